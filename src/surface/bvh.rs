//! A bounding-volume hierarchy over the triangles of a closed surface: the
//! spatial index that replaces the thesis' per-octant face lists (3.3.3).
//!
//! The thesis' mesher tests every face of Ω_s (or of the parent's face list)
//! against each new octant and casts its inside/outside ray against all faces,
//! so its time grows with the input's triangle count (3.3.4). Here every query
//! walks a BVH: an overlap query costs O(log n + k) for the k triangles whose
//! boxes meet the query box, and the "does anything overlap" query stops at
//! the first hit.
//!
//! Hand-written rather than parry3d-f64: we need an *exact* triangle–box
//! overlap (separating axes, Akenine-Möller 2001) inside the traversal, ray
//! parity with a degeneracy flag, and no conversion of the surface into
//! another crate's types; the whole index is ~300 lines and tested below.

use crate::mesh::Point;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use rayon::prelude::*;

type V3 = Vector3<f64>;

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: V3,
    pub max: V3,
}

impl Aabb {
    pub fn empty() -> Aabb {
        Aabb {
            min: V3::repeat(f64::INFINITY),
            max: V3::repeat(f64::NEG_INFINITY),
        }
    }
    pub fn new(min: V3, max: V3) -> Aabb {
        Aabb { min, max }
    }
    #[inline]
    pub fn grow(&mut self, p: &V3) {
        self.min = self.min.inf(p);
        self.max = self.max.sup(p);
    }
    #[inline]
    pub fn merge(&mut self, other: &Aabb) {
        self.min = self.min.inf(&other.min);
        self.max = self.max.sup(&other.max);
    }
    #[inline]
    pub fn overlaps(&self, other: &Aabb) -> bool {
        (0..3).all(|a| self.min[a] <= other.max[a] && other.min[a] <= self.max[a])
    }
    #[inline]
    pub fn centre(&self) -> V3 {
        (self.min + self.max) * 0.5
    }
    /// Squared distance from `p` to the box (0 inside).
    #[inline]
    pub fn distance_squared(&self, p: &V3) -> f64 {
        // Per axis the larger of (min − p), (p − max) and 0: at most one of
        // the first two is positive. Without branches: the closest-point
        // descent asks this of every node it meets, and which way a point
        // lies from a box is a coin toss to the branch predictor.
        let below = self.min - p;
        let above = p - self.max;
        let gap = below.sup(&above).sup(&V3::zeros());
        gap.x * gap.x + gap.y * gap.y + gap.z * gap.z
    }
    /// Parametric entry/exit of the ray `o + t d` (t ≥ 0); `None` when it misses.
    #[inline]
    fn ray_interval(&self, origin: &V3, inv_dir: &V3) -> Option<(f64, f64)> {
        let mut t0 = 0.0f64;
        let mut t1 = f64::INFINITY;
        for a in 0..3 {
            if !inv_dir[a].is_finite() {
                // Parallel to this slab: inside it or a miss (avoids 0·∞ = NaN).
                if origin[a] < self.min[a] || origin[a] > self.max[a] {
                    return None;
                }
                continue;
            }
            let ta = (self.min[a] - origin[a]) * inv_dir[a];
            let tb = (self.max[a] - origin[a]) * inv_dir[a];
            let (lo, hi) = if ta <= tb { (ta, tb) } else { (tb, ta) };
            t0 = t0.max(lo);
            t1 = t1.min(hi);
            if t0 > t1 {
                return None;
            }
        }
        Some((t0, t1))
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Node {
    bounds: Aabb,
    /// Leaf: first triangle slot; inner: index of the right child (the left is the next node).
    first_or_right: u32,
    /// Number of triangles for a leaf, 0 for an inner node.
    count: u32,
}

/// The points [`Bvh::max_and_strided_distances`] measures first, evenly
/// spread, for a lower bound of their largest distance.
pub const LARGEST_SEEDS: usize = 4096;

/// The BVH: triangles reordered into leaf order, plus the node array.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Triangle corners in leaf order (a copy, so traversal touches contiguous memory).
    corners: Vec<[V3; 3]>,
    /// The input index of each stored triangle.
    original: Vec<u32>,
    /// The stored triangles under each node, (first slot, count): a
    /// subtree's triangles are contiguous in leaf order.
    spans: Vec<(u32, u32)>,
    bounds: Aabb,
}

const LEAF_SIZE: usize = 4;

/// Ray directions for the inside test: fixed, irrational-looking, none parallel
/// to an axis or to a lattice diagonal, so octree lattice points and the
/// axis-aligned faces of test shapes never make every ray degenerate.
const RAY_DIRECTIONS: [[f64; 3]; 7] = [
    [0.5773, 0.6132, 0.5391],
    [-0.7023, 0.3317, 0.6245],
    [0.2113, -0.8421, 0.4961],
    [0.6661, 0.1234, -0.7355],
    [-0.3141, -0.5926, -0.7418],
    [0.9013, -0.3111, 0.3013],
    [-0.1618, 0.9732, -0.1635],
];

impl Bvh {
    /// Builds the hierarchy as a linear BVH (Karras 2012): every triangle
    /// gets a key, the Morton code of its box centre on a grid over the
    /// bounding cube of the vertices followed by its index; the keys are
    /// sorted once (a radix sort on the code bits), and every node splits its range where the
    /// highest bit differing within it turns to 1 (a binary search). In the
    /// code bits that is an octree-like spatial split; among equal codes it
    /// halves the range by index. After the O(n log n) sort the tree costs
    /// O(n), and it is the same on every run and thread count.
    pub fn build(surface: &TriangleSurface) -> Bvh {
        let n = surface.triangles.len();
        if n == 0 {
            return Bvh {
                nodes: vec![Node {
                    bounds: Aabb::empty(),
                    first_or_right: 0,
                    count: 0,
                }],
                corners: Vec::new(),
                original: Vec::new(),
                spans: vec![(0, 0)],
                bounds: Aabb::empty(),
            };
        }
        let (lo, hi) = surface
            .vertices
            .par_iter()
            .map(|p| (p.coords, p.coords))
            .reduce(
                || (V3::repeat(f64::INFINITY), V3::repeat(f64::NEG_INFINITY)),
                |a, b| (a.0.inf(&b.0), a.1.sup(&b.1)),
            );
        let index_bits = u64::BITS - (n as u64 - 1).leading_zeros();
        let axis_bits = ((u64::BITS - index_bits) / 3).min(RADIX_DIGIT_BITS);
        let cells = f64::from(1u32 << axis_bits);
        let extent = (hi - lo).max();
        let scale = if extent > 0.0 { cells / extent } else { 0.0 };
        let top = (1u64 << axis_bits) - 1;
        let mut keys: Vec<u64> = surface
            .triangles
            .par_iter()
            .enumerate()
            .map(|(t, &[a, b, c])| {
                let (a, b, c) = (
                    surface.vertices[a as usize].coords,
                    surface.vertices[b as usize].coords,
                    surface.vertices[c as usize].coords,
                );
                let centre = (a.inf(&b).inf(&c) + a.sup(&b).sup(&c)) * 0.5;
                let q = ((centre - lo) * scale).map(|x| (x as u64).min(top));
                (morton(q.x, q.y, q.z) << index_bits) | t as u64
            })
            .collect();
        radix_sort_codes(&mut keys, index_bits, 3 * axis_bits);
        let index_mask = (1u64 << index_bits) - 1;
        let original: Vec<u32> = keys.par_iter().map(|&k| (k & index_mask) as u32).collect();
        let corners: Vec<[V3; 3]> = original
            .par_iter()
            .map(|&i| surface.triangle(i as usize).map(|p| p.coords))
            .collect();
        let nodes = build_nodes(&keys, &corners);
        let bounds = nodes[0].bounds;
        let spans = subtree_spans(&nodes);
        Bvh {
            nodes,
            corners,
            original,
            spans,
            bounds,
        }
    }

    /// The bounding box of all triangles.
    pub fn bounds(&self) -> Aabb {
        self.bounds
    }

    pub fn triangle_count(&self) -> usize {
        self.corners.len()
    }

    /// Walks the nodes whose box passes `enter`, calling `leaf` with each
    /// stored triangle slot; stops as soon as `leaf` returns true.
    #[inline]
    fn walk(&self, enter: impl Fn(&Aabb) -> bool, leaf: impl FnMut(usize) -> bool) -> bool {
        self.walk_from(0, enter, leaf)
    }

    /// [`Bvh::walk`] over the subtree of node `start`, depth first, the left
    /// child first (so slots are met in storage order).
    #[inline]
    fn walk_from(
        &self,
        start: u32,
        enter: impl Fn(&Aabb) -> bool,
        mut leaf: impl FnMut(usize) -> bool,
    ) -> bool {
        if self.corners.is_empty() {
            return false;
        }
        // Every level of the tree consumes a bit of the 64-bit keys.
        let mut stack = [0u32; 66];
        stack[0] = start;
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let index = stack[top];
            let node = &self.nodes[index as usize];
            if !enter(&node.bounds) {
                continue;
            }
            if node.count > 0 {
                let first = node.first_or_right as usize;
                for slot in first..first + node.count as usize {
                    if leaf(slot) {
                        return true;
                    }
                }
            } else {
                // The left child is stored right after its parent.
                stack[top] = node.first_or_right;
                stack[top + 1] = index + 1;
                top += 2;
            }
        }
        false
    }

    /// Does any triangle overlap the closed box? (exact separating-axis test)
    pub fn any_overlaps_box(&self, bx: &Aabb) -> bool {
        let centre = bx.centre();
        let half = (bx.max - bx.min) * 0.5;
        self.walk(
            |b| b.overlaps(bx),
            |slot| triangle_box_overlap(&self.corners[slot], &centre, &half),
        )
    }

    /// Does any triangle overlapping the closed box satisfy `test` (given its
    /// corners)? Stops at the first that does.
    pub fn any_in_box(&self, bx: &Aabb, mut test: impl FnMut(&[V3; 3]) -> bool) -> bool {
        let centre = bx.centre();
        let half = (bx.max - bx.min) * 0.5;
        self.walk(
            |b| b.overlaps(bx),
            |slot| {
                let tri = &self.corners[slot];
                triangle_box_overlap(tri, &centre, &half) && test(tri)
            },
        )
    }

    /// [`Bvh::any_in_box`], skipping the nodes whose box `prune` says hold
    /// no triangle `test` could accept (so `prune` must be conservative: the
    /// answer is then the same, found sooner).
    pub fn any_in_box_pruned(
        &self,
        bx: &Aabb,
        prune: impl Fn(&Aabb) -> bool,
        mut test: impl FnMut(&[V3; 3]) -> bool,
    ) -> bool {
        let centre = bx.centre();
        let half = (bx.max - bx.min) * 0.5;
        self.walk(
            |b| b.overlaps(bx) && !prune(b),
            |slot| {
                let tri = &self.corners[slot];
                triangle_box_overlap(tri, &centre, &half) && test(tri)
            },
        )
    }

    /// Calls `visit` with a sample of the triangles overlapping the closed
    /// box: every one down to subtrees whose box is at most `detail` across,
    /// of which only the first overlapping triangle is taken. The cost is
    /// bounded by the box's size over `detail`, not by how finely the
    /// surface is tessellated (a 400k-triangle input costs what a 6k one does).
    pub fn sample_in_box(&self, bx: &Aabb, detail: f64, mut visit: impl FnMut(&[V3; 3])) {
        if self.corners.is_empty() {
            return;
        }
        let centre = bx.centre();
        let half = (bx.max - bx.min) * 0.5;
        let mut stack = [0u32; 66];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let index = stack[top];
            let node = &self.nodes[index as usize];
            if !node.bounds.overlaps(bx) {
                continue;
            }
            // A node inside the box holds only triangles inside it: no test.
            // (Not quite what the test says at the box's faces: it works
            // about the box centre, and a triangle lying exactly in a face
            // can round to just outside; such a triangle is in the closed
            // box, so taking it is the right answer.) Asked only of the
            // nodes that give triangles, not of those passed through.
            let inside = || {
                (0..3).all(|k| node.bounds.min[k] >= bx.min[k] && node.bounds.max[k] <= bx.max[k])
            };
            if (node.bounds.max - node.bounds.min).max() <= detail {
                // A small subtree gives its first triangle (in storage
                // order) that overlaps the box.
                let first = if inside() {
                    Some(self.spans[index as usize].0 as usize)
                } else {
                    self.first_overlapping(index, bx, &centre, &half)
                };
                if let Some(slot) = first {
                    visit(&self.corners[slot]);
                }
            } else if node.count > 0 {
                let inside = inside();
                let first = node.first_or_right as usize;
                for slot in first..first + node.count as usize {
                    if inside || triangle_box_overlap(&self.corners[slot], &centre, &half) {
                        visit(&self.corners[slot]);
                    }
                }
            } else {
                stack[top] = node.first_or_right;
                stack[top + 1] = index + 1;
                top += 2;
            }
        }
    }

    /// The first stored slot under node `index` whose triangle overlaps `bx`
    /// (of `centre` and `half` extents): a depth-first descent
    /// ([`Bvh::walk_from`]) that drops the children whose boxes miss it.
    /// (Testing the subtree's triangles in slot order, as this once did,
    /// tested dozens of triangles per subtree at 400k input triangles; the
    /// node boxes prune most of them.)
    fn first_overlapping(&self, index: u32, bx: &Aabb, centre: &V3, half: &V3) -> Option<usize> {
        let mut found = None;
        self.walk_from(
            index,
            |b| b.overlaps(bx),
            |slot| {
                let hit = triangle_box_overlap(&self.corners[slot], centre, half);
                if hit {
                    found = Some(slot);
                }
                hit
            },
        );
        found
    }

    /// The input indices of the triangles overlapping the closed box, ascending.
    pub fn triangles_overlapping_box(&self, bx: &Aabb) -> Vec<u32> {
        let centre = bx.centre();
        let half = (bx.max - bx.min) * 0.5;
        let mut out = Vec::new();
        self.walk(
            |b| b.overlaps(bx),
            |slot| {
                if triangle_box_overlap(&self.corners[slot], &centre, &half) {
                    out.push(self.original[slot]);
                }
                false
            },
        );
        out.sort_unstable();
        out
    }

    /// Calls `visit(i, j, corners_i, corners_j)` once for every unordered pair
    /// of triangles (input indices, in either order) whose bounding boxes,
    /// each grown by `margin`, overlap and which share no vertex: the
    /// candidate pairs of a self-intersection test. `triangles` are the index
    /// triples the tree was built from. Pairs with a common vertex are left
    /// out because their boxes always overlap, so in a fine mesh they are
    /// nearly all of the overlapping pairs (99% on a 400k-triangle cortex),
    /// and whether two triangles around one vertex fold over each other is
    /// better answered from that vertex's fan.
    ///
    /// The tree is descended against itself (node pairs, as in collision
    /// detection between two hierarchies): a pair of nodes whose boxes are
    /// apart drops every triangle pair under it at once, each candidate pair
    /// is met exactly once, and no walk restarts from the root, where one box
    /// query per triangle would find every pair twice and pay the descent
    /// n times. The upper levels of the descent run on rayon's threads, so
    /// `visit` is called concurrently and in no fixed order.
    pub fn for_each_overlapping_pair<F>(&self, margin: f64, triangles: &[[u32; 3]], visit: F)
    where
        F: Fn(u32, u32, &[V3; 3], &[V3; 3]) + Sync,
    {
        assert_eq!(
            triangles.len(),
            self.corners.len(),
            "the index triples the tree was built from"
        );
        if self.corners.len() < 2 {
            return;
        }
        let walk = PairWalk {
            bvh: self,
            boxes: self
                .corners
                .par_iter()
                .map(|[a, b, c]| Aabb::new(a.inf(b).inf(c), a.sup(b).sup(c)))
                .collect(),
            ids: self
                .original
                .par_iter()
                .map(|&t| triangles[t as usize])
                .collect(),
            spans: &self.spans,
            margin,
            visit: &visit,
        };
        walk.within(0, 0);
    }

    /// The closest point of the surface to `p`: (point, input triangle index,
    /// distance). Among triangles at the same distance (a point nearest to an
    /// edge or a vertex) the lowest index wins, so the answer does not depend
    /// on the shape of the tree.
    pub fn closest_point(&self, p: &Point) -> Option<(Point, u32, f64)> {
        self.closest_point_within(p, f64::INFINITY)
    }

    /// The distance from each of `points` to the nearest triangle (infinite
    /// when there is none): what [`Bvh::closest_point`] gives each, found
    /// faster when the points come in a coherent order (a surface's vertices,
    /// its triangles' centroids). The distance to a set is 1-Lipschitz, so
    /// the previous point's distance plus the step to the next bounds the
    /// next one, and its search starts pruned to that radius.
    pub fn distances_from(&self, points: &[Point]) -> Vec<f64> {
        const RUN: usize = 256;
        points
            .par_chunks(RUN)
            .flat_map_iter(|run| {
                let mut previous: Option<(Point, f64)> = None;
                run.iter()
                    .map(|p| {
                        let bound = previous.map(|(q, d)| {
                            // Rounding margin: the bound must never cut the true answer.
                            (d + (p - q).norm()) * (1.0 + 1e-9) + 1e-300
                        });
                        let found = bound
                            .and_then(|r| self.closest_point_within(p, r))
                            .or_else(|| self.closest_point(p));
                        let d = found.map_or(f64::INFINITY, |c| c.2);
                        previous = d.is_finite().then_some((*p, d));
                        d
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// The largest distance from `points` to the surface (exactly what the
    /// largest of [`Bvh::distances_from`] is), and the distances of every
    /// `stride`-th point (the first, the `stride + 1`-th, ...; for a mean).
    ///
    /// Only the largest is wanted of most points, so most need no closest
    /// point. First the strided points and [`LARGEST_SEEDS`] evenly spread
    /// ones are measured: their largest distance L is a lower bound of the
    /// answer, and on a surface sampled finely it is close to it. Then a
    /// point needs nothing when a bound of its distance is at most the
    /// largest found so far (≥ L): the previous point's bound plus the step
    /// (the distance to a set is 1-Lipschitz), or else the distance to a
    /// triangle found within that radius (a search that stops at the
    /// first). Only a point farther than every bound gets its closest
    /// point, and it raises the largest. The cost follows the surface's size over the distances'
    /// spread, not the number of points.
    pub fn max_and_strided_distances(&self, points: &[Point], stride: usize) -> (f64, Vec<f64>) {
        let (largest, _, kept) = self.largest_distances_within(points, stride, None);
        (largest, kept)
    }

    /// [`Bvh::max_and_strided_distances`], with also the largest distance of
    /// the points `within` marks (one flag per point; `None` when it marks
    /// none, or is not given): one pass instead of a second over those points. A marked
    /// point is skipped only when its bound is at most the marked points'
    /// largest so far, the others at most everyone's, so both are exact.
    pub fn largest_distances_within(
        &self,
        points: &[Point],
        stride: usize,
        within: Option<&[bool]>,
    ) -> (f64, Option<f64>, Vec<f64>) {
        const RUN: usize = 256;
        let stride = stride.max(1);
        let spread = points.len().div_ceil(LARGEST_SEEDS).max(1);
        let marked = |i: usize| within.is_some_and(|w| w[i]);
        let distance = |p: &Point| self.closest_point(p).map_or(f64::INFINITY, |c| c.2);
        let measured: Vec<(usize, f64)> = (0..points.len())
            .into_par_iter()
            .filter(|i| i % stride == 0 || i % spread == 0)
            .map(|i| (i, distance(&points[i])))
            .collect();
        let lower = measured.iter().map(|m| m.1).fold(0.0, f64::max);
        let lower_within = measured
            .iter()
            .filter(|m| marked(m.0))
            .map(|m| m.1)
            .fold(0.0, f64::max);
        let kept: Vec<f64> = measured
            .iter()
            .filter(|(i, _)| i % stride == 0)
            .map(|m| m.1)
            .collect();
        let (largest, largest_within) = points
            .par_chunks(RUN)
            .enumerate()
            .map(|(run_index, run)| {
                let (mut largest, mut largest_within) = (lower, lower_within);
                // The previous point and an upper bound of its distance.
                let mut previous: Option<(Point, f64)> = None;
                for (k, p) in run.iter().enumerate() {
                    let is_marked = marked(run_index * RUN + k);
                    let needed = if is_marked { largest_within } else { largest };
                    // Rounding margin: the bound must never fall below the true distance.
                    let bound = previous.map(|(q, d)| (d + (p - q).norm()) * (1.0 + 1e-9) + 1e-300);
                    if let Some(b) = bound.filter(|&b| b <= needed) {
                        previous = Some((*p, b));
                        continue;
                    }
                    if let Some(b) = self.distance_bound_within(p, needed) {
                        previous = Some((*p, b));
                        continue;
                    }
                    let d = distance(p);
                    largest = largest.max(d);
                    if is_marked {
                        largest_within = largest_within.max(d);
                    }
                    previous = d.is_finite().then_some((*p, d));
                }
                (largest, largest_within)
            })
            .reduce(
                || (lower, lower_within),
                |a, b| (a.0.max(b.0), a.1.max(b.1)),
            );
        let any_marked = within.is_some_and(|w| w.iter().any(|&m| m));
        (largest, any_marked.then_some(largest_within), kept)
    }

    /// The distance to some triangle strictly within `radius` of `p` (by a
    /// relative 1e-12, so that a point whose closest distance rounds to the
    /// radius is never counted as within it), `None` when there is none: an
    /// upper bound of `p`'s distance. Stops at the first such triangle, the
    /// nearer child first, so the bound is usually close to the distance.
    pub fn distance_bound_within(&self, p: &Point, radius: f64) -> Option<f64> {
        if self.corners.is_empty() || radius.is_nan() || radius <= 0.0 {
            return None;
        }
        let q = p.coords;
        let limit = radius * radius * (1.0 - 1e-12);
        let mut stack = [0u32; 66];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let i = stack[top];
            let node = &self.nodes[i as usize];
            if node.bounds.distance_squared(&q) >= limit {
                continue;
            }
            if node.count > 0 {
                let first = node.first_or_right as usize;
                let nearest = self.corners[first..first + node.count as usize]
                    .iter()
                    .map(|tri| (closest_on_triangle(&q, tri) - q).norm_squared())
                    .fold(f64::INFINITY, f64::min);
                if nearest < limit {
                    return Some(nearest.sqrt());
                }
            } else {
                top = self.push_children_nearer_last(&mut stack, top, i, &q);
            }
        }
        None
    }

    /// Pushes inner node `i`'s two children onto a depth-first stack, the
    /// one whose box is nearer to `q` last (so it is searched first); the
    /// new top.
    #[inline]
    fn push_children_nearer_last(
        &self,
        stack: &mut [u32; 66],
        top: usize,
        i: u32,
        q: &V3,
    ) -> usize {
        let left = i + 1;
        let right = self.nodes[i as usize].first_or_right;
        let dl = self.nodes[left as usize].bounds.distance_squared(q);
        let dr = self.nodes[right as usize].bounds.distance_squared(q);
        let (near, far) = if dl < dr {
            (left, right)
        } else {
            (right, left)
        };
        stack[top] = far;
        stack[top + 1] = near;
        top + 2
    }

    /// [`Bvh::closest_point`] if it is within `radius` of `p`, else `None`;
    /// boxes farther than `radius` are pruned from the start.
    pub fn closest_point_within(&self, p: &Point, radius: f64) -> Option<(Point, u32, f64)> {
        if self.corners.is_empty() {
            return None;
        }
        let q = p.coords;
        // No triangle yet: any one within the radius beats this.
        let mut best = (V3::zeros(), u32::MAX, radius * radius);
        // Depth-first, nearer child first, pruning boxes farther than the best
        // so far. A fixed stack: a level adds one entry, and the Morton keys
        // give the tree at most 64 levels (no allocation per query).
        let mut stack = [0u32; 66];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let i = stack[top];
            let node = &self.nodes[i as usize];
            // `>`, not `>=`: a box at the best distance may hold a tie with a lower index.
            if node.bounds.distance_squared(&q) > best.2 {
                continue;
            }
            if node.count > 0 {
                let first = node.first_or_right as usize;
                for slot in first..first + node.count as usize {
                    let c = closest_on_triangle(&q, &self.corners[slot]);
                    let d = (c - q).norm_squared();
                    if d < best.2 || (d == best.2 && self.original[slot] < best.1) {
                        best = (c, self.original[slot], d);
                    }
                }
            } else {
                top = self.push_children_nearer_last(&mut stack, top, i, &q);
            }
        }
        (best.1 != u32::MAX).then(|| (Point::from(best.0), best.1, best.2.sqrt()))
    }

    /// The nearest intersection of the ray `origin + t·dir`, t > 0: (t, input
    /// triangle index; the lowest among hits at the same t).
    pub fn first_hit(&self, origin: &Point, dir: &V3) -> Option<(f64, u32)> {
        let o = origin.coords;
        let inv = dir.map(|d| 1.0 / d);
        let mut best: Option<(f64, u32)> = None;
        let mut stack: Vec<u32> = vec![0];
        if self.corners.is_empty() {
            return None;
        }
        while let Some(i) = stack.pop() {
            let node = &self.nodes[i as usize];
            let Some((t0, _)) = node.bounds.ray_interval(&o, &inv) else {
                continue;
            };
            if best.is_some_and(|(t, _)| t0 > t) {
                continue;
            }
            if node.count > 0 {
                let first = node.first_or_right as usize;
                for slot in first..first + node.count as usize {
                    if let Some(hit) = ray_triangle(&o, dir, &self.corners[slot]) {
                        let better = |(t, i): (f64, u32)| {
                            hit.t < t || (hit.t == t && self.original[slot] < i)
                        };
                        if hit.t > 0.0 && best.is_none_or(better) {
                            best = Some((hit.t, self.original[slot]));
                        }
                    }
                }
            } else {
                stack.push(node.first_or_right);
                stack.push(i + 1);
            }
        }
        best
    }

    /// The thickness of Ω behind the triangles overlapping the closed box:
    /// the least, over at most `samples` of them (spread over the box, so
    /// the cost does not grow with a finer input), of the distance
    /// from a triangle's centroid along its inward normal to the next
    /// triangle the ray meets (infinite when it meets none, as for an open
    /// or inward surface). For an outward surface that is the local wall
    /// thickness: a plate's, a tube's diameter, a protrusion's width — what a
    /// mesh of Ω must resolve with cells smaller than it.
    pub fn thinnest_wall_in_box(&self, bx: &Aabb, samples: usize) -> f64 {
        // Patches of about a √samples-th of the box, one triangle each.
        let detail = (bx.max - bx.min).max() / (samples.max(1) as f64).sqrt();
        let mut tris = Vec::new();
        self.sample_in_box(bx, detail, |t| tris.push(*t));
        let step = tris.len().div_ceil(samples.max(1)).max(1);
        tris.iter()
            .step_by(step)
            .map(|t| self.wall_behind(t))
            .fold(f64::INFINITY, f64::min)
    }

    /// The distance from the centroid of a triangle along its inward normal
    /// to the next triangle (see [`Bvh::thinnest_wall_in_box`]).
    fn wall_behind(&self, tri: &[V3; 3]) -> f64 {
        let [a, b, c] = *tri;
        let normal = (b - a).cross(&(c - a));
        let len = normal.norm();
        if len == 0.0 {
            return f64::INFINITY;
        }
        let inward = -normal / len;
        let centroid = Point::from((a + b + c) / 3.0);
        // The ray starts on the triangle itself: hits within a hair of the
        // start are the triangle (or its neighbours across an edge).
        let size = (b - a).norm().max((c - a).norm()).max((c - b).norm());
        let start = centroid + inward * (1e-6 * size);
        self.first_hit(&start, &inward)
            .map_or(f64::INFINITY, |(t, _)| t + 1e-6 * size)
    }

    /// Crossings of the ray `origin + t·dir` (t > 0) with the surface, and
    /// whether any crossing was degenerate (through an edge or a vertex, or
    /// grazing, within a relative tolerance) so that its parity cannot be trusted.
    pub fn ray_crossings(&self, origin: &Point, dir: &V3) -> (usize, bool) {
        let o = origin.coords;
        let inv = dir.map(|d| 1.0 / d);
        let mut count = 0usize;
        let mut degenerate = false;
        self.walk(
            |b| b.ray_interval(&o, &inv).is_some(),
            |slot| {
                if let Some(hit) = ray_triangle(&o, dir, &self.corners[slot]) {
                    if hit.t > 0.0 {
                        count += 1;
                        degenerate |= hit.near_edge;
                    }
                }
                false
            },
        );
        (count, degenerate)
    }

    /// Is `p` inside the closed surface?
    ///
    /// The thesis (3.3.3) casts one ray to a point outside the bounding box and
    /// counts crossings; a ray through an edge or a vertex then counts a
    /// crossing twice or not at all. We cast rays along fixed non-axis
    /// directions and discard every ray that passes within a tolerance of an
    /// edge or vertex (or grazes a face): the first clean ray's parity decides.
    /// Only if all seven rays are degenerate (a point on the surface itself)
    /// does the majority of their parities decide. Points outside the
    /// bounding box are outside without a ray. The rays are cast shortest
    /// first (to the bounding box).
    pub fn contains(&self, p: &Point) -> bool {
        let b = &self.bounds;
        if (0..3).any(|a| p[a] < b.min[a] || p[a] > b.max[a]) {
            return false;
        }
        // The shortest ray first: a ray's cost is the boxes it passes, and
        // any clean ray gives the same parity.
        let exit = |d: &[f64; 3]| {
            (0..3)
                .map(|a| {
                    let bound = if d[a] > 0.0 { b.max[a] } else { b.min[a] };
                    (bound - p[a]) / d[a]
                })
                .fold(f64::INFINITY, f64::min)
        };
        let mut order = RAY_DIRECTIONS;
        order.sort_by(|x, y| exit(x).total_cmp(&exit(y)));
        let mut fallback_inside = 0;
        for d in order {
            let dir = V3::from(d).normalize();
            let (crossings, degenerate) = self.ray_crossings(p, &dir);
            let inside = crossings % 2 == 1;
            if !degenerate {
                return inside;
            }
            fallback_inside += inside as usize;
        }
        2 * fallback_inside > RAY_DIRECTIONS.len()
    }
}

/// Levels of the pair descent ([`Bvh::for_each_overlapping_pair`]) that
/// fork with `rayon::join`: enough tasks to balance two to a few dozen
/// cores, few enough that forking costs nothing next to the leaf tests.
const PARALLEL_PAIR_DEPTH: u32 = 12;

/// Subtrees of at most this many triangles are paired by testing all their
/// triangles' boxes rather than by descending to the leaves: at the bottom
/// levels the node tests cost as much as the box tests they would save (8
/// is a little faster than descending to the 4-triangle leaves, 16 no
/// faster than 8; figures: docs/benchmarks.md, "Figures behind code comments").
const PAIR_BLOCK: usize = 8;

/// The state of one [`Bvh::for_each_overlapping_pair`] descent.
struct PairWalk<'a, F> {
    bvh: &'a Bvh,
    /// The box of each stored triangle, in slot order: every box is met in
    /// many node pairs, so it is computed once.
    boxes: Vec<Aabb>,
    /// The vertex ids of each stored triangle, in slot order.
    ids: Vec<[u32; 3]>,
    /// The stored triangles under each node: (first slot, count).
    spans: &'a [(u32, u32)],
    margin: f64,
    visit: &'a F,
}

impl<F> PairWalk<'_, F>
where
    F: Fn(u32, u32, &[V3; 3], &[V3; 3]) + Sync,
{
    /// Do the triangles in slots `i` and `j` share a vertex? Asked before the
    /// box test: of the pairs it meets, most do (and are dropped sooner).
    #[inline]
    fn adjacent(&self, i: usize, j: usize) -> bool {
        let (a, b) = (&self.ids[i], &self.ids[j]);
        a.iter().any(|v| b.contains(v))
    }

    /// Do the boxes, each grown by the margin, overlap? Without branches:
    /// the outcome is a coin toss at the leaves, where a mispredicted
    /// branch costs more than the six comparisons.
    #[inline]
    fn meet(&self, a: &Aabb, b: &Aabb) -> bool {
        let m = self.margin;
        (a.min.x <= b.max.x + m)
            & (b.min.x <= a.max.x + m)
            & (a.min.y <= b.max.y + m)
            & (b.min.y <= a.max.y + m)
            & (a.min.z <= b.max.z + m)
            & (b.min.z <= a.max.z + m)
    }

    /// The pairs of triangles both under node `n`.
    fn within(&self, n: u32, depth: u32) {
        let node = &self.bvh.nodes[n as usize];
        let (first, count) = self.spans[n as usize];
        if count as usize <= PAIR_BLOCK {
            let first = first as usize;
            let end = first + count as usize;
            for i in first..end {
                for j in i + 1..end {
                    if !self.adjacent(i, j) && self.meet(&self.boxes[i], &self.boxes[j]) {
                        self.report(i, j);
                    }
                }
            }
            return;
        }
        let (left, right) = (n + 1, node.first_or_right);
        if depth < PARALLEL_PAIR_DEPTH {
            rayon::join(
                || self.within(left, depth + 1),
                || {
                    rayon::join(
                        || self.within(right, depth + 1),
                        || self.between(left, right, depth + 1),
                    )
                },
            );
        } else {
            self.within(left, depth + 1);
            self.within(right, depth + 1);
            self.between(left, right, depth + 1);
        }
    }

    /// The pairs of one triangle under node `a` and one under node `b`
    /// (disjoint subtrees).
    fn between(&self, a: u32, b: u32, depth: u32) {
        let (na, nb) = (&self.bvh.nodes[a as usize], &self.bvh.nodes[b as usize]);
        if !self.meet(&na.bounds, &nb.bounds) {
            return;
        }
        let (sa, sb) = (self.spans[a as usize], self.spans[b as usize]);
        if sa.1 as usize <= PAIR_BLOCK && sb.1 as usize <= PAIR_BLOCK {
            let (fa, fb) = (sa.0 as usize, sb.0 as usize);
            let boxes_b = &self.boxes[fb..fb + sb.1 as usize];
            for i in fa..fa + sa.1 as usize {
                let bi = &self.boxes[i];
                if !self.meet(bi, &nb.bounds) {
                    continue;
                }
                for (k, bj) in boxes_b.iter().enumerate() {
                    if !self.adjacent(i, fb + k) && self.meet(bi, bj) {
                        self.report(i, fb + k);
                    }
                }
            }
            return;
        }
        // Open the inner node with the larger box (both inner: the one whose
        // children are likelier to fall apart from the other).
        let extent = |n: &Node| (n.bounds.max - n.bounds.min).max();
        let open_a =
            sb.1 as usize <= PAIR_BLOCK || (sa.1 as usize > PAIR_BLOCK && extent(na) >= extent(nb));
        let (open, keep) = if open_a { (a, b) } else { (b, a) };
        let node = &self.bvh.nodes[open as usize];
        let (left, right) = (open + 1, node.first_or_right);
        if depth < PARALLEL_PAIR_DEPTH {
            rayon::join(
                || self.between(left, keep, depth + 1),
                || self.between(right, keep, depth + 1),
            );
        } else {
            self.between(left, keep, depth + 1);
            self.between(right, keep, depth + 1);
        }
    }

    #[inline]
    fn report(&self, i: usize, j: usize) {
        let c = &self.bvh.corners;
        (self.visit)(self.bvh.original[i], self.bvh.original[j], &c[i], &c[j]);
    }
}

/// The stored triangles under each node, (first slot, count): children
/// come after their parent, so one backward sweep.
fn subtree_spans(nodes: &[Node]) -> Vec<(u32, u32)> {
    let mut spans = vec![(0u32, 0u32); nodes.len()];
    for n in (0..nodes.len()).rev() {
        let node = &nodes[n];
        spans[n] = if node.count > 0 {
            (node.first_or_right, node.count)
        } else {
            let (l, r) = (spans[n + 1], spans[node.first_or_right as usize]);
            (l.0, l.1 + r.1)
        };
    }
    spans
}

/// Interleaves the low 21 bits of x, y, z into a 63-bit Morton code.
fn morton(x: u64, y: u64, z: u64) -> u64 {
    fn spread(v: u64) -> u64 {
        let mut v = v & 0x1f_ffff;
        v = (v | (v << 32)) & 0x001f_0000_0000_ffff;
        v = (v | (v << 16)) & 0x001f_0000_ff00_00ff;
        v = (v | (v << 8)) & 0x100f_00f0_0f00_f00f;
        v = (v | (v << 4)) & 0x10c3_0c30_c30c_30c3;
        (v | (v << 2)) & 0x1249_2492_4924_9249
    }
    (spread(x) << 2) | (spread(y) << 1) | spread(z)
}

/// Bits per radix digit, and at most per axis of the Morton code: three
/// passes sort a 4096³ grid, finer than any leaf needs.
const RADIX_DIGIT_BITS: u32 = 12;

/// Sorts keys built as `code << index_bits | index` in index order, by their
/// `code_bits` code bits: an LSD radix sort, stable, so equal codes stay in
/// index order and the result is that of sorting the whole keys. Linear, where
/// a comparison sort of 400k keys costs several times more on one core.
fn radix_sort_codes(keys: &mut Vec<u64>, index_bits: u32, code_bits: u32) {
    let mask = (1u64 << RADIX_DIGIT_BITS) - 1;
    let mut buffer = vec![0u64; keys.len()];
    let mut shift = index_bits;
    while shift < index_bits + code_bits {
        let digit = |k: u64| ((k >> shift) & mask) as usize;
        let mut offset = vec![0usize; 1 << RADIX_DIGIT_BITS];
        for &k in keys.iter() {
            offset[digit(k)] += 1;
        }
        let mut sum = 0;
        for o in offset.iter_mut() {
            let count = *o;
            *o = sum;
            sum += count;
        }
        for &k in keys.iter() {
            let slot = &mut offset[digit(k)];
            buffer[*slot] = k;
            *slot += 1;
        }
        std::mem::swap(keys, &mut buffer);
        shift += RADIX_DIGIT_BITS;
    }
}

/// Where to split a sorted range of keys: the first key with the highest
/// bit that differs between its ends (all keys share the bits above it).
fn split_point(keys: &[u64]) -> usize {
    let (first, last) = (keys[0], keys[keys.len() - 1]);
    let bit = 1u64 << (63 - (first ^ last).leading_zeros());
    keys.partition_point(|k| k & bit == 0)
}

/// Subtrees above this many triangles are built on two threads.
const PARALLEL_BUILD: usize = 8192;

fn leaf_bounds(corners: &[[V3; 3]]) -> Aabb {
    let mut b = Aabb::empty();
    for tri in corners {
        for p in tri {
            b.grow(p);
        }
    }
    b
}

/// How many nodes the subtree over `keys` has (the splits alone, no boxes).
fn count_nodes(keys: &[u64]) -> usize {
    if keys.len() <= LEAF_SIZE {
        return 1;
    }
    let mid = split_point(keys);
    1 + count_nodes(&keys[..mid]) + count_nodes(&keys[mid..])
}

/// Writes the subtree over `keys` (first stored slot `first`) into `out`
/// from `*cursor` on, in depth-first order; `base` is the index of `out[0]`
/// in the whole node array. Node boxes are merged bottom-up. Returns the
/// subtree's box.
fn build_into(
    out: &mut [Node],
    base: usize,
    cursor: &mut usize,
    keys: &[u64],
    first: usize,
    corners: &[[V3; 3]],
) -> Aabb {
    let index = *cursor;
    *cursor += 1;
    if keys.len() <= LEAF_SIZE {
        let bounds = leaf_bounds(&corners[first..first + keys.len()]);
        out[index] = Node {
            bounds,
            first_or_right: first as u32,
            count: keys.len() as u32,
        };
        return bounds;
    }
    let mid = split_point(keys);
    let (left, right) = keys.split_at(mid);
    let mut bounds = build_into(out, base, cursor, left, first, corners);
    let right_index = base + *cursor;
    bounds.merge(&build_into(out, base, cursor, right, first + mid, corners));
    out[index] = Node {
        bounds,
        first_or_right: right_index as u32,
        count: 0,
    };
    bounds
}

/// A piece of the top of the tree, in depth-first order: an inner node, or a
/// subtree small enough for one thread (its first slot and triangle count).
enum Piece {
    Inner,
    Subtree { first: usize, len: usize },
}

/// Splits the top of the tree until every piece has at most `grain` triangles.
fn plan(keys: &[u64], first: usize, grain: usize, pieces: &mut Vec<Piece>) {
    if keys.len() <= grain {
        pieces.push(Piece::Subtree {
            first,
            len: keys.len(),
        });
        return;
    }
    pieces.push(Piece::Inner);
    let mid = split_point(keys);
    plan(&keys[..mid], first, grain, pieces);
    plan(&keys[mid..], first + mid, grain, pieces);
}

/// All nodes over the sorted `keys`, in depth-first order (the left child
/// right after its parent). The top of the tree is cut into pieces; each
/// small subtree's node count is known from its splits, so every subtree is
/// built in parallel straight into its place in the one node array, and the
/// few inner nodes above them are linked last. The array is the same as a
/// sequential build's.
fn build_nodes(keys: &[u64], corners: &[[V3; 3]]) -> Vec<Node> {
    let mut pieces = Vec::new();
    plan(keys, 0, PARALLEL_BUILD, &mut pieces);
    let sizes: Vec<usize> = pieces
        .par_iter()
        .map(|piece| match *piece {
            Piece::Inner => 1,
            Piece::Subtree { first, len } => count_nodes(&keys[first..first + len]),
        })
        .collect();
    let empty = Node {
        bounds: Aabb::empty(),
        first_or_right: 0,
        count: 0,
    };
    let mut nodes = vec![empty; sizes.iter().sum()];
    let mut offsets = Vec::with_capacity(pieces.len());
    let mut slices = Vec::with_capacity(pieces.len());
    let mut rest = nodes.as_mut_slice();
    let mut offset = 0;
    for &size in &sizes {
        let (head, tail) = rest.split_at_mut(size);
        offsets.push(offset);
        slices.push(head);
        offset += size;
        rest = tail;
    }
    pieces
        .par_iter()
        .zip(slices)
        .zip(&offsets)
        .for_each(|((piece, out), &base)| {
            if let Piece::Subtree { first, len } = *piece {
                let mut cursor = 0;
                build_into(
                    out,
                    base,
                    &mut cursor,
                    &keys[first..first + len],
                    first,
                    corners,
                );
                debug_assert_eq!(cursor, out.len());
            }
        });
    let mut next = 0;
    link(&pieces, &offsets, &mut nodes, &mut next);
    nodes
}

/// Fills in the inner nodes of the top of the tree (piece `*next` and the
/// pieces below it); returns the box of that piece.
fn link(pieces: &[Piece], offsets: &[usize], nodes: &mut [Node], next: &mut usize) -> Aabb {
    let here = *next;
    *next += 1;
    match pieces[here] {
        Piece::Subtree { .. } => nodes[offsets[here]].bounds,
        Piece::Inner => {
            let mut bounds = link(pieces, offsets, nodes, next);
            let right = offsets[*next];
            bounds.merge(&link(pieces, offsets, nodes, next));
            nodes[offsets[here]] = Node {
                bounds,
                first_or_right: right as u32,
                count: 0,
            };
            bounds
        }
    }
}

struct RayHit {
    t: f64,
    near_edge: bool,
}

/// Möller–Trumbore ray/triangle intersection; also flags hits within a
/// relative tolerance of an edge (barycentric coordinate near 0) or a ray
/// nearly parallel to the triangle's plane.
#[inline]
fn ray_triangle(o: &V3, d: &V3, tri: &[V3; 3]) -> Option<RayHit> {
    const EPS: f64 = 1e-9;
    let e1 = tri[1] - tri[0];
    let e2 = tri[2] - tri[0];
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    let scale = e1.norm() * e2.norm();
    if det.abs() <= 1e-12 * scale {
        // Parallel to the plane: a crossing is impossible unless the ray lies in it;
        // treat an in-plane ray as degenerate so it is never trusted.
        let n = e1.cross(&e2);
        let dist = (o - tri[0]).dot(&n);
        if dist.abs() <= 1e-12 * scale * (o - tri[0]).norm().max(1.0) {
            return Some(RayHit {
                t: 1.0,
                near_edge: true,
            });
        }
        return None;
    }
    let inv = 1.0 / det;
    let s = o - tri[0];
    let u = s.dot(&p) * inv;
    if !(-EPS..=1.0 + EPS).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    if v < -EPS || u + v > 1.0 + EPS {
        return None;
    }
    let t = e2.dot(&q) * inv;
    let w = 1.0 - u - v;
    let near_edge = u.abs() <= EPS || v.abs() <= EPS || w.abs() <= EPS || det.abs() <= 1e-6 * scale;
    Some(RayHit { t, near_edge })
}

/// Closest point of triangle `tri` to `p` (Ericson, Real-Time Collision Detection 5.1.5).
pub fn closest_on_triangle(p: &V3, tri: &[V3; 3]) -> V3 {
    let (a, b, c) = (tri[0], tri[1], tri[2]);
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    // Each edge-region parameter below has a denominator that is zero only
    // when the edge has zero length (a degenerate triangle, which a
    // registered or fitted mesh's boundary may have): its first end then.
    let ratio = |num: f64, den: f64| if den > 0.0 { num / den } else { 0.0 };
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * ratio(d1, d1 - d3);
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * ratio(d2, d2 - d6);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ratio(d4 - d3, (d4 - d3) + (d5 - d6));
    }
    let sum = va + vb + vc;
    if sum.abs() <= f64::MIN_POSITIVE {
        // A degenerate triangle (validated surfaces have none, a registered
        // mesh's boundary may): its closest vertex is as good as any point.
        return [a, b, c]
            .into_iter()
            .min_by(|x, y| (x - p).norm_squared().total_cmp(&(y - p).norm_squared()))
            .expect("three vertices");
    }
    a + ab * (vb / sum) + ac * (vc / sum)
}

/// Exact (closed) triangle–box overlap by the separating axis theorem
/// (Akenine-Möller, "Fast 3D triangle-box overlap testing", 2001): the 3 box
/// normals, the triangle normal and the 9 edge cross products.
#[inline]
pub fn triangle_box_overlap(tri: &[V3; 3], centre: &V3, half: &V3) -> bool {
    let v = [tri[0] - centre, tri[1] - centre, tri[2] - centre];
    // Box face normals: the triangle's bounds against the box.
    for a in 0..3 {
        let lo = v[0][a].min(v[1][a]).min(v[2][a]);
        let hi = v[0][a].max(v[1][a]).max(v[2][a]);
        if lo > half[a] || hi < -half[a] {
            return false;
        }
    }
    let e = [v[1] - v[0], v[2] - v[1], v[0] - v[2]];
    // The nine cross products of box axes and triangle edges.
    for edge in &e {
        for a in 0..3 {
            let mut axis = V3::zeros();
            axis[(a + 1) % 3] = -edge[(a + 2) % 3];
            axis[(a + 2) % 3] = edge[(a + 1) % 3];
            if axis.norm_squared() == 0.0 {
                continue;
            }
            let p0 = axis.dot(&v[0]);
            let p1 = axis.dot(&v[1]);
            let p2 = axis.dot(&v[2]);
            let r = half[0] * axis[0].abs() + half[1] * axis[1].abs() + half[2] * axis[2].abs();
            if p0.min(p1).min(p2) > r || p0.max(p1).max(p2) < -r {
                return false;
            }
        }
    }
    // Triangle plane against the box.
    let n = e[0].cross(&e[1]);
    let d = n.dot(&v[0]);
    let r = half[0] * n[0].abs() + half[1] * n[1].abs() + half[2] * n[2].abs();
    d.abs() <= r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cube_surface, octahedron_sphere};

    #[test]
    fn distances_from_coherent_points_are_the_closest_points_distances() {
        let surface = crate::shapes::icosphere(Point::new(0.0, 0.0, 0.0), 1.0, 3);
        let bvh = Bvh::build(&surface);
        // A coherent run (the sphere's vertices scaled out), then jumps.
        let mut points: Vec<Point> = surface
            .vertices
            .iter()
            .map(|v| Point::from(v.coords * 1.3))
            .collect();
        points.extend((0..500).map(|i| {
            let t = i as f64 * 0.7;
            Point::new(3.0 * t.sin(), 2.0 * (1.3 * t).cos(), (0.4 * t).sin())
        }));
        let fast = bvh.distances_from(&points);
        for (p, d) in points.iter().zip(&fast) {
            let exact = bvh.closest_point(p).unwrap().2;
            assert_eq!(*d, exact, "at {p:?}");
        }
        assert!(Bvh::build(&TriangleSurface::new(vec![], vec![]))
            .distances_from(&points[..3])
            .iter()
            .all(|d| d.is_infinite()));
    }

    #[test]
    fn the_largest_distance_skipping_points_is_the_largest_of_every_query() {
        let surface = crate::shapes::icosphere(Point::new(0.0, 0.0, 0.0), 1.0, 3);
        let bvh = Bvh::build(&surface);
        // A fine coherent walk around the sphere at varying height, then jumps.
        let mut points: Vec<Point> = (0..5000)
            .map(|i| {
                let t = i as f64 * 0.01;
                let r = 1.2 + 0.3 * (7.0 * t).sin();
                Point::new(r * t.cos(), r * t.sin(), 0.2 * (3.0 * t).cos())
            })
            .collect();
        points.extend((0..500).map(|i| {
            let t = i as f64 * 0.7;
            Point::new(3.0 * t.sin(), 2.0 * (1.3 * t).cos(), (0.4 * t).sin())
        }));
        let every = bvh.distances_from(&points);
        let largest = every.iter().copied().fold(0.0, f64::max);
        for stride in [1, 3, 1000, usize::MAX] {
            let (found, kept) = bvh.max_and_strided_distances(&points, stride);
            assert_eq!(found, largest, "stride {stride}");
            let wanted: Vec<f64> = every.iter().copied().step_by(stride).collect();
            assert_eq!(kept, wanted, "stride {stride}");
        }
        let (none, _) =
            Bvh::build(&TriangleSurface::new(vec![], vec![])).max_and_strided_distances(&points, 1);
        assert!(none.is_infinite());
        // The largest over a marked subset (every third point, and the
        // jumps past 5,200), found in the same pass.
        let within: Vec<bool> = (0..points.len()).map(|i| i % 3 == 0 || i > 5200).collect();
        let wanted = every
            .iter()
            .zip(&within)
            .filter(|(_, &w)| w)
            .map(|(&d, _)| d)
            .fold(0.0, f64::max);
        for stride in [1, 1000, usize::MAX] {
            let (found, found_within, _) =
                bvh.largest_distances_within(&points, stride, Some(&within));
            assert_eq!(found, largest, "stride {stride}");
            assert_eq!(found_within, Some(wanted), "stride {stride}");
        }
        let nothing = vec![false; points.len()];
        assert_eq!(
            bvh.largest_distances_within(&points, 1, Some(&nothing)).1,
            None
        );
    }

    #[test]
    fn a_bound_within_a_radius_is_found_exactly_when_the_closest_is_nearer() {
        let surface = crate::shapes::icosphere(Point::new(0.0, 0.0, 0.0), 1.0, 2);
        let bvh = Bvh::build(&surface);
        for i in 0..400 {
            let t = i as f64 * 0.37;
            let p = Point::new(2.0 * t.sin(), 1.5 * (0.7 * t).cos(), 1.2 * (1.3 * t).sin());
            let d = bvh.closest_point(&p).unwrap().2;
            for r in [0.5 * d, 0.999 * d, 1.001 * d + 1e-9, 2.0 * d + 0.1] {
                let bound = bvh.distance_bound_within(&p, r);
                assert_eq!(bound.is_some(), d < r * (1.0 - 1e-9), "{p:?} d {d} r {r}");
                if let Some(b) = bound {
                    assert!(b >= d && b < r, "{p:?} d {d} r {r} bound {b}");
                }
            }
            assert_eq!(bvh.distance_bound_within(&p, 0.0), None);
        }
        let empty = Bvh::build(&TriangleSurface::new(vec![], vec![]));
        assert_eq!(
            empty.distance_bound_within(&Point::origin(), f64::INFINITY),
            None
        );
    }

    #[test]
    fn closest_point_on_a_triangle_with_coincident_corners_is_finite() {
        // a == b, a == c, b == c and all three: each edge-region formula
        // once divided 0 by 0 here (found as a NaN node on the fitted cortex).
        let (o, x, y) = (V3::zeros(), V3::new(1.0, 0.0, 0.0), V3::new(0.0, 1.0, 0.0));
        for tri in [[o, o, y], [o, x, o], [o, x, x], [o, o, o]] {
            for p in [
                V3::new(0.3, 0.6, 0.2),
                V3::new(-1.0, 2.0, 0.0),
                V3::new(0.5, -0.5, 1.0),
            ] {
                let q = closest_on_triangle(&p, &tri);
                assert!(q.iter().all(|c| c.is_finite()), "{tri:?} {p:?} -> {q:?}");
                // On the (degenerate) triangle: a convex combination of its corners.
                let on_segment = |a: V3, b: V3| {
                    let ab = b - a;
                    let t = if ab.norm_squared() > 0.0 {
                        (q - a).dot(&ab) / ab.norm_squared()
                    } else {
                        0.0
                    };
                    (-1e-12..=1.0 + 1e-12).contains(&t) && (a + ab * t - q).norm() < 1e-12
                };
                assert!(
                    on_segment(tri[0], tri[1])
                        || on_segment(tri[1], tri[2])
                        || on_segment(tri[0], tri[2]),
                    "{tri:?} {p:?} -> {q:?}"
                );
            }
        }
    }

    #[test]
    fn triangle_box_overlap_agrees_with_analytic_cases() {
        let tri = [
            V3::new(0., 0., 0.),
            V3::new(1., 0., 0.),
            V3::new(0., 1., 0.),
        ];
        let half = V3::repeat(0.1);
        assert!(triangle_box_overlap(&tri, &V3::new(0.2, 0.2, 0.05), &half));
        // Touching the plane exactly counts (closed boxes).
        assert!(triangle_box_overlap(&tri, &V3::new(0.2, 0.2, 0.1), &half));
        assert!(!triangle_box_overlap(
            &tri,
            &V3::new(0.2, 0.2, 0.1001),
            &half
        ));
        // Beyond the hypotenuse: only the edge cross-product axis separates.
        assert!(!triangle_box_overlap(
            &tri,
            &V3::new(0.62, 0.62, 0.0),
            &half
        ));
        assert!(triangle_box_overlap(&tri, &V3::new(0.59, 0.59, 0.0), &half));
        // A big triangle through a small box with no vertex inside.
        let big = [
            V3::new(-10., -10., 0.),
            V3::new(10., -10., 0.),
            V3::new(0., 10., 0.),
        ];
        assert!(triangle_box_overlap(&big, &V3::zeros(), &half));
    }

    #[test]
    fn overlap_query_matches_a_brute_force_scan() {
        // 32768 triangles: the parallel build path is taken at the top levels.
        let s = octahedron_sphere(1.0, 6);
        let bvh = Bvh::build(&s);
        assert!(s.triangles.len() > 2 * PARALLEL_BUILD);
        for k in 0..50 {
            let c = V3::new(
                ((k * 37) % 17) as f64 / 8.5 - 1.0,
                ((k * 11) % 13) as f64 / 6.5 - 1.0,
                ((k * 7) % 19) as f64 / 9.5 - 1.0,
            );
            let half = V3::repeat(0.05 + (k % 5) as f64 * 0.07);
            let bx = Aabb::new(c - half, c + half);
            let brute: Vec<u32> = (0..s.triangles.len() as u32)
                .filter(|&t| {
                    let tri = s.triangle(t as usize).map(|p| p.coords);
                    triangle_box_overlap(&tri, &c, &half)
                })
                .collect();
            assert_eq!(bvh.triangles_overlapping_box(&bx), brute, "box {k}");
            assert_eq!(bvh.any_overlaps_box(&bx), !brute.is_empty());
        }
    }

    #[test]
    fn the_pair_descent_finds_each_overlapping_pair_without_a_common_vertex_once() {
        // Two overlapping spheres (pairs across them, and within each), a
        // cube, and a sphere big enough for the parallel descent and blocks.
        let mut two = octahedron_sphere(1.0, 3);
        let other = octahedron_sphere(0.8, 3);
        let offset = two.vertices.len() as u32;
        two.vertices
            .extend(other.vertices.iter().map(|p| p + V3::new(0.9, 0.1, 0.0)));
        two.triangles
            .extend(other.triangles.iter().map(|t| t.map(|v| v + offset)));
        for (s, margin) in [
            (two, 0.0),
            (cube_surface(0.0, 1.0), 0.0),
            (octahedron_sphere(1.0, 5), 1e-3),
        ] {
            let bvh = Bvh::build(&s);
            let found = std::sync::Mutex::new(Vec::new());
            bvh.for_each_overlapping_pair(margin, &s.triangles, |i, j, p, q| {
                assert_eq!(*p, s.triangle(i as usize).map(|x| x.coords));
                assert_eq!(*q, s.triangle(j as usize).map(|x| x.coords));
                found.lock().unwrap().push([i.min(j), i.max(j)]);
            });
            let mut found = found.into_inner().unwrap();
            found.sort_unstable();
            let n = s.triangles.len() as u32;
            let bounds = |t: u32| {
                let mut b = Aabb::empty();
                s.triangle(t as usize)
                    .iter()
                    .for_each(|p| b.grow(&p.coords));
                b
            };
            let mut brute = Vec::new();
            for i in 0..n {
                for j in i + 1..n {
                    let (a, b) = (bounds(i), bounds(j));
                    let meet = (0..3)
                        .all(|k| a.min[k] <= b.max[k] + margin && b.min[k] <= a.max[k] + margin);
                    let (ti, tj) = (s.triangles[i as usize], s.triangles[j as usize]);
                    if meet && !ti.iter().any(|v| tj.contains(v)) {
                        brute.push([i, j]);
                    }
                }
            }
            assert!(!brute.is_empty());
            assert_eq!(found, brute, "{} triangles", n);
        }
    }

    #[test]
    fn sampling_a_box_takes_every_triangle_at_no_detail_and_fewer_at_more() {
        let s = octahedron_sphere(1.0, 6);
        let bvh = Bvh::build(&s);
        let key = |t: &[V3; 3]| t.map(|p| [p.x, p.y, p.z].map(|x| (x * 1e9).round() as i64));
        for k in 0..20 {
            let c = V3::new(
                ((k * 37) % 17) as f64 / 8.5 - 1.0,
                ((k * 11) % 13) as f64 / 6.5 - 1.0,
                ((k * 7) % 19) as f64 / 9.5 - 1.0,
            );
            let half = V3::repeat(0.1 + (k % 4) as f64 * 0.1);
            let bx = Aabb::new(c - half, c + half);
            let mut all = Vec::new();
            bvh.sample_in_box(&bx, 0.0, |t| all.push(key(t)));
            all.sort();
            let mut brute: Vec<_> = bvh
                .triangles_overlapping_box(&bx)
                .iter()
                .map(|&t| key(&s.triangle(t as usize).map(|p| p.coords)))
                .collect();
            brute.sort();
            assert_eq!(all, brute, "box {k}");
            // Coarser patches: a subset of those, none missed where any overlap.
            let mut some = Vec::new();
            bvh.sample_in_box(&bx, 0.25 * half.x, |t| some.push(key(t)));
            assert!(some.iter().all(|t| brute.binary_search(t).is_ok()));
            assert_eq!(some.is_empty(), brute.is_empty());
            assert!(some.len() <= brute.len());
        }
    }

    #[test]
    fn the_wall_behind_a_slab_is_its_thickness() {
        let slab = TriangleSurface::new(
            (0..8)
                .map(|i| {
                    Point::new(
                        if i & 1 == 0 { -1.0 } else { 1.0 },
                        if i & 2 == 0 { -1.0 } else { 1.0 },
                        if i & 4 == 0 { 0.0 } else { 0.2 },
                    )
                })
                .collect(),
            vec![
                [0, 2, 3],
                [0, 3, 1],
                [4, 5, 7],
                [4, 7, 6],
                [0, 1, 5],
                [0, 5, 4],
                [2, 6, 7],
                [2, 7, 3],
                [0, 4, 6],
                [0, 6, 2],
                [1, 3, 7],
                [1, 7, 5],
            ],
        );
        let bvh = Bvh::build(&slab);
        // A box on the top face sees the slab's 0.2; one at the rim sees the
        // side faces' 2.0 too, and the least wins.
        let top = Aabb::new(V3::new(-0.3, -0.3, 0.15), V3::new(0.3, 0.3, 0.25));
        let wall = bvh.thinnest_wall_in_box(&top, 16);
        assert!((wall - 0.2).abs() < 1e-6, "{wall}");
        let empty = Aabb::new(V3::new(-0.3, -0.3, 0.05), V3::new(0.3, 0.3, 0.15));
        assert_eq!(bvh.thinnest_wall_in_box(&empty, 16), f64::INFINITY);
    }

    #[test]
    fn morton_codes_interleave_the_bits() {
        let slow = |x: u64, y: u64, z: u64| {
            (0..21).fold(0u64, |code, bit| {
                code | ((x >> bit) & 1) << (3 * bit + 2)
                    | ((y >> bit) & 1) << (3 * bit + 1)
                    | ((z >> bit) & 1) << (3 * bit)
            })
        };
        for (x, y, z) in [
            (0, 0, 0),
            (1, 0, 0),
            (0, 1, 0),
            (0, 0, 1),
            (0x1f_ffff, 0, 0x15_5555),
            (123_456, 654_321, 1_048_575),
        ] {
            assert_eq!(morton(x, y, z), slow(x, y, z), "{x} {y} {z}");
        }
        assert_eq!(morton(0x1f_ffff, 0x1f_ffff, 0x1f_ffff), (1u64 << 63) - 1);
    }

    #[test]
    fn the_radix_sort_equals_sorting_the_whole_keys() {
        for (n, index_bits) in [(0usize, 1u32), (1, 1), (1000, 10), (70_000, 17)] {
            let axis_bits = ((64 - index_bits) / 3).min(RADIX_DIGIT_BITS);
            let mut state = 0x9e37_79b9_7f4a_7c15u64;
            let mut keys: Vec<u64> = (0..n as u64)
                .map(|i| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    // Few distinct codes, so ties are frequent.
                    let code = (state % 5000) & ((1u64 << (3 * axis_bits)) - 1);
                    (code << index_bits) | i
                })
                .collect();
            let mut want = keys.clone();
            want.sort_unstable();
            radix_sort_codes(&mut keys, index_bits, 3 * axis_bits);
            assert_eq!(keys, want, "{n}");
        }
    }

    /// Every stored triangle once, every node's box holding its children's, depth within the stack.
    fn assert_well_formed(bvh: &Bvh, triangles: usize) {
        let mut seen = vec![false; triangles];
        let mut stack = vec![(0u32, 1usize)];
        let mut deepest = 0;
        while let Some((i, depth)) = stack.pop() {
            deepest = deepest.max(depth);
            let node = &bvh.nodes[i as usize];
            let inside = |b: &Aabb| {
                (0..3).all(|a| node.bounds.min[a] <= b.min[a] && b.max[a] <= node.bounds.max[a])
            };
            if node.count > 0 {
                for slot in
                    node.first_or_right as usize..(node.first_or_right + node.count) as usize
                {
                    assert!(!std::mem::replace(
                        &mut seen[bvh.original[slot] as usize],
                        true
                    ));
                    let mut b = Aabb::empty();
                    bvh.corners[slot].iter().for_each(|p| b.grow(p));
                    assert!(inside(&b));
                }
            } else {
                for child in [i + 1, node.first_or_right] {
                    assert!(inside(&bvh.nodes[child as usize].bounds));
                    stack.push((child, depth + 1));
                }
            }
        }
        assert!(seen.iter().all(|&s| s));
        assert!(deepest < 64, "depth {deepest}");
    }

    #[test]
    fn the_tree_is_the_same_on_any_thread_count_and_well_formed() {
        let s = octahedron_sphere(1.0, 6);
        let build = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| Bvh::build(&s))
        };
        let one = build(1);
        assert_eq!(one, build(2));
        assert_eq!(one, build(3));
        assert_well_formed(&one, s.triangles.len());
    }

    #[test]
    fn clusters_far_below_the_morton_grid_still_answer_exactly() {
        // A big sphere plus 3000 tiny triangles within 1e-9 of one point: they
        // share one Morton code and are split by index alone.
        let mut s = octahedron_sphere(1.0, 3);
        for k in 0..3000u32 {
            let base = s.vertices.len() as u32;
            let o = 0.5 + f64::from(k) * 1e-13;
            s.vertices.push(Point::new(o, 0.1, 0.2));
            s.vertices.push(Point::new(o + 1e-12, 0.1, 0.2));
            s.vertices.push(Point::new(o, 0.1 + 1e-12, 0.2));
            s.triangles.push([base, base + 1, base + 2]);
        }
        let bvh = Bvh::build(&s);
        assert_well_formed(&bvh, s.triangles.len());
        for (c, h) in [
            (V3::new(0.5, 0.1, 0.2), 1e-10),
            (V3::new(0.5 + 1.5e-10, 0.1, 0.2), 1e-11),
            (V3::new(0.9, 0.0, 0.3), 0.1),
        ] {
            let bx = Aabb::new(c - V3::repeat(h), c + V3::repeat(h));
            // The centre and half size exactly as the query derives them.
            let (centre, half) = (bx.centre(), (bx.max - bx.min) * 0.5);
            let brute: Vec<u32> = (0..s.triangles.len() as u32)
                .filter(|&t| {
                    triangle_box_overlap(&s.triangle(t as usize).map(|p| p.coords), &centre, &half)
                })
                .collect();
            assert!(!brute.is_empty());
            assert_eq!(bvh.triangles_overlapping_box(&bx), brute);
        }
    }

    #[test]
    fn ties_go_to_the_lowest_triangle_index() {
        let s = cube_surface(0.0, 1.0);
        let bvh = Bvh::build(&s);
        // Nearest to the corner (1,1,1), which triangles 2, 3, 6, 7, 8 and 9 share.
        let (c, t, _) = bvh.closest_point(&Point::new(2.0, 2.0, 2.0)).unwrap();
        assert_eq!((c, t), (V3::repeat(1.0).into(), 2));
        // A ray through the middle of the diagonal edge of the top face (triangles 2 and 3).
        let (hit, t) = bvh
            .first_hit(&Point::new(0.5, 0.5, 3.0), &-V3::z())
            .unwrap();
        assert_eq!((hit, t), (2.0, 2));
    }

    #[test]
    fn closest_point_and_first_hit_on_a_sphere() {
        let s = octahedron_sphere(2.0, 4);
        let bvh = Bvh::build(&s);
        let (c, _, d) = bvh.closest_point(&Point::new(5.0, 0.0, 0.0)).unwrap();
        // (1,0,0)·2 is a vertex of the subdivided octahedron.
        assert!((c - Point::new(2.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((d - 3.0).abs() < 1e-12);
        let (t, _) = bvh
            .first_hit(&Point::new(0.0, 0.0, -5.0), &V3::z())
            .unwrap();
        assert!((t - 3.0).abs() < 1e-12);
        assert!(bvh
            .first_hit(&Point::new(0.0, 3.0, -5.0), &V3::z())
            .is_none());
    }

    #[test]
    fn the_bounded_closest_point_is_the_closest_point_or_none() {
        let s = octahedron_sphere(2.0, 3);
        let bvh = Bvh::build(&s);
        for k in 0..200 {
            let f = k as f64;
            let p = Point::new(
                3.0 * (0.37 * f).sin(),
                2.5 * (0.71 * f).cos(),
                2.0 * (0.13 * f).sin(),
            );
            let full = bvh.closest_point(&p).unwrap();
            for radius in [0.1, 0.5, 1.0, 3.0] {
                match bvh.closest_point_within(&p, radius) {
                    Some(near) => assert_eq!(near, full),
                    None => assert!(full.2 > radius, "{p}: {} within {radius}", full.2),
                }
            }
        }
    }

    #[test]
    fn inside_test_is_right_on_vertex_and_edge_lines() {
        let s = cube_surface(0.0, 1.0);
        let bvh = Bvh::build(&s);
        let first = V3::from(RAY_DIRECTIONS[0]).normalize();
        let second = V3::from(RAY_DIRECTIONS[1]).normalize();
        // Points whose first (and second) ray pass exactly through a vertex
        // or along the diagonal edge (0,0,0)-(1,1,0) of the bottom face... from inside and outside.
        let vertex = V3::new(1.0, 1.0, 1.0);
        let inside_on_vertex_line = Point::from(vertex - first * 0.3);
        let outside_on_vertex_line = Point::from(vertex + first * 0.3);
        let diagonal_edge_point = V3::new(0.5, 0.5, 0.0);
        let inside_on_edge_line = Point::from(diagonal_edge_point + second * 0.2);
        let outside_on_edge_line = Point::from(diagonal_edge_point - second * 0.2);
        assert!(bvh.contains(&inside_on_vertex_line));
        assert!(!bvh.contains(&outside_on_vertex_line));
        assert!(bvh.contains(&inside_on_edge_line));
        assert!(!bvh.contains(&outside_on_edge_line));
        // The flagged ray really was degenerate.
        assert!(bvh.ray_crossings(&inside_on_vertex_line, &first).1);
        // Lattice-aligned points and centres.
        assert!(bvh.contains(&Point::new(0.5, 0.5, 0.5)));
        assert!(bvh.contains(&Point::new(0.25, 0.75, 0.5)));
        assert!(!bvh.contains(&Point::new(1.5, 0.5, 0.5)));
        assert!(!bvh.contains(&Point::new(0.5, 0.5, -0.25)));
    }

    #[test]
    fn inside_test_on_a_sphere_matches_the_radius() {
        let s = octahedron_sphere(1.0, 4);
        let bvh = Bvh::build(&s);
        let mut wrong = 0;
        for i in 0..1000 {
            let x = ((i * 7919) % 1000) as f64 / 500.0 - 1.0;
            let y = ((i * 104729) % 997) as f64 / 498.5 - 1.0;
            let z = ((i * 1299709) % 991) as f64 / 495.5 - 1.0;
            let p = Point::new(x, y, z);
            let r = p.coords.norm();
            // The polyhedron lies between the inscribed and circumscribed radii.
            if !(0.97..=1.0).contains(&r) && bvh.contains(&p) != (r < 0.97) {
                wrong += 1;
            }
        }
        assert_eq!(wrong, 0);
    }
}

//! Validation of an input surface before any meshing (issue 2, point 3): the
//! octree mesher assumes a closed, 2-manifold, outward-oriented surface Ω_s
//! (thesis 3.1), so anything else is refused here with an actionable error.

use super::bvh::Bvh;
use super::{EdgeWitness, SurfaceError, TriangleSurface};
use crate::mesh::Point;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

type V3 = nalgebra::Vector3<f64>;

/// Vertices closer than this fraction of the bounding-box diagonal are merged
/// into one. STL stores every triangle's corners separately, and exporters
/// that round through f32 or text leave copies that differ in the last bits;
/// 1e-10 of the diagonal is far below any real feature (0.02 nm on a 200 mm
/// organ) yet well above f64 round-off on such coordinates.
pub const MERGE_TOLERANCE: f64 = 1e-10;

/// A triangle is degenerate when twice its area is at most this fraction of
/// its longest edge squared (a needle or a collapsed triangle: its normal is
/// meaningless), or when it uses a vertex twice after merging.
pub const DEGENERATE_TOLERANCE: f64 = 1e-12;

/// Beyond this many components the nesting of components is not computed
/// (it costs components × triangles ray tests); orientation then follows the
/// sign of the total enclosed volume alone.
const MAX_COMPONENTS_FOR_NESTING: usize = 1000;

/// What validation found and did, serialisable for job reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SurfaceReport {
    /// Vertices after merging and dropping unused ones.
    pub vertices: usize,
    pub triangles: usize,
    /// Input vertices that were merged into another one (exact or within the tolerance).
    pub merged_vertices: usize,
    /// Input vertices no triangle used; they are dropped.
    pub unused_vertices: usize,
    /// Connected components (through shared edges).
    pub components: usize,
    /// Some triangles faced inwards and were flipped.
    pub flipped: bool,
    /// How many components were flipped.
    pub flipped_components: usize,
    /// The volume the surface encloses (positive; cavities subtract).
    pub enclosed_volume: f64,
    pub area: f64,
    pub bbox_min: [f64; 3],
    pub bbox_max: [f64; 3],
    pub bbox_diagonal: f64,
    /// The absolute distance under which vertices were merged.
    pub merge_distance: f64,
}

/// A surface that passed [`validate`]: closed, 2-manifold, every edge shared by
/// exactly two triangles traversing it in opposite directions, normals outward.
///
/// Only [`validate`] makes one (the fields are private), so a function taking
/// a `ValidSurface` needs no check of its own: the guarantee is in the type.
#[derive(Clone)]
pub struct ValidSurface {
    surface: TriangleSurface,
    report: SurfaceReport,
    /// The BVH the self-intersection check built over the final surface,
    /// kept for the mesher's spatial queries: at 400k triangles a build
    /// costs as much as meshing a coarse surface's whole background.
    index: Arc<Bvh>,
}

impl std::fmt::Debug for ValidSurface {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ValidSurface")
            .field("surface", &self.surface)
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

/// Equal surfaces have equal indices (the BVH is a function of the surface).
impl PartialEq for ValidSurface {
    fn eq(&self, other: &Self) -> bool {
        self.surface == other.surface && self.report == other.report
    }
}

impl ValidSurface {
    /// The validated (merged, compacted, outward-oriented) surface.
    pub fn surface(&self) -> &TriangleSurface {
        &self.surface
    }
    /// The BVH over [`ValidSurface::surface`] (what `Bvh::build` of it gives).
    pub fn index(&self) -> &Bvh {
        &self.index
    }
    /// What validation found and did.
    pub fn report(&self) -> &SurfaceReport {
        &self.report
    }
    pub fn into_surface(self) -> TriangleSurface {
        self.surface
    }
}

/// Checks and normalises a surface read from a file.
///
/// Order of the checks (the first failure is returned, naming the element and
/// how many share the problem): empty → non-finite coordinate → index out of
/// range → (merge duplicate vertices, see [`MERGE_TOLERANCE`]) → degenerate
/// triangle → open edges → non-manifold edges → inconsistent orientation →
/// (orient every component outward) → self-intersection (two triangles meeting
/// other than along their shared edge or at their shared vertex, by more than
/// [`INTERSECTION_TOLERANCE`]). Vertex ids in edge errors are those after
/// merging; positions are given too. Triangle indices are the input's in every
/// error: merging renumbers vertices, never triangles.
///
/// Several components are allowed. Each component's orientation is decided by
/// its nesting depth (how many other components contain it): at even depth its
/// enclosed volume must be positive, at odd depth (a cavity) negative; a
/// component with the wrong sign is flipped and the report says so.
pub fn validate(surface: TriangleSurface) -> Result<ValidSurface, SurfaceError> {
    validate_with(surface, Guarantees::default())
}

/// What the code that made a surface already proves about it, so that
/// [`validate_with`] need not test it again. A file proves nothing
/// ([`Guarantees::default`]); a surface made by marching tetrahedra proves
/// both (see `labels::extract`). Every other check still runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Guarantees {
    /// No two vertices are within the merge distance of each other, so the
    /// merge is skipped (vertices are only compacted).
    pub distinct_vertices: bool,
    /// No two triangles meet other than along their shared edge or at their
    /// shared vertex, so the self-intersection check (at 1.3M triangles
    /// half the validation's time) is skipped; the BVH is still built.
    pub embedded: bool,
}

/// [`validate`], trusting what `guarantees` states and checking the rest.
pub fn validate_with(
    surface: TriangleSurface,
    guarantees: Guarantees,
) -> Result<ValidSurface, SurfaceError> {
    let TriangleSurface {
        vertices,
        triangles,
    } = surface;
    if vertices.is_empty() || triangles.is_empty() {
        return Err(SurfaceError::Empty {
            vertices: vertices.len(),
            triangles: triangles.len(),
        });
    }
    if triangles.len() as u64 > u32::MAX as u64 / 3 {
        return Err(SurfaceError::TooLarge {
            triangles: triangles.len() as u64,
            limit: u32::MAX as u64 / 3,
        });
    }
    check_finite(&vertices)?;
    check_indices(&triangles, vertices.len())?;

    let (bbox_min, bbox_max) = bounding_box(&vertices);
    let diagonal = (bbox_max - bbox_min).norm();
    let merge_distance = MERGE_TOLERANCE * diagonal;
    let representative = if guarantees.distinct_vertices {
        (0..vertices.len() as u32).collect()
    } else {
        merge_vertices(&vertices, merge_distance, (bbox_min, bbox_max))
    };

    // Compact: keep the representatives some triangle uses, in index order.
    let used = used_vertices(&triangles, &representative, vertices.len());
    let representatives = representative
        .par_iter()
        .enumerate()
        .filter(|&(i, &r)| r as usize == i)
        .count();
    let merged_vertices = vertices.len() - representatives;
    let kept_count = used.iter().filter(|&&u| u).count();
    let unused_vertices = representatives - kept_count;
    let (vertices, mut triangles) = if kept_count == vertices.len() {
        // Nothing merged, nothing unused (every clean OFF/PLY/OBJ file): the ids stand.
        (vertices, triangles)
    } else {
        let mut new_id = vec![u32::MAX; vertices.len()];
        let mut kept = Vec::with_capacity(kept_count);
        for (i, p) in vertices.iter().enumerate() {
            if used[i] {
                new_id[i] = kept.len() as u32;
                kept.push(*p);
            }
        }
        let triangles = triangles
            .into_par_iter()
            .map(|t| t.map(|v| new_id[representative[v as usize] as usize]))
            .collect();
        (kept, triangles)
    };

    check_degenerate(&vertices, &triangles)?;
    // The fast matching only answers "valid or not"; the sorting check names the problem.
    let adjacency = match matched_edges(&triangles, vertices.len()) {
        Some(adjacency) => adjacency,
        None => check_edges(&vertices, &triangles)?,
    };

    let component = label_components(triangles.len(), &adjacency);
    let components = component.iter().map(|&c| c as usize + 1).max().unwrap_or(0);
    // Σ a·(b×c) is translation-invariant for a closed surface; taken about the
    // box centre it does not cancel catastrophically for a small organ far from the origin.
    let centre = Point::from((bbox_min.coords + bbox_max.coords) / 2.0);
    let mut volumes = vec![0.0f64; components];
    if components == 1 {
        volumes[0] = chunked_sum(triangles.len(), |t| {
            triple(&vertices, &triangles[t], centre)
        });
    } else {
        for (t, tri) in triangles.iter().enumerate() {
            volumes[component[t] as usize] += triple(&vertices, tri, centre);
        }
    }
    let depth = nesting_depth(&vertices, &triangles, &component, components, &volumes);
    let mut flip = vec![false; components];
    for c in 0..components {
        let want_positive = depth[c].is_multiple_of(2);
        flip[c] = (volumes[c] > 0.0) != want_positive;
    }
    for (t, tri) in triangles.iter_mut().enumerate() {
        if flip[component[t] as usize] {
            tri.swap(1, 2);
        }
    }
    let flipped_components = flip.iter().filter(|&&f| f).count();
    let enclosed_volume = volumes
        .iter()
        .zip(&flip)
        .map(|(&v, &f)| if f { -v } else { v })
        .sum::<f64>()
        / 6.0;

    let surface = TriangleSurface::new(vertices, triangles);
    // Last: the costliest check, after the cheaper ones that name more specific problems.
    let index = Arc::new(Bvh::build(&surface));
    if !guarantees.embedded {
        check_self_intersection(&surface, &index, diagonal)?;
    }
    let report = SurfaceReport {
        vertices: surface.vertices.len(),
        triangles: surface.triangles.len(),
        merged_vertices,
        unused_vertices,
        components,
        flipped: flipped_components > 0,
        flipped_components,
        enclosed_volume,
        area: chunked_sum(surface.triangles.len(), |t| {
            let [a, b, c] = surface.triangle(t);
            (b - a).cross(&(c - a)).norm() * 0.5
        }),
        bbox_min: bbox_min.coords.into(),
        bbox_max: bbox_max.coords.into(),
        bbox_diagonal: diagonal,
        merge_distance,
    };
    Ok(ValidSurface {
        surface,
        report,
        index,
    })
}

fn check_finite(vertices: &[Point]) -> Result<(), SurfaceError> {
    let bad = |p: &Point| !p.iter().all(|c| c.is_finite());
    if !vertices.par_iter().any(bad) {
        return Ok(());
    }
    if let Some(vertex) = vertices.iter().position(bad) {
        return Err(SurfaceError::NonFiniteCoordinate {
            vertex,
            coordinate: vertices[vertex].coords.into(),
            count: vertices.iter().filter(|p| bad(p)).count(),
        });
    }
    Ok(())
}

fn check_indices(triangles: &[[u32; 3]], n: usize) -> Result<(), SurfaceError> {
    let bad = |t: &[u32; 3]| t.iter().any(|&v| v as usize >= n);
    if !triangles.par_iter().any(bad) {
        return Ok(());
    }
    if let Some(triangle) = triangles.iter().position(bad) {
        let index = *triangles[triangle]
            .iter()
            .find(|&&v| v as usize >= n)
            .expect("an index out of range");
        return Err(SurfaceError::IndexOutOfRange {
            triangle,
            index,
            vertices: n,
            count: triangles.iter().filter(|t| bad(t)).count(),
        });
    }
    Ok(())
}

fn bounding_box(vertices: &[Point]) -> (Point, Point) {
    // Minima and maxima are exact, so the parallel reduction is deterministic.
    vertices.par_iter().map(|p| (*p, *p)).reduce(
        || (vertices[0], vertices[0]),
        |(lo, hi), (a, b)| (lo.inf(&a), hi.sup(&b)),
    )
}

/// Σ f(t) for t in 0..n, in fixed chunks added in order: parallel, yet the
/// same bits whatever the number of threads.
fn chunked_sum(n: usize, f: impl Fn(usize) -> f64 + Sync) -> f64 {
    const CHUNK: usize = 1 << 14;
    let partial: Vec<f64> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| (c * CHUNK..((c + 1) * CHUNK).min(n)).map(&f).sum())
        .collect();
    partial.iter().sum()
}

/// A multiply-rotate hasher (the Fx hash of rustc) for the integer keys of
/// vertex merging: std's SipHash is DoS-resistant but several times slower,
/// and these keys come from coordinates, not from a network peer choosing
/// collisions (a crafted file can at worst slow its own validation).
#[derive(Default, Clone, Copy)]
struct FxHasher(u64);

impl std::hash::Hasher for FxHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(b));
        }
    }
    fn write_u64(&mut self, word: u64) {
        self.0 = (self.0.rotate_left(5) ^ word).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_i64(&mut self, word: i64) {
        self.write_u64(word as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type FxMap<K, V> = HashMap<K, V, std::hash::BuildHasherDefault<FxHasher>>;

/// For every vertex, the index of the first earlier vertex within `distance`
/// that is itself a representative (itself if none): the result of merging
/// the vertices one by one in index order.
fn merge_vertices(vertices: &[Point], distance: f64, bounds: (Point, Point)) -> Vec<u32> {
    if distance <= 0.0 || !distance.is_finite() {
        // All vertices coincide (or a single one): only exact copies merge.
        let mut seen: FxMap<[u64; 3], u32> = FxMap::default();
        return vertices
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let key = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
                *seen.entry(key).or_insert(i as u32)
            })
            .collect();
    }
    merge_exact_copies(vertices, distance, bounds)
        .unwrap_or_else(|| merge_sequential(vertices, distance))
}

/// [`merge_vertices`] one vertex after the other. Bucketing on a grid of
/// cells 4× the distance bounds the representatives per cell (they are more
/// than `distance` apart), and a vertex looks into a neighbouring cell along
/// an axis only when it lies within `distance` of that side.
fn merge_sequential(vertices: &[Point], distance: f64) -> Vec<u32> {
    let mut representative: Vec<u32> = Vec::with_capacity(vertices.len());
    let cell = 4.0 * distance;
    let d2 = distance * distance;
    // Cell → the most recent representative in it; `chain` links earlier ones.
    let mut head: FxMap<[i64; 3], u32> = FxMap::default();
    head.reserve(vertices.len());
    let mut chain: Vec<u32> = vec![u32::MAX; vertices.len()];
    for (i, p) in vertices.iter().enumerate() {
        let scaled = [p.x / cell, p.y / cell, p.z / cell];
        let base = scaled.map(|s| s.floor() as i64);
        let mut ranges = [(0i64, 0i64); 3];
        for k in 0..3 {
            let frac = scaled[k] - scaled[k].floor();
            let lo = if frac * cell < distance { -1 } else { 0 };
            let hi = if (1.0 - frac) * cell <= distance {
                1
            } else {
                0
            };
            ranges[k] = (lo, hi);
        }
        let mut found = None;
        'search: for dx in ranges[0].0..=ranges[0].1 {
            for dy in ranges[1].0..=ranges[1].1 {
                for dz in ranges[2].0..=ranges[2].1 {
                    let key = [
                        base[0].saturating_add(dx),
                        base[1].saturating_add(dy),
                        base[2].saturating_add(dz),
                    ];
                    let mut r = head.get(&key).copied().unwrap_or(u32::MAX);
                    let mut best = None;
                    while r != u32::MAX {
                        if (vertices[r as usize] - p).norm_squared() <= d2 {
                            best = Some(r); // keep walking: the earliest one wins
                        }
                        r = chain[r as usize];
                    }
                    if let Some(b) = best {
                        found = Some(found.map_or(b, |f: u32| f.min(b)));
                        if dx == 0 && dy == 0 && dz == 0 {
                            break 'search;
                        }
                    }
                }
            }
        }
        match found {
            Some(r) => representative.push(r),
            None => {
                representative.push(i as u32);
                let slot = head.entry(base).or_insert(u32::MAX);
                chain[i] = *slot;
                *slot = i as u32;
            }
        }
    }
    representative
}

fn check_degenerate(vertices: &[Point], triangles: &[[u32; 3]]) -> Result<(), SurfaceError> {
    let reason = |t: &[u32; 3]| -> Option<&'static str> {
        let [a, b, c] = *t;
        if a == b || b == c || a == c {
            return Some("it uses the same vertex twice after merging duplicates");
        }
        let (pa, pb, pc) = (
            vertices[a as usize],
            vertices[b as usize],
            vertices[c as usize],
        );
        let longest = (pb - pa)
            .norm_squared()
            .max((pc - pb).norm_squared())
            .max((pa - pc).norm_squared());
        let twice_area = (pb - pa).cross(&(pc - pa)).norm();
        if twice_area <= DEGENERATE_TOLERANCE * longest {
            return Some("its area is zero relative to its longest edge");
        }
        None
    };
    let bad: Vec<usize> = triangles
        .par_iter()
        .enumerate()
        .filter_map(|(i, t)| reason(t).map(|_| i))
        .collect();
    if let Some(&triangle) = bad.first() {
        let t = triangles[triangle];
        return Err(SurfaceError::DegenerateTriangle {
            triangle,
            reason: reason(&t).expect("degenerate"),
            corners: t.map(|v| vertices[v as usize].coords.into()),
            count: bad.len(),
        });
    }
    Ok(())
}

/// Two triangles are taken to intersect only when they cross, or overlap in a
/// common plane, by more than this fraction of the bounding-box diagonal
/// (see `check_self_intersection`); a contact along a line or at a point,
/// or a crossing shallower than that, counts as touching and is accepted. It
/// is ten times [`MERGE_TOLERANCE`] (corners nearer than that were merged, so
/// a contact at this scale is the file's rounding, not a shape: 0.2 nm on a
/// 200 mm organ), and far above the rounding of the plane distances computed
/// from f64 coordinates (about 1e-16 of the coordinates' magnitude, so a
/// surface may lie up to ~10⁵ diagonals from the origin before rounding
/// could mimic an overlap).
pub const INTERSECTION_TOLERANCE: f64 = 1e-9;

/// Where and how two triangles of [`check_self_intersection`] meet.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Contact {
    how: &'static str,
    point: V3,
}

/// The intersecting pairs found so far, from any thread: how many, and the
/// lowest pair (by lower, then higher index) with its contact, so that the
/// error is the same whatever the order the pairs are met in.
#[derive(Default)]
struct Contacts {
    count: AtomicUsize,
    lowest: Mutex<Option<([u32; 2], Contact)>>,
}

impl Contacts {
    fn add(&self, i: u32, j: u32, contact: Contact) {
        self.count.fetch_add(1, Ordering::Relaxed);
        let pair = [i.min(j), i.max(j)];
        let mut lowest = self.lowest.lock().unwrap_or_else(|e| e.into_inner());
        if lowest.is_none_or(|(best, _)| pair < best) {
            *lowest = Some((pair, contact));
        }
    }
}

/// Refuses a surface that passes through itself (two overlapping parts given
/// as one file, a vertex pulled through the opposite wall): the edge checks
/// cannot see it, every edge still has its two triangles, yet the surface
/// bounds no well-defined volume and the mesher's ray-parity inside test
/// turns the overlap into a void.
///
/// Triangles of a valid surface meet only along their common edge or at
/// their common vertex. Any other meeting, by more than ε = `tolerance`
/// (see [`INTERSECTION_TOLERANCE`]), is refused:
///
/// - disjoint triangles: Möller's test (T. Möller, "A fast triangle-triangle
///   intersection test", J. Graphics Tools 2(2), 1997) with margins: each
///   triangle's corners reach more than ε to both sides of the other's plane,
///   and the two segments where each meets the other's plane overlap on the
///   planes' common line by more than ε. The plane test first makes it fast:
///   nearby triangles of a smooth surface lie to one side of each other's
///   planes. Triangles within ε of each other's plane instead fall to a
///   separating-axis test in that plane: they intersect when they overlap by
///   more than ε, whichever way they face. Doubled (two overlapping boxes with
///   flush sides) or pressed together face to face (two solids, or a cavity
///   against the outer wall, leaving a zero-thickness wall), the surface
///   meets itself in an area the mesher cannot resolve; orientation cannot
///   tell these apart either, since between components it comes from their
///   nesting, which such a contact makes ambiguous.
/// - sharing one vertex v, `(v, a, b)` and `(v, c, d)`: when edge `cd`
///   passes through the interior of the first or `ab` through the second,
///   each by more than ε (their intersection is a segment from v, whose other
///   end lies on one of those opposite edges); or, both within ε of a common
///   plane, when their angles at v overlap (a fan folded over itself).
/// - sharing an edge: only when they lie in one plane and fold back onto each
///   other across it (the same angle test at the edge's lower vertex); two
///   planes through a common edge meet nowhere else.
///
/// The disjoint pairs to test are those whose boxes come within ε, found by
/// descending the BVH against itself ([`Bvh::for_each_overlapping_pair`]).
/// The pairs with a common corner (about twelve per triangle, 99% of the
/// overlapping boxes of a fine mesh) are not tested one by one but per
/// vertex: when every triangle around v faces along one direction u and
/// their projections along u wind around v once, each triangle is the graph
/// of a function over its projection, the projections meet only where the
/// triangles share a corner or a side, and so do the triangles
/// ([`fan_is_simple`], exact). Only the fans that fail this (a fold, a very
/// sharp spike, a pinched vertex where two fans meet) are tested pair by
/// pair; a valid smooth or flat surface's fans pass.
///
/// The geometry is hand-written: no crate in our dependencies tests triangle
/// pairs on our BVH (parry3d would mean a second tree and a conversion of the
/// surface). The count is exact and the pair named the lowest, so the error
/// is the same on any thread count.
///
/// The check costs several times the rest of the validation (figures:
/// docs/benchmarks.md, "Figures behind code comments"): the descent's work is the overlapping pairs of
/// boxes it must pass over, nearly all of them neighbours. A surface of long thin triangles whose boxes all overlap (a tube
/// tessellated lengthwise, say) makes the pairs, and the cost, quadratic.
fn check_self_intersection(
    surface: &TriangleSurface,
    bvh: &Bvh,
    diagonal: f64,
) -> Result<(), SurfaceError> {
    let tolerance = INTERSECTION_TOLERANCE * diagonal;
    let normals: Vec<V3> = (0..surface.triangles.len())
        .into_par_iter()
        .map(|t| unit_normal(&surface.triangle(t).map(|p| p.coords)))
        .collect();
    let contacts = Contacts::default();
    bvh.for_each_overlapping_pair(tolerance, &surface.triangles, |i, j, p, q| {
        let (ni, nj) = (&normals[i as usize], &normals[j as usize]);
        if let Some(contact) = crossing_contact(p, ni, q, nj, tolerance) {
            contacts.add(i, j, contact);
        }
    });
    let fans = VertexFans::new(&surface.triangles, surface.vertices.len());
    (0..surface.vertices.len() as u32)
        .into_par_iter()
        .with_min_len(1024)
        .for_each(|v| {
            let fan = fans.of(v);
            if fan_is_simple(surface, &normals, fan) {
                return;
            }
            for (x, &cs) in fan.iter().enumerate() {
                let (s, ps) = fan_corner(surface, cs);
                let ts = &surface.triangles[s as usize];
                for &ct in &fan[x + 1..] {
                    let (t, pt) = fan_corner(surface, ct);
                    let tt = &surface.triangles[t as usize];
                    // Neighbours across an edge v–w are tested at its lower end
                    // only (if that fan is simple, they do not fold back).
                    if ts.iter().any(|&w| w != v && tt.contains(&w) && w < v) {
                        continue;
                    }
                    let (ns, nt) = (&normals[s as usize], &normals[t as usize]);
                    if let Some(contact) = fold_contact(&ps, ns, &pt, nt, tolerance) {
                        contacts.add(s, t, contact);
                    }
                }
            }
        });
    let lowest = contacts
        .lowest
        .into_inner()
        .unwrap_or_else(|e| e.into_inner());
    match lowest {
        None => Ok(()),
        Some((pair, contact)) => Err(SurfaceError::SelfIntersection {
            triangles: pair.map(|t| t as usize),
            how: contact.how,
            point: contact.point.into(),
            corners: Box::new(pair.map(|t| surface.triangle(t as usize).map(|p| p.coords.into()))),
            count: contacts.count.into_inner(),
        }),
    }
}

/// The triangle corners at each vertex, as corner ids `3·t + k` (corner k
/// of triangle t; they fit 32 bits below [`SurfaceError::TooLarge`]'s
/// limit), in compressed rows: the fan of v is `corners[start[v]..start[v + 1]]`.
struct VertexFans {
    start: Vec<u32>,
    corners: Vec<u32>,
}

impl VertexFans {
    fn new(triangles: &[[u32; 3]], vertex_count: usize) -> VertexFans {
        let mut start = vec![0u32; vertex_count + 1];
        for t in triangles {
            for &v in t {
                start[v as usize + 1] += 1;
            }
        }
        for v in 0..vertex_count {
            start[v + 1] += start[v];
        }
        let mut fill = start.clone();
        let mut corners = vec![0u32; 3 * triangles.len()];
        for (t, tri) in triangles.iter().enumerate() {
            for (k, &v) in tri.iter().enumerate() {
                let slot = &mut fill[v as usize];
                corners[*slot as usize] = 3 * t as u32 + k as u32;
                *slot += 1;
            }
        }
        VertexFans { start, corners }
    }

    fn of(&self, v: u32) -> &[u32] {
        &self.corners[self.start[v as usize] as usize..self.start[v as usize + 1] as usize]
    }
}

/// The triangle of a corner id of [`VertexFans`] and its corners, rotated
/// (which keeps the orientation) to start at that corner's vertex.
#[inline]
fn fan_corner(surface: &TriangleSurface, corner: u32) -> (u32, [V3; 3]) {
    let (t, k) = (corner / 3, corner as usize % 3);
    let tri = &surface.triangles[t as usize];
    let p = |m: usize| surface.vertices[tri[(k + m) % 3] as usize].coords;
    (t, [p(0), p(1), p(2)])
}

/// Can no two triangles around a vertex v (its `fan` of corner ids) meet away
/// from it? True when, along u = the sum of their unit normals, every one
/// faces forward (n·u > 0: its projection along u keeps its orientation, so
/// the triangle is the graph of a function over it) and the projected angles
/// at v wind around it once: then the angles tile the plane around v without
/// overlapping, the projections of two triangles meet only at v (or along
/// the side they share), and so do the triangles themselves.
///
/// The winding is counted without angles: the bisector of the first
/// triangle's angle lies in exactly as many projected angles as the fan
/// winds around v (each cycle of triangles around v at least once; a
/// pinched vertex has two cycles), so it must lie in no other. The
/// containment test is inclusive with a relative slack, so rounding can
/// make a fan fail (then its pairs are tested one by one), never pass.
fn fan_is_simple(surface: &TriangleSurface, normals: &[V3], fan: &[u32]) -> bool {
    // Far above the rounding of the unit normals, far below any real slope.
    const FACING: f64 = 1e-9;
    // Relative to the lengths in a containment product: far above its rounding.
    const SLACK: f64 = 1e-12;
    if fan.len() < 3 {
        return false;
    }
    let u: V3 = fan.iter().map(|&c| normals[c as usize / 3]).sum();
    let u_len = u.norm();
    if u_len == 0.0
        || fan
            .iter()
            .any(|&c| normals[c as usize / 3].dot(&u) <= FACING * u_len)
    {
        return false;
    }
    let (_, [v, a, b]) = fan_corner(surface, fan[0]);
    let (a, b) = (a - v, b - v);
    let bisector = a * b.norm() + b * a.norm();
    // x = u·(side × bisector) counts as ≥ 0 down to −SLACK·|u|·|side|·|bisector|,
    // compared squared to spare a square root per side.
    let slack2 = (SLACK * u_len).powi(2) * bisector.norm_squared();
    let at_least_zero = |x: f64, side: &V3| x >= 0.0 || x * x <= slack2 * side.norm_squared();
    fan[1..].iter().all(|&c| {
        let (_, [w, a, b]) = fan_corner(surface, c);
        let (a, b) = (a - w, b - w);
        // Inside the angle from a counter-clockwise (about u) to b, or on its sides.
        let inside = at_least_zero(u.dot(&a.cross(&bisector)), &a)
            && at_least_zero(u.dot(&bisector.cross(&b)), &b);
        !inside
    })
}

/// The unit normal of a triangle (zero for a degenerate one), from the two
/// edges at its largest angle: their cross product keeps full relative
/// precision even for a needle, where the two long edges' would not.
fn unit_normal(&[a, b, c]: &[V3; 3]) -> V3 {
    let (ab, bc, ca) = (
        (b - a).norm_squared(),
        (c - b).norm_squared(),
        (a - c).norm_squared(),
    );
    // (b−a)×(c−a) = (c−b)×(a−b) = (a−c)×(b−c): the same normal from any corner.
    let n = if ab >= bc && ab >= ca {
        (a - c).cross(&(b - c))
    } else if bc >= ca {
        (b - a).cross(&(c - a))
    } else {
        (c - b).cross(&(a - b))
    };
    let len = n.norm();
    if len > 0.0 {
        n / len
    } else {
        V3::zeros()
    }
}

/// The signed distances of `x`'s corners from the plane through `origin`
/// with unit normal `n`.
#[inline]
fn plane_distances(n: &V3, origin: &V3, x: &[V3; 3]) -> [f64; 3] {
    x.map(|c| n.dot(&(c - origin)))
}

/// Do the distances reach more than `tolerance` to both sides?
#[inline]
fn straddles(d: &[f64], tolerance: f64) -> bool {
    d.iter().any(|&x| x > tolerance) && d.iter().any(|&x| x < -tolerance)
}

/// Möller's test for triangles without a common vertex (see
/// [`check_self_intersection`] for the margins).
fn crossing_contact(p: &[V3; 3], np: &V3, q: &[V3; 3], nq: &V3, tolerance: f64) -> Option<Contact> {
    let within = |d: &[f64; 3]| d.iter().all(|d| d.abs() <= tolerance);
    let dq = plane_distances(np, &p[0], q);
    if !straddles(&dq, tolerance) {
        return within(&dq).then(|| coplanar_contact(p, np, q, nq, tolerance))?;
    }
    let dp = plane_distances(nq, &q[0], p);
    if !straddles(&dp, tolerance) {
        // A small triangle lying on a large one (within ε of its plane) is coplanar too.
        return within(&dp).then(|| coplanar_contact(q, nq, p, np, tolerance))?;
    }
    let line = np.cross(nq);
    let len = line.norm();
    if len == 0.0 {
        return None;
    }
    let line = line / len;
    let (lo_p, hi_p) = plane_section(p, &dp, &line);
    let (lo_q, hi_q) = plane_section(q, &dq, &line);
    let lo = if lo_p.0 >= lo_q.0 { lo_p } else { lo_q };
    let hi = if hi_p.0 <= hi_q.0 { hi_p } else { hi_q };
    (hi.0 - lo.0 > tolerance).then(|| Contact {
        how: "cross each other",
        point: (lo.1 + hi.1) * 0.5,
    })
}

/// Where the triangle `x` meets the other plane (signed distances `d` of its
/// corners from it, of both signs): the ends of that segment as (position
/// along the planes' common `line`, point), lower first.
fn plane_section(x: &[V3; 3], d: &[f64; 3], line: &V3) -> ((f64, V3), (f64, V3)) {
    let mut lo = (f64::INFINITY, x[0]);
    let mut hi = (f64::NEG_INFINITY, x[0]);
    let mut take = |point: V3| {
        let s = line.dot(&point);
        if s < lo.0 {
            lo = (s, point);
        }
        if s > hi.0 {
            hi = (s, point);
        }
    };
    for k in 0..3 {
        let (a, b) = (k, (k + 1) % 3);
        if d[a] == 0.0 {
            take(x[a]);
        } else if (d[a] < 0.0 && d[b] > 0.0) || (d[a] > 0.0 && d[b] < 0.0) {
            take(x[a] + (x[b] - x[a]) * (d[a] / (d[a] - d[b])));
        }
    }
    (lo, hi)
}

/// Two triangles sharing their first corner v, `p` = (v, a, b) and
/// `q` = (v, c, d): do they meet away from v (beyond their common edge, if
/// they share one)? See [`check_self_intersection`].
fn fold_contact(p: &[V3; 3], np: &V3, q: &[V3; 3], nq: &V3, tolerance: f64) -> Option<Contact> {
    let dq = [np.dot(&(q[1] - p[0])), np.dot(&(q[2] - p[0]))];
    let dp = [nq.dot(&(p[1] - q[0])), nq.dot(&(p[2] - q[0]))];
    let within = |d: &[f64; 2]| d.iter().all(|d| d.abs() <= tolerance);
    if within(&dq) {
        return wedge_contact(p, np, q, nq, tolerance);
    }
    if within(&dp) {
        return wedge_contact(q, nq, p, np, tolerance);
    }
    let through = edge_through(p, np, (&q[1], &q[2]), dq, tolerance)
        .or_else(|| edge_through(q, nq, (&p[1], &p[2]), dp, tolerance))?;
    Some(Contact {
        how: "share a corner and cross each other away from it",
        point: through,
    })
}

/// [`fold_contact`] when `q` lies within `tolerance` of the plane of `p`:
/// they overlap away from v exactly when their angles at v do (each triangle
/// fills a neighbourhood of v inside its angle), whichever way each faces.
/// They do when a side of one angle passes more than `tolerance` inside the
/// other (measured at that side's far corner), or both sides coincide: a
/// few products, where the separating-axis test costs a dozen. A pair
/// sharing an edge v–w has the side along it in common, and overlaps when
/// folded back onto itself across it.
fn wedge_contact(p: &[V3; 3], np: &V3, q: &[V3; 3], nq: &V3, tolerance: f64) -> Option<Contact> {
    let v = p[0];
    let [a, b] = [p[1] - v, p[2] - v];
    // Both angles counter-clockwise about `np`: `q` turns the other way if it faces the other way.
    let [c, d] = if np.dot(nq) >= 0.0 {
        [q[1] - v, q[2] - v]
    } else {
        [q[2] - v, q[1] - v]
    };
    // The distance of y's end from the line along x, positive on the side
    // counter-clockwise from x about the normal.
    let left = |x: &V3, y: &V3| np.dot(&x.cross(y)) / x.norm();
    // y's side strictly inside the angle from x0 counter-clockwise to x1.
    let inside = |x0: &V3, x1: &V3, y: &V3| left(x0, y) > tolerance && -left(x1, y) > tolerance;
    let along = |x: &V3, y: &V3| left(x, y).abs() <= tolerance && x.dot(y) > 0.0;
    let overlap = inside(&a, &b, &c)
        || inside(&a, &b, &d)
        || inside(&c, &d, &a)
        || inside(&c, &d, &b)
        || (along(&a, &c) && along(&b, &d));
    overlap.then(|| Contact {
        how: "share a corner and overlap in one plane (the surface folds over onto itself)",
        point: overlap_centre(p, q, nq),
    })
}

/// Where the segment `(a, b)`, at signed distances `d` from the plane of
/// triangle `t` (unit normal `n`), passes through its interior, both ends
/// more than `tolerance` off the plane and the crossing more than
/// `tolerance` inside every edge.
fn edge_through(
    t: &[V3; 3],
    n: &V3,
    (a, b): (&V3, &V3),
    d: [f64; 2],
    tolerance: f64,
) -> Option<V3> {
    if !straddles(&d, tolerance) {
        return None;
    }
    let x = a + (b - a) * (d[0] / (d[0] - d[1]));
    for k in 0..3 {
        let edge = t[(k + 1) % 3] - t[k];
        // The in-plane distance from the edge's line, positive inside.
        if n.cross(&edge).dot(&(x - t[k])) <= tolerance * edge.norm() {
            return None;
        }
    }
    Some(x)
}

/// `q` within `tolerance` of the plane of `p`: do they overlap in that plane
/// by more than `tolerance` on every separating axis, whichever way each
/// faces? The axes are the six edge normals in the plane: by the
/// separating-axis theorem in 2-D, two convex polygons with disjoint
/// interiors are parted by a line along one of their edges.
fn coplanar_contact(p: &[V3; 3], np: &V3, q: &[V3; 3], nq: &V3, tolerance: f64) -> Option<Contact> {
    for x in [p, q] {
        for k in 0..3 {
            let axis = np.cross(&(x[(k + 1) % 3] - x[k]));
            let len = axis.norm();
            if len == 0.0 {
                continue;
            }
            let sp = p.map(|c| axis.dot(&c));
            let sq = q.map(|c| axis.dot(&c));
            let (lo_p, hi_p) = (sp[0].min(sp[1]).min(sp[2]), sp[0].max(sp[1]).max(sp[2]));
            let (lo_q, hi_q) = (sq[0].min(sq[1]).min(sq[2]), sq[0].max(sq[1]).max(sq[2]));
            if hi_p.min(hi_q) - lo_p.max(lo_q) <= tolerance * len {
                return None;
            }
        }
    }
    Some(Contact {
        how: "lie in one plane and overlap",
        point: overlap_centre(p, q, nq),
    })
}

/// A point inside the overlap of two coplanar triangles: the mean corner of
/// `p` clipped to the three half-planes of `q` (normal `nq`, so that its
/// sides' inward normals `nq × edge` point inside whichever way it faces;
/// Sutherland–Hodgman), which is convex.
fn overlap_centre(p: &[V3; 3], q: &[V3; 3], nq: &V3) -> V3 {
    let mut polygon: Vec<V3> = p.to_vec();
    for k in 0..3 {
        let (origin, edge) = (q[k], q[(k + 1) % 3] - q[k]);
        let inward = nq.cross(&edge);
        let side = |x: &V3| inward.dot(&(x - origin));
        let mut clipped = Vec::with_capacity(polygon.len() + 1);
        for (m, a) in polygon.iter().enumerate() {
            let b = polygon[(m + 1) % polygon.len()];
            let (sa, sb) = (side(a), side(&b));
            if sa >= 0.0 {
                clipped.push(*a);
            }
            if (sa < 0.0 && sb > 0.0) || (sa > 0.0 && sb < 0.0) {
                clipped.push(a + (b - a) * (sa / (sa - sb)));
            }
        }
        if clipped.is_empty() {
            // Overlapping by the tolerance only: any corner of the pair will do.
            return p[0];
        }
        polygon = clipped;
    }
    polygon.iter().sum::<V3>() / polygon.len() as f64
}

/// Whether some triangle uses each vertex's representative.
fn used_vertices(triangles: &[[u32; 3]], representative: &[u32], n: usize) -> Vec<bool> {
    // Per-chunk flags OR-ed together: no atomics, and the same result on any thread count.
    let chunk = triangles
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1 << 16);
    triangles
        .par_chunks(chunk)
        .map(|part| {
            let mut used = vec![false; n];
            for t in part {
                for &v in t {
                    used[representative[v as usize] as usize] = true;
                }
            }
            used
        })
        .reduce_with(|mut a, b| {
            a.iter_mut().zip(&b).for_each(|(x, &y)| *x |= y);
            a
        })
        .unwrap_or_else(|| vec![false; n])
}

/// The merge of [`merge_vertices`] in the common case where the only vertices
/// within `distance` of each other are exact copies (a clean OFF file: none;
/// an STL file: the copies of each corner). Then every vertex's representative
/// is the first copy of its position, which a parallel sort finds without the
/// sequential walk. Returns `None` when two distinct positions lie within
/// `distance` (or a grid cell is crowded, or the grid would not fit 32 bits
/// per axis): the sequential merge then decides, with the same meaning.
fn merge_exact_copies(
    vertices: &[Point],
    distance: f64,
    (lo, hi): (Point, Point),
) -> Option<Vec<u32>> {
    // Cells of 1024 distances: a vertex looks into a neighbouring cell only
    // when within 2 distances of its side (twice the need, for the rounding of
    // the scaled coordinates), i.e. for about 1 in 256 vertices per axis.
    const CELL_IN_DISTANCES: f64 = 1024.0;
    const MAX_RUN: usize = 64;
    let cell = CELL_IN_DISTANCES * distance;
    let cells = (hi - lo) / cell;
    if vertices.len() >= u32::MAX as usize
        || cells
            .iter()
            .any(|&c| c.is_nan() || c >= f64::from(u32::MAX - 2))
    {
        return None;
    }
    let scaled = |p: &Point| (p - lo) / cell;
    let key = |c: [u32; 3]| (u128::from(c[0]) << 64) | (u128::from(c[1]) << 32) | u128::from(c[2]);
    let mut sorted: Vec<u128> = vertices
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let s = scaled(p);
            (key([s.x as u32, s.y as u32, s.z as u32]) << 32) | i as u128
        })
        .collect();
    sorted.par_sort_unstable();
    let d2 = distance * distance;
    let near_other_cell = |p: &Point, i: u32| -> bool {
        let s = scaled(p);
        let base = [s.x as u32, s.y as u32, s.z as u32];
        let margin = 2.0 / CELL_IN_DISTANCES;
        let mut ranges = [(0i64, 0i64); 3];
        for k in 0..3 {
            let frac = s[k] - f64::from(base[k]);
            ranges[k] = (
                -i64::from(frac < margin && base[k] > 0),
                i64::from(1.0 - frac < margin),
            );
        }
        for dx in ranges[0].0..=ranges[0].1 {
            for dy in ranges[1].0..=ranges[1].1 {
                for dz in ranges[2].0..=ranges[2].1 {
                    if (dx, dy, dz) == (0, 0, 0) {
                        continue;
                    }
                    let c = [
                        (i64::from(base[0]) + dx) as u32,
                        (i64::from(base[1]) + dy) as u32,
                        (i64::from(base[2]) + dz) as u32,
                    ];
                    let k = key(c);
                    let from = sorted.partition_point(|&e| (e >> 32) < k);
                    let hit = sorted[from..]
                        .iter()
                        .take_while(|&&e| (e >> 32) == k)
                        .any(|&e| {
                            (vertices[e as u32 as usize] - p).norm_squared() <= d2 && e as u32 != i
                        });
                    if hit {
                        return true;
                    }
                }
            }
        }
        false
    };
    let copies: Vec<(u32, u32)> = sorted
        .par_chunk_by(|a, b| a >> 32 == b >> 32)
        .try_fold(Vec::new, |mut copies, run| {
            if run.len() > MAX_RUN {
                return None;
            }
            // Within a cell the entries are in index order: the first copy comes first.
            for (m, &e) in run.iter().enumerate() {
                let i = e as u32;
                let p = &vertices[i as usize];
                let mut first_copy = None;
                for &earlier in &run[..m] {
                    let j = earlier as u32;
                    let q = &vertices[j as usize];
                    if q == p {
                        first_copy = Some(j);
                        break;
                    }
                    if (q - p).norm_squared() <= d2 {
                        return None;
                    }
                }
                match first_copy {
                    Some(j) => copies.push((i, j)),
                    // The first copy alone checks the neighbouring cells (its copies share them).
                    None if near_other_cell(p, i) => return None,
                    None => {}
                }
            }
            Some(copies)
        })
        .try_reduce(Vec::new, |mut a, b| {
            a.extend(b);
            Some(a)
        })?;
    let mut representative: Vec<u32> = (0..vertices.len() as u32).collect();
    for (copy, first) in copies {
        representative[copy as usize] = first;
    }
    Some(representative)
}

/// For a closed, 2-manifold, consistently oriented surface: the pairs of
/// triangles across every edge (each edge once). `None` when some edge is not
/// traversed exactly once in each direction; [`check_edges`] then says how.
///
/// Both half-edges of an edge {a, b} are bucketed under min(a, b) (a counting
/// sort), so each edge is matched within one small bucket read in order: the
/// linear alternative to sorting all 3T half-edges by their edge. The vertex
/// ids are cut into a few ranges handled in parallel, each reading all the
/// triangles and keeping the edges whose lower vertex is its own (the pairs
/// come out in another order for another cut, which nothing depends on).
fn matched_edges(triangles: &[[u32; 3]], vertex_count: usize) -> Option<Vec<[u32; 2]>> {
    const FORWARD: u32 = 1 << 31;
    if vertex_count >= FORWARD as usize {
        return None;
    }
    let parts = if triangles.len() < 1 << 16 { 1 } else { 4 };
    let part = vertex_count.div_ceil(parts).max(1);
    let pairs: Option<Vec<Vec<[u32; 2]>>> = (0..parts)
        .into_par_iter()
        .map(|p| {
            let (lo, hi) = (
                (p * part).min(vertex_count),
                ((p + 1) * part).min(vertex_count),
            );
            matched_edges_from(triangles, lo as u32, hi as u32)
        })
        .collect();
    Some(pairs?.into_iter().flatten().collect())
}

/// [`matched_edges`] for the edges whose lower vertex is in `lo..hi`.
fn matched_edges_from(triangles: &[[u32; 3]], lo: u32, hi: u32) -> Option<Vec<[u32; 2]>> {
    const FORWARD: u32 = 1 << 31;
    let span = (hi - lo) as usize;
    let mut start = vec![0u32; span + 1];
    for t in triangles {
        for k in 0..3 {
            let low = t[k].min(t[(k + 1) % 3]);
            if (lo..hi).contains(&low) {
                start[(low - lo) as usize + 1] += 1;
            }
        }
    }
    for v in 0..span {
        start[v + 1] += start[v];
    }
    // (other vertex | FORWARD if this half-edge runs from the lower id, triangle).
    let mut bucketed = vec![(0u32, 0u32); start[span] as usize];
    let mut fill = start.clone();
    for (t, tri) in triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            let (low, other) = if a < b { (a, b | FORWARD) } else { (b, a) };
            if (lo..hi).contains(&low) {
                let slot = &mut fill[(low - lo) as usize];
                bucketed[*slot as usize] = (other, t as u32);
                *slot += 1;
            }
        }
    }
    drop(fill);
    let mut pairs = Vec::with_capacity(bucketed.len() / 2);
    for v in 0..span {
        let bucket = &bucketed[start[v] as usize..start[v + 1] as usize];
        for &(other, triangle) in bucket.iter().filter(|e| e.0 & FORWARD != 0) {
            // Exactly one more half-edge on this edge, running the other way.
            let mut same_edge = bucket.iter().filter(|e| e.0 & !FORWARD == other & !FORWARD);
            let (first, second) = (same_edge.next()?, same_edge.next()?);
            if same_edge.next().is_some() || (first.0 ^ second.0) != FORWARD {
                return None;
            }
            let twin = if first.0 & FORWARD != 0 {
                second
            } else {
                first
            };
            pairs.push([triangle, twin.1]);
        }
        // Every backward half-edge needs its forward partner: equal counts.
        let forward = bucket.iter().filter(|e| e.0 & FORWARD != 0).count();
        if 2 * forward != bucket.len() {
            return None;
        }
    }
    Some(pairs)
}

/// An undirected edge key with the traversal direction of one triangle.
#[derive(Clone, Copy)]
struct HalfEdge {
    key: u64,
    triangle: u32,
    forward: bool,
}

/// Checks that every edge is shared by exactly two triangles traversing it in
/// opposite directions; returns the triangle pairs across edges.
fn check_edges(vertices: &[Point], triangles: &[[u32; 3]]) -> Result<Vec<[u32; 2]>, SurfaceError> {
    let mut half: Vec<HalfEdge> = Vec::with_capacity(triangles.len() * 3);
    for (t, tri) in triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            half.push(HalfEdge {
                key: ((a.min(b) as u64) << 32) | a.max(b) as u64,
                triangle: t as u32,
                forward: a < b,
            });
        }
    }
    half.par_sort_unstable_by_key(|h| (h.key, h.triangle));
    let witness = |key: u64| {
        let (a, b) = ((key >> 32) as u32, key as u32);
        EdgeWitness {
            vertices: [a, b],
            positions: [
                vertices[a as usize].coords.into(),
                vertices[b as usize].coords.into(),
            ],
        }
    };
    let groups: Vec<&[HalfEdge]> = half.chunk_by(|x, y| x.key == y.key).collect();

    let open: Vec<&&[HalfEdge]> = groups.iter().filter(|g| g.len() == 1).collect();
    if let Some(g) = open.first() {
        return Err(SurfaceError::OpenEdges {
            count: open.len(),
            first: witness(g[0].key),
            triangle: g[0].triangle as usize,
        });
    }
    let crowded: Vec<&&[HalfEdge]> = groups.iter().filter(|g| g.len() > 2).collect();
    if let Some(g) = crowded.first() {
        return Err(SurfaceError::NonManifoldEdges {
            count: crowded.len(),
            first: witness(g[0].key),
            sharing: g.len(),
            triangles: g.iter().take(8).map(|h| h.triangle as usize).collect(),
        });
    }
    let same: Vec<&&[HalfEdge]> = groups
        .iter()
        .filter(|g| g[0].forward == g[1].forward)
        .collect();
    if let Some(g) = same.first() {
        return Err(SurfaceError::InconsistentOrientation {
            count: same.len(),
            first: witness(g[0].key),
            triangles: [g[0].triangle as usize, g[1].triangle as usize],
        });
    }
    Ok(groups
        .iter()
        .map(|g| [g[0].triangle, g[1].triangle])
        .collect())
}

/// Connected components of triangles through shared edges (union-find),
/// numbered 0.. in order of their lowest triangle.
fn label_components(n: usize, adjacency: &[[u32; 2]]) -> Vec<u32> {
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            let up = parent[parent[x as usize] as usize];
            parent[x as usize] = up;
            x = up;
        }
        x
    }
    for &[a, b] in adjacency {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            parent[hi as usize] = lo;
        }
    }
    let mut label = vec![u32::MAX; n];
    let mut next = 0u32;
    (0..n as u32)
        .map(|t| {
            let r = find(&mut parent, t) as usize;
            if label[r] == u32::MAX {
                label[r] = next;
                next += 1;
            }
            label[r]
        })
        .collect()
}

#[inline]
fn triple(vertices: &[Point], t: &[u32; 3], centre: Point) -> f64 {
    let a = vertices[t[0] as usize] - centre;
    let b = vertices[t[1] as usize] - centre;
    let c = vertices[t[2] as usize] - centre;
    a.dot(&b.cross(&c))
}

/// How many other components contain each component (ray parity from the
/// centroid of its first triangle). With a single component, or too many to
/// afford it, every depth is 0 (or, past the limit, chosen so that the sign of
/// the total volume decides).
fn nesting_depth(
    vertices: &[Point],
    triangles: &[[u32; 3]],
    component: &[u32],
    components: usize,
    volumes: &[f64],
) -> Vec<usize> {
    if components <= 1 {
        return vec![0; components];
    }
    if components > MAX_COMPONENTS_FOR_NESTING {
        let total: f64 = volumes.iter().sum();
        // Depth 0 for all: components whose sign disagrees with the total are
        // treated like the rest, i.e. flip everything iff the total is negative.
        return volumes
            .iter()
            .map(|&v| usize::from((v > 0.0) != (total > 0.0)))
            .collect();
    }
    let mut first_triangle = vec![usize::MAX; components];
    let mut lo = vec![Point::new(f64::MAX, f64::MAX, f64::MAX); components];
    let mut hi = vec![Point::new(f64::MIN, f64::MIN, f64::MIN); components];
    for (t, tri) in triangles.iter().enumerate() {
        let c = component[t] as usize;
        if first_triangle[c] == usize::MAX {
            first_triangle[c] = t;
        }
        for &v in tri {
            let p = vertices[v as usize];
            for k in 0..3 {
                lo[c][k] = lo[c][k].min(p[k]);
                hi[c][k] = hi[c][k].max(p[k]);
            }
        }
    }
    // An irrational-looking direction so that rays rarely graze edges of
    // axis-aligned or symmetric test shapes.
    let dir = nalgebra::Vector3::new(0.5774, 0.5771, 0.5776).normalize();
    (0..components)
        .into_par_iter()
        .map(|a| {
            let [p, q, r] = triangles[first_triangle[a]].map(|v| vertices[v as usize]);
            let origin = Point::from((p.coords + q.coords + r.coords) / 3.0);
            let mut crossings = vec![0usize; components];
            for (t, tri) in triangles.iter().enumerate() {
                let b = component[t] as usize;
                if b == a || (0..3).any(|k| origin[k] < lo[b][k] || origin[k] > hi[b][k]) {
                    continue;
                }
                if ray_hits(origin, dir, tri.map(|v| vertices[v as usize])) {
                    crossings[b] += 1;
                }
            }
            crossings.iter().filter(|&&n| n % 2 == 1).count()
        })
        .collect()
}

/// Möller–Trumbore ray/triangle intersection, hits strictly ahead of the origin.
fn ray_hits(origin: Point, dir: nalgebra::Vector3<f64>, [a, b, c]: [Point; 3]) -> bool {
    let e1 = b - a;
    let e2 = c - a;
    let pvec = dir.cross(&e2);
    let det = e1.dot(&pvec);
    if det.abs() < 1e-300 {
        return false;
    }
    let inv = 1.0 / det;
    let tvec = origin - a;
    let u = tvec.dot(&pvec) * inv;
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let qvec = tvec.cross(&e1);
    let v = dir.dot(&qvec) * inv;
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    e2.dot(&qvec) * inv > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    fn flipped(mut s: TriangleSurface) -> TriangleSurface {
        for t in &mut s.triangles {
            t.swap(1, 2);
        }
        s
    }

    /// A surface as STL delivers it: three fresh vertices per triangle.
    fn unshared(s: &TriangleSurface) -> TriangleSurface {
        let mut out = TriangleSurface::default();
        for t in 0..s.triangles.len() {
            let base = out.vertices.len() as u32;
            out.vertices.extend(s.triangle(t));
            out.triangles.push([base, base + 1, base + 2]);
        }
        out
    }

    #[test]
    fn a_closed_outward_sphere_passes_unchanged() {
        let s = shapes::icosphere(Point::new(1.0, 2.0, 3.0), 2.0, 2);
        let v = validate(s.clone()).unwrap();
        assert_eq!(v.surface, s);
        assert_eq!(v.report.components, 1);
        assert!(!v.report.flipped);
        assert_eq!(v.report.merged_vertices, 0);
        let analytic = 4.0 / 3.0 * std::f64::consts::PI * 8.0;
        assert!((v.report.enclosed_volume - analytic).abs() < 0.05 * analytic);
        assert_eq!(v.report.bbox_min, [-1.0, 0.0, 1.0]);
        assert!((v.report.bbox_diagonal - (48.0f64).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn an_inward_surface_is_flipped_and_the_report_says_so() {
        let s = shapes::box_surface(Point::new(0., 0., 0.), Point::new(1., 2., 3.));
        let v = validate(flipped(s.clone())).unwrap();
        assert!(v.report.flipped);
        assert_eq!(v.report.flipped_components, 1);
        assert!((v.report.enclosed_volume - 6.0).abs() < 1e-12);
        assert_eq!(v.surface, s);
    }

    #[test]
    fn stl_style_copies_are_merged_exactly_and_within_tolerance() {
        let s = shapes::box_surface(Point::new(0., 0., 0.), Point::new(1., 1., 1.));
        let mut u = unshared(&s);
        assert_eq!(u.vertices.len(), 36);
        // A copy off by far less than the tolerance merges too.
        u.vertices[5].x += 1e-13;
        let v = validate(u).unwrap();
        assert_eq!(v.report.vertices, 8);
        assert_eq!(v.report.merged_vertices, 28);
        assert!((v.report.enclosed_volume - 1.0).abs() < 1e-9);
    }

    #[test]
    fn empty_surfaces_are_refused() {
        let err = validate(TriangleSurface::default()).unwrap_err();
        assert_eq!(
            err,
            SurfaceError::Empty {
                vertices: 0,
                triangles: 0
            }
        );
    }

    #[test]
    fn nan_names_the_vertex_and_the_count() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 1);
        s.vertices[7].y = f64::NAN;
        s.vertices[9].z = f64::INFINITY;
        match validate(s).unwrap_err() {
            SurfaceError::NonFiniteCoordinate { vertex, count, .. } => {
                assert_eq!((vertex, count), (7, 2));
            }
            e => panic!("wrong error {e}"),
        }
    }

    #[test]
    fn index_out_of_range_names_triangle_index_and_vertex_count() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 0);
        s.triangles[4][1] = 99;
        let err = validate(s).unwrap_err();
        assert_eq!(
            err,
            SurfaceError::IndexOutOfRange {
                triangle: 4,
                index: 99,
                vertices: 12,
                count: 1
            }
        );
        assert!(err.to_string().contains("triangle 4 refers to vertex 99"));
    }

    #[test]
    fn degenerate_triangles_are_refused() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 0);
        s.triangles[3] = [0, 0, 1];
        match validate(s).unwrap_err() {
            SurfaceError::DegenerateTriangle {
                triangle, count, ..
            } => assert_eq!((triangle, count), (3, 1)),
            e => panic!("wrong error {e}"),
        }
        // A collinear triangle: zero area without a repeated vertex.
        let line = TriangleSurface::new(
            vec![
                Point::new(0., 0., 0.),
                Point::new(1., 0., 0.),
                Point::new(2., 0., 0.),
            ],
            vec![[0, 1, 2]],
        );
        assert!(matches!(
            validate(line).unwrap_err(),
            SurfaceError::DegenerateTriangle { triangle: 0, .. }
        ));
    }

    #[test]
    fn an_open_surface_names_an_open_edge_and_the_count() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 1);
        s.triangles.remove(10);
        match validate(s).unwrap_err() {
            SurfaceError::OpenEdges { count, first, .. } => {
                assert_eq!(count, 3);
                assert_ne!(first.vertices[0], first.vertices[1]);
            }
            e => panic!("wrong error {e}"),
        }
    }

    #[test]
    fn a_non_manifold_edge_is_refused() {
        // Two tetrahedra glued along one edge plus a fin: three closed
        // tetrahedra sharing edge 0-1 gives an edge used six times.
        let p = |x, y, z| Point::new(x, y, z);
        let mut s = TriangleSurface::new(vec![p(0., 0., 0.), p(0., 0., 1.)], Vec::new());
        for k in 0..3 {
            let a = k as f64 * 2.0 * std::f64::consts::PI / 3.0;
            let b = a + 0.8;
            s.vertices.push(p(a.cos(), a.sin(), 0.5));
            s.vertices.push(p(b.cos(), b.sin(), 0.5));
        }
        for k in 0..3u32 {
            let (c, d) = (2 + 2 * k, 3 + 2 * k);
            // Tetrahedron (0, 1, c, d), consistently oriented.
            let tet = TriangleSurface::new(
                vec![
                    s.vertices[0],
                    s.vertices[1],
                    s.vertices[c as usize],
                    s.vertices[d as usize],
                ],
                vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]],
            );
            let tet = if tet.signed_volume() < 0.0 {
                flipped(tet)
            } else {
                tet
            };
            let map = [0, 1, c, d];
            s.triangles
                .extend(tet.triangles.iter().map(|t| t.map(|v| map[v as usize])));
        }
        match validate(s).unwrap_err() {
            SurfaceError::NonManifoldEdges {
                count,
                first,
                sharing,
                triangles,
            } => {
                assert_eq!(count, 1);
                assert_eq!(first.vertices, [0, 1]);
                assert_eq!(sharing, 6);
                assert_eq!(triangles.len(), 6);
            }
            e => panic!("wrong error {e}"),
        }
    }

    #[test]
    fn an_inconsistently_oriented_triangle_is_refused() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 1);
        s.triangles[17].swap(0, 1);
        match validate(s).unwrap_err() {
            SurfaceError::InconsistentOrientation {
                count, triangles, ..
            } => {
                assert_eq!(count, 3);
                assert!(triangles.contains(&17));
            }
            e => panic!("wrong error {e}"),
        }
    }

    #[test]
    fn two_components_are_allowed_and_a_cavity_keeps_its_inward_orientation() {
        let two = shapes::two_spheres(Point::new(-2., 0., 0.), Point::new(2., 0., 0.), 1.0, 2);
        let v = validate(two).unwrap();
        assert_eq!(v.report.components, 2);
        assert!(!v.report.flipped);

        // A hollow ball: the outer sphere outward, the inner one inward, as it should be.
        let outer = shapes::icosphere(Point::origin(), 2.0, 2);
        let inner = flipped(shapes::icosphere(Point::origin(), 1.0, 2));
        let hollow = concat(&outer, &inner);
        let v = validate(hollow.clone()).unwrap();
        assert_eq!(v.report.components, 2);
        assert!(!v.report.flipped, "a cavity must stay inward");
        let expect = outer.signed_volume() - inner.signed_volume().abs();
        assert!((v.report.enclosed_volume - expect).abs() < 1e-9);

        // Everything inside out: both are flipped.
        let v = validate(flipped(hollow)).unwrap();
        assert_eq!(v.report.flipped_components, 2);
        assert!((v.report.enclosed_volume - expect).abs() < 1e-9);

        // One sphere of two the wrong way: only that one is flipped.
        let a = shapes::icosphere(Point::new(-3., 0., 0.), 1.0, 1);
        let b = flipped(shapes::icosphere(Point::new(3., 0., 0.), 1.0, 1));
        let v = validate(concat(&a, &b)).unwrap();
        assert_eq!(v.report.flipped_components, 1);
        assert!((v.report.enclosed_volume - 2.0 * a.signed_volume()).abs() < 1e-9);
    }

    fn concat(a: &TriangleSurface, b: &TriangleSurface) -> TriangleSurface {
        let mut s = a.clone();
        let off = s.vertices.len() as u32;
        s.vertices.extend(&b.vertices);
        s.triangles
            .extend(b.triangles.iter().map(|t| t.map(|v| v + off)));
        s
    }

    #[test]
    fn unused_vertices_are_dropped_and_counted() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 0);
        s.vertices.push(Point::new(5., 5., 5.));
        let v = validate(s).unwrap();
        assert_eq!(v.report.unused_vertices, 1);
        assert_eq!(v.report.vertices, 12);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// Moved, rotated, scaled and split into STL-style copies, a closed surface
        /// validates to the same vertices and a volume scaled by s³, in either orientation.
        #[test]
        fn validation_is_invariant_under_similarity_and_unsharing(
            angle in 0.0..std::f64::consts::TAU, axis_z in -1.0..1.0f64, log_scale in -3.0..3.0f64,
            shift in -1e3..1e3f64, inward: bool,
        ) {
            let scale = 10f64.powf(log_scale);
            let base = shapes::folded_sphere(Point::origin(), 1.0, 0.2, 3, 2);
            let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.3, 0.5, axis_z));
            let rot = nalgebra::Rotation3::from_axis_angle(&axis, angle);
            let mut moved = base.clone();
            for p in &mut moved.vertices {
                *p = Point::from(rot * p.coords * scale) + nalgebra::Vector3::repeat(shift);
            }
            let input = if inward { flipped(unshared(&moved)) } else { unshared(&moved) };
            let v = validate(input).unwrap();
            proptest::prop_assert_eq!(v.report.vertices, base.vertices.len());
            proptest::prop_assert_eq!(v.report.flipped, inward);
            let want = base.signed_volume() * scale.powi(3);
            proptest::prop_assert!((v.report.enclosed_volume - want).abs() < 1e-9 * want);
        }
    }

    /// Sorted, each pair low-high: adjacency lists compared as sets.
    fn normalised(mut pairs: Vec<[u32; 2]>) -> Vec<[u32; 2]> {
        for p in &mut pairs {
            p.sort_unstable();
        }
        pairs.sort_unstable();
        pairs
    }

    #[test]
    fn edge_matching_agrees_with_the_sorting_check() {
        let surfaces = [
            shapes::icosphere(Point::origin(), 1.0, 3),
            shapes::torus(2.0, 0.5, 24, 12),
            shapes::two_spheres(Point::new(-2., 0., 0.), Point::new(2., 0., 0.), 1.0, 2),
            shapes::box_surface(Point::new(0., 0., 0.), Point::new(1., 2., 3.)),
            // 81920 triangles: matched in four vertex ranges.
            shapes::icosphere(Point::origin(), 1.0, 6),
        ];
        for s in &surfaces {
            let fast = matched_edges(&s.triangles, s.vertices.len()).expect("a closed surface");
            let sorted = check_edges(&s.vertices, &s.triangles).unwrap();
            assert_eq!(fast.len(), 3 * s.triangles.len() / 2);
            assert_eq!(normalised(fast), normalised(sorted));
        }
        // Every way to be invalid is refused by both.
        let sphere = shapes::icosphere(Point::origin(), 1.0, 1);
        let mut open = sphere.clone();
        open.triangles.remove(10);
        let mut inconsistent = sphere.clone();
        inconsistent.triangles[17].swap(0, 1);
        // All three half-edges of one triangle reversed twice over: a doubled,
        // inward copy of a triangle makes three edges shared four times.
        let mut doubled = sphere.clone();
        let mut copy = doubled.triangles[5];
        doubled.triangles.push(copy);
        copy.swap(1, 2);
        doubled.triangles.push(copy);
        let mut two_flipped = sphere.clone();
        for t in [3usize, 4] {
            two_flipped.triangles[t].swap(0, 2);
        }
        let mut large_open = surfaces[4].clone();
        large_open.triangles.remove(70_000);
        let mut large_inconsistent = surfaces[4].clone();
        large_inconsistent.triangles[100].swap(0, 1);
        for (name, s) in [
            ("large open", &large_open),
            ("large inconsistent", &large_inconsistent),
            ("open", &open),
            ("inconsistent", &inconsistent),
            ("doubled", &doubled),
            ("two flipped", &two_flipped),
        ] {
            assert!(
                matched_edges(&s.triangles, s.vertices.len()).is_none(),
                "{name}"
            );
            assert!(check_edges(&s.vertices, &s.triangles).is_err(), "{name}");
        }
    }

    #[test]
    fn the_parallel_merge_gives_way_when_distinct_vertices_are_close() {
        let s = shapes::icosphere(Point::origin(), 1.0, 2);
        let bounds = bounding_box(&s.vertices);
        let distance = MERGE_TOLERANCE * (bounds.1 - bounds.0).norm();
        // Clean vertices: every vertex its own representative.
        let clean = merge_exact_copies(&s.vertices, distance, bounds).unwrap();
        assert_eq!(clean, (0..s.vertices.len() as u32).collect::<Vec<_>>());
        // Exact copies: the first copy represents them, as one by one.
        let copies = unshared(&s);
        let cb = bounding_box(&copies.vertices);
        let fast = merge_exact_copies(&copies.vertices, distance, cb).unwrap();
        assert_eq!(fast, merge_sequential(&copies.vertices, distance));
        // A copy moved by half the distance, within one grid cell or across a
        // cell side: the fast merge declines and the sequential one decides.
        let cell = 1024.0 * distance;
        let mut near = s.clone();
        near.vertices
            .push(near.vertices[3] + nalgebra::Vector3::new(0.5 * distance, 0.0, 0.0));
        let nb = bounding_box(&near.vertices);
        assert!(merge_exact_copies(&near.vertices, distance, nb).is_none());
        let merged = merge_vertices(&near.vertices, distance, nb);
        assert_eq!(merged[near.vertices.len() - 1], 3);
        let mut across = s.clone();
        // A vertex inside the box on every axis, so moving it keeps the grid.
        let v = (0..s.vertices.len())
            .find(|&i| {
                (0..3).all(|k| s.vertices[i][k] > bounds.0[k] && s.vertices[i][k] < bounds.1[k])
            })
            .unwrap();
        let side = bounds.0.x + cell * ((s.vertices[v].x - bounds.0.x) / cell).round();
        across.vertices[v].x = side - 0.4 * distance;
        let mut twin = across.vertices[v];
        twin.x = side + 0.4 * distance;
        across.vertices.push(twin);
        let ab = bounding_box(&across.vertices);
        assert_eq!(ab, bounds, "the box (and so the grid) is unchanged");
        assert!(merge_exact_copies(&across.vertices, distance, ab).is_none());
        assert_eq!(
            merge_vertices(&across.vertices, distance, ab)[across.vertices.len() - 1],
            v as u32
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Random points with exact copies and with copies moved by up to two
        /// merge distances: the merge equals the one-by-one merge.
        #[test]
        fn the_merge_equals_the_one_by_one_merge(
            seeds in proptest::collection::vec((0.0..1.0f64, 0.0..1.0f64, 0.0..1.0f64), 2..40),
            copies in proptest::collection::vec((0usize..40, -2.0..2.0f64, proptest::bool::ANY), 0..60),
        ) {
            let mut vertices: Vec<Point> = seeds.iter().map(|&(x, y, z)| Point::new(x, y, z)).collect();
            let bounds = bounding_box(&vertices);
            let distance = MERGE_TOLERANCE * (bounds.1 - bounds.0).norm();
            for &(of, shift, exact) in &copies {
                let mut p = vertices[of % seeds.len()];
                if !exact {
                    p.y += shift * distance;
                }
                vertices.push(p);
            }
            let bounds = bounding_box(&vertices);
            proptest::prop_assert_eq!(
                merge_vertices(&vertices, distance, bounds),
                merge_sequential(&vertices, distance)
            );
        }
    }

    #[test]
    fn errors_read_as_instructions() {
        let mut s = shapes::icosphere(Point::origin(), 1.0, 1);
        s.triangles.pop();
        let msg = validate(s).unwrap_err().to_string();
        assert!(
            msg.contains("not closed") && msg.contains("3 edges"),
            "{msg}"
        );
    }

    /// Every pair of triangles tested directly, with no BVH and no per-vertex
    /// shortcut: (intersecting pairs, the lowest), the definition
    /// [`check_self_intersection`] must agree with.
    fn brute_force_contacts(s: &TriangleSurface) -> (usize, Option<[usize; 2]>) {
        let (lo, hi) = bounding_box(&s.vertices);
        let tolerance = INTERSECTION_TOLERANCE * (hi - lo).norm();
        let corners: Vec<[V3; 3]> = (0..s.triangles.len())
            .map(|t| s.triangle(t).map(|p| p.coords))
            .collect();
        let normals: Vec<V3> = corners.iter().map(unit_normal).collect();
        let (mut count, mut lowest) = (0, None);
        for i in 0..s.triangles.len() {
            for j in i + 1..s.triangles.len() {
                let (a, b) = (s.triangles[i], s.triangles[j]);
                let shared: Vec<(usize, usize)> = (0..3)
                    .filter_map(|k| b.iter().position(|&w| w == a[k]).map(|m| (k, m)))
                    .collect();
                let rotate = |x: &[V3; 3], k: usize| [x[k], x[(k + 1) % 3], x[(k + 2) % 3]];
                let (p, q, np, nq) = (&corners[i], &corners[j], &normals[i], &normals[j]);
                // Pairs with a common corner are tested at the lowest one.
                let contact = match shared.iter().min_by_key(|&&(k, _)| a[k]) {
                    None => crossing_contact(p, np, q, nq, tolerance),
                    Some(&(k, m)) => fold_contact(&rotate(p, k), np, &rotate(q, m), nq, tolerance),
                };
                if contact.is_some() {
                    count += 1;
                    lowest = lowest.or(Some([i, j]));
                }
            }
        }
        (count, lowest)
    }

    /// The self-intersection error's fields, or a panic naming what came instead.
    fn self_intersection(s: TriangleSurface) -> ([usize; 2], &'static str, V3, usize) {
        match validate(s) {
            Err(SurfaceError::SelfIntersection {
                triangles,
                how,
                point,
                count,
                ..
            }) => (triangles, how, V3::from(point), count),
            Err(e) => panic!("wrong error {e}"),
            Ok(_) => panic!("a self-intersecting surface was accepted"),
        }
    }

    #[test]
    fn triangle_pairs_meet_as_drawn() {
        let v = |x: f64, y: f64, z: f64| V3::new(x, y, z);
        let tol = 1e-9;
        let cross = |p: [V3; 3], q: [V3; 3]| {
            crossing_contact(&p, &unit_normal(&p), &q, &unit_normal(&q), tol)
        };
        let fold =
            |p: [V3; 3], q: [V3; 3]| fold_contact(&p, &unit_normal(&p), &q, &unit_normal(&q), tol);
        let p = [v(0., 0., 0.), v(1., 0., 0.), v(0., 1., 0.)];
        // Upright in x = 0.25, through p along y ∈ [0.1, 0.6] (its corner on p's plane).
        let upright = |x: f64, z: f64| [v(x, 0.1, z - 1.0), v(x, 0.1, z + 1.0), v(x, 0.6, z)];
        let hit = cross(p, upright(0.25, 0.0)).unwrap();
        assert_eq!(hit.how, "cross each other");
        assert!(
            (hit.point - v(0.25, 0.35, 0.0)).norm() < 1e-12,
            "{}",
            hit.point
        );
        // At x = 0.9, p spans y ∈ [0, 0.1]: the segments only touch. Raised
        // until its lowest corner is on the plane: touching again.
        assert_eq!(cross(p, upright(0.9, 0.0)), None);
        assert_eq!(
            cross(p, [v(0.25, 0.1, 0.), v(0.25, 0.1, 1.), v(0.25, 0.6, 0.5)]),
            None
        );
        // In p's plane: overlapping (either facing), apart, touching at a corner.
        let over = [v(0.2, 0.2, 0.), v(1., 0.2, 0.), v(0.2, 1., 0.)];
        let hit = cross(p, over).unwrap();
        assert_eq!(hit.how, "lie in one plane and overlap");
        assert!(hit.point.x > 0.2 && hit.point.y > 0.2 && hit.point.x + hit.point.y < 1.0);
        assert!(cross(p, [over[0], over[2], over[1]]).is_some());
        assert_eq!(
            cross(p, [v(1., 1., 0.), v(2., 1., 0.), v(1., 2., 0.)]),
            None
        );
        assert_eq!(
            cross(p, [v(1., 0., 0.), v(2., 0., 0.), v(1., 1., 0.)]),
            None
        );

        // Sharing the corner at the origin: a flat fan's far neighbour, a
        // fold inside p's angle, an edge through p away from the corner, a
        // tent that meets p only at the corner.
        let o = v(0., 0., 0.);
        assert_eq!(fold(p, [o, v(-1., 0., 0.), v(0., -1., 0.)]), None);
        let inside = fold(p, [o, v(0.5, 0.2, 0.), v(0.2, 0.5, 0.)]).unwrap();
        assert!(inside.how.contains("folds over"), "{}", inside.how);
        let through = fold(p, [o, v(0.3, 0.3, -1.), v(0.3, 0.3, 1.)]).unwrap();
        assert_eq!(
            through.how,
            "share a corner and cross each other away from it"
        );
        assert!((through.point - v(0.3, 0.3, 0.)).norm() < 1e-12);
        assert_eq!(fold(p, [o, v(-1., 0., 1.), v(0., -1., 1.)]), None);
        // Sharing the edge along x: the flat neighbour, then folded back onto p.
        let rotated = [o, v(1., 0., 0.), v(0., 1., 0.)];
        assert_eq!(fold(rotated, [o, v(0.5, -1., 0.), v(1., 0., 0.)]), None);
        assert!(fold(rotated, [o, v(0.5, 0.5, 0.), v(1., 0., 0.)]).is_some());
        // Or hinged upwards: the planes meet along the edge only.
        assert_eq!(fold(rotated, [o, v(0.5, 0.5, 0.5), v(1., 0., 0.)]), None);
    }

    #[test]
    fn two_overlapping_spheres_are_refused_naming_a_triangle_of_each() {
        // Off the axes, so that no vertex of one lands on a vertex of the other
        // (they would be merged, and the spheres joined at it).
        let (a, b) = (Point::new(-0.45, 0.02, 0.01), Point::new(0.5, -0.01, 0.0));
        let s = shapes::two_spheres(a, b, 1.0, 2);
        assert_eq!(s.triangles.len(), 640);
        let (triangles, how, point, count) = self_intersection(s.clone());
        assert!(triangles[0] < 320 && triangles[1] >= 320, "{triangles:?}");
        assert_eq!(how, "cross each other");
        // On both spheres (to their polyhedra's sagitta, 0.015), so on the
        // circle where they cross, of radius √(1 − (|ab|/2)²) around the midpoint.
        let (ra, rb) = ((point - a.coords).norm(), (point - b.coords).norm());
        assert!(
            (ra - 1.0).abs() < 0.02 && (rb - 1.0).abs() < 0.02,
            "{point}: {ra} {rb}"
        );
        let half = 0.5 * (b - a).norm();
        let around = (point - nalgebra::center(&a, &b).coords).norm();
        assert!(
            (around - (1.0 - half * half).sqrt()).abs() < 0.03,
            "{point}"
        );
        // A circle of circumference 5.4 across edges 0.3 long: dozens of pairs, all counted.
        let (brute, lowest) = brute_force_contacts(&s);
        assert_eq!((count, Some(triangles)), (brute, lowest));
        assert!((30..400).contains(&count), "{count}");
    }

    #[test]
    fn the_error_names_the_pair_and_the_count_and_says_what_to_do() {
        let a = Point::new(-0.45, 0.02, 0.01);
        let s = shapes::two_spheres(a, Point::new(0.5, -0.01, 0.), 1.0, 1);
        let err = validate(s).unwrap_err();
        let SurfaceError::SelfIntersection {
            triangles,
            count,
            point,
            corners,
            ..
        } = &err
        else {
            panic!("wrong error {err}");
        };
        let msg = err.to_string();
        let pair = format!(
            "triangles {} and {} cross each other near (",
            triangles[0], triangles[1]
        );
        assert!(msg.starts_with("the surface intersects itself: "), "{msg}");
        assert!(msg.contains(&pair), "{msg}");
        assert!(msg.contains(&format!("{:.6}", point[0])), "{msg}");
        assert!(
            msg.contains(&format!("{count} pair(s) of triangles intersect")),
            "{msg}"
        );
        assert!(
            msg.contains("union the parts or remove the overlap before meshing"),
            "{msg}"
        );
        // The corners are the named triangles' (the first sphere's ids are the file's).
        let first = shapes::icosphere(a, 1.0, 1);
        assert_eq!(
            corners[0],
            first
                .triangle(triangles[0])
                .map(|p| -> [f64; 3] { p.coords.into() })
        );
    }

    #[test]
    fn a_vertex_pulled_through_the_opposite_side_is_refused() {
        let sphere = shapes::icosphere(Point::origin(), 1.0, 2);
        let v = 0usize;
        let dir = sphere.vertices[v].coords.normalize();
        let mut spiked = sphere.clone();
        spiked.vertices[v] = Point::from(-1.3 * dir);
        let (triangles, how, point, count) = self_intersection(spiked.clone());
        // One triangle of the spike's fan, one of the far side it pierces.
        let in_fan = |t: usize| sphere.triangles[t].contains(&(v as u32));
        assert!(
            in_fan(triangles[0]) != in_fan(triangles[1]),
            "{triangles:?}"
        );
        let far = if in_fan(triangles[0]) {
            triangles[1]
        } else {
            triangles[0]
        };
        let centroid = sphere.triangle(far).iter().map(|p| p.coords).sum::<V3>() / 3.0;
        assert!(centroid.dot(&dir) < -0.8, "{centroid}");
        assert!(point.dot(&dir) < -0.9 && point.dot(&dir) > -1.0, "{point}");
        assert_eq!(how, "cross each other");
        assert_eq!((count, Some(triangles)), brute_force_contacts(&spiked));

        // Pushed in halfway (a dent, not through anything): accepted.
        let mut dented = sphere.clone();
        dented.vertices[v] = Point::from(0.5 * dir);
        assert!(validate(dented).is_ok());
    }

    #[test]
    fn a_fold_at_a_vertex_is_refused_as_a_fold() {
        // A vertex pushed sideways past its neighbours, so that its fan turns
        // over itself: the fan's triangles overlap next to the vertex.
        let sphere = shapes::icosphere(Point::origin(), 1.0, 2);
        let v = 5usize;
        let p = sphere.vertices[v].coords;
        let neighbour = sphere
            .triangles
            .iter()
            .find(|t| t.contains(&(v as u32)))
            .and_then(|t| t.iter().find(|&&w| w != v as u32))
            .map(|&w| sphere.vertices[w as usize].coords)
            .unwrap();
        let mut folded = sphere.clone();
        // Past the neighbour by twice the edge, pulled a little inward.
        folded.vertices[v] = Point::from(p + 2.0 * (neighbour - p) * 1.0 - 0.05 * p);
        let (brute, lowest) = brute_force_contacts(&folded);
        assert!(brute > 0);
        let (triangles, _, _, count) = self_intersection(folded);
        assert_eq!((count, Some(triangles)), (brute, lowest));
    }

    #[test]
    fn disjoint_nested_and_touching_solids_pass() {
        let ok = |s: TriangleSurface| match validate(s) {
            Ok(v) => v,
            Err(e) => panic!("{e}"),
        };
        // Apart, and a ball with an off-centre cavity (the inner sphere inward).
        ok(shapes::two_spheres(
            Point::new(-1.2, 0., 0.),
            Point::new(1.2, 0., 0.),
            1.0,
            3,
        ));
        let hollow = concat(
            &shapes::icosphere(Point::origin(), 2.0, 3),
            &flipped(shapes::icosphere(Point::new(0.3, 0., 0.), 1.0, 3)),
        );
        assert_eq!(ok(hollow).report.components, 2);

        // Boxes touching along an edge (no area in common) or a corner: touching, accepted.
        let cube = shapes::box_surface(Point::new(0., 0., 0.), Point::new(1., 1., 1.));
        let edge = shapes::box_surface(Point::new(1., 1., 0.2), Point::new(2., 2., 0.8));
        ok(concat(&cube, &edge));
        let corner = shapes::box_surface(Point::new(1., 1., 1.), Point::new(2., 2., 2.));
        ok(concat(&cube, &shapes::subdivide(&corner)));
        // Two spheres touching at a vertex, merged into one: a pinched vertex
        // with two fans, tested pair by pair, meeting only there.
        let a = shapes::icosphere(Point::origin(), 1.0, 2);
        let b = shapes::icosphere(Point::from(2.0 * a.vertices[0].coords), 1.0, 2);
        let pinched = ok(concat(&a, &b));
        assert_eq!(pinched.report.merged_vertices, 1);
        assert_eq!(pinched.report.components, 2);
    }

    /// A box beside the unit cube, its face on the cube's face x = 1 (shifted by `dx`).
    fn box_against_cube(dx: f64) -> TriangleSurface {
        let cube = shapes::box_surface(Point::new(0., 0., 0.), Point::new(1., 1., 1.));
        let beside = shapes::box_surface(
            Point::new(1.0 + dx, 0.25, 0.25),
            Point::new(2.0 + dx, 0.75, 0.75),
        );
        concat(&cube, &beside)
    }

    #[test]
    fn solids_pressed_together_or_overlapping_are_refused() {
        // The tolerance is 1e-9 of the diagonal √6.
        let tolerance = INTERSECTION_TOLERANCE * 6f64.sqrt();
        // A millimetre apart: fine. Face to face (in contact, or within the
        // tolerance of it): an area in common, refused whichever way the faces turn.
        assert!(validate(box_against_cube(1e-3)).is_ok());
        for dx in [0.0, 0.5 * tolerance, -0.5 * tolerance] {
            let (triangles, how, point, count) = self_intersection(box_against_cube(dx));
            assert_eq!(how, "lie in one plane and overlap", "{dx}");
            assert!(triangles[0] < 12 && triangles[1] >= 12, "{triangles:?}");
            assert!((point.x - 1.0).abs() < 1e-6, "{point}");
            assert_eq!(
                (count, Some(triangles)),
                brute_force_contacts(&box_against_cube(dx))
            );
        }
        // Pushed in by 100 tolerances: the side faces cross the cube's face.
        let (_, how, point, _) = self_intersection(box_against_cube(-100.0 * tolerance));
        assert_eq!(how, "cross each other");
        assert!((point.x - 1.0).abs() < 1e-6, "{point}");

        // Two overlapping boxes with flush sides: no face crosses another, the
        // shared planes overlap.
        let a = shapes::box_surface(Point::new(0., 0., 0.), Point::new(2., 2., 2.));
        let b = shapes::box_surface(Point::new(1., 0., 0.), Point::new(3., 2., 2.));
        let s = concat(&a, &b);
        let (triangles, how, point, count) = self_intersection(s.clone());
        assert_eq!(how, "lie in one plane and overlap");
        assert!(triangles[0] < 12 && triangles[1] >= 12, "{triangles:?}");
        assert!((1.0..=2.0).contains(&point.x), "{point}");
        assert_eq!((count, Some(triangles)), brute_force_contacts(&s));
    }

    #[test]
    fn a_triangle_folded_back_across_its_edge_is_refused() {
        // A zero-volume pillow: one triangle and its reverse, closed and
        // consistently oriented, but the two sides lie on each other.
        let pillow = TriangleSurface::new(
            vec![
                Point::new(0., 0., 0.),
                Point::new(1., 0., 0.),
                Point::new(0., 1., 0.),
            ],
            vec![[0, 1, 2], [0, 2, 1]],
        );
        let (triangles, how, point, count) = self_intersection(pillow);
        assert_eq!((triangles, count), ([0, 1], 1));
        assert!(how.contains("folds over"), "{how}");
        assert!(
            point.x > 0.0 && point.y > 0.0 && point.x + point.y < 1.0,
            "{point}"
        );

        // An icosahedron with one vertex moved into the plane of the triangle
        // across an edge, on that triangle's side: the pair folds flat onto itself.
        let mut s = shapes::icosphere(Point::origin(), 1.0, 0);
        let [v, w, c] = s.triangles[0];
        let q = (1..s.triangles.len())
            .find(|&t| s.triangles[t].contains(&v) && s.triangles[t].contains(&w))
            .unwrap();
        let d = *s.triangles[q].iter().find(|&&x| x != v && x != w).unwrap();
        let [pv, pw, pc] = [v, w, c].map(|x| s.vertices[x as usize]);
        let mid = nalgebra::center(&pv, &pw);
        s.vertices[d as usize] = mid + 0.5 * (pc - mid);
        let brute = brute_force_contacts(&s);
        let (triangles, _, _, count) = self_intersection(s);
        assert_eq!((count, Some(triangles)), brute);
        assert!(count >= 1);
    }

    #[test]
    fn every_test_shape_passes_without_a_false_positive() {
        let o = Point::origin();
        let shapes = [
            (
                "uv sphere",
                shapes::uv_sphere(Point::new(1., 2., 3.), 2.0, 24, 48),
            ),
            ("uv sphere, coarse", shapes::uv_sphere(o, 1.0, 2, 3)),
            ("icosahedron", shapes::icosphere(o, 1.0, 0)),
            ("icosphere", shapes::icosphere(o, 1.0, 4)),
            ("torus", shapes::torus(3.0, 1.0, 48, 24)),
            ("thin torus", shapes::torus(10.0, 0.05, 96, 6)),
            ("box", shapes::box_surface(o, Point::new(1., 2., 3.))),
            ("flat box", shapes::box_surface(o, Point::new(1., 1., 1e-6))),
            (
                "plate with a hole",
                shapes::plate_with_hole(2.0, 0.2, 0.5, 32),
            ),
            (
                "two spheres",
                shapes::two_spheres(Point::new(-1.05, 0., 0.), Point::new(1.05, 0., 0.), 1.0, 3),
            ),
            (
                "folded sphere",
                shapes::folded_sphere(Point::new(10., 20., 30.), 60.0, 0.15, 5, 4),
            ),
            ("deep folds", shapes::folded_sphere(o, 1.0, 0.6, 7, 4)),
        ];
        for (name, s) in shapes {
            for (level, s) in [
                (0, s.clone()),
                (1, shapes::subdivide(&s)),
                (2, shapes::subdivide(&shapes::subdivide(&s))),
            ] {
                if s.triangles.len() <= 3000 {
                    assert_eq!(
                        brute_force_contacts(&s),
                        (0, None),
                        "{name}, subdivided {level}×"
                    );
                }
                if let Err(e) = validate(s) {
                    panic!("{name}, subdivided {level}×: {e}");
                }
            }
        }
    }

    #[test]
    fn the_shared_cortex_passes_and_a_spike_through_it_is_refused() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/cortex.off");
        if !path.exists() {
            eprintln!("{} not found beside the project: skipped", path.display());
            return;
        }
        let cortex = crate::surface::read_surface(&path, None).unwrap();
        let valid = validate(cortex.clone()).unwrap();
        // Subdivided (flat fans of coplanar triangles everywhere) it still passes.
        assert!(validate(shapes::subdivide(valid.surface())).is_ok());
        // The topmost vertex pulled down through the brain and out of its base.
        let top = (0..cortex.vertices.len())
            .max_by(|&a, &b| cortex.vertices[a].z.total_cmp(&cortex.vertices[b].z))
            .unwrap();
        let bottom = valid.report().bbox_min[2];
        let mut spiked = cortex.clone();
        spiked.vertices[top].z = bottom - 5.0;
        let (triangles, _, point, count) = self_intersection(spiked.clone());
        assert!(
            triangles
                .iter()
                .any(|&t| cortex.triangles[t].contains(&(top as u32))),
            "{triangles:?}"
        );
        assert!(
            count >= 2,
            "in through the top's far side and out through the base: {count}"
        );
        assert!(point.z < cortex.vertices[top].z, "{point}");
    }

    #[test]
    fn the_error_is_the_same_on_any_thread_count() {
        let s = shapes::two_spheres(Point::new(-0.7, 0.1, 0.), Point::new(0.7, 0., 0.2), 1.0, 4);
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| validate(s.clone()).unwrap_err())
        };
        let one = on(1);
        assert!(
            matches!(one, SurfaceError::SelfIntersection { .. }),
            "{one}"
        );
        assert_eq!(one, on(3));
        assert_eq!(one, on(8));
    }

    /// A random rotation (an axis from two angles, an angle about it).
    fn rotation(theta: f64, phi: f64, angle: f64) -> nalgebra::Rotation3<f64> {
        let axis = V3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        );
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// Moved, turned and scaled anywhere, a folded sphere never intersects itself.
        #[test]
        fn rigid_motions_never_make_a_self_intersection(
            theta in 0.0..std::f64::consts::PI, phi in 0.0..std::f64::consts::TAU,
            angle in 0.0..std::f64::consts::TAU, log_scale in -3.0..3.0f64,
            shift in proptest::array::uniform3(-1e3..1e3f64),
        ) {
            let rot = rotation(theta, phi, angle);
            let scale = 10f64.powf(log_scale);
            let mut s = shapes::folded_sphere(Point::origin(), 1.0, 0.3, 4, 3);
            for p in &mut s.vertices {
                *p = Point::from(rot * p.coords * scale + V3::from(shift));
            }
            proptest::prop_assert!(validate(s).is_ok());
        }

        /// Two icospheres intersect when their centres are nearer than the sum
        /// of their in-radii and farther than the difference of the outer
        /// radius of one and the in-radius of the other (neither inside the
        /// other), and not when they are apart or nested; in between (where the
        /// facets decide) only agreement with the brute force is asked.
        #[test]
        fn two_spheres_intersect_exactly_when_their_shells_cross(
            r1 in 0.3..1.5f64, r2 in 0.3..1.5f64, d in 0.0..3.2f64,
            theta in 0.0..std::f64::consts::PI, phi in 0.0..std::f64::consts::TAU,
            angle in 0.0..std::f64::consts::TAU,
        ) {
            let rot = rotation(theta, phi, angle);
            let a = shapes::icosphere(Point::origin(), r1, 2);
            let mut b = shapes::icosphere(Point::origin(), r2, 2);
            let offset = rot * V3::new(d, 0.0, 0.0);
            for p in &mut b.vertices {
                *p = Point::from(rot * p.coords + offset);
            }
            // The icosphere's faces come within about cos(0.17 rad) of the radius.
            let unit = shapes::icosphere(Point::origin(), 1.0, 2);
            let in_radius = (0..unit.triangles.len())
                .map(|t| {
                    let c = unit.triangle(t).map(|p| p.coords);
                    unit_normal(&c).dot(&c[0])
                })
                .fold(f64::INFINITY, f64::min);
            let (i1, i2) = (in_radius * r1, in_radius * r2);
            let s = concat(&a, &b);
            let crossing = d < i1 + i2 && d + i2 > r1 && d + i1 > r2;
            let apart = d > r1 + r2 || d + r2 < i1 || d + r1 < i2;
            match validate(s.clone()) {
                Err(SurfaceError::SelfIntersection { triangles, count, .. }) => {
                    proptest::prop_assert!(!apart, "d {d}, r {r1} {r2}");
                    proptest::prop_assert!(triangles[0] < 320 && triangles[1] >= 320);
                    proptest::prop_assert_eq!((count, Some(triangles)), brute_force_contacts(&s));
                }
                Ok(_) => {
                    proptest::prop_assert!(!crossing, "d {d}, r {r1} {r2}");
                    proptest::prop_assert_eq!(brute_force_contacts(&s), (0, None));
                }
                Err(e) => proptest::prop_assert!(false, "{}", e),
            }
        }

        /// Random vertex displacements of an icosphere (folds, spikes, crossings
        /// of every kind): the check finds exactly the pairs the brute force does.
        #[test]
        fn the_fast_check_agrees_with_testing_every_pair(
            moves in proptest::collection::vec(
                (0usize..42, proptest::array::uniform3(-1.2..1.2f64)), 1..6),
        ) {
            let mut s = shapes::icosphere(Point::origin(), 1.0, 1);
            for &(v, m) in &moves {
                s.vertices[v] = Point::from(s.vertices[v].coords + V3::from(m));
            }
            let brute = brute_force_contacts(&s);
            match validate(s) {
                Err(SurfaceError::SelfIntersection { triangles, count, .. }) => {
                    proptest::prop_assert_eq!((count, Some(triangles)), brute);
                }
                Ok(_) => proptest::prop_assert_eq!(brute, (0, None)),
                // A displacement may flatten a triangle: refused before this check.
                Err(SurfaceError::DegenerateTriangle { .. }) => {}
                Err(e) => proptest::prop_assert!(false, "{}", e),
            }
        }
    }
}

//! Validation of an input surface before any meshing (issue 2, point 3): the
//! octree mesher assumes a closed, 2-manifold, outward-oriented surface Ω_s
//! (thesis 3.1), so anything else is refused here with an actionable error.

use super::{EdgeWitness, SurfaceError, TriangleSurface};
use crate::mesh::Point;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::HashMap;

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
#[derive(Clone, Debug, PartialEq, Serialize)]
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
#[derive(Clone, Debug, PartialEq)]
pub struct ValidSurface {
    surface: TriangleSurface,
    report: SurfaceReport,
}

impl ValidSurface {
    /// The validated (merged, compacted, outward-oriented) surface.
    pub fn surface(&self) -> &TriangleSurface {
        &self.surface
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
/// triangle → open edges → non-manifold edges → inconsistent orientation.
/// Vertex ids in edge errors are those after merging; positions are given too.
///
/// Several components are allowed. Each component's orientation is decided by
/// its nesting depth (how many other components contain it): at even depth its
/// enclosed volume must be positive, at odd depth (a cavity) negative; a
/// component with the wrong sign is flipped and the report says so.
pub fn validate(surface: TriangleSurface) -> Result<ValidSurface, SurfaceError> {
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
    let representative = merge_vertices(&vertices, merge_distance, (bbox_min, bbox_max));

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
    Ok(ValidSurface { surface, report })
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
    use crate::surface::shapes;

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
}

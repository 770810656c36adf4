//! The organ's surface from its labels: a closed, 2-manifold, outward
//! surface with sub-voxel accuracy, neither a staircase nor holed.
//!
//! 1. **Indicator.** Inside at the voxels carrying a selected label, outside
//!    elsewhere, on the labels' bounding box padded with one voxel of
//!    background so that the surface closes inside it.
//! 2. **Marching tetrahedra** on the Kuhn (Freudenthal) subdivision of each
//!    cube of voxel centres into six tetrahedra around its main diagonal: a
//!    vertex on every edge of the subdivision that joins an inside centre to
//!    an outside one. The subdivision is the same in every cube, so the
//!    pieces meet face to face, and the level set of a piecewise-linear
//!    field on a simplicial complex whose vertices are never on it is a
//!    closed 2-manifold (Doi & Koide 1991; Treece, Prager & Gee 1999): unlike
//!    marching cubes there is no ambiguous case to resolve and no hole to
//!    patch, whatever the labels.
//! 3. **Components.** One per connected region (and one per cavity); those
//!    enclosing less than `min_component_share` of the largest are dropped
//!    with a warning (specks of a segmentation).
//! 4. **Constrained smoothing** (Gibson 1998, "Constrained elastic surface
//!    nets"): the vertices start at the edges' midpoints, a staircase, and
//!    take `smoothing_steps` of Taubin's λ|μ smoothing (1995: no shrinkage,
//!    unlike plain Laplacian smoothing, which is also why the labels are not
//!    blurred first: a Gaussian of σ voxels pulls a ball of radius R in by
//!    about σ²/R), each vertex kept on its own edge, between the inside and
//!    the outside voxel centre it separates. So the surface is smooth, and
//!    still puts every labelled centre inside and every other outside: a part
//!    one voxel thick stays one voxel thick, and no feature the labels hold
//!    is rounded away or invented. The smoothing runs in world millimetres,
//!    so an anisotropic grid is smoothed by its real geometry.
//!    A last correction moves the vertices along their edges until the
//!    surface encloses the labelled voxels' volume (see [`match_volume`]).
//! 5. **World.** Vertices go through the image's voxel-to-world map (RAS mm)
//!    and then to the requested [`Coordinates`]; a map that reverses
//!    orientation (negative determinant) reverses the triangles.

use super::{Coordinates, LabelError, LabelImage, LabelSelection, Limits};
use crate::mesh::Point;
use crate::surface::{Guarantees, TriangleSurface};
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};

/// No vertex comes nearer a voxel centre than this fraction of its edge,
/// so no triangle degenerates to a point.
const MIN_EDGE_FRACTION: f64 = 0.02;
/// Taubin's factors: a pass-band of k ≈ 0.1 (his 1995 paper's example).
const TAUBIN_LAMBDA: f64 = 0.6307;
const TAUBIN_MU: f64 = -0.6732;
/// The most smoothing steps accepted.
pub const MAX_SMOOTHING_STEPS: usize = 500;

/// What [`extract_surface`]'s construction proves, so that validation need
/// not test it on a million triangles again (0.4 s of 0.65 s on the cortex
/// at 256³):
///
/// - **Distinct vertices.** Each vertex lies on its own edge of the Kuhn
///   subdivision, at least [`MIN_EDGE_FRACTION`] of the edge from either end,
///   and two edges of a simplicial complex meet only at a grid point.
/// - **Embedded.** Each triangle's corners lie on edges of one tetrahedron,
///   so the triangle lies in that (convex) tetrahedron. Two tetrahedra meet
///   in a common face, edge, grid point or nothing; a triangle meets a face
///   of its tetrahedron in the hull of its corners on that face's edges, and
///   a face whose corners differ has exactly two crossing edges, whose
///   vertices both tetrahedra share. So triangles of different tetrahedra
///   meet only on that shared segment, as edge neighbours, or at a shared
///   vertex; the two triangles of a quad meet along their diagonal. Where a
///   vertex sits on its edge does not matter, so smoothing and the volume
///   correction keep this, and so does the affine voxel-to-world map.
///
/// Everything else (closed, manifold, oriented, not degenerate) is still
/// checked, and the tests run the full validation on extracted surfaces.
pub const GUARANTEES: Guarantees = Guarantees {
    distinct_vertices: true,
    embedded: true,
};

/// [`GUARANTEES`] where they survive floating point, else none. The proof is
/// exact; the checks it skips use tolerances (vertices within 1e-10 of the
/// diagonal merge, triangles overlapping by about 1e-9 of it intersect). Two
/// vertices come no nearer than about 1% of the grid's shortest world step
/// (each at least [`MIN_EDGE_FRACTION`] along edges at least 35° apart in
/// voxel space), so the guarantees are used when that is a thousand times
/// those tolerances; a nearly singular or extremely anisotropic map gets the
/// full validation.
pub fn guarantees_for(image: &LabelImage) -> Guarantees {
    let singular = image.linear.svd(false, false).singular_values;
    let extent: f64 = image
        .dims
        .iter()
        .map(|&n| (n as f64 + 2.0).powi(2))
        .sum::<f64>()
        .sqrt();
    let diagonal = singular.max() * extent;
    if singular.min() * 0.01 > 1e-6 * diagonal {
        GUARANTEES
    } else {
        Guarantees::default()
    }
}

/// How the surface is made from the labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtractOptions {
    /// Steps of constrained λ|μ smoothing (0: the midpoint staircase).
    pub smoothing_steps: usize,
    /// Components enclosing less than this share of the largest one's volume are dropped.
    pub min_component_share: f64,
    /// The world convention of the output.
    pub coordinates: Coordinates,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            smoothing_steps: 40,
            min_component_share: 1e-3,
            coordinates: Coordinates::Ras,
        }
    }
}

impl ExtractOptions {
    pub fn check(&self) -> Result<(), String> {
        if self.smoothing_steps > MAX_SMOOTHING_STEPS {
            return Err(format!(
                "smoothing_steps must be at most {MAX_SMOOTHING_STEPS}, got {}",
                self.smoothing_steps
            ));
        }
        if !(self.min_component_share.is_finite() && (0.0..1.0).contains(&self.min_component_share))
        {
            return Err(format!(
                "min_component_share must be in [0, 1), got {}",
                self.min_component_share
            ));
        }
        Ok(())
    }
}

/// What the extraction did, for the job's report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractionReport {
    /// The selection as given (`every non-zero label`, `label 3, 42`).
    pub selection: String,
    /// The label values it matched.
    pub labels: Vec<i32>,
    /// Voxels carrying them.
    pub voxels: usize,
    pub triangles: usize,
    /// Components kept (bodies and cavities).
    pub components: usize,
    pub dropped_components: usize,
    /// Volume the kept surface encloses, mm³.
    pub volume_mm3: f64,
    /// The selected voxels' volume, mm³ (the staircase's).
    pub voxel_volume_mm3: f64,
    pub seconds: f64,
}

/// A surface made from labels, and how.
#[derive(Clone, Debug)]
pub struct Extraction {
    pub surface: TriangleSurface,
    pub report: ExtractionReport,
    pub warnings: Vec<String>,
}

/// The indicator on a box of the voxel grid, padded: `lo` may be negative
/// and `lo + n` beyond the image.
struct Indicator {
    lo: [i64; 3],
    n: [usize; 3],
    /// 1 inside, 0 outside (bytes, so that eight are compared at once).
    inside: Vec<u8>,
}

impl Indicator {
    #[inline]
    fn index(&self, x: usize, y: usize, z: usize) -> usize {
        x + self.n[0] * (y + self.n[1] * z)
    }

    /// A grid point's image index (i, j, k).
    fn image_index(&self, point: usize) -> Vector3<f64> {
        let [nx, ny, _] = self.n;
        Vector3::new(
            ((point % nx) as i64 + self.lo[0]) as f64,
            (((point / nx) % ny) as i64 + self.lo[1]) as f64,
            ((point / (nx * ny)) as i64 + self.lo[2]) as f64,
        )
    }
}

/// Makes the surface of the voxels `selection` picks in `image` (see the
/// module's documentation for the steps).
pub fn extract_surface(
    image: &LabelImage,
    selection: &LabelSelection,
    options: &ExtractOptions,
) -> Result<Extraction, LabelError> {
    extract_surface_within(image, selection, options, &Limits::default())
}

/// [`extract_surface`], stopping as soon as the surface has more triangles
/// than `limits` allow (a checkerboard of 2^28 voxels compresses to a few
/// kilobytes and would make billions).
pub fn extract_surface_within(
    image: &LabelImage,
    selection: &LabelSelection,
    options: &ExtractOptions,
    limits: &Limits,
) -> Result<Extraction, LabelError> {
    let started = std::time::Instant::now();
    let pairs = selection.resolve(image)?;
    let indicator = indicator(image, &pairs, selection.0.is_empty()).ok_or_else(|| {
        LabelError::EmptySelection {
            what: selection.describe(),
        }
    })?;
    let voxels = indicator.inside.par_iter().filter(|&&b| b != 0).count();
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: indicator"
    );
    let (edges, mut triangles) =
        march(&indicator, limits.max_triangles).map_err(|made| LabelError::TooManyTriangles {
            what: selection.describe(),
            made,
            max: limits.max_triangles,
        })?;
    tracing::debug!(seconds = started.elapsed().as_secs_f64(), "labels: marched");
    let from_ras = options.coordinates.matrix_from_ras();
    let linear = from_ras * image.linear;
    let offset = from_ras * image.offset;
    // Each vertex's edge in world mm: from the centre `a` it starts at, along `e`.
    let (origins, directions): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = edges
        .par_iter()
        .map(|&key| {
            let (point, d) = ((key >> 3) as usize, corner((key & 7) as u8));
            let a = linear * indicator.image_index(point) + offset;
            let e = linear * Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
            (a, e)
        })
        .unzip();
    let mut t = vec![0.5f64; edges.len()];
    let position = |t: &[f64], v: usize| origins[v] + directions[v] * t[v];

    let (components, dropped) = {
        let positions: Vec<Vector3<f64>> = (0..t.len()).map(|v| position(&t, v)).collect();
        drop_small_components(&positions, &mut triangles, options.min_component_share)
    };
    if triangles.is_empty() {
        return Err(LabelError::NoSurface {
            what: selection.describe(),
            share: options.min_component_share,
        });
    }
    // The vertices the kept triangles use, renumbered in key order (every
    // vertex is used unless a component was dropped).
    let mut used = vec![false; t.len()];
    for tri in triangles.iter() {
        for &v in tri {
            used[v as usize] = true;
        }
    }
    let kept: Vec<usize> = (0..t.len()).filter(|&v| used[v]).collect();
    if kept.len() < t.len() {
        let mut new_index = vec![u32::MAX; t.len()];
        for (n, &v) in kept.iter().enumerate() {
            new_index[v] = n as u32;
        }
        triangles
            .par_iter_mut()
            .for_each(|tri| *tri = tri.map(|v| new_index[v as usize]));
    }
    let origins: Vec<Vector3<f64>> = kept.iter().map(|&v| origins[v]).collect();
    let directions: Vec<Vector3<f64>> = kept.iter().map(|&v| directions[v]).collect();
    t.truncate(kept.len());
    t.fill(0.5);

    let neighbours = Neighbours::of(&triangles, kept.len());
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: neighbours"
    );
    // The smoothing reads every neighbour's position 80 times: in f32 (to
    // 0.01 µm on a 200 mm organ) it moves half the memory; `t` stays f64.
    let origins32: Vec<Vector3<f32>> = origins.iter().map(|o| o.cast::<f32>()).collect();
    let directions32: Vec<Vector3<f32>> = directions.iter().map(|d| d.cast::<f32>()).collect();
    let mut positions: Vec<Vector3<f32>> = (0..t.len())
        .into_par_iter()
        .map(|v| origins32[v] + directions32[v] * t[v] as f32)
        .collect();
    let mut next = positions.clone();
    for _ in 0..options.smoothing_steps {
        for factor in [TAUBIN_LAMBDA, TAUBIN_MU] {
            // Reads `positions`, writes `t` and `next`, then the two swap.
            t.par_iter_mut()
                .zip(next.par_iter_mut())
                .with_min_len(1 << 12)
                .enumerate()
                .for_each(|(v, (tv, out))| {
                    let around = neighbours.of_vertex(v);
                    let mean = around
                        .iter()
                        .map(|&w| positions[w as usize])
                        .sum::<Vector3<f32>>()
                        / around.len() as f32;
                    let e = directions32[v];
                    let step = factor * f64::from((mean - positions[v]).dot(&e) / e.norm_squared());
                    *tv = (*tv + step).clamp(MIN_EDGE_FRACTION, 1.0 - MIN_EDGE_FRACTION);
                    *out = origins32[v] + e * *tv as f32;
                });
            std::mem::swap(&mut positions, &mut next);
        }
    }
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: smoothed"
    );
    if image.linear.determinant() < 0.0 {
        triangles.par_iter_mut().for_each(|tri| tri.swap(1, 2));
    }
    let voxel_volume = image.linear.determinant().abs();
    let target = voxels as f64 * voxel_volume - dropped.1;
    match_volume(&mut t, &origins, &directions, &triangles, target);
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: volume matched"
    );
    let vertices: Vec<Point> = (0..t.len())
        .into_par_iter()
        .map(|v| Point::from(origins[v] + directions[v] * t[v]))
        .collect();
    let mut warnings = Vec::new();
    if dropped.0 > 0 {
        warnings.push(format!(
            "{}: dropped {} component(s) enclosing less than {} of the largest ({:.3} mm³ in all)",
            selection.describe(),
            dropped.0,
            options.min_component_share,
            dropped.1
        ));
    }
    let mut labels: Vec<i32> = pairs.iter().map(|&(_, v)| v).collect();
    labels.sort_unstable();
    labels.dedup();
    let surface = TriangleSurface::new(vertices, triangles);
    let report = ExtractionReport {
        selection: selection.describe(),
        labels,
        voxels,
        triangles: surface.triangles.len(),
        components,
        dropped_components: dropped.0,
        volume_mm3: surface.signed_volume(),
        voxel_volume_mm3: voxels as f64 * voxel_volume,
        seconds: started.elapsed().as_secs_f64(),
    };
    Ok(Extraction {
        surface,
        report,
        warnings,
    })
}

/// The selected voxels on their bounding box grown by one voxel of
/// background; `None` when no voxel is selected.
fn indicator(image: &LabelImage, pairs: &[(usize, i32)], every_label: bool) -> Option<Indicator> {
    let [nx, ny, nz] = image.dims;
    let slice = nx * ny;
    // Per layer, the values selected (sorted, as `resolve` gives them); a
    // selection of every label is tested as non-zero, so an image of many
    // labels costs no more than one of a few.
    let mut per_layer: Vec<Vec<i32>> = vec![Vec::new(); image.layers.len()];
    for &(layer, value) in pairs {
        per_layer[layer].push(value);
    }
    let selected = |v: usize| {
        image.layers.iter().zip(&per_layer).any(|(labels, values)| {
            let label = labels[v];
            if every_label {
                label != 0
            } else {
                values.binary_search(&label).is_ok()
            }
        })
    };
    let per_slice: Vec<Option<([usize; 3], [usize; 3])>> = (0..nz)
        .into_par_iter()
        .map(|k| {
            let mut lo = [usize::MAX; 3];
            let mut hi = [0usize; 3];
            let mut any = false;
            for j in 0..ny {
                for i in 0..nx {
                    if selected(i + nx * j + slice * k) {
                        any = true;
                        for (a, c) in [i, j, k].into_iter().enumerate() {
                            lo[a] = lo[a].min(c);
                            hi[a] = hi[a].max(c);
                        }
                    }
                }
            }
            any.then_some((lo, hi))
        })
        .collect();
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    let mut any = false;
    for (l, h) in per_slice.into_iter().flatten() {
        any = true;
        for a in 0..3 {
            lo[a] = lo[a].min(l[a]);
            hi[a] = hi[a].max(h[a]);
        }
    }
    if !any {
        return None;
    }
    let box_lo = lo.map(|l| l as i64 - 1);
    let n = [0, 1, 2].map(|a| (hi[a] as i64 + 1 - box_lo[a] + 1) as usize);
    let plane = n[0] * n[1];
    let mut inside = vec![0u8; plane * n[2]];
    inside
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(z, out)| {
            let k = z as i64 + box_lo[2];
            if !(0..nz as i64).contains(&k) {
                return;
            }
            for y in 0..n[1] {
                let j = y as i64 + box_lo[1];
                if !(0..ny as i64).contains(&j) {
                    continue;
                }
                for x in 0..n[0] {
                    let i = x as i64 + box_lo[0];
                    if (0..nx as i64).contains(&i) {
                        out[x + n[0] * y] =
                            u8::from(selected(i as usize + nx * j as usize + slice * k as usize));
                    }
                }
            }
        });
    Some(Indicator {
        lo: box_lo,
        n,
        inside,
    })
}

/// A cube's corner `c` (bits x, y, z) as an offset.
#[inline]
const fn corner(c: u8) -> [usize; 3] {
    [
        (c & 1) as usize,
        ((c >> 1) & 1) as usize,
        ((c >> 2) & 1) as usize,
    ]
}

/// The Kuhn subdivision: for each order of the axes, the chain 0 ⊂ a ⊂ a+b ⊂ 7.
const KUHN: [[u8; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// How many triangles a slab makes between two looks at the shared count.
const COUNT_EVERY: usize = 4096;

/// Marching tetrahedra over every cube of the grid: the edges that carry a
/// vertex (in key order) and the outward triangles on them. An edge of the
/// subdivision joins a grid point to one of its seven forward neighbours,
/// so `point · 8 + direction` names it, and its vertex, once. More than
/// `max_triangles` stops every slab and is `Err` with the count made.
fn march(indicator: &Indicator, max_triangles: usize) -> Result<(Vec<u64>, Vec<[u32; 3]>), usize> {
    let [nx, ny, nz] = indicator.n;
    let made = AtomicUsize::new(0);
    let plane = nx * ny;
    // Per slab between planes z and z + 1: its triangles (as edge keys), and
    // the vertices on the edges starting in plane z. Every edge (p, p + d)
    // is an edge of the cube whose corner 0 is p (any d is a step 0 ⊂ d of
    // some chain), and the box's last planes are background, so each vertex
    // is listed by exactly one cube, and the loop's order is the keys'.
    let slabs: Vec<(Vec<[u64; 3]>, Vec<u64>)> = (0..nz - 1)
        .into_par_iter()
        .map(|z| {
            let mut triangles = Vec::new();
            let mut keys = Vec::new();
            // Triangles of this slab not yet counted in `made`: added every
            // few thousand, so that no slab (nor one long row of an image of
            // N × 1 × 1 voxels) runs far past the limit.
            let mut counted = 0;
            'rows: for y in 0..ny - 1 {
                // The cube's corner c is in row (c >> 1) & 3 at column x + (c & 1).
                let row = |dy: usize, dz: usize| {
                    let start = indicator.index(0, y + dy, z + dz);
                    &indicator.inside[start..start + nx]
                };
                let rows = [row(0, 0), row(1, 0), row(0, 1), row(1, 1)];
                let eight = |r: &[u8], at: usize| -> u64 {
                    u64::from_ne_bytes(std::array::from_fn(|i| r[at + i]))
                };
                let mut x = 0;
                while x + 1 < nx {
                    // Most cubes are wholly in or out: eight at a time when
                    // the four rows agree over the nine columns they span.
                    if x + 9 <= nx {
                        let w = eight(rows[0], x);
                        if (w == 0 || w == 0x0101_0101_0101_0101)
                            && rows
                                .iter()
                                .all(|r| eight(r, x) == w && eight(r, x + 1) == w)
                        {
                            x += 8;
                            continue;
                        }
                    }
                    let inside: [bool; 8] =
                        std::array::from_fn(|c| rows[(c >> 1) & 3][x + (c & 1)] != 0);
                    x += 1;
                    if inside.iter().all(|&b| b) || inside.iter().all(|&b| !b) {
                        continue;
                    }
                    let cube = x - 1;
                    let at = |c: u8| {
                        let o = corner(c);
                        indicator.index(cube + o[0], y + o[1], z + o[2])
                    };
                    let origin = at(0) as u64;
                    for d in 1u8..8 {
                        if inside[d as usize] != inside[0] {
                            keys.push((origin << 3) | d as u64);
                        }
                    }
                    for tet in KUHN {
                        march_tet(&tet, &inside, &at, &mut triangles);
                    }
                    if triangles.len() - counted >= COUNT_EVERY {
                        let total = made.fetch_add(triangles.len() - counted, Ordering::Relaxed)
                            + (triangles.len() - counted);
                        counted = triangles.len();
                        if total > max_triangles {
                            break 'rows;
                        }
                    }
                }
                if made.load(Ordering::Relaxed) + (triangles.len() - counted) > max_triangles {
                    break;
                }
            }
            made.fetch_add(triangles.len() - counted, Ordering::Relaxed);
            (triangles, keys)
        })
        .collect();
    let made = made.into_inner();
    if made > max_triangles {
        return Err(made);
    }
    let mut offsets = Vec::with_capacity(nz);
    offsets.push(0usize);
    for (_, keys) in &slabs {
        offsets.push(offsets.last().copied().unwrap_or(0) + keys.len());
    }
    let triangles: Vec<[u32; 3]> = slabs
        .par_iter()
        .flat_map_iter(|(triangles, _)| {
            triangles.iter().map(|t| {
                t.map(|k| {
                    let z = (k >> 3) as usize / plane;
                    let rank = slabs[z]
                        .1
                        .binary_search(&k)
                        .expect("every triangle's edge crosses");
                    (offsets[z] + rank) as u32
                })
            })
        })
        .collect();
    Ok((
        slabs.into_iter().flat_map(|(_, keys)| keys).collect(),
        triangles,
    ))
}

/// The triangles of one tetrahedron, oriented from its inside corners to its
/// outside ones. The orientation taken at the edges' midpoints holds for any
/// vertex position along the edges: the signed volume of the inside corner
/// and the triangle is a positive multiple of the tetrahedron's.
fn march_tet(
    tet: &[u8; 4],
    inside: &[bool; 8],
    at: &impl Fn(u8) -> usize,
    out: &mut Vec<[u64; 3]>,
) {
    let (mut ins, mut outs) = ([0usize; 4], [0usize; 4]);
    let (mut n_in, mut n_out) = (0, 0);
    for v in 0..4 {
        if inside[tet[v] as usize] {
            ins[n_in] = v;
            n_in += 1;
        } else {
            outs[n_out] = v;
            n_out += 1;
        }
    }
    if n_in == 0 || n_out == 0 {
        return;
    }
    // The chain order makes the earlier vertex of any pair the edge's origin.
    let key = |u: usize, w: usize| -> u64 {
        let (u, w) = if u < w { (u, w) } else { (w, u) };
        ((at(tet[u]) as u64) << 3) | (tet[w] ^ tet[u]) as u64
    };
    let local = |c: u8| -> Vector3<f64> {
        let o = corner(c);
        Vector3::new(o[0] as f64, o[1] as f64, o[2] as f64)
    };
    let midpoint = |u: usize, w: usize| (local(tet[u]) + local(tet[w])) * 0.5;
    let centroid = |vs: &[usize]| -> Vector3<f64> {
        vs.iter().map(|&v| local(tet[v])).sum::<Vector3<f64>>() / vs.len() as f64
    };
    let outward = centroid(&outs[..n_out]) - centroid(&ins[..n_in]);
    let mut emit = |edges: [(usize, usize); 3]| {
        let [p, q, r] = edges.map(|(u, w)| midpoint(u, w));
        let mut keys = edges.map(|(u, w)| key(u, w));
        if (q - p).cross(&(r - p)).dot(&outward) < 0.0 {
            keys.swap(1, 2);
        }
        out.push(keys);
    };
    match (n_in, n_out) {
        (1, 3) => emit([(ins[0], outs[0]), (ins[0], outs[1]), (ins[0], outs[2])]),
        (3, 1) => emit([(outs[0], ins[0]), (outs[0], ins[1]), (outs[0], ins[2])]),
        _ => {
            let (p, q, r, s) = (ins[0], ins[1], outs[0], outs[1]);
            // The quad p–r, p–s, q–s, q–r, cut along (p–r, q–s).
            emit([(p, r), (p, s), (q, s)]);
            emit([(p, r), (q, s), (q, r)]);
        }
    }
}

/// Moves the vertices along their edges, by one offset along the surface's
/// normals, until the surface encloses `target` (the labelled voxels'
/// volume, an unbiased estimate of a smooth body's): smoothing, even
/// Taubin's, leaves a curved surface slightly inside (a ball of 10 voxels
/// loses 1% of its volume to 40 steps). Vertices whose edge runs nearly along
/// the surface are left to their neighbours; a few rounds make up for them.
fn match_volume(
    t: &mut [f64],
    origins: &[Vector3<f64>],
    directions: &[Vector3<f64>],
    triangles: &[[u32; 3]],
    target: f64,
) {
    for _ in 0..4 {
        let at = |v: u32| origins[v as usize] + directions[v as usize] * t[v as usize];
        let mut normals = vec![Vector3::zeros(); t.len()];
        let (mut volume, mut area) = (0.0, 0.0);
        for tri in triangles {
            let [a, b, c] = tri.map(at);
            let n = (b - a).cross(&(c - a));
            volume += a.dot(&b.cross(&c)) / 6.0;
            area += 0.5 * n.norm();
            for &v in tri {
                normals[v as usize] += n;
            }
        }
        let offset = (target - volume) / area.max(f64::MIN_POSITIVE);
        if !offset.is_finite() || (target - volume).abs() <= 1e-4 * target.abs() {
            return;
        }
        t.par_iter_mut().enumerate().for_each(|(v, tv)| {
            let e = directions[v];
            let along = normals[v].normalize().dot(&e);
            if along > 0.3 * e.norm() {
                *tv = (*tv + offset / along).clamp(MIN_EDGE_FRACTION, 1.0 - MIN_EDGE_FRACTION);
            }
        });
    }
}

/// Each vertex's neighbours through the triangles' edges, in one array.
struct Neighbours {
    start: Vec<usize>,
    list: Vec<u32>,
}

impl Neighbours {
    /// Each corner lists the triangle's other two corners; an interior edge
    /// is listed from both its triangles, so each vertex's short list is
    /// sorted and deduplicated on its own.
    fn of(triangles: &[[u32; 3]], vertices: usize) -> Neighbours {
        let mut count = vec![0usize; vertices + 1];
        for t in triangles {
            for &v in t {
                count[v as usize + 1] += 2;
            }
        }
        for v in 0..vertices {
            count[v + 1] += count[v];
        }
        let mut fill = count.clone();
        let mut raw = vec![0u32; count[vertices]];
        for t in triangles {
            for (i, &v) in t.iter().enumerate() {
                let at = &mut fill[v as usize];
                raw[*at] = t[(i + 1) % 3];
                raw[*at + 1] = t[(i + 2) % 3];
                *at += 2;
            }
        }
        // Sorted and deduplicated in place, list by list.
        let mut start = Vec::with_capacity(vertices + 1);
        start.push(0);
        let mut write = 0;
        for v in 0..vertices {
            let list = &mut raw[count[v]..count[v + 1]];
            list.sort_unstable();
            let mut last = u32::MAX;
            for read in count[v]..count[v + 1] {
                let w = raw[read];
                if w != last {
                    raw[write] = w;
                    write += 1;
                    last = w;
                }
            }
            start.push(write);
        }
        raw.truncate(write);
        Neighbours { start, list: raw }
    }

    fn of_vertex(&self, v: usize) -> &[u32] {
        &self.list[self.start[v]..self.start[v + 1]]
    }
}

/// Labels the surface's components (through shared vertices) and drops the
/// triangles of those enclosing less than `share` of the largest. Returns
/// the components kept and (dropped, their volume in mm³).
fn drop_small_components(
    positions: &[Vector3<f64>],
    triangles: &mut Vec<[u32; 3]>,
    share: f64,
) -> (usize, (usize, f64)) {
    let n = positions.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    for t in triangles.iter() {
        let a = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = find(&mut parent, v);
            if a != b {
                parent[b as usize] = a;
            }
        }
    }
    let roots: Vec<u32> = (0..n as u32).map(|v| find(&mut parent, v)).collect();
    let centre = positions.iter().sum::<Vector3<f64>>() / n.max(1) as f64;
    let mut volume = vec![0.0f64; n];
    for t in triangles.iter() {
        let [a, b, c] = t.map(|v| positions[v as usize] - centre);
        volume[roots[t[0] as usize] as usize] += a.dot(&b.cross(&c)) / 6.0;
    }
    let components: Vec<u32> = (0..n as u32).filter(|&v| roots[v as usize] == v).collect();
    let largest = components
        .iter()
        .fold(0.0f64, |m, &r| m.max(volume[r as usize].abs()));
    let keep = |root: u32| volume[root as usize].abs() >= share * largest;
    let dropped: Vec<u32> = components.iter().copied().filter(|&r| !keep(r)).collect();
    // Signed: dropping a cavity adds its volume to the body around it.
    let dropped_volume: f64 = dropped.iter().map(|&r| volume[r as usize]).sum();
    if !dropped.is_empty() {
        triangles.retain(|t| keep(roots[t[0] as usize]));
    }
    (
        components.len() - dropped.len(),
        (dropped.len(), dropped_volume),
    )
}

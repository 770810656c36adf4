//! What the fitting stage reports (issue 4, item 5; thesis tables 4.10–4.13).

use super::measure::{aspect_ratio, cell_volume, scaled_jacobian};
use super::query::SurfaceQuery;
use super::relax::RelaxationStats;
use super::split::SplitCounts;
use super::topology::cut_quad;
use super::{FitOptions, FitStrategy};
use crate::mesh::{CellKind, Point, VolumeMesh};
use crate::quality::jacobian::is_inverted;
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One row of the per-type table (thesis tables 4.10–4.13).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KindStats {
    pub kind: CellKind,
    pub count: usize,
    /// Share of the mesh volume, in percent.
    pub volume_percent: f64,
    pub inverted: usize,
    pub min_scaled_jacobian: f64,
    /// Infinite (JSON `null`) when a cell of the kind is degenerate, which
    /// the table before the quality stage may show.
    #[serde(with = "infinite_as_null")]
    pub mean_aspect_ratio: f64,
    #[serde(with = "infinite_as_null")]
    pub worst_aspect_ratio: f64,
}

/// JSON has no infinity: an infinite aspect ratio is written `null` and read
/// back as infinity, so a report round-trips.
mod infinite_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            serializer.serialize_f64(*value)
        } else {
            serializer.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::INFINITY))
    }
}

/// One direction of the surface distance.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SurfaceDistance {
    pub max: f64,
    pub mean: f64,
    /// `max` and `mean` over the bounding-box diagonal of Ω_s.
    pub max_relative: f64,
    pub mean_relative: f64,
}

/// A second build of a layered mesh short of Ω's volume.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VolumeRebuild {
    /// The first mesh's volume error ((mesh − Ω) / Ω).
    pub first_volume_error: f64,
    /// The second mesh's; `None` when the budget left no room for the
    /// finer leaves (or their build failed) and the first mesh stands.
    pub second_volume_error: Option<f64>,
    /// Points of Ω_s whose leaves were split for the second build (with
    /// those of parts the first build missed).
    pub points: usize,
    /// Whether the second mesh is the one returned (less short, and
    /// meeting the quality targets if the first did).
    pub kept: bool,
    /// The second mesh's octree root over the first's: 1 when it was built
    /// with finer leaves at `points`, more when on a larger root whose
    /// thin-part leaves are finer where the first fell short.
    #[serde(default = "unscaled")]
    pub root_scale: f64,
}

fn unscaled() -> f64 {
    1.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    pub strategy: FitStrategy,
    pub split: SplitCounts,
    /// The buffer layer (strategy `layer`).
    #[serde(default)]
    pub layer: Option<super::layer::LayerCounts>,
    /// Boundary nodes put on the input's vertices (strategy `layer`).
    #[serde(default)]
    pub captured: Option<super::capture::CaptureCounts>,
    /// The mesh was built a second time for being short of Ω's volume
    /// (strategy `layer`, see [`super::layer::volume_shortfall`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub volume_rebuild: Option<VolumeRebuild>,
    /// The quality stage's schedule, step by step ([`super::schedule`]).
    #[serde(default)]
    pub schedule: Vec<super::schedule::StepRecord>,
    pub nodes: usize,
    pub cells: usize,
    pub boundary_nodes: usize,
    /// The bounding-box diagonal of Ω_s, the unit of the relative figures.
    pub surface_diagonal: f64,
    /// Mesh boundary nodes → Ω_s.
    pub boundary_to_surface: SurfaceDistance,
    /// Ω_s (its vertices, and points on its triangles at most a fifth of a
    /// boundary edge apart: [`surface_samples`]) → the mesh boundary faces:
    /// the largest over every sample, the mean over at most [`MEAN_SAMPLES`]
    /// of them, evenly strided.
    pub surface_to_boundary: SurfaceDistance,
    /// The two-sided (Hausdorff) distance, over the diagonal.
    pub hausdorff_relative: f64,
    /// The same within the RoIs (see [`surface_distances_within`]); absent without one.
    #[serde(default)]
    pub hausdorff_in_roi_relative: Option<f64>,
    pub mesh_volume: f64,
    pub enclosed_volume: f64,
    /// (mesh − enclosed) / enclosed.
    pub volume_error: f64,
    /// Per type: the input, after the strategy moved the nodes, and the output.
    pub before: Vec<KindStats>,
    pub after_strategy: Vec<KindStats>,
    pub after: Vec<KindStats>,
    pub quality_stage: QualityOutcome,
    pub relaxation: Option<RelaxationStats>,
    /// When the quality stage left inverted cells: what `crate::repair` did with them.
    pub repair: Option<crate::repair::RepairReport>,
    /// Inner nodes moved inwards because the boundary's move left them
    /// outside Ω_s or flush with it.
    pub cleared_inner_nodes: usize,
    /// Whether flips and collapses undid the tangles the node moves left
    /// (then nothing was released or held back).
    #[serde(default)]
    pub untangled_by_flips: bool,
    /// Boundary nodes of tangles let off Ω_s to untangle them.
    #[serde(default)]
    pub released: super::Released,
    /// Nodes the stage returned part of the way to keep every cell valid
    /// when nothing else untangled them (boundary ones are then off Ω_s).
    pub held_back: super::HeldBack,
    /// The targets of the quality stage and whether every cell reached them.
    pub target_min_scaled_jacobian: f64,
    pub target_max_aspect_ratio: f64,
    pub targets_met: bool,
    /// The whole stage, and its parts: the boundary preparation (step 1),
    /// the fitting proper (the closest points, the strategy with its FE
    /// solve, the inner nodes' clearance) and the quality stage after it.
    pub seconds: f64,
    #[serde(default)]
    pub timings: FitTimings,
}

/// Where the fitting stage's time went, in seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FitTimings {
    pub preparation: f64,
    pub fitting: f64,
    pub quality: f64,
}

pub(crate) struct Inputs<'a> {
    pub strategy: FitStrategy,
    pub split: SplitCounts,
    pub before: Vec<KindStats>,
    pub after_strategy: Vec<KindStats>,
    pub quality: QualityOutcome,
    pub relaxation: Option<RelaxationStats>,
    pub repair: Option<crate::repair::RepairReport>,
    pub cleared_inner_nodes: usize,
    pub untangled_by_flips: bool,
    pub released: super::Released,
    pub held_back: super::HeldBack,
    pub seconds: f64,
    pub timings: FitTimings,
    pub options: &'a FitOptions,
    /// The RoIs, for the distance within them.
    pub focus: Option<&'a (dyn Fn(&Point) -> bool + Sync)>,
}

/// The per-type table of a mesh; kinds it does not have are left out.
pub fn kind_stats(mesh: &VolumeMesh) -> Vec<KindStats> {
    let per_cell: Vec<(CellKind, f64, bool, f64, f64)> = mesh
        .cells
        .par_iter()
        .map(|c| {
            let cp = mesh.cell_points(c);
            let pts = cp.points();
            (
                c.kind,
                cell_volume(c.kind, pts),
                is_inverted(c.kind, pts),
                scaled_jacobian(c.kind, pts),
                aspect_ratio(c.kind, pts),
            )
        })
        .collect();
    let total: f64 = per_cell.iter().map(|c| c.1).sum();
    CellKind::ALL
        .iter()
        .filter_map(|&kind| {
            let rows: Vec<_> = per_cell.iter().filter(|c| c.0 == kind).collect();
            if rows.is_empty() {
                return None;
            }
            let volume: f64 = rows.iter().map(|c| c.1).sum();
            Some(KindStats {
                kind,
                count: rows.len(),
                volume_percent: if total != 0.0 {
                    100.0 * volume / total
                } else {
                    0.0
                },
                inverted: rows.iter().filter(|c| c.2).count(),
                min_scaled_jacobian: rows.iter().map(|c| c.3).fold(f64::INFINITY, f64::min),
                mean_aspect_ratio: rows.iter().map(|c| c.4).sum::<f64>() / rows.len() as f64,
                worst_aspect_ratio: rows.iter().map(|c| c.4).fold(0.0, f64::max),
            })
        })
        .collect()
}

/// The cells with det J ≤ 0 at a corner.
pub fn inverted_cells(mesh: &VolumeMesh) -> Vec<usize> {
    (0..mesh.cells.len())
        .into_par_iter()
        .filter(|&c| {
            let cell = &mesh.cells[c];
            is_inverted(cell.kind, mesh.cell_points(cell).points())
        })
        .collect()
}

/// The bounding-box diagonal of a point set.
pub fn diagonal(points: &[Point]) -> f64 {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for p in points {
        lo = lo.inf(&p.coords);
        hi = hi.sup(&p.coords);
    }
    if points.is_empty() {
        0.0
    } else {
        (hi - lo).norm()
    }
}

/// The volume Ω_s encloses, whatever its orientation (divergence theorem).
pub fn enclosed_volume(surface: &TriangleSurface) -> f64 {
    let n = surface.vertices.len().max(1) as f64;
    let origin = Point::from(
        surface
            .vertices
            .iter()
            .fold(Vector3::zeros(), |s, p| s + p.coords)
            / n,
    );
    let signed: f64 = (0..surface.triangles.len())
        .map(|t| {
            let [a, b, c] = surface.triangle(t);
            (a - origin).dot(&(b - origin).cross(&(c - origin))) / 6.0
        })
        .sum();
    signed.abs()
}

/// The mesh boundary as a triangle surface (quadrilaterals cut by the global rule).
pub fn boundary_surface(mesh: &VolumeMesh) -> TriangleSurface {
    let mut triangles = Vec::new();
    for face in mesh.boundary_faces() {
        if face.len() == 3 {
            triangles.push([face[0], face[1], face[2]]);
        } else {
            triangles.extend(cut_quad([face[0], face[1], face[2], face[3]]));
        }
    }
    TriangleSurface::new(mesh.points.clone(), triangles)
}

fn distance_stats(distances: &[f64], diagonal: f64) -> SurfaceDistance {
    let max = distances.iter().copied().fold(0.0, f64::max);
    let mean = distances.iter().sum::<f64>() / distances.len().max(1) as f64;
    SurfaceDistance {
        max,
        mean,
        max_relative: max / diagonal,
        mean_relative: mean / diagonal,
    }
}

/// The mean edge length of a surface (each edge once per triangle side).
pub(crate) fn mean_edge_length(surface: &TriangleSurface) -> f64 {
    let (sum, count) = surface
        .triangles
        .par_iter()
        .map(|t| {
            let p = |k: usize| surface.vertices[t[k] as usize];
            (
                (p(0) - p(1)).norm() + (p(1) - p(2)).norm() + (p(2) - p(0)).norm(),
                3usize,
            )
        })
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    sum / count.max(1) as f64
}

/// The two-sided distance between the mesh boundary and Ω_s (each way),
/// and with a `region` also the two-sided distance
/// within it, over Ω_s's diagonal: from the boundary nodes in the region to
/// Ω_s and from Ω_s's samples in it ([`surface_samples`]) to the boundary
/// (0 when the region holds neither). Both from the same boundary, index,
/// samples and node distances (measured apart, they were a tenth of a run
/// at a few thousand nodes).
pub fn surface_distances_within(
    mesh: &VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    region: Option<&(dyn Fn(&Point) -> bool + Sync)>,
) -> (SurfaceDistance, SurfaceDistance, Option<f64>) {
    let diag = diagonal(&surface.vertices);
    let to_surface: Vec<f64> = mesh
        .boundary_nodes
        .par_iter()
        .map(|&n| {
            query
                .closest_point(&mesh.points[n as usize])
                .map_or(f64::INFINITY, |c| c.distance)
        })
        .collect();
    let boundary = boundary_surface(mesh);
    let index = Bvh::build(&boundary);
    let samples = surface_samples(surface, &boundary, &|_| true);
    // The largest over every sample and over those in the region, in one
    // pass; the mean over at most about MEAN_SAMPLES of them, evenly
    // strided, so a finely tessellated input does not cost more than a
    // coarse one (the mean of a smooth distance over 65k points is as good
    // as over 600k).
    let in_region: Option<Vec<bool>> =
        region.map(|region| samples.par_iter().map(region).collect());
    let stride = samples.len().div_ceil(MEAN_SAMPLES).max(1);
    let (largest, samples_largest_within, strided) =
        index.largest_distances_within(&samples, stride, in_region.as_deref());
    let mut to_boundary = distance_stats(&strided, diag);
    to_boundary.max = largest;
    to_boundary.max_relative = largest / diag;
    let within = region.map(|region| {
        let nodes = mesh
            .boundary_nodes
            .iter()
            .zip(&to_surface)
            .filter(|(&n, _)| region(&mesh.points[n as usize]))
            .map(|(_, &d)| d)
            .fold(0.0, f64::max);
        nodes.max(samples_largest_within.unwrap_or(0.0)) / diag
    });
    (distance_stats(&to_surface, diag), to_boundary, within)
}

/// The most input samples the mean distance from Ω_s to the mesh boundary
/// is taken over (a statistic; the largest takes them all).
pub const MEAN_SAMPLES: usize = 1 << 13;

/// Samples of Ω_s are at most this share of the mesh's mean boundary edge
/// apart (see [`surface_samples`]).
pub const SAMPLE_SPACING: f64 = 0.2;

/// At most this many samples of Ω_s: past it the spacing grows.
const MAX_SURFACE_SAMPLES: usize = 1 << 22;

/// Points of Ω_s within `region` from which its distance to the mesh
/// boundary is measured: its vertices, each triangle's centroid, and on
/// every triangle longer than the spacing a barycentric grid of points
/// (edges included) at most [`SAMPLE_SPACING`] of the boundary's mean edge
/// apart. The vertices and centroids alone miss what a coarse input has
/// between them: a cube of 12 triangles with its corners on boundary
/// nodes and its edges cut across measured 0% from its vertices and
/// centroids, 1.7% of the diagonal from a grid (20k nodes, 2026-12-18).
/// The distance to a set is 1-Lipschitz, so the largest over the samples
/// is within about half a spacing of the true largest. A finely tessellated input (triangles
/// shorter than the spacing) gets no grid points and costs what it did.
pub fn surface_samples(
    surface: &TriangleSurface,
    boundary: &TriangleSurface,
    region: &(dyn Fn(&Point) -> bool + Sync),
) -> Vec<Point> {
    let mean_edge = mean_edge_length(boundary);
    let divisions = |spacing: f64, t: usize| -> usize {
        let [a, b, c] = surface.triangle(t);
        let longest = (a - b).norm().max((b - c).norm()).max((c - a).norm());
        if spacing > 0.0 && spacing.is_finite() {
            ((longest / spacing).ceil() as usize).clamp(1, 1 << 12)
        } else {
            1
        }
    };
    let count = |spacing: f64| -> usize {
        (0..surface.triangles.len())
            .into_par_iter()
            .map(|t| {
                let n = divisions(spacing, t);
                (n + 1) * (n + 2) / 2
            })
            .sum()
    };
    let mut spacing = SAMPLE_SPACING * mean_edge;
    let mut total = count(spacing);
    while total > MAX_SURFACE_SAMPLES {
        spacing *= (total as f64 / MAX_SURFACE_SAMPLES as f64).sqrt() * 1.05;
        total = count(spacing);
    }
    let mut samples: Vec<Point> = surface
        .vertices
        .par_iter()
        .filter(|p| region(p))
        .copied()
        .collect();
    // One buffer per task, not one per triangle (a fine input has hundreds
    // of thousands), in the triangles' order.
    samples.par_extend(
        (0..surface.triangles.len())
            .into_par_iter()
            .fold(Vec::new, |mut points, t| {
                let [a, b, c] = surface.triangle(t);
                let mut keep = |p: Point| {
                    if region(&p) {
                        points.push(p);
                    }
                };
                keep(Point::from((a.coords + b.coords + c.coords) / 3.0));
                let n = divisions(spacing, t);
                if n > 1 {
                    let step = 1.0 / n as f64;
                    for i in 0..=n {
                        for j in 0..=n - i {
                            let k = n - i - j;
                            // The corners are the vertices, taken above.
                            if i == n || j == n || k == n {
                                continue;
                            }
                            let (u, v, w) = (i as f64 * step, j as f64 * step, k as f64 * step);
                            keep(Point::from(a.coords * u + b.coords * v + c.coords * w));
                        }
                    }
                }
                points
            })
            .flatten_iter(),
    );
    samples
}

pub(crate) fn build(
    mesh: &VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    inputs: Inputs,
) -> FitReport {
    let (boundary_to_surface, surface_to_boundary, hausdorff_in_roi_relative) =
        surface_distances_within(mesh, surface, query, inputs.focus);
    let after = kind_stats(mesh);
    let mesh_volume: f64 = mesh
        .cells
        .par_iter()
        .map(|c| cell_volume(c.kind, mesh.cell_points(c).points()))
        .sum();
    let enclosed = enclosed_volume(surface);
    let options = inputs.options;
    FitReport {
        strategy: inputs.strategy,
        split: inputs.split,
        layer: None,
        captured: None,
        volume_rebuild: None,
        schedule: Vec::new(),
        nodes: mesh.points.len(),
        cells: mesh.cells.len(),
        boundary_nodes: mesh.boundary_nodes.len(),
        surface_diagonal: diagonal(&surface.vertices),
        boundary_to_surface,
        surface_to_boundary,
        hausdorff_relative: boundary_to_surface
            .max_relative
            .max(surface_to_boundary.max_relative),
        hausdorff_in_roi_relative,
        mesh_volume,
        enclosed_volume: enclosed,
        volume_error: (mesh_volume - enclosed) / enclosed,
        targets_met: inputs.quality.poor_after == 0,
        before: inputs.before,
        after_strategy: inputs.after_strategy,
        after,
        quality_stage: inputs.quality,
        relaxation: inputs.relaxation,
        repair: inputs.repair,
        cleared_inner_nodes: inputs.cleared_inner_nodes,
        untangled_by_flips: inputs.untangled_by_flips,
        released: inputs.released,
        held_back: inputs.held_back,
        target_min_scaled_jacobian: options.min_scaled_jacobian,
        target_max_aspect_ratio: options.max_aspect_ratio,
        seconds: inputs.seconds,
        timings: inputs.timings,
    }
}

/// What the quality stage did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct QualityOutcome {
    pub sweeps: usize,
    /// Node moves accepted.
    pub relocations: usize,
    /// Cells below the target before and after.
    pub poor_before: usize,
    pub poor_after: usize,
    /// The lowest cell quality (scaled Jacobian, or the tetrahedron's ARC
    /// expressed on the same scale) before and after.
    pub worst_before: f64,
    pub worst_after: f64,
    /// The flips of the rounds after the relocation (see [`super::flip`]).
    #[serde(default)]
    pub flips: FlipCounts,
}

/// How many flips of each kind were made.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FlipCounts {
    /// Two tetrahedra around an interior face → three around an edge.
    pub two_three: usize,
    /// Three tetrahedra around an interior edge → two.
    pub three_two: usize,
    /// Interior edges of degree 4..=[`super::flip::MAX_RING`] removed.
    pub edge_removals: usize,
    /// Boundary edges removed (two tetrahedra: the 2-2 flip).
    pub boundary: usize,
    /// Inner nodes removed by collapsing one of their edges.
    #[serde(default)]
    pub collapses: usize,
    /// Boundary slivers removed ([`super::peel`]).
    #[serde(default)]
    pub peeled: usize,
    /// Edges split at a new inner node ([`super::steiner`]).
    #[serde(default)]
    pub edge_splits: usize,
    /// Passes over the poor tetrahedra.
    pub passes: usize,
}

impl FlipCounts {
    /// The flips of every kind.
    pub fn total(&self) -> usize {
        self.two_three
            + self.three_two
            + self.edge_removals
            + self.boundary
            + self.collapses
            + self.peeled
            + self.edge_splits
    }

    pub(crate) fn add(&mut self, other: FlipCounts) {
        self.two_three += other.two_three;
        self.three_two += other.three_two;
        self.edge_removals += other.edge_removals;
        self.boundary += other.boundary;
        self.collapses += other.collapses;
        self.peeled += other.peeled;
        self.edge_splits += other.edge_splits;
        self.passes += other.passes;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The right triangle with legs `side` along x and y, at height `z`.
    fn right_triangle(side: f64, z: f64) -> TriangleSurface {
        TriangleSurface::new(
            vec![
                Point::new(0.0, 0.0, z),
                Point::new(side, 0.0, z),
                Point::new(0.0, side, z),
            ],
            vec![[0, 1, 2]],
        )
    }

    #[test]
    fn a_coarse_triangle_is_sampled_at_a_fifth_of_the_boundary_edge_and_a_fine_one_is_not() {
        let big = right_triangle(1.0, 0.0);
        // A boundary of one triangle with edges 0.5, 0.5 and 0.707.
        let boundary = right_triangle(0.5, 0.1);
        let mean_edge = (0.5 + 0.5 + 0.5f64.sqrt()) / 3.0;
        let samples = surface_samples(&big, &boundary, &|_| true);
        // Every point of the triangle is within a spacing of a sample.
        let spacing = SAMPLE_SPACING * mean_edge;
        let n = 60;
        for i in 0..=n {
            for j in 0..=n - i {
                let p = Point::new(i as f64 / n as f64, j as f64 / n as f64, 0.0);
                let nearest = samples
                    .iter()
                    .map(|s| (s - p).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(nearest <= spacing, "{p:?} is {nearest} from every sample");
            }
        }
        // All on the triangle, and the corners among them.
        assert!(samples
            .iter()
            .all(|s| s.z == 0.0 && s.x + s.y <= 1.0 + 1e-12));
        assert!(big.vertices.iter().all(|v| samples.contains(v)));
        // Triangles shorter than the spacing: their vertices and centroids only.
        let tiny = right_triangle(0.01, 0.0);
        assert_eq!(surface_samples(&tiny, &boundary, &|_| true).len(), 4);
        // The region keeps its own.
        let left = surface_samples(&big, &boundary, &|p| p.x < 0.5);
        assert!(!left.is_empty() && left.len() < samples.len());
        assert!(left.iter().all(|p| p.x < 0.5));
    }
}

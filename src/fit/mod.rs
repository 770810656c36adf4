//! Surface representation (thesis 3.3.7, 4.3.2 and 5.2.2): moves the mesh
//! boundary onto Ω_s, then repairs whatever that broke.
//!
//! [`fit_to_surface`] runs, in order:
//! 1. boundary preparation ([`split`]): every cell with a boundary node is cut
//!    into tetrahedra conformingly (4.3.2), so projected cells degrade into
//!    tetrahedra the quality stage can mend instead of warped hexahedra;
//! 2. the targets: every boundary node's closest point on Ω_s (figure 3.22),
//!    outside nodes moving in and nodes of cells that fall short moving out;
//! 3. one of three strategies ([`FitStrategy`]) moving the nodes;
//! 4. the quality stage ([`untangle`]): node relocation on the cells that are
//!    inverted or poor, boundary nodes sliding on Ω_s, with flips ([`flip`])
//!    and, for the cells those cannot mend, edge splits ([`steiner`]);
//! 5. the [`FitReport`]. A mesh with an inverted cell is never returned.

pub mod capture;
pub mod damped;
pub mod error;
pub mod flip;
pub mod layer;
pub mod measure;
pub(crate) mod passes;
pub mod peel;
pub mod query;
pub mod relax;
pub mod report;
pub mod schedule;
pub mod split;
pub mod steiner;
pub mod topology;
pub mod untangle;

#[cfg(test)]
mod tests;

pub use error::FitError;
pub use passes::hold_back::HeldBack;
pub use passes::release::{Released, RELEASED_TOLERANCE};
pub use query::{ClosestPoint, SurfaceQuery};
pub use report::{FitReport, KindStats, SurfaceDistance};

use crate::mesh::{Region, VolumeMesh};
use crate::run::Progress;
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// How the boundary reaches Ω_s.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitStrategy {
    /// A buffer layer ([`layer`]): the octree mesh is cut back to a core
    /// strictly inside Ω and one layer of hexahedra and prisms joins the
    /// core's boundary to its closest points on Ω_s. The default: no cell
    /// has two faces on Ω_s, so few cells need the quality stage, and the
    /// layer adds only the core's boundary nodes (no tetrahedra, no centre
    /// nodes), which leaves the budget to the RoI.
    #[default]
    Layer,
    /// The boundary cells are split into tetrahedra ([`split`]) and the
    /// boundary nodes jump to their closest point; inner nodes stay (figure 3.22).
    Projection,
    /// Algorithm 3: boundary nodes driven in steps, inner nodes relaxed by a
    /// linear elastic model whose degrading elements are stiffened.
    Relaxation,
    /// 5.2.2: projection, with each ring of inner nodes following a fraction
    /// of the mean displacement of the ring outside it.
    DampedProjection,
}

impl FitStrategy {
    pub const ALL: [FitStrategy; 4] = [
        FitStrategy::Layer,
        FitStrategy::Projection,
        FitStrategy::Relaxation,
        FitStrategy::DampedProjection,
    ];

    /// The name used in JSON and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            FitStrategy::Layer => "layer",
            FitStrategy::Projection => "projection",
            FitStrategy::Relaxation => "relaxation",
            FitStrategy::DampedProjection => "damped_projection",
        }
    }

    /// The strategy of a name given by [`FitStrategy::name`].
    pub fn from_name(name: &str) -> Option<FitStrategy> {
        FitStrategy::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// Options of the fitting stage; every field has a default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitOptions {
    pub strategy: FitStrategy,
    /// Inner nodes whose cells are all in the RoI do not follow the boundary
    /// (damped projection and relaxation), so the RoI keeps its nodes.
    pub keep_roi_nodes_in_roi: bool,
    /// Relaxation: MAX_STEP, the number of steps the boundary takes to reach
    /// Ω_s (default 2; see `relax::MAX_REDOS` for what more steps buy).
    pub max_steps: usize,
    /// Relaxation: the cap on an element's stiffness, as a multiple of the initial one.
    pub max_stiffness_factor: f64,
    /// Relaxation: the rings of inner nodes behind the boundary that the
    /// mechanical model relaxes; the deeper ones hold still (0: every inner
    /// node, the thesis' model).
    pub relaxation_rings: usize,
    /// Damped projection: the share of the outer ring's displacement a ring follows.
    pub damping: f64,
    /// Damped projection: how many rings of inner nodes follow.
    pub damping_rings: usize,
    /// The quality stage works until every cell reaches this scaled Jacobian...
    pub min_scaled_jacobian: f64,
    /// ... and every tetrahedron this aspect ratio coefficient (3.3.6) at most.
    pub max_aspect_ratio: f64,
    /// The quality stage's budget of optimisation sweeps.
    pub max_quality_sweeps: usize,
    /// Vertex capture ([`capture`]): boundary nodes move onto the input's
    /// vertices farther than this share of the surface's bounding-box
    /// diagonal from the boundary (0: off).
    pub capture_tolerance: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            strategy: FitStrategy::default(),
            keep_roi_nodes_in_roi: false,
            max_steps: 2,
            max_stiffness_factor: 64.0,
            relaxation_rings: 4,
            damping: 0.5,
            damping_rings: 3,
            min_scaled_jacobian: 0.25,
            max_aspect_ratio: 16.0,
            max_quality_sweeps: 60,
            capture_tolerance: 0.002,
        }
    }
}

/// Fits `mesh` to `surface` with a closest-point index built here; see
/// [`fit_to_surface_with`] to pass one (the pipeline passes the surface BVH).
pub fn fit_to_surface(
    mesh: VolumeMesh,
    surface: &TriangleSurface,
    options: &FitOptions,
    progress: &Progress,
) -> Result<(VolumeMesh, FitReport), FitError> {
    let index = Bvh::build(surface);
    fit_to_surface_with(mesh, surface, &index, options, progress)
}

/// The fitting stage (module comment) with the caller's closest-point index
/// over `surface`.
pub fn fit_to_surface_with(
    mesh: VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<(VolumeMesh, FitReport), FitError> {
    let started = Instant::now();
    if surface.triangles.is_empty() {
        return Err(FitError::EmptySurface);
    }
    check_options(options)?;
    let prepared = match options.strategy {
        FitStrategy::Layer => prepare_layer(mesh, query, &layer::Hints::default())?,
        _ => prepare(mesh)?,
    };
    fit_prepared(prepared, surface, query, options, None, progress, started)
}

/// A mesh after the boundary preparation (step 1), ready to be fitted.
///
/// The preparation is the only step that adds nodes, so a caller with a node
/// budget prepares, counts [`Prepared::nodes`], and fits only a mesh that keeps
/// the budget.
#[derive(Clone, Debug)]
pub struct Prepared {
    mesh: VolumeMesh,
    before: Vec<KindStats>,
    split: split::SplitCounts,
    node_limit: usize,
    /// Node → its neighbours on the mesh boundary, from the split's face
    /// index: fitting moves nodes but changes no cell, so they still hold
    /// when [`spread_targets`] reads them.
    boundary_neighbours: Vec<Vec<u32>>,
    /// The buffer layer, when the mesh was prepared by [`prepare_layer`]
    /// (its boundary is then on Ω_s already).
    layer: Option<LayerPreparation>,
}

/// What [`prepare_layer`] keeps for the fitting: the octree mesh the layer
/// was built from, so that a core cell under a tangle the quality stage
/// cannot undo can be left out and the layer built again.
#[derive(Clone, Debug)]
struct LayerPreparation {
    source: layer::Source,
    counts: layer::LayerCounts,
    /// Per cell of the prepared mesh: its source cell.
    origin: Vec<u32>,
}

impl Prepared {
    /// The nodes of the prepared mesh. Fitting moves nodes; the quality
    /// stage's collapses remove some and its edge splits ([`steiner`]) add a
    /// few, never beyond [`Prepared::with_node_limit`].
    pub fn nodes(&self) -> usize {
        self.mesh.points.len()
    }

    /// The most nodes the fitted mesh may have (a node budget; none by default).
    pub fn with_node_limit(mut self, limit: usize) -> Prepared {
        self.node_limit = limit;
        self
    }

    /// The prepared mesh.
    pub fn mesh(&self) -> &VolumeMesh {
        &self.mesh
    }

    /// The nodes the preparation added (cell and face centres).
    pub fn added_nodes(&self) -> usize {
        self.split.centre_nodes + self.split.face_centre_nodes
    }
}

/// Step 1 of the stage: checks the mesh and splits the cells that will move
/// into tetrahedra (see [`split`]).
pub fn prepare(mut mesh: VolumeMesh) -> Result<Prepared, FitError> {
    mesh.check_topology()?;
    let before = report::kind_stats(&mesh);
    mesh.mark_boundary();
    let to_split = split::cells_on_boundary(&mesh);
    let (split, faces) = split::split_cells_indexed(&mut mesh, &to_split);
    let boundary_neighbours = mesh.boundary_neighbours_with(&faces);
    Ok(Prepared {
        mesh,
        before,
        split,
        node_limit: usize::MAX,
        boundary_neighbours,
        layer: None,
    })
}

/// Step 1 for [`FitStrategy::Layer`]: the core of `mesh` with its buffer
/// layer on Ω_s ([`layer`]); `hints` from the octree save surface queries.
pub fn prepare_layer(
    mesh: VolumeMesh,
    query: &dyn SurfaceQuery,
    hints: &layer::Hints,
) -> Result<Prepared, FitError> {
    mesh.check_topology()?;
    let before = report::kind_stats(&mesh);
    let source = layer::Source::new(mesh, query, layer::DEFAULT_CLEARANCE, hints);
    let layered = layer::build(&source, query, TARGET_SPREAD_PASSES, &[])?;
    Ok(Prepared {
        mesh: layered.mesh,
        before,
        split: split::SplitCounts::default(),
        node_limit: usize::MAX,
        boundary_neighbours: Vec::new(),
        layer: Some(LayerPreparation {
            source,
            counts: layered.counts,
            origin: layered.origin,
        }),
    })
}

/// Steps 2–5 of the stage on a prepared mesh; `started` is when the stage
/// began (the report's time includes the preparation). `focus` says which
/// points are inside a RoI (vertex capture is tighter there).
pub fn fit_prepared(
    prepared: Prepared,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    focus: Option<&(dyn Fn(&crate::mesh::Point) -> bool + Sync)>,
    progress: &Progress,
    started: Instant,
) -> Result<(VolumeMesh, FitReport), FitError> {
    let Prepared {
        mut mesh,
        before,
        split: split_counts,
        node_limit,
        boundary_neighbours,
        layer: layer_preparation,
    } = prepared;
    if surface.triangles.is_empty() {
        return Err(FitError::EmptySurface);
    }
    check_options(options)?;
    progress.report("fit", 0.1)?;
    let preparation = started.elapsed().as_secs_f64();
    let fitting_started = Instant::now();
    let mut strategy_stats = None;
    let mut cleared_inner_nodes = 0;
    let mut prepared_points = Vec::new();
    let layered = layer_preparation.is_some();
    if !layered {
        // Every cell is valid here (the octree mesh, split into positive
        // tetrahedra): the hold-back returns to these positions.
        prepared_points = mesh.points.clone();
        let mut targets = project_boundary(&mesh, query)?;
        let projected = fitting_started.elapsed().as_secs_f64();
        spread_targets(
            &boundary_neighbours,
            &mut targets,
            query,
            TARGET_SPREAD_PASSES,
        );
        let spread = fitting_started.elapsed().as_secs_f64();
        progress.report("fit", 0.2)?;
        let pinned = if options.keep_roi_nodes_in_roi {
            roi_interior_nodes(&mesh)
        } else {
            vec![false; mesh.points.len()]
        };
        strategy_stats = match options.strategy {
            FitStrategy::Layer | FitStrategy::Projection => {
                for &(node, target) in &targets {
                    mesh.points[node as usize] = target;
                }
                None
            }
            FitStrategy::DampedProjection => {
                damped::damped_projection(&mut mesh, &targets, &pinned, options);
                None
            }
            FitStrategy::Relaxation => Some(relax::relax(
                &mut mesh, &targets, &pinned, options, progress,
            )?),
        };
        progress.report("fit", 0.6)?;
        let moved = fitting_started.elapsed().as_secs_f64();
        cleared_inner_nodes = clear_inner_nodes(&mut mesh, surface, query);
        tracing::debug!(
            projection_seconds = projected,
            spread_seconds = spread - projected,
            strategy_seconds = moved - spread,
            clearance_seconds = fitting_started.elapsed().as_secs_f64() - moved,
            "fit: fitting proper"
        );
    }
    drop(boundary_neighbours);
    let fitting = fitting_started.elapsed().as_secs_f64();
    let after_strategy = report::kind_stats(&mesh);
    let quality_started = Instant::now();
    let fitted_points = if layered {
        Vec::new()
    } else {
        mesh.points.clone()
    };
    let layer_run = layer_preparation.map(|p| schedule::LayerRun {
        excluded: vec![false; p.source.mesh.cells.len()],
        source: p.source,
        origin: p.origin,
        counts: p.counts,
    });
    let mut run = schedule::Run {
        mesh,
        surface,
        query,
        options,
        focus,
        progress,
        node_limit,
        quality: None,
        prepared_points,
        fitted_points,
        captured: Vec::new(),
        capture: capture::CaptureCounts::default(),
        released: Released::default(),
        held_back: HeldBack::default(),
        repair: None,
        untangled_by_flips: false,
        layer: layer_run,
    };
    let steps = schedule::run(
        &mut run,
        if layered {
            schedule::LAYER
        } else {
            schedule::SPLIT
        },
    )?;
    let quality = run.quality();
    let schedule::Run {
        mesh,
        capture: captured,
        released,
        held_back,
        repair: repair_report,
        untangled_by_flips,
        layer: layer_run,
        ..
    } = run;
    let inverted = report::inverted_cells(&mesh);
    if let Some(&first) = inverted.first() {
        return Err(FitError::Inverted {
            count: inverted.len(),
            first,
            kind: mesh.cells[first].kind.name(),
        });
    }
    progress.report("fit", 0.9)?;
    let timings = report::FitTimings {
        preparation,
        fitting,
        quality: quality_started.elapsed().as_secs_f64(),
    };
    let mut fit_report = report::build(
        &mesh,
        surface,
        query,
        report::Inputs {
            strategy: options.strategy,
            split: split_counts,
            before,
            after_strategy,
            quality,
            relaxation: strategy_stats,
            repair: repair_report,
            cleared_inner_nodes,
            untangled_by_flips,
            released,
            held_back,
            seconds: started.elapsed().as_secs_f64(),
            timings,
            options,
            focus,
        },
    );
    fit_report.schedule = steps;
    if let Some(layer_run) = layer_run {
        fit_report.layer = Some(layer_run.counts);
        fit_report.captured = Some(captured);
    }
    progress.report("fit", 1.0)?;
    Ok((mesh, fit_report))
}

/// The outcome of `first` followed by `then`: their work added, `first`'s
/// state before, `then`'s after.
pub(crate) fn merged(
    first: report::QualityOutcome,
    mut then: report::QualityOutcome,
) -> report::QualityOutcome {
    then.sweeps += first.sweeps;
    then.relocations += first.relocations;
    then.poor_before = first.poor_before;
    then.worst_before = first.worst_before;
    then.flips.add(first.flips);
    then
}

/// The largest `max_steps` an option may ask for (the OpenAPI spec's bound).
pub const MAX_STEPS: usize = 1000;
/// The largest `relaxation_rings`.
pub const MAX_RELAXATION_RINGS: usize = 1000;
/// The largest `damping_rings`.
pub const MAX_DAMPING_RINGS: usize = 64;
/// The largest `max_quality_sweeps`.
pub const MAX_QUALITY_SWEEPS: usize = 10_000;

/// The capture tolerance stays below half an edge: a node that far from a
/// surface vertex could be captured by two.
pub const MAX_CAPTURE_TOLERANCE: f64 = 0.5;

/// Refuses options out of range, naming the field.
pub fn check_options(options: &FitOptions) -> Result<(), FitError> {
    let bad =
        |field: &'static str, message: String| Err(FitError::InvalidOption { field, message });
    if options.max_steps == 0 || options.max_steps > MAX_STEPS {
        return bad("max_steps", format!("must be in 1..={MAX_STEPS}"));
    }
    if !(options.damping >= 0.0 && options.damping <= 1.0) {
        return bad("damping", "must be in [0, 1]".into());
    }
    if !(options.max_stiffness_factor >= 1.0 && options.max_stiffness_factor.is_finite()) {
        return bad("max_stiffness_factor", "must be a finite number ≥ 1".into());
    }
    if !(options.min_scaled_jacobian > -1.0 && options.min_scaled_jacobian < 1.0) {
        return bad("min_scaled_jacobian", "must be in (-1, 1)".into());
    }
    if options.max_aspect_ratio.is_nan() || options.max_aspect_ratio < 1.0 {
        return bad("max_aspect_ratio", "must be ≥ 1".into());
    }
    if options.relaxation_rings > MAX_RELAXATION_RINGS {
        return bad(
            "relaxation_rings",
            format!("must be in 0..={MAX_RELAXATION_RINGS}"),
        );
    }
    if options.damping_rings > MAX_DAMPING_RINGS {
        return bad(
            "damping_rings",
            format!("must be in 0..={MAX_DAMPING_RINGS}"),
        );
    }
    if options.max_quality_sweeps > MAX_QUALITY_SWEEPS {
        return bad(
            "max_quality_sweeps",
            format!("must be in 0..={MAX_QUALITY_SWEEPS}"),
        );
    }
    if !(options.capture_tolerance >= 0.0 && options.capture_tolerance < MAX_CAPTURE_TOLERANCE) {
        return bad(
            "capture_tolerance",
            format!("must be in [0, {MAX_CAPTURE_TOLERANCE})"),
        );
    }
    Ok(())
}

/// Every boundary node with its closest point on Ω_s, in node order.
pub fn project_boundary(
    mesh: &VolumeMesh,
    query: &dyn SurfaceQuery,
) -> Result<Vec<(u32, crate::mesh::Point)>, FitError> {
    mesh.boundary_nodes
        .par_iter()
        .map(|&n| {
            query
                .closest_point(&mesh.points[n as usize])
                .map(|c| (n, c.point))
                .ok_or(FitError::EmptySurface)
        })
        .collect()
}

/// Passes of [`spread_targets`].
pub(crate) const TARGET_SPREAD_PASSES: usize = 3;

/// Evens out the boundary nodes' targets on Ω_s: each pass moves every target
/// halfway to the centroid of its boundary neighbours' targets and back onto
/// Ω_s by its closest point (all from the same positions, so the result does
/// not depend on the thread count). A move that lands farther than the mean
/// distance to those neighbours has jumped across a thin part and is dropped.
///
/// Closest points crowd: every staircase node outside a convex ridge of Ω_s
/// (a crease of the input's facets, a gyral crown) lands on the ridge, and the
/// boundary triangles between them collapse, which no later node move of
/// the quality stage, bound to keep the local minimum, undoes (measured on
/// the cortex: a third fewer tetrahedra below a scaled Jacobian of 0.2).
///
/// `boundary_neighbours` is [`VolumeMesh::boundary_neighbours`] of the mesh
/// whose boundary nodes the targets are for.
pub fn spread_targets(
    boundary_neighbours: &[Vec<u32>],
    targets: &mut [(u32, crate::mesh::Point)],
    query: &dyn SurfaceQuery,
    passes: usize,
) {
    if passes == 0 || targets.is_empty() {
        return;
    }
    let mut index = vec![usize::MAX; boundary_neighbours.len()];
    for (k, &(n, _)) in targets.iter().enumerate() {
        index[n as usize] = k;
    }
    // Each target's neighbours among the targets, as target indices.
    let neighbours: Vec<Vec<usize>> = targets
        .par_iter()
        .map(|&(n, _)| {
            boundary_neighbours[n as usize]
                .iter()
                .map(|&w| index[w as usize])
                .filter(|&k| k != usize::MAX)
                .collect()
        })
        .collect();
    for _ in 0..passes {
        let next: Vec<crate::mesh::Point> = (0..targets.len())
            .into_par_iter()
            .map(|k| {
                let p = targets[k].1;
                let ring = &neighbours[k];
                if ring.is_empty() {
                    return p;
                }
                let centroid = ring
                    .iter()
                    .fold(nalgebra::Vector3::zeros(), |s, &w| s + targets[w].1.coords)
                    / ring.len() as f64;
                let reach = ring.iter().map(|&w| (targets[w].1 - p).norm()).sum::<f64>()
                    / ring.len() as f64;
                let halfway = crate::mesh::Point::from((p.coords + centroid) * 0.5);
                match query.closest_point_near(&halfway, &p) {
                    Some(c) if (c.point - p).norm() <= reach => c.point,
                    _ => p,
                }
            })
            .collect();
        for (target, p) in targets.iter_mut().zip(next) {
            target.1 = p;
        }
    }
}

/// How deep inside Ω_s an inner node must lie after the strategy, as a share
/// of its mean edge length.
const INNER_CLEARANCE: f64 = 0.25;

/// An offset from the closest point this close to parallel with the
/// triangle's normal (cosine) is along it: the closest point is inside the
/// triangle.
const NORMAL_OFFSET: f64 = 1.0 - 1e-9;

/// Moves every inner node that the boundary's move left outside Ω_s, or
/// closer to it than [`INNER_CLEARANCE`] of its edges, to that depth along
/// the inward normal at its closest point; returns how many moved. (Not
/// only the rings behind the boundary: in a part thinner than the cells,
/// nodes three rings in lie outside Ω_s.)
///
/// The octree keeps every cell that meets Ω_s, so an inner node can lie
/// anywhere in the boundary layer: a hair inside Ω_s, or outside it where the
/// layer is two cells thick. Once the boundary lies on Ω_s such a node is
/// flush with the boundary faces of its cells, or beyond them, and those
/// cells are flat or inverted in a way moving the node by its neighbours
/// (the quality stage) undoes only slowly, if at all. All moves are computed
/// from the same positions, so the result does not depend on the thread count.
/// `mesh.boundary_nodes` must be current.
pub fn clear_inner_nodes(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
) -> usize {
    let boundary = mesh.boundary_mask();
    let node_cells = mesh.node_cells();
    let moves: Vec<(usize, crate::mesh::Point)> = (0..mesh.points.len())
        .into_par_iter()
        .filter(|&v| !boundary[v] && !node_cells.of(v as u32).is_empty())
        .filter_map(|v| {
            let p = mesh.points[v];
            let mut neighbours: Vec<u32> = node_cells
                .of(v as u32)
                .iter()
                .flat_map(|&c| {
                    let cell = &mesh.cells[c as usize];
                    cell.kind.edges().iter().filter_map(move |&[a, b]| {
                        let (a, b) = (cell.nodes()[a], cell.nodes()[b]);
                        (a as usize == v)
                            .then_some(b)
                            .or((b as usize == v).then_some(a))
                    })
                })
                .collect();
            neighbours.sort_unstable();
            neighbours.dedup();
            let edge = neighbours
                .iter()
                .map(|&w| (mesh.points[w as usize] - p).norm())
                .sum::<f64>()
                / neighbours.len() as f64;
            let depth = INNER_CLEARANCE * edge;
            // Most inner nodes are deeper than that: the bounded query
            // dismisses them cheaply, and only those outside need the rest.
            let closest = match query.closest_point_within(&p, depth) {
                Some(closest) => closest,
                None if query.contains(&p) => return None,
                None => query.closest_point(&p)?,
            };
            let normal = query::triangle_normal(&surface.triangle(closest.triangle));
            // Where the closest point is inside its triangle, the offset is
            // along the triangle's normal and its sign tells the side; only
            // a closest point on an edge or a corner needs the ray cast
            // (which costs several times the closest point on the cortex).
            let along = (p - closest.point).dot(&normal);
            let inside =
                if closest.distance > 0.0 && along.abs() >= NORMAL_OFFSET * closest.distance {
                    along < 0.0
                } else {
                    query.contains(&p)
                };
            if inside && closest.distance >= depth {
                return None;
            }
            // Inward: away from the closest point when clearly inside, else
            // against the outward normal of the closest triangle.
            let inward = if inside && closest.distance > 1e-3 * edge {
                (p - closest.point) / closest.distance
            } else {
                -normal
            };
            (inward.norm() > 0.5).then(|| (v, closest.point + inward * depth))
        })
        .collect();
    for &(v, p) in &moves {
        mesh.points[v] = p;
    }
    moves.len()
}

/// Inner nodes all of whose cells are RoI cells.
fn roi_interior_nodes(mesh: &VolumeMesh) -> Vec<bool> {
    let boundary = mesh.boundary_mask();
    let mut all_roi = vec![true; mesh.points.len()];
    let mut used = vec![false; mesh.points.len()];
    for cell in &mesh.cells {
        for &n in cell.nodes() {
            used[n as usize] = true;
            if cell.tags.region != Region::Roi {
                all_roi[n as usize] = false;
            }
        }
    }
    (0..mesh.points.len())
        .map(|n| used[n] && all_roi[n] && !boundary[n])
        .collect()
}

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
pub mod flip;
pub mod layer;
pub mod measure;
pub mod peel;
pub mod query;
pub mod relax;
pub mod report;
pub mod split;
pub mod steiner;
pub mod untangle;

#[cfg(test)]
pub(crate) mod testing;
#[cfg(test)]
mod tests;

pub use query::{ClosestPoint, SurfaceQuery};
pub use report::{FitReport, KindStats, SurfaceDistance};

use crate::mesh::{Region, VolumeMesh};
use crate::pipeline::{PipelineError, Progress};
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
) -> Result<(VolumeMesh, FitReport), PipelineError> {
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
) -> Result<(VolumeMesh, FitReport), PipelineError> {
    let started = Instant::now();
    if surface.triangles.is_empty() {
        return Err(PipelineError::InvalidSurface(
            "the surface to fit has no triangles".into(),
        ));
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

    /// The nodes the preparation added (cell and face centres).
    pub fn added_nodes(&self) -> usize {
        self.split.centre_nodes + self.split.face_centre_nodes
    }
}

/// Step 1 of the stage: checks the mesh and splits the cells that will move
/// into tetrahedra (see [`split`]).
pub fn prepare(mut mesh: VolumeMesh) -> Result<Prepared, PipelineError> {
    mesh.check_topology()
        .map_err(|e| PipelineError::InvalidMesh(e.to_string()))?;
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
) -> Result<Prepared, PipelineError> {
    mesh.check_topology()
        .map_err(|e| PipelineError::InvalidMesh(e.to_string()))?;
    let before = report::kind_stats(&mesh);
    let source = layer::Source::new(mesh, query, layer::DEFAULT_CLEARANCE, hints);
    let layered = layer::build(&source, query, TARGET_SPREAD_PASSES, &[])
        .map_err(|e| PipelineError::Failed(format!("surface fitting: {e}")))?;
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

/// Rounds of [`fit_layered`]: the layer is built again without the core
/// cells under the cells its quality stage left inverted.
const LAYER_REBUILDS: usize = 3;

/// Steps 2–5 for a mesh prepared by [`prepare_layer`]: relocation, vertex
/// capture ([`capture`]) and relocation around the captured nodes; where a
/// cell is left inverted, the core cells under it (and next to it) are left
/// out and the layer is built again, up to [`LAYER_REBUILDS`] times, then
/// the tangles' boundary nodes are released from Ω_s ([`release_tangles`]).
#[allow(clippy::too_many_arguments)]
fn fit_layered(
    mut mesh: VolumeMesh,
    preparation: LayerPreparation,
    node_limit: usize,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    focus: Option<&(dyn Fn(&crate::mesh::Point) -> bool + Sync)>,
    progress: &Progress,
) -> Result<(VolumeMesh, Layered), PipelineError> {
    let LayerPreparation {
        source,
        mut counts,
        mut origin,
    } = preparation;
    let diagonal = report::diagonal(&surface.vertices);
    let after_strategy = report::kind_stats(&mesh);
    let mut excluded = vec![false; source.mesh.cells.len()];
    let mut quality = untangle::QualityOutcome::default();
    let mut captured_total = capture::CaptureCounts::default();
    let mut rebuilds = 0;
    loop {
        let mut outcome = untangle::improve(&mut mesh, surface, query, options, progress)?;
        if options.capture_tolerance > 0.0 && report::inverted_cells(&mesh).is_empty() {
            let mut captured = Vec::new();
            let far = options.capture_tolerance * diagonal;
            let tolerance = |p: &crate::mesh::Point| {
                if focus.is_some_and(|f| f(p)) {
                    far * crate::octree::surface_refine::NEAR_ROI_TOLERANCE
                } else {
                    far
                }
            };
            let counts =
                capture::capture_vertices(&mut mesh, surface, options, &tolerance, &mut captured);
            captured_total.add(counts);
            let again = untangle::improve_around_fixed(
                &mut mesh, surface, query, options, progress, &captured,
            )?;
            outcome = merged(outcome, again);
        }
        quality = if rebuilds == 0 {
            outcome
        } else {
            merged(quality, outcome)
        };
        let inverted = report::inverted_cells(&mesh);
        if inverted.is_empty() || rebuilds == LAYER_REBUILDS {
            break;
        }
        // The core cells under the tangle, and those sharing a node with
        // them: the layer there then stands on the faces behind them.
        let mut under: Vec<bool> = vec![false; source.mesh.points.len()];
        for &c in &inverted {
            for &n in source.mesh.cells[origin[c] as usize].nodes() {
                under[n as usize] = true;
            }
        }
        for (c, cell) in source.mesh.cells.iter().enumerate() {
            if cell.nodes().iter().any(|&n| under[n as usize]) {
                excluded[c] = true;
            }
        }
        let rebuilt = layer::build(&source, query, TARGET_SPREAD_PASSES, &excluded)
            .map_err(|e| PipelineError::Failed(format!("surface fitting: {e}")))?;
        if rebuilt.mesh.points.len() > node_limit {
            break;
        }
        tracing::debug!(
            rebuild = rebuilds + 1,
            inverted = inverted.len(),
            excluded = excluded.iter().filter(|&&e| e).count(),
            "fit: layer rebuilt without the core cells under a tangle"
        );
        mesh = rebuilt.mesh;
        origin = rebuilt.origin;
        counts = rebuilt.counts;
        rebuilds += 1;
    }
    let mut released = Released::default();
    if !report::inverted_cells(&mesh).is_empty() {
        let (outcome, stats) = release_tangles(&mut mesh, surface, query, options, progress)?;
        quality = merged(quality, outcome);
        released = stats;
    }
    counts.rebuilds = rebuilds;
    Ok((
        mesh,
        Layered {
            counts,
            after_strategy,
            quality,
            captured: captured_total,
            released,
        },
    ))
}

/// What [`fit_layered`] reports.
struct Layered {
    counts: layer::LayerCounts,
    after_strategy: Vec<KindStats>,
    quality: untangle::QualityOutcome,
    captured: capture::CaptureCounts,
    released: Released,
}

/// Steps 2–5 of the stage on a prepared mesh; `started` is when the stage
/// began (the report's time includes the preparation).
pub fn fit_prepared(
    prepared: Prepared,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    focus: Option<&(dyn Fn(&crate::mesh::Point) -> bool + Sync)>,
    progress: &Progress,
    started: Instant,
) -> Result<(VolumeMesh, FitReport), PipelineError> {
    let Prepared {
        mut mesh,
        before,
        split: split_counts,
        node_limit,
        boundary_neighbours,
        layer: layer_counts,
    } = prepared;
    if surface.triangles.is_empty() {
        return Err(PipelineError::InvalidSurface(
            "the surface to fit has no triangles".into(),
        ));
    }
    check_options(options)?;
    progress.report("fit", 0.1)?;
    if let Some(preparation) = layer_counts {
        let preparation_seconds = started.elapsed().as_secs_f64();
        let quality_started = Instant::now();
        let (mesh, layered) = fit_layered(
            mesh,
            preparation,
            node_limit,
            surface,
            query,
            options,
            focus,
            progress,
        )?;
        let inverted = report::inverted_cells(&mesh);
        if let Some(&first) = inverted.first() {
            return Err(PipelineError::Failed(format!(
                "surface fitting left {} inverted cell(s) (first: cell {first}, a {}) that neither relocation nor a layer without the core cells under them could untangle",
                inverted.len(),
                mesh.cells[first].kind.name()
            )));
        }
        progress.report("fit", 0.9)?;
        let timings = report::FitTimings {
            preparation: preparation_seconds,
            fitting: 0.0,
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
                after_strategy: layered.after_strategy,
                quality: layered.quality,
                relaxation: None,
                repair: None,
                cleared_inner_nodes: 0,
                untangled_by_flips: false,
                released: layered.released,
                held_back: HeldBack::default(),
                seconds: started.elapsed().as_secs_f64(),
                timings,
                options,
            },
        );
        fit_report.layer = Some(layered.counts);
        fit_report.captured = Some(layered.captured);
        progress.report("fit", 1.0)?;
        return Ok((mesh, fit_report));
    }
    // Every cell is valid here (the octree mesh, split into positive
    // tetrahedra): the fallback of `hold_back` returns to these positions.
    let prepared_points = mesh.points.clone();
    let fitting_started = Instant::now();
    let preparation = started.elapsed().as_secs_f64();
    let mut targets = project_boundary(&mesh, query)?;
    let projected = fitting_started.elapsed().as_secs_f64();
    spread_targets(
        &boundary_neighbours,
        &mut targets,
        query,
        TARGET_SPREAD_PASSES,
    );
    drop(boundary_neighbours);
    let spread = fitting_started.elapsed().as_secs_f64();
    progress.report("fit", 0.2)?;
    let pinned = if options.keep_roi_nodes_in_roi {
        roi_interior_nodes(&mesh)
    } else {
        vec![false; mesh.points.len()]
    };
    let strategy_stats = match options.strategy {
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
    let cleared_inner_nodes = clear_inner_nodes(&mut mesh, surface, query);
    let fitting = fitting_started.elapsed().as_secs_f64();
    tracing::debug!(
        projection_seconds = projected,
        spread_seconds = spread - projected,
        strategy_seconds = moved - spread,
        clearance_seconds = fitting - moved,
        "fit: fitting proper"
    );
    let after_strategy = report::kind_stats(&mesh);

    let quality_started = Instant::now();
    // A few sweeps before the first flips: past them the relocation only
    // nibbles at cells that need new connectivity (on the cortex at 60k
    // nodes, sweeps 6–22 took 45k → 33k poor cells, the first round of flips
    // 33k → 329). The final minimum depends on the path chaotically (one
    // sliver decides it), but 4 sweeps left the cortex at 0.250 / 0.237 /
    // 0.250 / 0.250 / 0.250 / 0.223 (3.7k / 10k / 17k / 30k / 50k / 60k
    // nodes) in 40% of the time of 60 sweeps (0.250 / – / 0.222 / – / 0.250 /
    // 0.222); 6 and 8 sweeps each left one budget near 0.17–0.21.
    let first_options = FitOptions {
        max_quality_sweeps: options.max_quality_sweeps.min(SWEEPS_BEFORE_FLIPS),
        ..options.clone()
    };
    let fitted_points = mesh.points.clone();
    let quality = untangle::improve(&mut mesh, surface, query, &first_options, progress)?;
    tracing::debug!(
        preparation_seconds = preparation,
        fitting_seconds = fitting,
        relocation_seconds = quality_started.elapsed().as_secs_f64(),
        ?quality,
        "fit: fitted, first relocation done"
    );
    let mut repair_report = None;
    let mut quality = quality;
    let mut untangled_by_flips = false;
    let mut released = Released::default();
    // Flips and collapses change the connectivity, which the hold-back must
    // not see (it walks from the prepared mesh): they are tried on a copy,
    // kept only if no cell is left inverted. First on their own after the
    // few sweeps, since they are cheap and untangle most meshes (the cortex
    // at 3.7k–60k nodes); if they cannot, after the full relocation from the
    // fitted positions (a plate thinner than the cells); then, after the
    // repair engine, with the release after them.
    for full_relocation in [false, true] {
        if report::inverted_cells(&mesh).is_empty() {
            break;
        }
        if full_relocation {
            if options.max_quality_sweeps <= SWEEPS_BEFORE_FLIPS {
                break;
            }
            mesh.points.clone_from(&fitted_points);
            quality = untangle::improve(&mut mesh, surface, query, options, progress)?;
        }
        if let Some((trial, outcome, _)) = flip_trial(
            &mesh, surface, query, options, progress, &quality, false, node_limit,
        )? {
            mesh = trial;
            quality = outcome;
            untangled_by_flips = true;
        }
    }
    if !report::inverted_cells(&mesh).is_empty() {
        // The repair engine (thesis algorithm 2 with region growth) as a second
        // line: it may move more nodes, boundary nodes sliding on the mesh
        // boundary, which lies on Ω_s by now.
        let settings = crate::repair::RepairSettings {
            boundary: crate::repair::BoundaryNodes::Slide,
            ..crate::repair::RepairSettings::default()
        };
        let repaired =
            crate::repair::repair(&mut mesh, &settings, progress).map_err(|e| match e {
                crate::repair::RepairError::Cancelled => PipelineError::Cancelled,
                other => PipelineError::Failed(format!("repair after fitting: {other}")),
            })?;
        repair_report = Some(repaired);
        quality = untangle::improve(&mut mesh, surface, query, options, progress)?;
    }
    if !report::inverted_cells(&mesh).is_empty() {
        if let Some((trial, outcome, trial_released)) = flip_trial(
            &mesh, surface, query, options, progress, &quality, true, node_limit,
        )? {
            mesh = trial;
            quality = outcome;
            released = trial_released;
            untangled_by_flips = true;
        }
    }
    if !report::inverted_cells(&mesh).is_empty() {
        let (outcome, stats) = release_tangles(&mut mesh, surface, query, options, progress)?;
        quality = outcome;
        released = stats;
    }
    let mut held_back = HeldBack::default();
    if !report::inverted_cells(&mesh).is_empty() {
        held_back = hold_back(&mut mesh, &prepared_points, options, progress)?;
        quality = untangle::improve(&mut mesh, surface, query, options, progress)?;
    }
    let mut quality =
        flip::improve_with_flips(&mut mesh, surface, query, options, progress, quality)?;
    // Relocation and flips after a peel can make the next sliver peelable.
    for _ in 0..PEEL_ROUNDS {
        if quality.poor_after == 0 || !report::inverted_cells(&mesh).is_empty() {
            break;
        }
        let peeled = peel_slivers(&mut mesh, query, options);
        if peeled == 0 {
            break;
        }
        let again =
            untangle::improve_without_laplacian(&mut mesh, surface, query, options, progress)?;
        let mut again =
            flip::improve_with_flips(&mut mesh, surface, query, options, progress, again)?;
        again.flips.peeled += peeled;
        quality = merged(quality, again);
    }
    // The few cells still below the target: an edge split each, then
    // relocation and flips, for a few rounds on a copy; the best round is
    // kept if it raised the minimum (module [`steiner`]). Not for a mesh
    // with many (a part of Ω thinner than its cells, where every cell is
    // poor and splits would only feed the collapses that cut its rims).
    let few_poor = quality.poor_after <= MAX_POOR_TO_SPLIT.max(mesh.cells.len() / 1000);
    if quality.poor_after > 0 && few_poor && report::inverted_cells(&mesh).is_empty() {
        let mut trial = mesh.clone();
        let mut trial_quality = quality.clone();
        for _ in 0..SPLIT_ROUNDS {
            let poor: Vec<usize> = (0..trial.cells.len())
                .into_par_iter()
                .filter(|&c| {
                    let cell = &trial.cells[c];
                    untangle::cell_quality(cell.kind, trial.cell_points(cell).points(), options)
                        < options.min_scaled_jacobian
                })
                .collect();
            let Some((split, again)) = split_and_relocate(
                &mut trial, &poor, node_limit, surface, query, options, progress,
            )?
            else {
                break;
            };
            let mut again =
                flip::improve_with_flips(&mut trial, surface, query, options, progress, again)?;
            tracing::debug!(split, ?again, "fit: edges of poor cells split");
            again.flips.edge_splits += split;
            trial_quality = merged(trial_quality, again);
            if !report::inverted_cells(&trial).is_empty() {
                break;
            }
            if trial_quality.worst_after > quality.worst_after {
                mesh.clone_from(&trial);
                quality = trial_quality.clone();
            }
            if trial_quality.poor_after == 0 {
                break;
            }
        }
    }
    let inverted = report::inverted_cells(&mesh);
    if let Some(&first) = inverted.first() {
        return Err(PipelineError::Failed(format!(
            "surface fitting left {} inverted cell(s) (first: cell {first}, a {}) that node relocation could not untangle",
            inverted.len(),
            mesh.cells[first].kind.name()
        )));
    }
    progress.report("fit", 0.9)?;
    let timings = report::FitTimings {
        preparation,
        fitting,
        quality: quality_started.elapsed().as_secs_f64(),
    };
    let fit_report = report::build(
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
        },
    );
    progress.report("fit", 1.0)?;
    Ok((mesh, fit_report))
}

/// Flips and collapses on a copy of a tangled mesh, then edge splits
/// ([`steiner`], up to `node_limit` nodes) for the cells they leave inverted,
/// with the release of [`release_tangles`] after them when `release` says
/// so: the copy, its quality and what was released, if no cell of it is
/// left inverted.
#[allow(clippy::too_many_arguments)]
fn flip_trial(
    mesh: &VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    quality: &untangle::QualityOutcome,
    release: bool,
    node_limit: usize,
) -> Result<Option<(VolumeMesh, untangle::QualityOutcome, Released)>, PipelineError> {
    let mut trial = mesh.clone();
    let mut outcome = flip::flip_rounds(
        &mut trial,
        surface,
        query,
        options,
        progress,
        quality.clone(),
    )?;
    for _ in 0..SPLIT_ROUNDS {
        let inverted = report::inverted_cells(&trial);
        let Some((split, again)) = split_and_relocate(
            &mut trial, &inverted, node_limit, surface, query, options, progress,
        )?
        else {
            break;
        };
        let mut again = flip::flip_rounds(&mut trial, surface, query, options, progress, again)?;
        tracing::debug!(split, ?again, "fit: edges split");
        again.flips.edge_splits += split;
        outcome = merged(outcome, again);
    }
    let mut released = Released::default();
    if release && !report::inverted_cells(&trial).is_empty() {
        let (after, stats) = release_tangles(&mut trial, surface, query, options, progress)?;
        outcome.sweeps += after.sweeps;
        outcome.relocations += after.relocations;
        outcome.poor_after = after.poor_after;
        outcome.worst_after = after.worst_after;
        released = stats;
    }
    Ok(report::inverted_cells(&trial)
        .is_empty()
        .then_some((trial, outcome, released)))
}

/// Removes the boundary slivers ([`peel`]) among the nodes on Ω_s and the
/// nodes left in no cell; returns how many cells went.
fn peel_slivers(mesh: &mut VolumeMesh, query: &dyn SurfaceQuery, options: &FitOptions) -> usize {
    mesh.mark_boundary();
    let boundary = mesh.boundary_mask();
    let tolerance = ON_SURFACE_TOLERANCE * report::diagonal(&mesh.points);
    let mut on_surface: Vec<bool> = mesh
        .points
        .par_iter()
        .zip(boundary.par_iter())
        .map(|(p, &b)| {
            b && query
                .closest_point(p)
                .is_some_and(|c| c.distance <= tolerance)
        })
        .collect();
    let peeled = peel::peel_boundary_slivers(mesh, &mut on_surface, options, &|p| {
        query.closest_point(p).map(|c| c.point)
    });
    if peeled > 0 {
        mesh.remove_orphan_nodes();
        mesh.mark_boundary();
    }
    peeled
}

/// Splits an edge of each of `cells` ([`steiner`]) while `mesh` has fewer
/// than `node_limit` nodes, then relocates: how many were split and the
/// relocation's outcome, or `None` if none was.
#[allow(clippy::too_many_arguments)]
fn split_and_relocate(
    mesh: &mut VolumeMesh,
    cells: &[usize],
    node_limit: usize,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<Option<(usize, untangle::QualityOutcome)>, PipelineError> {
    let room = node_limit.saturating_sub(mesh.points.len());
    let split = steiner::split_edges(mesh, cells, room);
    if split == 0 {
        return Ok(None);
    }
    mesh.mark_boundary();
    let relocated = untangle::improve_without_laplacian(mesh, surface, query, options, progress)?;
    Ok(Some((split, relocated)))
}

/// The outcome of `first` followed by `then`: their work added, `first`'s
/// state before, `then`'s after.
fn merged(
    first: untangle::QualityOutcome,
    mut then: untangle::QualityOutcome,
) -> untangle::QualityOutcome {
    then.sweeps += first.sweeps;
    then.relocations += first.relocations;
    then.poor_before = first.poor_before;
    then.worst_before = first.worst_before;
    then.flips.add(first.flips);
    then
}

/// The quality stage splits edges of the cells below the target at its end
/// only when there are at most this many of them, or a thousandth of the
/// cells (the cortex ends with 5–40 at 8k–60k nodes; a plate thinner than
/// its cells with thousands).
const MAX_POOR_TO_SPLIT: usize = 64;

/// Rounds of edge splits, relocation and flips for the cells the flips
/// leave inverted (each round splits an edge of each cell left).
const SPLIT_ROUNDS: usize = 3;

/// The relocation sweeps of the quality stage before its first flips.
const SWEEPS_BEFORE_FLIPS: usize = 4;

/// The most rounds of peeling, relocation and flips at the end of the stage.
const PEEL_ROUNDS: usize = 3;

/// A boundary node this close to Ω_s (share of the mesh's diagonal) is on it.
const ON_SURFACE_TOLERANCE: f64 = 1e-4;

/// Refuses options out of range, naming the field.
pub fn check_options(options: &FitOptions) -> Result<(), PipelineError> {
    let bad = |field: &str, why: &str| {
        Err(PipelineError::Failed(format!(
            "invalid fitting option {field}: {why}"
        )))
    };
    if options.max_steps == 0 || options.max_steps > 1000 {
        return bad("max_steps", "must be in 1..=1000");
    }
    if !(options.damping >= 0.0 && options.damping <= 1.0) {
        return bad("damping", "must be in [0, 1]");
    }
    if !(options.max_stiffness_factor >= 1.0 && options.max_stiffness_factor.is_finite()) {
        return bad("max_stiffness_factor", "must be a finite number ≥ 1");
    }
    if !(options.min_scaled_jacobian > -1.0 && options.min_scaled_jacobian < 1.0) {
        return bad("min_scaled_jacobian", "must be in (-1, 1)");
    }
    if options.max_aspect_ratio.is_nan() || options.max_aspect_ratio < 1.0 {
        return bad("max_aspect_ratio", "must be ≥ 1");
    }
    if options.relaxation_rings > 1000 {
        return bad("relaxation_rings", "must be in 0..=1000");
    }
    if options.damping_rings > 64 || options.max_quality_sweeps > 10_000 {
        return bad("damping_rings / max_quality_sweeps", "too large");
    }
    Ok(())
}

/// Every boundary node with its closest point on Ω_s, in node order.
pub fn project_boundary(
    mesh: &VolumeMesh,
    query: &dyn SurfaceQuery,
) -> Result<Vec<(u32, crate::mesh::Point)>, PipelineError> {
    mesh.boundary_nodes
        .par_iter()
        .map(|&n| {
            query
                .closest_point(&mesh.points[n as usize])
                .map(|c| (n, c.point))
                .ok_or_else(|| PipelineError::InvalidSurface("the surface is empty".into()))
        })
        .collect()
}

/// Passes of [`spread_targets`].
const TARGET_SPREAD_PASSES: usize = 3;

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
                match query.closest_point(&halfway) {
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

/// What [`release_tangles`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Released {
    /// Rings of nodes around the tangles released in the last round (0: none was needed).
    pub rings: usize,
    /// How far from Ω_s they could go in it, as a share of their mean edge length.
    pub leash: f64,
    /// Boundary nodes allowed off Ω_s.
    pub boundary_nodes: usize,
    /// Of those, the ones that left it by more than [`RELEASED_TOLERANCE`] of the diagonal.
    pub off_surface: usize,
}

/// The rounds of [`release_tangles`]: how many rings of nodes around the
/// inverted cells are released, and how far from Ω_s (as a share of their
/// mean edge length) they may go. Short leashes first: a node off Ω_s costs
/// surface distance.
const RELEASE_ROUNDS: [(usize, f64); 3] = [(1, 0.3), (2, 0.3), (4, 0.3)];

/// A released boundary node farther than this share of Ω_s's diagonal from
/// Ω_s counts as having left it.
pub const RELEASED_TOLERANCE: f64 = 1e-4;

/// The second-to-last line of the stage, for tangles that sliding on Ω_s
/// could not undo: the boundary nodes of the inverted cells and of `k` rings
/// of nodes around them are released from Ω_s (on a leash) and the quality
/// stage runs again, with growing `k` and leash ([`RELEASE_ROUNDS`]). Where the surface folds
/// within a cell, a node held on Ω_s has nowhere to go; freed, it needs only
/// a small step off Ω_s, where [`hold_back`] would return a whole region
/// (on the 50k-node cortex: the whole mesh) part of the way to the octree's
/// staircase.
fn release_tangles(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<(untangle::QualityOutcome, Released), PipelineError> {
    let neighbours = node_neighbours(mesh);
    let boundary = mesh.boundary_mask();
    let mut out = Released::default();
    let mut outcome = untangle::QualityOutcome::default();
    for (rings, leash) in RELEASE_ROUNDS {
        let inverted = report::inverted_cells(mesh);
        if inverted.is_empty() {
            break;
        }
        let mut free = vec![false; mesh.points.len()];
        let mut front: Vec<u32> = inverted
            .iter()
            .flat_map(|&c| mesh.cells[c].nodes().iter().copied())
            .collect();
        for &v in &front {
            free[v as usize] = true;
        }
        for _ in 0..rings {
            let mut next = Vec::new();
            for &v in &front {
                for &w in &neighbours[v as usize] {
                    if !free[w as usize] {
                        free[w as usize] = true;
                        next.push(w);
                    }
                }
            }
            front = next;
        }
        let released_boundary = (0..free.len()).filter(|&v| free[v] && boundary[v]).count();
        outcome =
            untangle::improve_releasing(mesh, surface, query, options, progress, &free, leash)?;
        out.rings = rings;
        out.leash = leash;
        out.boundary_nodes = out.boundary_nodes.max(released_boundary);
    }
    let tolerance = RELEASED_TOLERANCE * report::diagonal(&surface.vertices);
    let off_surface = |mesh: &VolumeMesh| -> Vec<usize> {
        (0..mesh.points.len())
            .into_par_iter()
            .filter(|&v| boundary[v])
            .filter(|&v| {
                query
                    .closest_point(&mesh.points[v])
                    .is_some_and(|c| c.distance > tolerance)
            })
            .collect()
    };
    let mut away = off_surface(mesh);
    if !away.is_empty() {
        return_to_surface(mesh, query, &away, options);
        away = off_surface(mesh);
        let mut free = vec![false; mesh.points.len()];
        for &v in &away {
            free[v] = true;
        }
        outcome =
            untangle::improve_releasing(mesh, surface, query, options, progress, &free, out.leash)?;
        away = off_surface(mesh);
    }
    out.off_surface = away.len();
    Ok((outcome, out))
}

/// The fewest cell quality a node's return to Ω_s may leave around it.
const RETURN_FLOOR: f64 = 0.05;

/// Moves the released nodes back to Ω_s as far as their cells allow: each
/// node (in index order, one at a time, so the result does not depend on
/// the thread count) tries its closest point, then half and a quarter of
/// the way, and takes the first that keeps every cell around it above
/// [`RETURN_FLOOR`] or its present minimum, whichever is lower; repeated
/// while nodes move, a few rounds. Being on Ω_s is worth more than quality
/// above the floor, which the quality stage afterwards raises again.
fn return_to_surface(
    mesh: &mut VolumeMesh,
    query: &dyn SurfaceQuery,
    nodes: &[usize],
    options: &FitOptions,
) {
    let node_cells = mesh.node_cells();
    let local_min = |mesh: &VolumeMesh, v: usize| {
        node_cells
            .of(v as u32)
            .iter()
            .map(|&c| {
                let cell = &mesh.cells[c as usize];
                untangle::cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
            })
            .fold(f64::INFINITY, f64::min)
    };
    for _ in 0..4 {
        let mut moved = 0;
        for &v in nodes {
            let start = mesh.points[v];
            let Some(target) = query.closest_point(&start) else {
                continue;
            };
            if target.distance == 0.0 {
                continue;
            }
            let floor = local_min(mesh, v).min(RETURN_FLOOR);
            for t in [1.0, 0.5, 0.25] {
                mesh.points[v] = start + (target.point - start) * t;
                if local_min(mesh, v) > floor {
                    moved += 1;
                    break;
                }
                mesh.points[v] = start;
            }
        }
        if moved == 0 {
            break;
        }
    }
}

/// What [`hold_back`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeldBack {
    /// Nodes returned part of the way to where the octree put them.
    pub nodes: usize,
    /// Of those, nodes of the mesh boundary: no longer on Ω_s.
    pub boundary_nodes: usize,
    /// The share of its fitted displacement each of them kept (the smallest over the regions).
    pub min_fraction_kept: f64,
}

/// The steps of the walk from the prepared mesh to the fitted one in
/// [`hold_back`]: every node may stop at any k/HOLD_BACK_STEPS of its move.
const HOLD_BACK_STEPS: usize = 20;

/// The least quality (as a share of the target scaled Jacobian) a step of
/// [`hold_back`] may leave a cell with.
const HOLD_BACK_MIN_QUALITY: f64 = 0.6;

/// The last line of the stage, for cells the quality stage and the repair
/// engine could not untangle (typically a boundary coarse against the
/// surface's folds). The mesh walks from the prepared positions (valid by
/// construction) to the fitted ones in [`HOLD_BACK_STEPS`] steps, one node at
/// a time free to stop: at each step every node not yet arrived takes the
/// next step of its own straight path; the nodes of a cell that this made
/// inverted go back to where they were (repeated until no touched cell is
/// inverted, which ends, at worst with the step undone) and try again at the
/// next step, when their neighbours may have made room. The mesh stays valid
/// throughout, and only the nodes whose own cells cannot follow are held
/// back, each by as little as the steps allow: where a tangle is local the
/// rest of the fit is kept whole. (An earlier version returned whole
/// regions, graded by rings, to a common fraction: on the cortex it held
/// back tens of thousands of nodes for a few hundred inverted cells.)
///
/// The price is boundary nodes off Ω_s, which the report counts and the
/// distance figures show. Deterministic: the order of the reverts does not
/// depend on the thread count.
fn hold_back(
    mesh: &mut VolumeMesh,
    prepared: &[crate::mesh::Point],
    options: &FitOptions,
    progress: &Progress,
) -> Result<HeldBack, PipelineError> {
    let node_cells = mesh.node_cells();
    let n = mesh.points.len();
    let fitted = mesh.points.clone();
    // A non-finite fitted position (seen from the repair engine) has no
    // path to walk: such a node stays where the preparation put it.
    let finite: Vec<bool> = fitted
        .iter()
        .map(|p| p.coords.iter().all(|c| c.is_finite()))
        .collect();
    let mut steps_taken = vec![0usize; n];
    for v in 0..n {
        if fitted[v] == prepared[v] {
            steps_taken[v] = HOLD_BACK_STEPS;
        }
    }
    mesh.points.copy_from_slice(prepared);
    // A step may not take a cell below this quality (nor below the quality
    // it had in the prepared mesh, if that was lower): the quality stage
    // after the walk cannot lift a cell whose nodes the walk pinned flat.
    let floor: Vec<f64> = (0..mesh.cells.len())
        .into_par_iter()
        .map(|c| {
            let cell = &mesh.cells[c];
            let q = untangle::cell_quality(cell.kind, mesh.cell_points(cell).points(), options);
            q.min(HOLD_BACK_MIN_QUALITY * options.min_scaled_jacobian)
        })
        .collect();
    let below_floor = |mesh: &VolumeMesh, c: u32| {
        let cell = &mesh.cells[c as usize];
        untangle::cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
            < floor[c as usize]
            || crate::quality::jacobian::is_inverted(cell.kind, mesh.cell_points(cell).points())
    };
    let at_step = |v: usize, k: usize| {
        if k >= HOLD_BACK_STEPS {
            fitted[v]
        } else {
            prepared[v] + (fitted[v] - prepared[v]) * (k as f64 / HOLD_BACK_STEPS as f64)
        }
    };
    if !report::inverted_cells(mesh).is_empty() {
        return Err(PipelineError::Failed(
            "surface fitting: the prepared mesh has an inverted cell".into(),
        ));
    }
    // The walk needs as many rounds as steps, plus a few for nodes that
    // were held up and catch up once their neighbours have moved.
    for _round in 0..2 * HOLD_BACK_STEPS {
        progress.checkpoint()?;
        let movers: Vec<u32> = (0..n as u32)
            .filter(|&v| steps_taken[v as usize] < HOLD_BACK_STEPS && finite[v as usize])
            .collect();
        if movers.is_empty() {
            break;
        }
        let mut moved = vec![false; n];
        for &v in &movers {
            let v = v as usize;
            mesh.points[v] = at_step(v, steps_taken[v] + 1);
            moved[v] = true;
        }
        let mut cells: Vec<u32> = movers
            .iter()
            .flat_map(|&v| node_cells.of(v).iter().copied())
            .collect();
        cells.sort_unstable();
        cells.dedup();
        loop {
            let bad: Vec<u32> = cells
                .par_iter()
                .copied()
                .filter(|&c| below_floor(mesh, c))
                .collect();
            if bad.is_empty() {
                break;
            }
            // Undo this step at every moved node of the inverted cells; the
            // cells they share are the next ones to look at.
            let mut undone: Vec<u32> = bad
                .iter()
                .flat_map(|&c| mesh.cells[c as usize].nodes().iter().copied())
                .filter(|&v| moved[v as usize])
                .collect();
            undone.sort_unstable();
            undone.dedup();
            if undone.is_empty() {
                // Every node of an inverted cell is where the previous,
                // valid, step left it: cannot happen unless that step was not.
                return Err(PipelineError::Failed(
                    "surface fitting: holding back left a cell inverted".into(),
                ));
            }
            for &v in &undone {
                let v = v as usize;
                mesh.points[v] = at_step(v, steps_taken[v]);
                moved[v] = false;
            }
            cells = undone
                .iter()
                .flat_map(|&v| node_cells.of(v).iter().copied())
                .collect();
            cells.sort_unstable();
            cells.dedup();
        }
        let mut advanced = 0;
        for &v in &movers {
            if moved[v as usize] {
                steps_taken[v as usize] += 1;
                advanced += 1;
            }
        }
        if advanced == 0 {
            break;
        }
    }
    mesh.mark_boundary();
    let boundary = mesh.boundary_mask();
    let held: Vec<usize> = (0..n)
        .filter(|&v| steps_taken[v] < HOLD_BACK_STEPS || !finite[v])
        .collect();
    Ok(HeldBack {
        nodes: held.len(),
        boundary_nodes: held.iter().filter(|&&v| boundary[v]).count(),
        min_fraction_kept: held
            .iter()
            .map(|&v| steps_taken[v] as f64 / HOLD_BACK_STEPS as f64)
            .fold(1.0, f64::min),
    })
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

/// The nodes joined to each node by a cell edge, sorted.
pub(crate) fn node_neighbours(mesh: &VolumeMesh) -> Vec<Vec<u32>> {
    let mut out = vec![Vec::new(); mesh.points.len()];
    for cell in &mesh.cells {
        let nodes = cell.nodes();
        for &[a, b] in cell.kind.edges() {
            out[nodes[a] as usize].push(nodes[b]);
            out[nodes[b] as usize].push(nodes[a]);
        }
    }
    for list in &mut out {
        list.sort_unstable();
        list.dedup();
    }
    out
}

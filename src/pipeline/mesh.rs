//! The meshing run (thesis algorithm 4): surface → RoI → octree → balance →
//! transitions → fitting → quality.

use super::{MeshOptions, MeshRequest, Outcome, PipelineError, Progress};
use crate::mesh::{CellKind, Region};
use crate::octree::assemble::{assemble, uses_centre};
use crate::octree::refine::{refine, StageFigures};
use crate::octree::removal::{remove_outside_cells, RemovalRule};
use crate::octree::surface_refine::RefinePlan;
use crate::octree::{Class, Domain, Lattice, OctreeError};
use crate::quality::report::{QualityReport, TypeReport};
use crate::roi::{Roi, MAX_ROIS};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// One stage of the run, as the thesis' table 4.9: nodes, elements and time
/// after the stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    /// `surface`, `background`, `refinement` (RoI splits with 1-irregular
    /// balancing), `transitions`, `removal` (cells outside Ω), `fit`.
    pub name: String,
    pub nodes: usize,
    /// Octree leaves for the octree stages, cells after the transitions.
    pub elements: usize,
    pub seconds: f64,
}

/// What a meshing run reports (serialised as the job's JSON report).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshReport {
    /// Nodes of the final mesh (never above `node_budget`).
    pub nodes: usize,
    /// Cells of the final mesh.
    pub elements: usize,
    /// The hard maximum the request gave.
    pub node_budget: usize,
    /// `nodes / node_budget`.
    pub budget_used: f64,
    /// Share of the nodes inside or on a RoI: where the budget went.
    pub roi_node_share: f64,
    /// Share of the nodes used by a cell inside or meeting a RoI (the
    /// thesis' figure, 66.8% in 4.3.2; larger than `roi_node_share`, since
    /// the RoI's cells reach out of it).
    #[serde(default)]
    pub roi_cell_node_share: f64,
    /// Octree level of the cells outside the RoI (root = 0).
    pub background_level: u32,
    /// The finest octree level reached (in the RoI).
    pub finest_level: u32,
    /// Whether the finest level covers only part of the RoI (the budget ran out within it).
    pub partial_level: bool,
    /// The octree root's side over the enclosing cube's (or box's): 1, or
    /// more when the domain's thin parts needed more nodes than the budget
    /// on that root and fewer on a larger one (see
    /// [`crate::octree::lattice::Lattice::scaled`]).
    #[serde(default = "unscaled_root")]
    pub root_scale: f64,
    /// Balanced trees evaluated while fitting the budget (in the octree mesh kept).
    pub budget_trials: usize,
    /// Octree meshes built to keep the budget once fitting adds its nodes.
    pub octree_attempts: usize,
    /// Leaves put back outside Ω so that the boundary stays a closed 2-manifold.
    pub restored_leaves: usize,
    /// Template cells removed as entirely outside Ω (thesis 3.3.5).
    pub removed_cells: usize,
    /// Per stage, as table 4.9.
    pub stages: Vec<StageReport>,
    /// The surface-feature refinement (absent when its share was 0).
    #[serde(default)]
    pub surface_refinement: Option<SurfaceRefinementReport>,
    /// Per cell type, as table 4.8 (count, volume share, mean and worst aspect ratio).
    pub by_type: BTreeMap<CellKind, TypeReport>,
    /// Cells with det J ≤ 0 at a corner (0 for a mesh straight from the templates).
    pub invalid_elements: usize,
    /// The surface fitting (absent when the request skipped it).
    pub fit: Option<crate::fit::FitReport>,
    /// What validating the input surface found and did (merged vertices,
    /// flipped components, enclosed volume).
    #[serde(default)]
    pub surface: Option<crate::surface::SurfaceReport>,
    /// The label image the surface was made from (absent for a surface file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label_image: Option<crate::labels::LabelImageReport>,
    /// Problems that did not stop the run (a RoI that misses the domain, ...).
    pub warnings: Vec<String>,
}

/// What the surface-feature refinement ([`crate::octree::surface_refine`]) took and gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SurfaceRefinementReport {
    /// The share of the budget it could use.
    pub share: f64,
    /// Leaves it split (besides the splits balancing made).
    pub leaves_split: usize,
    /// Nodes of the balanced tree it added to the background mesh.
    pub nodes_added: usize,
    /// The surface error allowed far from the RoIs (model units), if the
    /// stage stopped at a tolerance rather than at its share.
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Leaves split because the domain behind them is thinner than three of them.
    #[serde(default)]
    pub thin_part_splits: usize,
    /// The largest distance of Ω_s from its least-squares plane within one
    /// surface leaf, before and after the stage (model units).
    pub max_leaf_error_before: f64,
    pub max_leaf_error_after: f64,
}

fn stage(s: &StageFigures) -> StageReport {
    StageReport {
        name: s.name.to_string(),
        nodes: s.nodes,
        elements: s.elements,
        seconds: s.seconds,
    }
}

/// The most octree meshes one run builds while fitting the node budget (the
/// fitting adds nodes, see [`run_mesh`]).
const MAX_FIT_BUDGET_TRIALS: usize = 8;

/// A fitted mesh may use this share of the budget and stop looking for a larger one.
const GOOD_BUDGET_USE: f64 = 0.95;

/// The octree part of a run (octree, balancing, transitions, removal) at one
/// node budget for the octree mesh.
struct OctreeMesh {
    /// Empty once handed to the fitting's preparation (see `fit_budget`).
    mesh: crate::mesh::VolumeMesh,
    /// What the buffer layer's preparation may take from the octree.
    hints: crate::fit::layer::Hints,
    stages: Vec<StageReport>,
    background_level: u8,
    finest_level: u8,
    partial_level: bool,
    trials: usize,
    restored_leaves: usize,
    removed_cells: usize,
    /// RoIs (by index) that meet the domain in no volume.
    rois_missing: Vec<usize>,
    surface_refinement: Option<SurfaceRefinementReport>,
    /// Its root over the one of the domain it was asked for (see
    /// [`thin_parts_root`], [`finer_root`]).
    root_scale: f64,
}

fn octree_mesh(
    domain: &Domain,
    budget: usize,
    background: Option<u8>,
    surface: &RefinePlan,
    removal: Option<RemovalRule>,
    progress: &Progress,
) -> Result<OctreeMesh, PipelineError> {
    let refined = refine(domain, budget, background, surface, &uses_centre, progress)?;
    octree_mesh_of(domain, refined, surface, removal, progress)
}

/// [`octree_mesh`] from a refined tree: transitions, the removal (if any), the figures.
fn octree_mesh_of(
    domain: &Domain,
    refined: crate::octree::Refined,
    surface: &RefinePlan,
    removal: Option<RemovalRule>,
    progress: &Progress,
) -> Result<OctreeMesh, PipelineError> {
    let budget = refined.node_count;
    let mut stages: Vec<StageReport> = refined.stages.iter().map(stage).collect();
    let crate::octree::Refined {
        tree,
        finalized,
        background_level,
        finest_level,
        partial_level,
        trials,
        surface: surface_figures,
        ..
    } = refined;
    let surface_refinement = surface_figures.map(|f| SurfaceRefinementReport {
        share: surface.share,
        tolerance: surface.tolerance,
        thin_part_splits: f.thin_splits,
        leaves_split: f.leaves_split,
        nodes_added: f.nodes_added,
        max_leaf_error_before: f.error_before,
        max_leaf_error_after: f.error_after,
    });
    // The octree is not needed past this point; free it before the mesh is built.
    drop(tree);

    let start = Instant::now();
    let mut assembled = assemble(&domain.lattice, &finalized, progress)?;
    stages.push(StageReport {
        name: "transitions".into(),
        nodes: assembled.mesh.points.len(),
        elements: assembled.mesh.cells.len(),
        seconds: start.elapsed().as_secs_f64(),
    });
    let mut removed_cells = 0;
    if let Some(removal) = removal {
        let start = Instant::now();
        removed_cells = remove_outside_cells(
            &mut assembled,
            &finalized,
            domain.surface,
            removal,
            progress,
        )?;
        stages.push(StageReport {
            name: "removal".into(),
            nodes: assembled.mesh.points.len(),
            elements: assembled.mesh.cells.len(),
            seconds: start.elapsed().as_secs_f64(),
        });
    }
    let cell_inside: Vec<bool> = assembled
        .cell_leaf
        .iter()
        .map(|&l| finalized.leaves[l as usize].1.class == Class::Inside)
        .collect();
    let mesh = assembled.mesh;
    if mesh.points.len() > budget {
        // The refinement counted exactly these nodes; this is a bug guard, not a fallback.
        return Err(PipelineError::OverBudget {
            mesh: "octree mesh",
            nodes: mesh.points.len(),
            budget,
        });
    }
    let rois_missing = (0..domain.rois.len())
        .filter(|&i| {
            let bit = 1u32 << i;
            !finalized
                .leaves
                .iter()
                .any(|(_, info)| info.meets_domain() && info.roi & bit != 0)
        })
        .collect();
    Ok(OctreeMesh {
        mesh,
        hints: crate::fit::layer::Hints { cell_inside },
        stages,
        background_level,
        finest_level,
        partial_level,
        trials,
        restored_leaves: finalized.restored.iter().filter(|&&r| r).count(),
        removed_cells,
        rois_missing,
        surface_refinement,
        root_scale: 1.0,
    })
}

/// Runs the mesher on a request: the octree stages, then the surface fitting.
///
/// The budget is a hard maximum on the nodes of the *fitted* mesh. Fitting
/// adds the centre nodes of the boundary cells it splits (a number known only
/// once the octree mesh exists), so the octree is built for a smaller budget:
/// first scaled by the ratio the last attempt overshot by, then bisected, until
/// the fitted count is within the budget and uses at least 95% of it (or the
/// attempts run out, keeping the largest mesh that fits).
pub fn run_mesh(
    request: &MeshRequest,
    progress: &Progress,
) -> Result<Outcome<MeshReport>, PipelineError> {
    let start = Instant::now();
    progress.report("surface", 0.0)?;
    if request.rois.len() > MAX_ROIS {
        return Err(PipelineError::InvalidRoi {
            index: MAX_ROIS,
            message: format!(
                "at most {MAX_ROIS} regions of interest per request, got {}",
                request.rois.len()
            ),
        });
    }
    request.options.check()?;
    let surface = request.surface.surface();
    let rois: Vec<Roi> = request
        .rois
        .iter()
        .enumerate()
        .map(|(i, spec)| Roi::from_spec(spec, i))
        .collect::<Result<_, _>>()?;
    // Validation built it over this very surface.
    let bvh = request.surface.index();
    let bounds = bvh.bounds();
    let domain = Domain {
        lattice: Lattice::new(bounds.min, bounds.max, request.options.uses_cube_root()),
        surface: bvh,
        rois: &rois,
    };
    let surface_stage = StageReport {
        name: "surface".into(),
        nodes: surface.vertices.len(),
        elements: surface.triangles.len(),
        seconds: start.elapsed().as_secs_f64(),
    };
    let budget = request.node_budget;
    let diagonal = surface_diagonal(&bounds);
    let in_roi = |p: &crate::mesh::Point| rois.iter().any(|r| r.contains(&p.coords));
    let focus: Option<&(dyn Fn(&crate::mesh::Point) -> bool + Sync)> =
        (!rois.is_empty()).then_some(&in_roi as _);
    // `rescale`: whether a mesh short of Ω's volume may be built again on
    // another root (once a root was chosen for the thin parts, not).
    let run = |domain: &Domain, options: &MeshOptions, rescale: bool, progress: &Progress| {
        let place = Place {
            domain,
            surface,
            budget,
            diagonal,
            focus,
            rescale,
        };
        octree_and_fit(&place, options, progress)
    };
    let attempt = |domain: &Domain, rescale: bool, progress: &Progress| {
        let mut fallback_warning = None;
        let built = match run(domain, &request.options, rescale, progress) {
            // A buffer layer that cannot be untangled is the rare case of a
            // shape the cells are too coarse for; the split-and-project fitting
            // always ends valid (its last line holds nodes back), so it takes over.
            Err(why)
                if why.is_meshing_failure()
                    && request
                        .options
                        .fit
                        .as_ref()
                        .is_some_and(|f| f.strategy == crate::fit::FitStrategy::Layer) =>
            {
                let mut options = request.options.clone();
                if let Some(fit) = options.fit.as_mut() {
                    fit.strategy = crate::fit::FitStrategy::Projection;
                }
                tracing::warn!(%why, "fit: the buffer layer failed, fitting by projection");
                fallback_warning = Some(format!(
                "the buffer layer could not be fitted ({why}); the mesh was fitted by projection instead"
            ));
                // Its stages were reported already: the second run reports as one.
                progress.report("fit by projection", 0.0)?;
                let again = run(domain, &options, rescale, &progress.unreported())?;
                progress.report("fit by projection", 1.0)?;
                again
            }
            other => other?,
        };
        Ok::<_, PipelineError>((built, fallback_warning))
    };
    let ((octree, fitted, attempts), fallback_warning, root_scale) =
        match attempt(&domain, true, progress) {
            // Thin parts whose leaves must be a power of two below the root's
            // side can need several times the nodes a root a little larger
            // would: the refused request is tried once more on that root.
            Err(PipelineError::BudgetTooSmall { minimum, .. }) => {
                let Some(scale) = thin_parts_root(&domain, &request.options, diagonal, progress)?
                else {
                    return Err(PipelineError::BudgetTooSmall { budget, minimum });
                };
                let scaled = Domain {
                    lattice: domain.lattice.scaled(scale),
                    ..domain
                };
                progress.report("root fitted to the thin parts", 0.0)?;
                match attempt(&scaled, false, &progress.unreported()) {
                    Ok((built, warning)) => {
                        progress.report("root fitted to the thin parts", 1.0)?;
                        (built, warning, scale)
                    }
                    Err(PipelineError::BudgetTooSmall { minimum: least, .. }) => {
                        return Err(PipelineError::BudgetTooSmall {
                            budget,
                            minimum: minimum.min(least),
                        })
                    }
                    Err(e) => return Err(e),
                }
            }
            other => {
                let (built, warning) = other?;
                (built, warning, 1.0)
            }
        };
    let OctreeMesh {
        mesh,
        hints: _,
        mut stages,
        background_level,
        finest_level,
        partial_level,
        trials,
        restored_leaves,
        removed_cells,
        rois_missing,
        surface_refinement,
        root_scale: octree_root_scale,
    } = octree;
    let root_scale = root_scale * octree_root_scale;
    stages.insert(0, surface_stage);
    let (mesh, fit_report) = match fitted {
        Some((mut fitted, report)) => {
            fitted.mark_boundary();
            stages.push(StageReport {
                name: "fit".into(),
                nodes: fitted.points.len(),
                elements: fitted.cells.len(),
                seconds: report.seconds,
            });
            (fitted, Some(report))
        }
        None => (mesh, None),
    };
    if mesh.points.len() > budget {
        return Err(PipelineError::OverBudget {
            mesh: "fitted mesh",
            nodes: mesh.points.len(),
            budget,
        });
    }

    let mut in_roi = vec![false; mesh.points.len()];
    for cell in mesh.cells.iter().filter(|c| c.tags.region == Region::Roi) {
        for &n in cell.nodes() {
            in_roi[n as usize] = true;
        }
    }
    let roi_nodes = in_roi.iter().filter(|&&b| b).count();
    let inside_roi = mesh
        .points
        .par_iter()
        .filter(|p| rois.iter().any(|r| r.contains(&p.coords)))
        .count();
    let mut warnings: Vec<String> = fallback_warning.into_iter().collect();
    let surface_report = request.surface.report().clone();
    warnings.extend(surface_warnings(&surface_report));
    for i in rois_missing {
        warnings.push(format!(
            "region of interest {i} ({}) meets the domain in no volume: nothing was refined for it",
            match &request.rois[i] {
                super::RoiSpec::Box { .. } => "box",
                super::RoiSpec::Sphere { .. } => "sphere",
                super::RoiSpec::Capsule { .. } => "capsule",
                super::RoiSpec::Surface(_) => "surface",
            }
        ));
    }
    if !rois.is_empty() && finest_level == background_level {
        warnings.push(format!(
            "the node budget of {} left no room to refine the regions of interest beyond the background level {}",
            request.node_budget, background_level
        ));
    }
    if let Some(report) = &fit_report {
        if report.released.off_surface > 0 {
            warnings.push(format!(
                "{} boundary node(s) were released from the surface to untangle their cells and stay off it, by up to {:.2}% of its diagonal; a finer background level (options.background_level) avoids this",
                report.released.off_surface,
                100.0 * report.boundary_to_surface.max_relative
            ));
        }
        if report.held_back.boundary_nodes > 0 {
            warnings.push(format!(
                "{} boundary node(s) were held back from the surface (keeping {:.0}% or more of their move) because no cell around them could be untangled on it: the boundary misses the surface by up to {:.2}% of its diagonal; a finer background level (options.background_level) avoids this",
                report.held_back.boundary_nodes,
                100.0 * report.held_back.min_fraction_kept,
                100.0 * report.boundary_to_surface.max_relative
            ));
        }
        if !report.targets_met {
            warnings.push(format!(
                "after fitting, some cells stay below the quality targets (scaled Jacobian {}, tetrahedron aspect ratio {}); none is inverted",
                report.target_min_scaled_jacobian, report.target_max_aspect_ratio
            ));
        }
    }
    progress.report("quality", 0.0)?;
    let quality = QualityReport::evaluate(&mesh, 30.0);
    let report = MeshReport {
        nodes: mesh.points.len(),
        elements: mesh.cells.len(),
        node_budget: request.node_budget,
        budget_used: mesh.points.len() as f64 / request.node_budget.max(1) as f64,
        roi_node_share: inside_roi as f64 / mesh.points.len().max(1) as f64,
        roi_cell_node_share: roi_nodes as f64 / mesh.points.len().max(1) as f64,
        background_level: u32::from(background_level),
        finest_level: u32::from(finest_level),
        partial_level,
        root_scale,
        budget_trials: trials,
        octree_attempts: attempts,
        restored_leaves,
        removed_cells,
        stages,
        surface_refinement,
        by_type: quality.by_type,
        invalid_elements: quality.invalid_elements,
        fit: fit_report,
        surface: Some(surface_report),
        label_image: None,
        warnings,
    };
    progress.report("quality", 1.0)?;
    Ok(Outcome {
        mesh,
        report,
        annotations: crate::io::Annotations {
            units: request.options.units.clone(),
            ..Default::default()
        },
    })
}

/// What validation changed in the input, said where a client reads first:
/// an inward-facing component meshed as it was would have been a cavity.
/// (Merged duplicate vertices are in the report's `surface` only: every STL
/// file has them, one copy per triangle corner.)
fn surface_warnings(report: &crate::surface::SurfaceReport) -> Vec<String> {
    let mut warnings = Vec::new();
    if report.flipped {
        warnings.push(format!(
            "the surface faced inwards: {} of its {} component(s) were flipped to face outwards before meshing",
            report.flipped_components, report.components
        ));
    }
    warnings
}

/// What [`octree_and_fit`] gives: the octree mesh (empty once fitted) with
/// its figures, the fitted mesh and its report, and how many octree meshes
/// the budget search built.
type Built = (
    OctreeMesh,
    Option<(crate::mesh::VolumeMesh, crate::fit::FitReport)>,
    usize,
);

/// What [`octree_and_fit`] meshes: the domain, the surface, the budget,
/// the unit of relative tolerances, the RoIs' test, and whether a mesh
/// short of Ω's volume may be built again on another root.
struct Place<'p, 'd> {
    domain: &'p Domain<'d>,
    surface: &'p crate::surface::TriangleSurface,
    budget: usize,
    diagonal: f64,
    focus: Option<&'p (dyn Fn(&crate::mesh::Point) -> bool + Sync)>,
    rescale: bool,
}

/// The octree stages under the budget and, when `options` ask for it, the
/// fitting: the budget search of the fitting's strategy, then the fit.
fn octree_and_fit(
    place: &Place,
    options: &MeshOptions,
    progress: &Progress,
) -> Result<Built, PipelineError> {
    let Place {
        domain,
        surface,
        budget,
        diagonal,
        focus,
        ..
    } = *place;
    let layered = options
        .fit
        .as_ref()
        .is_some_and(|f| f.strategy == crate::fit::FitStrategy::Layer);
    let background = octree_background(options);
    let plan = options.surface_plan(diagonal);
    let Some(fit_options) = &options.fit else {
        let octree = octree_mesh(
            domain,
            budget,
            background,
            &plan,
            Some(RemovalRule::Untouched),
            progress,
        )?;
        return Ok((octree, None, 1));
    };
    // The layered search leaves in `plan` the parts it refined because a
    // first mesh missed them.
    let mut plan = plan;
    let (octree, prepared, attempts) = if layered {
        layer_budget(
            domain, surface, budget, background, &mut plan, None, progress,
        )?
    } else {
        fit_budget(domain, budget, background, plan.clone(), progress)?
    };
    let Some((prepared, prepared_at)) = prepared else {
        return Ok((octree, None, attempts));
    };
    let fit = |prepared: crate::fit::Prepared, prepared_at, progress: &Progress| {
        crate::fit::fit_prepared(
            prepared.with_node_limit(budget),
            surface,
            domain.surface,
            fit_options,
            focus,
            progress,
            Instant::now() - prepared_at,
        )
    };
    let fitted = fit(prepared, prepared_at, progress)?;
    if !layered {
        return Ok((octree, Some(fitted), attempts));
    }
    // A layered mesh short of Ω's volume (a tube a few cells thick: its
    // cross-sections are polygons of few sides) is built again with finer
    // leaves where its boundary falls inside Ω_s the most, if the budget
    // allows, and kept if it is less short.
    let short = crate::fit::layer::volume_shortfall(&fitted.0, surface, fitted.1.volume_error);
    if short.is_empty() {
        return Ok((octree, Some(fitted), attempts));
    }
    let first = fitted.1.volume_error;
    progress.report("volume rebuild", 0.0)?;
    let mut fitted = fitted;
    fitted.1.volume_rebuild = Some(crate::fit::report::VolumeRebuild {
        first_volume_error: first,
        second_volume_error: None,
        points: 0,
        kept: false,
        root_scale: 1.0,
    });
    // The mesh returned so far; the first stands whatever befalls a
    // second, but a cancel.
    let (mut best_octree, mut best, mut attempts) = (octree, fitted, attempts);
    let shortfall = Shortfall {
        domain,
        budget,
        background,
        plan: &plan,
        short: &short,
    };
    let quiet = progress.unreported();
    // Finer leaves where it falls short, on this root.
    if let Some((mut resolved_plan, staged)) = resolve_shortfall(&shortfall, progress)? {
        let resolved_points = resolved_plan.resolve.as_ref().map_or(0, |r| r.len());
        let second = layer_budget(
            domain,
            surface,
            budget,
            background,
            &mut resolved_plan,
            Some(staged),
            &quiet,
        )
        .and_then(|(again, prepared, more)| match prepared {
            Some((prepared, prepared_at)) => fit(prepared, prepared_at, &quiet)
                .map(|refitted| Some((again, refitted, more)))
                .map_err(PipelineError::from),
            None => Ok(None),
        });
        match second {
            Err(PipelineError::Cancelled) => return Err(PipelineError::Cancelled),
            Ok(Some((again, mut refitted, more))) => {
                let second = refitted.1.volume_error;
                tracing::debug!(
                    points = short.len(),
                    first,
                    second,
                    "fit: layered mesh short of the volume; built again finer there"
                );
                let kept = better_for_volume(&best.1, &refitted.1);
                let rebuild = Some(crate::fit::report::VolumeRebuild {
                    first_volume_error: first,
                    second_volume_error: Some(second),
                    points: resolved_points,
                    kept,
                    root_scale: 1.0,
                });
                attempts += more;
                if kept {
                    refitted.1.volume_rebuild = rebuild;
                    (best_octree, best) = (again, refitted);
                } else {
                    best.1.volume_rebuild = rebuild;
                }
            }
            Ok(None) | Err(_) => {}
        }
    }
    // Still short: a root on which the thin parts' own leaves are finer
    // where the first mesh fell short costs less than finer leaves on this
    // one (a level finer is 8 times the leaves; a root half an octave
    // larger, about 2.8 times fewer than that).
    let still_short = -best.1.volume_error > crate::fit::layer::SHORTFALL_TRIGGER;
    let scale = if still_short && place.rescale {
        finer_root(&shortfall, progress)?
    } else {
        None
    };
    if let Some(scale) = scale {
        let scaled = Domain {
            lattice: domain.lattice.scaled(scale),
            ..*domain
        };
        let again = Place {
            domain: &scaled,
            rescale: false,
            ..*place
        };
        match octree_and_fit(&again, options, &quiet) {
            Err(PipelineError::Cancelled) => return Err(PipelineError::Cancelled),
            Ok((mut rebuilt, Some(mut refitted), more)) => {
                let kept = better_for_volume(&best.1, &refitted.1);
                tracing::debug!(
                    scale,
                    first,
                    second = refitted.1.volume_error,
                    kept,
                    "fit: layered mesh short of the volume; built again on a larger root"
                );
                // Its own rebuild's points, if it kept one.
                let inner = refitted.1.volume_rebuild.filter(|r| r.kept);
                let rebuild = Some(crate::fit::report::VolumeRebuild {
                    first_volume_error: first,
                    second_volume_error: Some(refitted.1.volume_error),
                    points: inner.map_or(0, |r| r.points),
                    kept,
                    root_scale: scale,
                });
                attempts += more;
                if kept {
                    rebuilt.root_scale = scale;
                    refitted.1.volume_rebuild = rebuild;
                    (best_octree, best) = (rebuilt, refitted);
                } else if best.1.volume_rebuild.is_some_and(|r| !r.kept) {
                    best.1.volume_rebuild = rebuild;
                }
            }
            // That root could not be meshed within the budget.
            Ok((_, None, _)) | Err(_) => {}
        }
    }
    progress.report("volume rebuild", 1.0)?;
    Ok((best_octree, Some(best), attempts))
}

/// The octree's background level for `options`: the user's, else for the
/// buffer layer the domain's shape (the coarsest level, refined wherever Ω
/// is thinner than three cells; the surface is then refined to a tolerance
/// and the rest of the budget goes to the RoI), else chosen from the budget
/// (`None`).
fn octree_background(options: &MeshOptions) -> Option<u8> {
    let user = options
        .background_level
        .map(|l| l.min(u32::from(crate::octree::refine::FINEST_LEAF_LEVEL)) as u8);
    let layered = options
        .fit
        .as_ref()
        .is_some_and(|f| f.strategy == crate::fit::FitStrategy::Layer);
    if layered {
        user.or(Some(crate::octree::refine::DEFAULT_MIN_BACKGROUND_LEVEL))
    } else {
        user
    }
}

fn unscaled_root() -> f64 {
    1.0
}

/// The roots [`thin_parts_root`] tries, as multiples of the enclosing
/// cube's side: a quarter of an octave apart, so that a wall gets leaves
/// within a fifth of the largest side it allows (the side at a level
/// jumps by 2 from one level to the next).
const THIN_ROOT_SCALES: [f64; 3] = [1.189_207_115, std::f64::consts::SQRT_2, 1.681_792_831];

/// The root, as a multiple of `domain`'s, on which the stages before the
/// RoIs (the background and the thin parts, the flatness stage left out)
/// give the fewest nodes, if that is not `domain`'s own; `None` when the
/// run has no thin-part stage or a background chosen from the budget.
///
/// A plate 0.16 thick on a root of side 1 (the plate of
/// `tests/fitted_shapes.rs`) needs leaves of at most 0.053, so of 1/32:
/// 17,156 octree nodes; on a root 1.68 times as large, leaves of 0.053
/// themselves.
fn thin_parts_root(
    domain: &Domain,
    options: &MeshOptions,
    diagonal: f64,
    progress: &Progress,
) -> Result<Option<f64>, PipelineError> {
    let plan = options.surface_plan(diagonal);
    let Some(background) = octree_background(options) else {
        return Ok(None);
    };
    if !plan.thin_parts {
        return Ok(None);
    }
    let nodes = |scale: f64| -> Result<Option<usize>, PipelineError> {
        Ok(thin_stages(domain, scale, background, &plan, progress)?.map(|(_, s)| s.nodes()))
    };
    let Some(own) = nodes(1.0)? else {
        return Ok(None);
    };
    let mut best = (1.0, own);
    for scale in THIN_ROOT_SCALES {
        if let Some(n) = nodes(scale)? {
            if n < best.1 {
                best = (scale, n);
            }
        }
    }
    tracing::debug!(
        scale = best.0,
        nodes = best.1,
        "octree: the root that gives the thin parts the fewest nodes"
    );
    Ok((best.0 > 1.0).then_some(best.0))
}

/// The stages before the RoIs without the flatness stage (the background
/// and the thin parts, with the parts `plan` resolves) on `domain`'s root
/// grown `scale` times, and that root; `None` if they could not be built.
fn thin_stages(
    domain: &Domain,
    scale: f64,
    background: u8,
    plan: &RefinePlan,
    progress: &Progress,
) -> Result<Option<(Lattice, crate::octree::refine::Staged)>, PipelineError> {
    let scaled = Domain {
        lattice: domain.lattice.scaled(scale),
        ..*domain
    };
    let mut plan = plan.clone();
    plan.share = 0.0;
    // The budget is what the caller compares the count with.
    match crate::octree::refine::refine_before_rois(
        &scaled,
        usize::MAX,
        Some(background),
        &plan,
        &uses_centre,
        &progress.unreported(),
    ) {
        Ok(staged) => Ok(Some((scaled.lattice, staged))),
        Err(OctreeError::Cancelled) => Err(PipelineError::Cancelled),
        Err(_) => Ok(None),
    }
}

/// The bounding-box diagonal of the surface, the unit of relative tolerances.
fn surface_diagonal(bounds: &crate::surface::bvh::Aabb) -> f64 {
    (bounds.max - bounds.min).norm()
}

/// Octree meshes built by [`layer_budget`] at most.
const MAX_LAYER_BUDGET_TRIALS: usize = 4;

/// A layered mesh may use this share of the budget and stop looking for a larger one.
const GOOD_LAYER_BUDGET_USE: f64 = 0.9;

/// The budget search of a run fitted by a buffer layer: the octree is built
/// for a node budget, cut to its core and layered; the layer drops the
/// nodes of the cells near Ω_s and adds one per boundary node of the core,
/// usually fewer, so the first octree is built at the budget itself and
/// rebuilt (aiming by the ratio the last one missed by) only when the
/// layered mesh overshoots or uses less than [`GOOD_LAYER_BUDGET_USE`] of it.
#[allow(clippy::type_complexity)]
fn layer_budget(
    domain: &Domain,
    surface: &crate::surface::TriangleSurface,
    budget: usize,
    background: Option<u8>,
    plan: &mut RefinePlan,
    staged: Option<crate::octree::refine::Staged>,
    progress: &Progress,
) -> Result<
    (
        OctreeMesh,
        Option<(crate::fit::Prepared, std::time::Duration)>,
        usize,
    ),
    PipelineError,
> {
    use crate::octree::refine::{refine_before_rois, refine_rois};
    // The stages before the RoIs are built once, their share taken of the
    // user's budget; only the RoI stage runs again at each octree budget.
    let mut staged = match staged {
        Some(staged) => staged,
        None => refine_before_rois(domain, budget, background, plan, &uses_centre, progress)?,
    };
    let mut best: Option<(OctreeMesh, crate::fit::Prepared, std::time::Duration)> = None;
    let mut octree_budget = first_layer_budget(domain, &staged, budget);
    // Octree budgets known to give a layered mesh within / above the budget.
    let mut fits: Option<usize> = None;
    let mut overshoots: Option<usize> = None;
    let mut attempts = 0;
    while attempts < MAX_LAYER_BUDGET_TRIALS {
        attempts += 1;
        let stages = attempt_progress(progress, attempts, MAX_LAYER_BUDGET_TRIALS)?;
        let refined = refine_rois(
            domain,
            staged.clone(),
            octree_budget.max(staged.nodes()),
            plan.roi_order,
            &uses_centre,
            &stages,
        )?;
        let octree_nodes = refined.node_count;
        let mut octree = octree_mesh_of(domain, refined, plan, None, &stages)?;
        let prepare_start = Instant::now();
        let hints = std::mem::take(&mut octree.hints);
        let prepared =
            crate::fit::prepare_layer(std::mem::take(&mut octree.mesh), domain.surface, &hints)?;
        let prepare_time = prepare_start.elapsed();
        let total = prepared.nodes();
        // A part of Ω the core did not reach (thinner than the thin-part
        // stage could tell, or lost to the clearance) is refined where the
        // boundary missed it, once, and the octree built again at the same
        // budget: a mesh without a part of the organ is no mesh of it.
        if plan.resolve.is_none() && attempts < MAX_LAYER_BUDGET_TRIALS {
            let missed = crate::fit::layer::missed_vertices(prepared.mesh(), surface);
            if !missed.is_empty() {
                tracing::debug!(
                    missed = missed.len(),
                    "fit: layered mesh missed part of the surface; refining there"
                );
                plan.resolve = Some(std::sync::Arc::new(missed));
                staged = refine_before_rois(
                    domain,
                    budget,
                    background,
                    plan,
                    &uses_centre,
                    &progress.unreported(),
                )?;
                continue;
            }
        }
        tracing::debug!(
            attempt = attempts,
            octree_budget,
            octree_nodes,
            layered = total,
            budget,
            octree_seconds = octree.stages.iter().map(|s| s.seconds).sum::<f64>(),
            layer_seconds = prepare_time.as_secs_f64(),
            "fit: layered octree attempt"
        );
        if total <= budget {
            fits = Some(fits.map_or(octree_budget, |f| f.max(octree_budget)));
            if best.as_ref().is_none_or(|(_, p, _)| total > p.nodes()) {
                best = Some((octree, prepared, prepare_time));
            }
            if total as f64 >= GOOD_LAYER_BUDGET_USE * budget as f64 {
                break;
            }
        } else {
            overshoots = Some(overshoots.map_or(octree_budget, |o| o.min(octree_budget)));
            if octree_budget <= staged.nodes() {
                // Even the octree without any RoI refinement layers above the budget.
                return Err(PipelineError::BudgetTooSmall {
                    budget,
                    minimum: total,
                });
            }
        }
        // The layer changes the count by about as much at the next budget
        // (it works near Ω_s, which the RoI stage changes little): aim by
        // the difference, a little short of the budget.
        // Past the budget, step back by more than the excess: the RoI stage
        // counts to within a hundredth of its budget, so a step of a few
        // nodes may not change its tree at all.
        let shift = budget as f64 - total as f64;
        let step = if shift >= 0.0 {
            shift * LAYER_AIM
        } else {
            1.5 * shift - budget as f64 / 100.0
        };
        let aim = (octree_budget as f64 + step).max(1.0) as usize;
        let next = match (fits, overshoots) {
            (Some(lo), Some(hi)) => aim.clamp(lo + 1, hi.max(lo + 2) - 1),
            _ => aim,
        };
        let settled = match (fits, overshoots) {
            (Some(lo), Some(hi)) => hi <= lo + (budget / 200).max(1),
            _ => false,
        };
        if settled || next == octree_budget {
            break;
        }
        octree_budget = next;
    }
    match best {
        Some((octree, prepared, at)) => Ok((octree, Some((prepared, at)), attempts)),
        None => Err(PipelineError::NoMeshWithinBudget {
            attempts,
            budget,
            after: "layered for fitting",
        }),
    }
}

/// A layered mesh short of Ω's volume, for a second build: where it was
/// meshed (the domain, the budget, the background level and the plan of
/// the stages before the RoIs) and the points where it falls short, first
/// things first (see [`crate::fit::layer::volume_shortfall`]).
#[derive(Clone, Copy)]
struct Shortfall<'s, 'd> {
    domain: &'s Domain<'d>,
    budget: usize,
    background: Option<u8>,
    plan: &'s RefinePlan,
    short: &'s [(crate::mesh::Point, f64)],
}

/// Whether a mesh built again for its volume is kept: less short, no
/// worse in quality, and no farther from Ω_s than a tenth more (the
/// flatness stage may have had less of the budget).
fn better_for_volume(first: &crate::fit::FitReport, second: &crate::fit::FitReport) -> bool {
    second.volume_error.abs() < first.volume_error.abs()
        && (second.targets_met || !first.targets_met)
        && second.hausdorff_relative <= SHORTFALL_HAUSDORFF_SLACK * first.hausdorff_relative
}

/// The root, as a multiple of `domain`'s among [`THIN_ROOT_SCALES`], on
/// which the stages before the RoIs without the flatness stage (the
/// background and the thin parts, with the parts `plan` resolves) give
/// the finest leaves where a layered mesh fell short (`short`, the mean
/// side over its points), finer than on `domain`'s root by a tenth at
/// least, within [`SHORTFALL_MAX_SHARE`] of the budget; `None` if none does.
///
/// The thin-part stage gives a tube leaves a power of two below the root's
/// side: the torus of `tests/fitted_shapes.rs` (tube 0.3 across, root
/// side 2.3) gets 0.072 on its root and 0.051 on one 1.41 times as large.
/// At 10k nodes the second was 3.4% short, Hausdorff 0.50%, RoI share
/// 0.45; the first 12.3% short after finer leaves where it fell short,
/// 1.50%, 0.73 (2026-12-18).
fn finer_root(shortfall: &Shortfall, progress: &Progress) -> Result<Option<f64>, PipelineError> {
    let Some(background) = shortfall.background else {
        return Ok(None);
    };
    let most = SHORTFALL_MAX_SHARE * shortfall.budget as f64;
    // The stages' nodes and the mean leaf side at the points.
    let side = |scale: f64| -> Result<Option<(usize, f64)>, PipelineError> {
        let built = thin_stages(
            shortfall.domain,
            scale,
            background,
            shortfall.plan,
            progress,
        )?;
        let Some((lattice, staged)) = built else {
            return Ok(None);
        };
        let sides: Vec<f64> = shortfall
            .short
            .iter()
            .filter_map(|(p, _)| staged.leaf_side_at(&lattice, p))
            .collect();
        Ok((!sides.is_empty()).then(|| {
            (
                staged.nodes(),
                sides.iter().sum::<f64>() / sides.len() as f64,
            )
        }))
    };
    let Some((_, own)) = side(1.0)? else {
        return Ok(None);
    };
    let mut best: Option<(f64, f64)> = None;
    for scale in THIN_ROOT_SCALES {
        if let Some((nodes, s)) = side(scale)? {
            let fits = nodes as f64 <= most;
            if fits && s < FINER_ROOT_GAIN * own && best.is_none_or(|(_, b)| s < b) {
                best = Some((scale, s));
            }
        }
    }
    Ok(best.map(|(scale, _)| scale))
}

/// [`finer_root`] takes a root whose leaves are at most this share of the
/// side they have on the domain's root.
const FINER_ROOT_GAIN: f64 = 0.9;

/// A mesh built again for its volume is kept only if its Hausdorff
/// distance is at most this multiple of the first one's.
const SHORTFALL_HAUSDORFF_SLACK: f64 = 1.1;

/// The stages before the RoIs may take at most this share of the budget
/// with a volume shortfall resolved (see [`resolve_shortfall`]): the rest
/// is the RoI's.
const SHORTFALL_MAX_SHARE: f64 = 0.7;

/// The stages before the RoIs built again with the points of a layered
/// mesh's volume shortfall resolved (`short`, first things first): all of
/// them, or the longest prefix a bisection of [`SHORTFALL_TRIALS`] builds
/// finds that keeps those stages within [`SHORTFALL_MAX_SHARE`] of the
/// budget; `None` when not even the first eighth of them fits, and the
/// mesh stays as it was.
fn resolve_shortfall(
    shortfall: &Shortfall,
    progress: &Progress,
) -> Result<Option<(RefinePlan, crate::octree::refine::Staged)>, PipelineError> {
    let Shortfall {
        domain,
        budget,
        background,
        plan,
        short,
    } = *shortfall;
    let most = SHORTFALL_MAX_SHARE * budget as f64;
    // Without the flatness stage, to see what a prefix of the points costs;
    // the flatness stage then gets what is left of its share.
    // The parts the first search refined because it missed them stay in.
    let earlier: &[(crate::mesh::Point, f64)] = plan.resolve.as_deref().map_or(&[], |r| r);
    let thin_plan = |points: &[(crate::mesh::Point, f64)]| {
        let mut p = plan.clone();
        p.resolve = Some(std::sync::Arc::new([earlier, points].concat()));
        p.share = 0.0;
        p
    };
    let build = |plan: &RefinePlan| match crate::octree::refine::refine_before_rois(
        domain,
        budget,
        background,
        plan,
        &uses_centre,
        &progress.unreported(),
    ) {
        Ok(staged) => Ok(Some(staged)),
        // A second build is an improvement, never a reason to fail.
        Err(OctreeError::Cancelled) => Err(PipelineError::Cancelled),
        Err(_) => Ok(None),
    };
    // The longest prefix within `most`: all of them, else a bisection.
    let (mut fits, mut too_many) = (0, short.len() + 1);
    let mut best: Option<(RefinePlan, crate::octree::refine::Staged)> = None;
    let mut take = short.len();
    for _ in 0..SHORTFALL_TRIALS {
        if take == 0 {
            break;
        }
        let candidate = thin_plan(&short[..take]);
        match build(&candidate)? {
            Some(staged) if staged.nodes() as f64 <= most => {
                fits = take;
                best = Some((candidate, staged));
            }
            _ => too_many = take,
        }
        take = (fits + too_many) / 2;
        if take <= fits {
            break;
        }
    }
    let Some((mut resolved_plan, thin)) = best else {
        return Ok(None);
    };
    resolved_plan.share = plan.share.min((most - thin.nodes() as f64) / budget as f64);
    if resolved_plan.share <= 0.0 {
        return Ok(Some((resolved_plan, thin)));
    }
    Ok(build(&resolved_plan)?.map(|staged| (resolved_plan, staged)))
}

/// Stage builds [`resolve_shortfall`] makes at most to find how many points fit.
const SHORTFALL_TRIALS: usize = 4;

/// The progress an attempt of a budget search hands its octree stages: they
/// report once, the first time; a rebuild reports the search's own.
fn attempt_progress(
    progress: &Progress,
    attempt: usize,
    most: usize,
) -> Result<Progress, PipelineError> {
    if attempt == 1 {
        return Ok(progress.clone());
    }
    progress.report("budget search", attempt as f64 / most as f64)?;
    Ok(progress.unreported())
}

/// [`layer_budget`]'s first octree is built for the budget over this when
/// the layer's loss cannot be estimated ([`first_layer_budget`]): the
/// layer drops the nodes near Ω_s and adds fewer, so a layered mesh has
/// fewer nodes than its octree, and an octree at the budget itself was
/// built again whenever the layered count fell below 90% of it.
const FIRST_LAYER_RATIO: f64 = 0.95;

/// [`layer_budget`]'s first octree budget: the layer's net loss of nodes,
/// estimated on the staged tree ([`crate::octree::refine::Staged::core_estimate`]:
/// its nodes less the core's and the core boundary's, which the layer
/// keeps), added to [`FIRST_LAYER_AIM`] of the budget. The loss depends on
/// the band along Ω_s, which the RoI stage changes little, so it is about
/// the same at the octree's budget. Where the estimate says the layer
/// would take more than [`MOST_TRUSTED_LOSS`] of the budget (thin parts
/// whose leaves are nearly all cut by Ω_s: on the plate of
/// `tests/fitted_shapes.rs` it gave 13,362 nodes, 5x the 2,636 lost) the
/// first octree is built at the budget over [`FIRST_LAYER_RATIO`] instead.
///
/// Measured (2026-12-18, 12th session, the estimated loss / the loss at
/// the first octree): cortex 987 / 967 at 3.6k nodes, 2,066 / 2,119 at
/// 17k, 7,785 / 7,495 at 103k; sphere 498 / 276 at 5k, 1,344 / 978 at
/// 20k; cube 242 / 330 at 5k, 615 / 942 at 20k; folded sphere 1,917 /
/// 1,549 at 10k; torus 2,772 / 3,479 at 10k. The fixed ratio assumed a loss
/// of 5% of the budget: the cortex at 3.6k loses 27% of it, so its first
/// layered mesh used 78% of the budget and the octree was built twice;
/// the sphere and the cube at 20k lose less than 5% and overshot it.
fn first_layer_budget(
    domain: &Domain,
    staged: &crate::octree::refine::Staged,
    budget: usize,
) -> usize {
    let estimate = staged.core_estimate(domain, crate::fit::layer::DEFAULT_CLEARANCE);
    let kept = estimate.core_nodes + estimate.boundary_nodes;
    let loss = staged.nodes().saturating_sub(kept) as f64;
    if loss > MOST_TRUSTED_LOSS * budget as f64 {
        return (budget as f64 / FIRST_LAYER_RATIO).round() as usize;
    }
    (FIRST_LAYER_AIM * budget as f64 + loss).round() as usize
}

/// [`first_layer_budget`] aims the first layered mesh at this share of the
/// budget, so that the estimate's errors (the cortex's within 4%, the
/// shapes' from −35% to +80%: within 5% of the budget but on the torus,
/// 6–7%, which is then built again) mostly land between
/// [`GOOD_LAYER_BUDGET_USE`] and the budget: at 0.96 the sphere at 5k,
/// whose loss is overestimated most, would be about 22 nodes over it
/// (an octree of 5,298 nodes less the 276 its layer loses).
const FIRST_LAYER_AIM: f64 = 0.95;

/// [`first_layer_budget`] trusts an estimated loss of at most this share of
/// the budget.
const MOST_TRUSTED_LOSS: f64 = 0.3;

/// [`layer_budget`] aims the next octree this share of the way to the
/// layered count's shortfall or excess.
const LAYER_AIM: f64 = 0.9;

/// The octree meshes of [`run_mesh`]'s budget search for a fitted run: the
/// largest one whose prepared (split) mesh keeps `budget`, its preparation and
/// when that began, and how many octree meshes were built.
#[allow(clippy::type_complexity)]
fn fit_budget(
    domain: &Domain,
    budget: usize,
    background: Option<u8>,
    plan: RefinePlan,
    progress: &Progress,
) -> Result<
    (
        OctreeMesh,
        Option<(crate::fit::Prepared, std::time::Duration)>,
        usize,
    ),
    PipelineError,
> {
    let mut best: Option<(OctreeMesh, crate::fit::Prepared, std::time::Duration)> = None;
    // Octree budgets known to give a fitted mesh within / above the budget.
    let mut fits: Option<usize> = None;
    let mut overshoots: Option<usize> = None;
    let mut octree_budget = budget;
    let mut attempts = 0;
    while attempts < MAX_FIT_BUDGET_TRIALS {
        attempts += 1;
        let stages = attempt_progress(progress, attempts, MAX_FIT_BUDGET_TRIALS)?;
        let mut octree = match octree_mesh(
            domain,
            octree_budget,
            background,
            &plan,
            Some(RemovalRule::CentroidOutside),
            &stages,
        ) {
            Ok(o) => o,
            Err(PipelineError::BudgetTooSmall { minimum, .. }) => {
                if best.is_some() {
                    break;
                }
                // Below the coarsest octree mesh: that one is the last to try;
                // if it does not keep the budget once prepared, its prepared
                // count is the minimum a user must ask for.
                let mut coarsest = octree_mesh(
                    domain,
                    minimum,
                    background,
                    &plan,
                    Some(RemovalRule::CentroidOutside),
                    &progress.unreported(),
                )?;
                let prepared = crate::fit::prepare(std::mem::take(&mut coarsest.mesh))?;
                if prepared.nodes() <= budget {
                    best = Some((coarsest, prepared, std::time::Duration::ZERO));
                    break;
                }
                return Err(PipelineError::BudgetTooSmall {
                    budget,
                    minimum: prepared.nodes(),
                });
            }
            Err(e) => return Err(e),
        };
        let prepare_start = Instant::now();
        let octree_nodes = octree.mesh.points.len();
        // The preparation takes the mesh; the kept `OctreeMesh` carries the rest.
        let prepared = crate::fit::prepare(std::mem::take(&mut octree.mesh))?;
        let prepare_time = prepare_start.elapsed();
        let total = prepared.nodes();
        if total <= budget {
            fits = Some(fits.map_or(octree_budget, |f| f.max(octree_budget)));
            if best.as_ref().is_none_or(|(_, p, _)| total > p.nodes()) {
                best = Some((octree, prepared, prepare_time));
            }
            if total as f64 >= GOOD_BUDGET_USE * budget as f64 {
                break;
            }
        } else {
            overshoots = Some(overshoots.map_or(octree_budget, |o| o.min(octree_budget)));
            if octree_nodes < 8 {
                break;
            }
        }
        let next = match (fits, overshoots) {
            (Some(lo), Some(hi)) => lo + (hi - lo) / 2,
            // Nodes added scale with the boundary, roughly with the mesh: aim
            // at the budget by the ratio, a little low to land inside it.
            (None, Some(hi)) => ((hi as f64 * budget as f64 / total as f64) * 0.98) as usize,
            // Not capped at the budget: the removal of cells whose centroid
            // is outside Ω can take more nodes than the split adds.
            (Some(lo), None) => (lo as f64 * budget as f64 / total as f64) as usize,
            (None, None) => unreachable!("every attempt either fits or overshoots"),
        };
        let settled = match (fits, overshoots) {
            (Some(lo), Some(hi)) => hi - lo <= (budget / 200).max(1),
            (Some(lo), None) => next <= lo,
            _ => false,
        };
        if settled || next == octree_budget || next == 0 {
            break;
        }
        octree_budget = next;
    }
    match best {
        Some((octree, prepared, at)) => Ok((octree, Some((prepared, at)), attempts)),
        None => Err(PipelineError::NoMeshWithinBudget {
            attempts,
            budget,
            after: "the boundary cells are split for fitting",
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Point;
    use crate::pipeline::{MeshOptions, RoiSpec};
    use crate::quality::jacobian::corner_determinants;
    use crate::quality::scaled_jacobian::scaled_jacobian;
    use crate::shapes;
    use crate::surface::TriangleSurface;

    /// A unit-sphere-sized request; fitted ones with a background of level 4
    /// (boundary cells an eighth of the radius: see `MeshOptions::fit`).
    fn request(surface: TriangleSurface, budget: usize, fit: bool) -> MeshRequest {
        MeshRequest {
            surface: crate::surface::validate(surface).expect("a valid test surface"),
            rois: vec![RoiSpec::Sphere {
                centre: [0.3, 0.2, 0.1],
                radius: 0.35,
            }],
            node_budget: budget,
            options: MeshOptions {
                fit: fit.then(|| crate::fit::FitOptions {
                    strategy: crate::fit::FitStrategy::DampedProjection,
                    ..crate::fit::FitOptions::default()
                }),
                background_level: fit.then_some(4),
                ..MeshOptions::default()
            },
        }
    }

    /// Conforming (no face used three times), the boundary a closed
    /// 2-manifold, every cell positive at every corner.
    fn check_valid_and_conforming(mesh: &crate::mesh::VolumeMesh) {
        let uses = mesh.face_use();
        assert!(uses.values().all(|&u| u <= 2));
        assert_eq!(
            mesh.non_manifold_boundary_edges(),
            0,
            "boundary not closed 2-manifold"
        );
        assert_eq!(
            mesh.non_manifold_boundary_nodes(),
            0,
            "boundary sheets meet at a node"
        );
        for cell in &mesh.cells {
            let cp = mesh.cell_points(cell);
            assert!(corner_determinants(cell.kind, cp.points()).min() > 0.0);
            assert!(scaled_jacobian(cell.kind, cp.points()) > 0.0);
        }
    }

    #[test]
    fn a_fitted_sphere_keeps_the_budget_and_lies_on_the_surface() {
        let surface = shapes::icosphere(Point::origin(), 1.0, 4);
        let budget = 9_000;
        let out = run_mesh(&request(surface, budget, true), &Progress::silent()).unwrap();
        let r = &out.report;
        assert_eq!(r.nodes, out.mesh.points.len());
        assert!(r.nodes <= budget, "{} > {budget}", r.nodes);
        assert!(
            r.nodes as f64 >= 0.85 * budget as f64,
            "{} of {budget}",
            r.nodes
        );
        assert!(
            r.octree_attempts >= 2,
            "the split nodes must have been accounted for"
        );
        let fit = r.fit.as_ref().expect("fitted");
        eprintln!(
            "fitted sphere: {} of {budget} nodes after {} octree meshes, min scaled Jacobian {:.3}, Hausdorff {:.4}, volume {:+.4}, fit {:.2} s",
            r.nodes,
            r.octree_attempts,
            fit.after.iter().map(|k| k.min_scaled_jacobian).fold(1.0, f64::min),
            fit.hausdorff_relative,
            fit.volume_error,
            fit.seconds
        );
        assert!(fit.split.centre_nodes > 0);
        assert_eq!(r.stages.last().unwrap().name, "fit");
        assert_eq!(r.invalid_elements, 0);
        assert!(
            fit.boundary_to_surface.max_relative <= 1e-3,
            "{:?}",
            fit.boundary_to_surface
        );
        assert!(fit.hausdorff_relative <= 0.02, "{}", fit.hausdorff_relative);
        assert!(fit.volume_error.abs() <= 0.03, "{}", fit.volume_error);
        check_valid_and_conforming(&out.mesh);
        // Every boundary node on the sphere.
        let mut mesh = out.mesh.clone();
        mesh.mark_boundary();
        for &n in &mesh.boundary_nodes {
            let d = mesh.points[n as usize].coords.norm();
            assert!((d - 1.0).abs() < 0.01, "boundary node {n} at radius {d}");
        }
        assert!(r.roi_node_share > 0.2);
        // The report round-trips through JSON.
        let json = serde_json::to_string(r).unwrap();
        let back: MeshReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back.fit.map(|f| f.nodes), Some(r.nodes));
    }

    #[test]
    fn a_boundary_too_coarse_to_fit_is_untangled_by_flips_and_stays_on_the_surface() {
        // Boundary cells a quarter of the radius, projected. Flips and
        // collapses of the squeezed inner nodes untangle it before the repair
        // engine is needed, so nothing leaves the sphere (measured: min
        // scaled Jacobian 0.250, volume −1.78%). When the repair engine ran
        // first, its sliding on the mesh boundary left 8 nodes to be
        // released by up to 0.89% of the diagonal.
        let surface = shapes::icosphere(Point::origin(), 1.0, 4);
        let mut req = request(surface, 6_000, true);
        req.options.background_level = Some(3);
        req.options.fit.as_mut().unwrap().strategy = crate::fit::FitStrategy::Projection;
        let out = run_mesh(&req, &Progress::silent()).unwrap();
        let fit = out.report.fit.as_ref().unwrap();
        assert!(fit.untangled_by_flips, "{fit:?}");
        assert!(fit.repair.is_none(), "the flips came first and were enough");
        assert!(fit.quality_stage.flips.collapses > 0);
        assert_eq!(fit.held_back.nodes, 0, "{:?}", fit.held_back);
        assert_eq!(fit.released.off_surface, 0, "{:?}", fit.released);
        assert!(
            fit.boundary_to_surface.max_relative <= 1e-9,
            "{:?}",
            fit.boundary_to_surface
        );
        let min_sj = fit
            .after
            .iter()
            .map(|k| k.min_scaled_jacobian)
            .fold(f64::INFINITY, f64::min);
        assert!(min_sj >= 0.2, "{min_sj}");
        assert!(fit.volume_error.abs() <= 0.025, "{}", fit.volume_error);
        assert!(out.report.warnings.iter().all(|w| !w.contains("held back")));
        assert_eq!(out.report.invalid_elements, 0);
        check_valid_and_conforming(&out.mesh);
    }

    #[test]
    fn a_plate_thinner_than_the_cells_keeps_its_cells_when_fitted() {
        // 0.12 thick against background cells of 0.25 (level 3 over a box 2
        // wide): under the fitted removal rule a cell stays only if its
        // centroid is inside, so a part thinner than the cells relies on the
        // finer RoI and surface cells and the manifold repair to keep cells.
        // Measured: 2,395 nodes, volume −4.1%, surface to boundary 3.2% of
        // the diagonal (the sharp rim, which closest-point fitting rounds);
        // at level 4 with 8,000 nodes −1.1% and 2.2%.
        let surface =
            shapes::box_surface(Point::new(-1.0, -1.0, -0.06), Point::new(1.0, 1.0, 0.06));
        let mut req = request(surface, 4_000, true);
        req.options.background_level = Some(3);
        let out = run_mesh(&req, &Progress::silent()).unwrap();
        let fit = out.report.fit.as_ref().unwrap();
        eprintln!(
            "thin plate: {} nodes, Hausdorff {:.3}% (surface to boundary {:.3}%), volume {:+.3}%, held {:?}, released {:?}",
            out.report.nodes,
            100.0 * fit.hausdorff_relative,
            100.0 * fit.surface_to_boundary.max_relative,
            100.0 * fit.volume_error,
            fit.held_back,
            fit.released
        );
        check_valid_and_conforming(&out.mesh);
        assert!(fit.volume_error.abs() <= 0.05, "{}", fit.volume_error);
        assert!(fit.hausdorff_relative <= 0.04, "{}", fit.hausdorff_relative);
        assert_eq!(fit.held_back.nodes, 0);
    }

    #[test]
    fn skipping_the_fit_returns_the_octree_mesh() {
        let surface = shapes::icosphere(Point::origin(), 1.0, 3);
        let out = run_mesh(&request(surface, 3_000, false), &Progress::silent()).unwrap();
        assert!(out.report.fit.is_none());
        assert_eq!(out.report.octree_attempts, 1);
        assert!(out.report.stages.iter().all(|s| s.name != "fit"));
        // Octree cells only: the staircase boundary is not on the sphere.
        let mut mesh = out.mesh;
        mesh.mark_boundary();
        let off = mesh
            .boundary_nodes
            .iter()
            .filter(|&&n| (mesh.points[n as usize].coords.norm() - 1.0).abs() > 0.01)
            .count();
        assert!(off > 0);
    }

    #[test]
    fn a_fitted_budget_too_small_names_the_minimum_of_the_fitted_mesh() {
        let surface = shapes::icosphere(Point::origin(), 1.0, 3);
        let err = run_mesh(&request(surface.clone(), 50, true), &Progress::silent()).unwrap_err();
        let PipelineError::BudgetTooSmall { budget, minimum } = err else {
            panic!("{err:?}")
        };
        assert_eq!(budget, 50);
        let unfitted =
            run_mesh(&request(surface.clone(), 50, false), &Progress::silent()).unwrap_err();
        let PipelineError::BudgetTooSmall {
            minimum: octree_minimum,
            ..
        } = unfitted
        else {
            panic!("{unfitted:?}")
        };
        assert!(minimum > octree_minimum, "{minimum} vs {octree_minimum}");
        // The minimum itself is accepted.
        let out = run_mesh(&request(surface, minimum, true), &Progress::silent()).unwrap();
        assert!(out.report.nodes <= minimum);
        assert_eq!(out.report.invalid_elements, 0);
    }

    #[test]
    fn a_fitted_mesh_is_the_same_whatever_the_thread_count() {
        let surface = shapes::folded_sphere(Point::origin(), 1.0, 0.15, 4, 4);
        let go = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| run_mesh(&request(surface.clone(), 6_000, true), &Progress::silent()))
                .unwrap()
        };
        let a = go(1);
        let b = go(2);
        assert_eq!(a.mesh, b.mesh);
        check_valid_and_conforming(&a.mesh);
    }

    #[test]
    fn bad_fit_options_are_refused_before_any_work() {
        let surface = shapes::icosphere(Point::origin(), 1.0, 2);
        let mut req = request(surface, 3_000, true);
        req.options.fit.as_mut().unwrap().damping = 2.0;
        let err = run_mesh(&req, &Progress::silent()).unwrap_err();
        assert!(err.to_string().contains("damping"), "{err}");
        let parsed: MeshOptions = serde_json::from_str(r#"{"fit": null}"#).unwrap();
        assert!(parsed.fit.is_none());
        let parsed: MeshOptions =
            serde_json::from_str(r#"{"fit": {"strategy": "damped_projection"}}"#).unwrap();
        assert_eq!(
            parsed.fit.unwrap().strategy,
            crate::fit::FitStrategy::DampedProjection
        );
        let parsed: MeshOptions = serde_json::from_str(r#"{"fit": {}}"#).unwrap();
        assert_eq!(parsed.fit, Some(crate::fit::FitOptions::default()));
        // Fitting is on by default, off with false (or null, its meaning
        // from before it was the default).
        let parsed: MeshOptions = serde_json::from_str("{}").unwrap();
        assert_eq!(parsed.fit, Some(crate::fit::FitOptions::default()));
        assert_eq!(parsed, MeshOptions::default());
        let parsed: MeshOptions = serde_json::from_str(r#"{"fit": true}"#).unwrap();
        assert_eq!(parsed.fit, Some(crate::fit::FitOptions::default()));
        let parsed: MeshOptions = serde_json::from_str(r#"{"fit": false}"#).unwrap();
        assert!(parsed.fit.is_none());
        assert_eq!(parsed, MeshOptions::unfitted());
        // The options round-trip, and a wrong field is named.
        for options in [MeshOptions::default(), MeshOptions::unfitted()] {
            let text = serde_json::to_string(&options).unwrap();
            assert_eq!(serde_json::from_str::<MeshOptions>(&text).unwrap(), options);
        }
        let err = serde_json::from_str::<MeshOptions>(r#"{"fit": {"strategy": "magic"}}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("magic"), "{err}");
        let err = serde_json::from_str::<MeshOptions>(r#"{"fit": {"dampin": 0.3}}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("dampin"), "{err}");
    }

    #[test]
    fn a_bad_surface_share_is_refused_naming_the_field() {
        let surface = shapes::icosphere(Point::origin(), 1.0, 2);
        for share in [-0.1, 1.5, f64::NAN, f64::INFINITY] {
            let mut req = request(surface.clone(), 3_000, false);
            req.options.surface_share = Some(share);
            let err = run_mesh(&req, &Progress::silent()).unwrap_err();
            assert!(
                matches!(
                    err,
                    PipelineError::InvalidOption {
                        field: "surface_share",
                        ..
                    }
                ),
                "{share}: {err:?}"
            );
            assert_eq!(err.code(), "invalid_options");
            assert!(err.to_string().contains("surface_share"), "{err}");
        }
        let parsed: MeshOptions = serde_json::from_str(r#"{"surface_share": 0.2}"#).unwrap();
        assert_eq!(parsed.surface_share, Some(0.2));
        assert_eq!(parsed.effective_surface_share(), 0.2);
        let projected: MeshOptions =
            serde_json::from_str(r#"{"fit": {"strategy": "projection"}}"#).unwrap();
        assert_eq!(
            projected.effective_surface_share(),
            crate::pipeline::DEFAULT_FITTED_SURFACE_SHARE
        );
        assert_eq!(MeshOptions::unfitted().effective_surface_share(), 0.0);
        assert_eq!(
            MeshOptions::default().effective_surface_share(),
            crate::pipeline::DEFAULT_LAYER_SURFACE_SHARE
        );
    }

    #[test]
    fn the_surface_stage_is_reported_and_keeps_the_budget() {
        let surface = shapes::folded_sphere(Point::origin(), 1.0, 0.15, 4, 4);
        let mut req = request(surface, 8_000, false);
        req.options.surface_share = Some(0.3);
        let out = run_mesh(&req, &Progress::silent()).unwrap();
        let r = &out.report;
        assert!(r.nodes <= 8_000);
        let stage = r.surface_refinement.as_ref().expect("the stage ran");
        assert!(
            stage.nodes_added > 0 && stage.nodes_added <= 2_400,
            "{stage:?}"
        );
        assert!(stage.max_leaf_error_after < stage.max_leaf_error_before);
        let names: Vec<&str> = r.stages.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "surface",
                "background",
                "surface refinement",
                "refinement",
                "transitions",
                "removal"
            ]
        );
        check_valid_and_conforming(&out.mesh);
        // Off by default without fitting.
        req.options.surface_share = None;
        let plain = run_mesh(&req, &Progress::silent()).unwrap();
        assert!(plain.report.surface_refinement.is_none());
        assert!(plain
            .report
            .stages
            .iter()
            .all(|s| s.name != "surface refinement"));
    }

    #[test]
    fn the_surface_stage_brings_the_fitted_boundary_closer_at_the_same_budget() {
        let surface = shapes::folded_sphere(Point::origin(), 1.0, 0.15, 4, 4);
        let fitted = |share: f64| {
            let mut req = request(surface.clone(), 8_000, true);
            req.options.surface_share = Some(share);
            let out = run_mesh(&req, &Progress::silent()).unwrap();
            assert!(out.report.nodes <= 8_000);
            assert_eq!(out.report.invalid_elements, 0);
            check_valid_and_conforming(&out.mesh);
            let fit = out.report.fit.clone().unwrap();
            eprintln!(
                "folded sphere, 8000 nodes, share {share}: {} nodes, Hausdorff {:.4}% (surface to boundary {:.4}%, mean {:.5}%), volume {:+.4}%, held back {:?}, stage {:?}",
                out.report.nodes,
                100.0 * fit.hausdorff_relative,
                100.0 * fit.surface_to_boundary.max_relative,
                100.0 * fit.surface_to_boundary.mean_relative,
                100.0 * fit.volume_error,
                fit.held_back,
                out.report.surface_refinement
            );
            fit
        };
        // Measured: 1.55% of the diagonal without the stage, 1.18% with it
        // (volume −0.44% / −0.47%), nothing held back in either (3.41% and
        // 1.91% when the boundary enclosed Ω instead of straddling Ω_s).
        let without = fitted(0.0);
        let with = fitted(0.3);
        assert!(
            with.hausdorff_relative <= 0.013,
            "{}",
            with.hausdorff_relative
        );
        assert!(
            with.hausdorff_relative < 0.8 * without.hausdorff_relative,
            "{} vs {}",
            with.hausdorff_relative,
            without.hausdorff_relative
        );
        assert!(with.volume_error.abs() <= 0.03, "{}", with.volume_error);
        // The stage's level changes sit one leaf away from the features, so
        // the fit keeps every boundary node on the surface.
        assert_eq!(with.held_back.boundary_nodes, 0, "{:?}", with.held_back);
    }
}

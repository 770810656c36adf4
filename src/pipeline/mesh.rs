//! The meshing run (thesis algorithm 4): surface → RoI → octree → balance →
//! transitions → (fitting) → quality.

use super::{MeshRequest, Outcome, PipelineError, Progress};
use crate::mesh::{CellKind, Region};
use crate::octree::assemble::{assemble, uses_centre};
use crate::octree::refine::{refine, StageFigures};
use crate::octree::removal::remove_outside_cells;
use crate::octree::{Domain, Lattice};
use crate::quality::report::{QualityReport, TypeReport};
use crate::roi::Roi;
use crate::surface::bvh::Bvh;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// The most RoIs one request may have (one bit each in the octree's leaves).
pub const MAX_ROIS: usize = 32;

/// One stage of the run, as the thesis' table 4.9: nodes, elements and time
/// after the stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    /// `surface`, `background`, `refinement` (RoI splits with 1-irregular
    /// balancing), `transitions`, `removal` (cells outside Ω).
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
    /// Share of the nodes used by a cell inside or meeting a RoI (the thesis: 66.8%).
    pub roi_node_share: f64,
    /// Octree level of the cells outside the RoI (root = 0).
    pub background_level: u32,
    /// The finest octree level reached (in the RoI).
    pub finest_level: u32,
    /// Whether the finest level covers only part of the RoI (the budget ran out within it).
    pub partial_level: bool,
    /// Balanced trees evaluated while fitting the budget.
    pub budget_trials: usize,
    /// Leaves put back outside Ω so that the boundary stays a closed 2-manifold.
    pub restored_leaves: usize,
    /// Template cells removed as entirely outside Ω (thesis 3.3.5).
    pub removed_cells: usize,
    /// Per stage, as table 4.9.
    pub stages: Vec<StageReport>,
    /// Per cell type, as table 4.8 (count, volume share, mean and worst aspect ratio).
    pub by_type: BTreeMap<CellKind, TypeReport>,
    /// Cells with det J ≤ 0 at a corner (0 for a mesh straight from the templates).
    pub invalid_elements: usize,
    /// Problems that did not stop the run (a RoI that misses the domain, ...).
    pub warnings: Vec<String>,
}

fn stage(s: &StageFigures) -> StageReport {
    StageReport {
        name: s.name.to_string(),
        nodes: s.nodes,
        elements: s.elements,
        seconds: s.seconds,
    }
}

/// Runs the octree mesher on a request.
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
    let surface = request.surface.surface();
    let rois: Vec<Roi> = request
        .rois
        .iter()
        .enumerate()
        .map(|(i, spec)| Roi::from_spec(spec, i))
        .collect::<Result<_, _>>()?;
    let bvh = Bvh::build(surface);
    let bounds = bvh.bounds();
    let domain = Domain {
        lattice: Lattice::new(bounds.min, bounds.max, request.options.cube_root),
        surface: &bvh,
        rois: &rois,
    };
    let mut stages = vec![StageReport {
        name: "surface".into(),
        nodes: surface.vertices.len(),
        elements: surface.triangles.len(),
        seconds: start.elapsed().as_secs_f64(),
    }];
    let background = request
        .options
        .background_level
        .map(|l| l.min(u32::from(crate::octree::refine::FINEST_LEAF_LEVEL)) as u8);
    let refined = refine(
        &domain,
        request.node_budget,
        background,
        &uses_centre,
        progress,
    )?;
    stages.extend(refined.stages.iter().map(stage));
    let crate::octree::Refined {
        tree,
        finalized,
        background_level,
        finest_level,
        partial_level,
        trials,
        ..
    } = refined;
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
    let start = Instant::now();
    let removed_cells = remove_outside_cells(&mut assembled, &finalized, &bvh, progress)?;
    let mesh = assembled.mesh;
    stages.push(StageReport {
        name: "removal".into(),
        nodes: mesh.points.len(),
        elements: mesh.cells.len(),
        seconds: start.elapsed().as_secs_f64(),
    });
    if mesh.points.len() > request.node_budget {
        // The refinement counted exactly these nodes; this is a bug guard, not a fallback.
        return Err(PipelineError::Failed(format!(
            "the mesh has {} nodes, above the budget of {} the refinement planned for",
            mesh.points.len(),
            request.node_budget
        )));
    }

    let mut in_roi = vec![false; mesh.points.len()];
    for cell in mesh.cells.iter().filter(|c| c.tags.region == Region::Roi) {
        for &n in cell.nodes() {
            in_roi[n as usize] = true;
        }
    }
    let roi_nodes = in_roi.iter().filter(|&&b| b).count();
    let mut warnings = Vec::new();
    for (i, spec) in request.rois.iter().enumerate() {
        let bit = 1u32 << i;
        let meets = finalized
            .leaves
            .iter()
            .any(|(_, info)| info.meets_domain() && info.roi & bit != 0);
        if !meets {
            warnings.push(format!(
                "region of interest {i} ({}) meets the domain in no volume: nothing was refined for it",
                match spec {
                    super::RoiSpec::Box { .. } => "box",
                    super::RoiSpec::Sphere { .. } => "sphere",
                    super::RoiSpec::Capsule { .. } => "capsule",
                    super::RoiSpec::Surface(_) => "surface",
                }
            ));
        }
    }
    if !rois.is_empty() && finest_level == background_level {
        warnings.push(format!(
            "the node budget of {} left no room to refine the regions of interest beyond the background level {}",
            request.node_budget, background_level
        ));
    }
    let restored_leaves = finalized.restored.iter().filter(|&&r| r).count();
    drop(finalized);
    progress.report("quality", 0.0)?;
    let quality = QualityReport::evaluate(&mesh, 30.0);
    let report = MeshReport {
        nodes: mesh.points.len(),
        elements: mesh.cells.len(),
        node_budget: request.node_budget,
        budget_used: mesh.points.len() as f64 / request.node_budget.max(1) as f64,
        roi_node_share: roi_nodes as f64 / mesh.points.len().max(1) as f64,
        background_level: u32::from(background_level),
        finest_level: u32::from(finest_level),
        partial_level,
        budget_trials: trials,
        restored_leaves,
        removed_cells,
        stages,
        by_type: quality.by_type,
        invalid_elements: quality.invalid_elements,
        warnings,
    };
    progress.report("quality", 1.0)?;
    Ok(Outcome { mesh, report })
}

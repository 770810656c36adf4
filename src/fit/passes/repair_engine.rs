//! `repair_engine`: the registration repair engine (thesis algorithm 2 with
//! region growth, [`crate::repair`]) as a second line: it may move more
//! nodes, boundary nodes sliding on the mesh boundary, which lies on Ω_s by
//! now; then relocation.

use crate::fit::schedule::Run;
use crate::pipeline::PipelineError;

/// The nodes the engine moved.
pub(crate) fn run(run: &mut Run) -> Result<usize, PipelineError> {
    let settings = crate::repair::RepairSettings {
        boundary: crate::repair::BoundaryNodes::Slide,
        ..crate::repair::RepairSettings::default()
    };
    let repaired =
        crate::repair::repair(&mut run.mesh, &settings, run.progress).map_err(|e| match e {
            crate::repair::RepairError::Cancelled => PipelineError::Cancelled,
            other => PipelineError::Failed(format!("repair after fitting: {other}")),
        })?;
    let moved = repaired.displacement.nodes_moved;
    run.repair = Some(repaired);
    let outcome = run.relocate()?;
    run.quality = Some(outcome);
    Ok(moved.max(1))
}

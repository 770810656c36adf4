//! `repair_engine`: the registration repair engine (thesis algorithm 2 with
//! region growth, [`crate::repair`]) as a second line: it may move more
//! nodes, boundary nodes sliding on the mesh boundary, which lies on Ω_s by
//! now; then relocation.

use crate::fit::schedule::Run;
use crate::fit::FitError;

/// The nodes the engine moved.
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let settings = crate::repair::RepairSettings {
        boundary: crate::repair::BoundaryNodes::Slide,
        ..crate::repair::RepairSettings::default()
    };
    let repaired = crate::repair::repair(&mut run.mesh, &settings, run.progress)?;
    let moved = repaired.displacement.nodes_moved;
    run.repair = Some(repaired);
    let outcome = run.relocate()?;
    run.quality = Some(outcome);
    Ok(moved.max(1))
}

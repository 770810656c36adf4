//! The repair run (thesis 3.2.4, algorithms 1 and 2): the pipeline's entry to
//! [`crate::repair`], mapping the request's options and errors.

use super::{BoundaryMode, Outcome, PipelineError, Progress, RepairRequest};
use crate::repair::{repair, BoundaryNodes, RepairError, RepairReport, RepairSettings};

/// Repairs the registered mesh of `request`: validity first, then quality below
/// `request.options.threshold`; the report holds the thesis' tables 4.2–4.7.
pub fn run_repair(
    request: &RepairRequest,
    progress: &Progress,
) -> Result<Outcome<RepairReport>, PipelineError> {
    let settings = RepairSettings {
        threshold: request.options.threshold,
        boundary: match request.options.boundary {
            BoundaryMode::Fixed => BoundaryNodes::Fixed,
            BoundaryMode::Slide => BoundaryNodes::Slide,
        },
        ..RepairSettings::default()
    };
    let mut mesh = request.mesh.clone();
    let report = repair(&mut mesh, &settings, progress).map_err(|e| match e {
        RepairError::Cancelled => PipelineError::Cancelled,
        RepairError::Topology(t) => PipelineError::InvalidMesh(t.to_string()),
        other => PipelineError::Failed(other.to_string()),
    })?;
    Ok(Outcome { mesh, report })
}

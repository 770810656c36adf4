//! `capture`: boundary nodes onto the input vertices the boundary misses
//! ([`crate::fit::capture`]), then relocation around them (they stay).

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{capture, report, untangle};

/// The vertices captured (0 when capture is off or none needed it).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    if run.options.capture_tolerance <= 0.0 {
        return Ok(0);
    }
    let far = run.options.capture_tolerance * report::diagonal(&run.surface.vertices);
    let focus = run.focus;
    let tolerance = |p: &crate::mesh::Point| {
        if focus.is_some_and(|f| f(p)) {
            far * crate::octree::surface_refine::NEAR_ROI_TOLERANCE
        } else {
            far
        }
    };
    run.mesh.mark_boundary();
    let counts = capture::capture_vertices(
        &mut run.mesh,
        run.surface,
        run.options,
        &tolerance,
        &mut run.captured,
    );
    run.capture.add(counts);
    if counts.captured > 0 {
        let outcome = untangle::improve_around_fixed(
            &mut run.mesh,
            run.surface,
            run.query,
            run.options,
            run.progress,
            &run.captured,
        )?;
        run.absorb(outcome);
    }
    Ok(counts.captured)
}

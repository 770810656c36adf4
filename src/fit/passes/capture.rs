//! `capture`: boundary nodes onto the input vertices and creases the
//! boundary misses ([`crate::fit::capture`]), then relocation around them
//! (they stay); then a tentative round on the sharp, long creases.
//!
//! A capture is refused when it takes a cell below the quality target. At
//! a machined edge the layer rounded (a cube's at a few thousand nodes),
//! the node nearest to the edge often lands there with its cells a little
//! below the target (0.21 for a target of 0.25), which relocating the
//! cells' other nodes would lift. So the tentative round lets captures go
//! down to [`TENTATIVE_FLOOR`] of the target, one at a time, each followed
//! by the relocation of the other nodes of its cells left below the target
//! ([`untangle::LocalRelocation`]); a capture whose cells that does not
//! lift to the target (or what they had) is undone. The unit cube at 5,000
//! nodes: 4.83% → 2.57% of the diagonal (2026-12-18). Only sharp, long
//! creases are tried ([`capture::Candidates::Creases`]): an organic
//! surface has none, and pays nothing.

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
        relocate_around_captured(run)?;
    }
    let tentative = if counts.vertices_off > counts.captured {
        tentative_round(run, &tolerance)?
    } else {
        0
    };
    Ok(counts.captured + tentative)
}

/// The share of the quality target a tentative capture may take its cells down to.
pub(crate) const TENTATIVE_FLOOR: f64 = 0.6;

fn relocate_around_captured(run: &mut Run) -> Result<(), FitError> {
    let outcome = untangle::improve_around_fixed(
        &mut run.mesh,
        run.surface,
        run.query,
        run.options,
        run.progress,
        &run.captured,
    )?;
    run.absorb(outcome);
    Ok(())
}

/// The tentative round of the module comment: the captures it kept.
fn tentative_round(
    run: &mut Run,
    tolerance: &(dyn Fn(&crate::mesh::Point) -> f64 + Sync),
) -> Result<usize, FitError> {
    let floor = TENTATIVE_FLOOR * run.options.min_scaled_jacobian;
    let (surface, query, options) = (run.surface, run.query, run.options);
    // Built at the first point off the boundary: most inputs have no crease.
    let mut local: Option<untangle::LocalRelocation> = None;
    let fixed = run.captured.clone();
    // The boundary marked by `run` stands: node moves keep the topology.
    let counts = capture::capture_with(
        &mut run.mesh,
        surface,
        tolerance,
        &mut run.captured,
        capture::Candidates::Creases,
        &mut |mesh, n, target| {
            local
                .get_or_insert_with(|| {
                    untangle::LocalRelocation::new(mesh, surface, query, options, &fixed)
                })
                .settle(mesh, n, target, floor)
        },
    );
    run.capture.captured += counts.captured;
    run.capture.rounds += counts.rounds;
    Ok(counts.captured)
}

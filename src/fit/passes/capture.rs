//! `capture`: boundary nodes onto the input vertices the boundary misses
//! ([`crate::fit::capture`]), then relocation around them (they stay).

use crate::fit::measure::{cell_quality, local_min_quality};
use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{capture, report, untangle};
use crate::mesh::{Point, VolumeMesh};
use rayon::prelude::*;

/// A tentative capture may leave the cells around its node at this share
/// of the quality target: relocation around the captured nodes then
/// usually lifts them back (a node on a crest whose neighbours still sit
/// where the uncaptured boundary put them), and the captures it does not
/// lift are undone.
pub(crate) const TENTATIVE_FLOOR_SHARE: f64 = 0.5;

/// The tentative round looks only at the vertices missed by this many
/// times the capture tolerance.
pub(crate) const TENTATIVE_TOLERANCE_FACTOR: f64 = 4.0;

/// The vertices captured (0 when capture is off or none needed it).
///
/// First the captures that keep every cell at the target, with relocation
/// around them; then, for the vertices still missed, tentative ones down
/// to [`TENTATIVE_FLOOR_SHARE`] of it, relocation, and every tentative
/// node whose cells stay below the target put back where it was (the
/// whole tentative round is dropped if the mesh ends worse than before it).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    if run.options.capture_tolerance <= 0.0 {
        return Ok(0);
    }
    let far = run.options.capture_tolerance * report::diagonal(&run.surface.vertices);
    let focus = run.focus;
    let tolerance = |p: &Point| {
        if focus.is_some_and(|f| f(p)) {
            far * crate::octree::surface_refine::NEAR_ROI_TOLERANCE
        } else {
            far
        }
    };
    let target = run.options.min_scaled_jacobian;
    run.mesh.mark_boundary();
    let counts = capture::capture_vertices(
        &mut run.mesh,
        run.surface,
        run.options,
        target,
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
    // Only the vertices missed by several tolerances: they set the distance
    // to Ω_s, and the round costs relocation for each node it moves.
    let wide = |p: &Point| TENTATIVE_TOLERANCE_FACTOR * tolerance(p);
    Ok(counts.captured + tentative(run, &wide)?)
}

/// The tentative round of [`run`]: the captures it keeps.
fn tentative(run: &mut Run, tolerance: &(dyn Fn(&Point) -> f64 + Sync)) -> Result<usize, FitError> {
    let target = run.options.min_scaled_jacobian;
    let points_before = run.mesh.points.clone();
    let captured_before = run.captured.clone();
    let worst_before = worst_quality(&run.mesh, run.options);
    let counts = capture::capture_vertices(
        &mut run.mesh,
        run.surface,
        run.options,
        TENTATIVE_FLOOR_SHARE * target,
        tolerance,
        &mut run.captured,
    );
    if counts.captured == 0 {
        return Ok(0);
    }
    let mut outcome = untangle::improve_around_fixed(
        &mut run.mesh,
        run.surface,
        run.query,
        run.options,
        run.progress,
        &run.captured,
    )?;
    let node_cells = run.mesh.node_cells();
    let tentative: Vec<usize> = (0..points_before.len())
        .filter(|&n| run.captured[n] && !captured_before[n])
        .collect();
    let mut undone = 0;
    for &n in &tentative {
        if local_min_quality(&run.mesh, &node_cells, n as u32, run.options) < target {
            run.mesh.points[n] = points_before[n];
            run.captured[n] = false;
            undone += 1;
        }
    }
    if undone > 0 {
        outcome = untangle::improve_around_fixed(
            &mut run.mesh,
            run.surface,
            run.query,
            run.options,
            run.progress,
            &run.captured,
        )?;
    }
    if worst_quality(&run.mesh, run.options) < worst_before.min(target) {
        run.mesh.points = points_before;
        run.captured = captured_before;
        return Ok(0);
    }
    let kept = tentative.len() - undone;
    run.capture.add(capture::CaptureCounts {
        vertices_off: 0,
        captured: kept,
        rounds: counts.rounds,
    });
    run.absorb(outcome);
    Ok(kept)
}

/// The lowest cell quality of the mesh (the measure relocation maximises).
fn worst_quality(mesh: &VolumeMesh, options: &crate::fit::FitOptions) -> f64 {
    mesh.cells
        .par_iter()
        .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
        .reduce(|| f64::INFINITY, f64::min)
}

//! `flips` and `flips_with_release`: flips and collapses ([`crate::fit::flip`])
//! on a copy of a tangled mesh, edge splits for what they leave inverted,
//! kept only if no cell is left inverted. Flips change the connectivity,
//! which the hold-back must not see (it walks from the prepared mesh): hence
//! the copy.

use super::release::Released;
use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{flip, report, FitOptions, SurfaceQuery};
use crate::mesh::VolumeMesh;
use crate::run::Progress;
use crate::surface::TriangleSurface;

/// The flips and collapses made when the trial untangled the mesh (then
/// kept), else 0.
pub(crate) fn run(run: &mut Run, release: bool) -> Result<usize, FitError> {
    let quality = run.quality();
    let Some((trial, outcome, released)) = flip_trial(
        &run.mesh,
        run.surface,
        run.query,
        run.options,
        run.progress,
        &quality,
        release,
        run.node_limit,
    )?
    else {
        return Ok(0);
    };
    let f = outcome.flips;
    let work =
        f.two_three + f.three_two + f.edge_removals + f.boundary + f.collapses + f.edge_splits;
    run.mesh = trial;
    run.quality = Some(outcome);
    run.untangled_by_flips = true;
    if release {
        run.released = released;
    }
    Ok(work.max(1))
}

/// Flips and collapses on a copy of a tangled mesh, then edge splits
/// ([`crate::fit::steiner`], up to `node_limit` nodes) for the cells they leave inverted,
/// with the release of [`super::release::release_tangles`] after them when `release` says
/// so: the copy, its quality and what was released, if no cell of it is
/// left inverted.
#[allow(clippy::too_many_arguments)]
pub(crate) fn flip_trial(
    mesh: &VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    quality: &report::QualityOutcome,
    release: bool,
    node_limit: usize,
) -> Result<Option<(VolumeMesh, report::QualityOutcome, Released)>, FitError> {
    let mut trial = mesh.clone();
    let mut outcome = flip::flip_rounds(
        &mut trial,
        surface,
        query,
        options,
        progress,
        quality.clone(),
    )?;
    for _ in 0..super::edge_splits::SPLIT_ROUNDS {
        let inverted = report::inverted_cells(&trial);
        let Some((split, again)) = super::edge_splits::split_and_relocate(
            &mut trial, &inverted, node_limit, surface, query, options, progress,
        )?
        else {
            break;
        };
        let mut again = flip::flip_rounds(&mut trial, surface, query, options, progress, again)?;
        tracing::debug!(split, ?again, "fit: edges split");
        again.flips.edge_splits += split;
        outcome = crate::fit::merged(outcome, again);
    }
    let mut released = Released::default();
    if release && !report::inverted_cells(&trial).is_empty() {
        let (after, stats) =
            super::release::release_tangles(&mut trial, surface, query, options, progress)?;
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

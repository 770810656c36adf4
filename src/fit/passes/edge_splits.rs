//! `edge_splits`: an edge split ([`crate::fit::steiner`]) for each of the
//! few cells still below the target, then relocation and flips, for a few
//! rounds on a copy; the best round is kept if it raised the minimum.

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{flip, report, steiner, untangle, FitOptions, SurfaceQuery};
use crate::mesh::VolumeMesh;
use crate::run::Progress;
use crate::surface::TriangleSurface;
use rayon::prelude::*;

/// Rounds of edge splits, relocation and flips (each round splits an edge
/// of each cell left); also the rounds the flips' trial splits the cells
/// they leave inverted.
pub(crate) const SPLIT_ROUNDS: usize = 3;

/// The edges split in the round kept (0: none kept).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let options = run.options;
    let mut quality = run.quality();
    let mut trial = run.mesh.clone();
    let mut trial_quality = quality.clone();
    let mut kept = 0;
    let mut split_total = 0;
    for _ in 0..SPLIT_ROUNDS {
        let poor: Vec<usize> = (0..trial.cells.len())
            .into_par_iter()
            .filter(|&c| {
                let cell = &trial.cells[c];
                crate::fit::measure::cell_quality(
                    cell.kind,
                    trial.cell_points(cell).points(),
                    options,
                ) < options.min_scaled_jacobian
            })
            .collect();
        let Some((split, again)) = split_and_relocate(
            &mut trial,
            &poor,
            run.node_limit,
            run.surface,
            run.query,
            options,
            run.progress,
        )?
        else {
            break;
        };
        let mut again = flip::improve_with_flips(
            &mut trial,
            run.surface,
            run.query,
            options,
            run.progress,
            again,
        )?;
        tracing::debug!(split, ?again, "fit: edges of poor cells split");
        again.flips.edge_splits += split;
        split_total += split;
        trial_quality = crate::fit::merged(trial_quality, again);
        if !report::inverted_cells(&trial).is_empty() {
            break;
        }
        if trial_quality.worst_after > quality.worst_after {
            run.mesh.clone_from(&trial);
            quality = trial_quality.clone();
            kept = split_total;
        }
        if trial_quality.poor_after == 0 {
            break;
        }
    }
    run.quality = Some(quality);
    Ok(kept)
}

/// Splits an edge of each of `cells` ([`crate::fit::steiner`]) while `mesh` has fewer
/// than `node_limit` nodes, then relocates: how many were split and the
/// relocation's outcome, or `None` if none was.
#[allow(clippy::too_many_arguments)]
pub(crate) fn split_and_relocate(
    mesh: &mut VolumeMesh,
    cells: &[usize],
    node_limit: usize,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<Option<(usize, report::QualityOutcome)>, FitError> {
    let room = node_limit.saturating_sub(mesh.points.len());
    let split = steiner::split_edges(mesh, cells, room);
    if split == 0 {
        return Ok(None);
    }
    mesh.mark_boundary();
    let relocated = untangle::improve_without_laplacian(mesh, surface, query, options, progress)?;
    Ok(Some((split, relocated)))
}

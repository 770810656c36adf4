//! `peel`: boundary slivers removed ([`crate::fit::peel`]), then relocation
//! and flips, which can make the next sliver peelable (the step repeats).

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{peel, report, untangle, FitOptions, SurfaceQuery};
use crate::mesh::VolumeMesh;
use rayon::prelude::*;

/// A boundary node this close to Ω_s (share of the mesh's diagonal) is on it.
const ON_SURFACE_TOLERANCE: f64 = 1e-4;

/// The cells peeled (0: none could be).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let peeled = peel_slivers(&mut run.mesh, run.query, run.options);
    if peeled == 0 {
        return Ok(0);
    }
    let again = untangle::improve_without_laplacian(
        &mut run.mesh,
        run.surface,
        run.query,
        run.options,
        run.progress,
    )?;
    let mut again = run.polish_from(again)?;
    again.flips.peeled += peeled;
    run.absorb(again);
    Ok(peeled)
}

/// Removes the boundary slivers ([`crate::fit::peel`]) among the nodes on Ω_s and the
/// nodes left in no cell; returns how many cells went.
pub(crate) fn peel_slivers(
    mesh: &mut VolumeMesh,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
) -> usize {
    mesh.mark_boundary();
    let boundary = mesh.boundary_mask();
    let tolerance = ON_SURFACE_TOLERANCE * report::diagonal(&mesh.points);
    let mut on_surface: Vec<bool> = mesh
        .points
        .par_iter()
        .zip(boundary.par_iter())
        .map(|(p, &b)| {
            b && query
                .closest_point(p)
                .is_some_and(|c| c.distance <= tolerance)
        })
        .collect();
    let peeled = peel::peel_boundary_slivers(mesh, &mut on_surface, options, &|p| {
        query.closest_point(p).map(|c| c.point)
    });
    if peeled > 0 {
        mesh.remove_orphan_nodes();
        mesh.mark_boundary();
    }
    peeled
}

//! `release`: the boundary nodes of the tangles sliding on Ω_s could not
//! undo let off it on a leash (see [`release_tangles`]).

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{report, untangle, FitOptions, SurfaceQuery};
use crate::mesh::VolumeMesh;
use crate::run::Progress;
use crate::surface::TriangleSurface;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The boundary nodes released.
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let (outcome, stats) = release_tangles(
        &mut run.mesh,
        run.surface,
        run.query,
        run.options,
        run.progress,
    )?;
    run.absorb(outcome);
    run.released = stats;
    Ok(stats.boundary_nodes.max(1))
}

/// What [`release_tangles`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Released {
    /// Rings of nodes around the tangles released in the last round (0: none was needed).
    pub rings: usize,
    /// How far from Ω_s they could go in it, as a share of their mean edge length.
    pub leash: f64,
    /// Boundary nodes allowed off Ω_s.
    pub boundary_nodes: usize,
    /// Of those, the ones that left it by more than [`RELEASED_TOLERANCE`] of the diagonal.
    pub off_surface: usize,
}

/// The rounds of [`release_tangles`]: how many rings of nodes around the
/// inverted cells are released, and how far from Ω_s (as a share of their
/// mean edge length) they may go. Short leashes first: a node off Ω_s costs
/// surface distance.
const RELEASE_ROUNDS: [(usize, f64); 3] = [(1, 0.3), (2, 0.3), (4, 0.3)];

/// A released boundary node farther than this share of Ω_s's diagonal from
/// Ω_s counts as having left it.
pub const RELEASED_TOLERANCE: f64 = 1e-4;

/// The second-to-last line of the stage, for tangles that sliding on Ω_s
/// could not undo: the boundary nodes of the inverted cells and of `k` rings
/// of nodes around them are released from Ω_s (on a leash) and the quality
/// stage runs again, with growing `k` and leash ([`RELEASE_ROUNDS`]). Where the surface folds
/// within a cell, a node held on Ω_s has nowhere to go; freed, it needs only
/// a small step off Ω_s, where [`hold_back`] would return a whole region
/// (on the 50k-node cortex: the whole mesh) part of the way to the octree's
/// staircase.
pub(crate) fn release_tangles(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<(report::QualityOutcome, Released), FitError> {
    let neighbours = crate::fit::topology::node_neighbours(mesh);
    let boundary = mesh.boundary_mask();
    let mut out = Released::default();
    let mut outcome = report::QualityOutcome::default();
    for (rings, leash) in RELEASE_ROUNDS {
        let inverted = report::inverted_cells(mesh);
        if inverted.is_empty() {
            break;
        }
        let mut free = vec![false; mesh.points.len()];
        let mut front: Vec<u32> = inverted
            .iter()
            .flat_map(|&c| mesh.cells[c].nodes().iter().copied())
            .collect();
        for &v in &front {
            free[v as usize] = true;
        }
        for _ in 0..rings {
            let mut next = Vec::new();
            for &v in &front {
                for &w in &neighbours[v as usize] {
                    if !free[w as usize] {
                        free[w as usize] = true;
                        next.push(w);
                    }
                }
            }
            front = next;
        }
        let released_boundary = (0..free.len()).filter(|&v| free[v] && boundary[v]).count();
        outcome =
            untangle::improve_releasing(mesh, surface, query, options, progress, &free, leash)?;
        out.rings = rings;
        out.leash = leash;
        out.boundary_nodes = out.boundary_nodes.max(released_boundary);
    }
    let tolerance = RELEASED_TOLERANCE * report::diagonal(&surface.vertices);
    let off_surface = |mesh: &VolumeMesh| -> Vec<usize> {
        (0..mesh.points.len())
            .into_par_iter()
            .filter(|&v| boundary[v])
            .filter(|&v| {
                query
                    .closest_point(&mesh.points[v])
                    .is_some_and(|c| c.distance > tolerance)
            })
            .collect()
    };
    let mut away = off_surface(mesh);
    if !away.is_empty() {
        return_to_surface(mesh, query, &away, options);
        away = off_surface(mesh);
        let mut free = vec![false; mesh.points.len()];
        for &v in &away {
            free[v] = true;
        }
        outcome =
            untangle::improve_releasing(mesh, surface, query, options, progress, &free, out.leash)?;
        away = off_surface(mesh);
    }
    out.off_surface = away.len();
    Ok((outcome, out))
}

/// The fewest cell quality a node's return to Ω_s may leave around it.
const RETURN_FLOOR: f64 = 0.05;

/// Moves the released nodes back to Ω_s as far as their cells allow: each
/// node (in index order, one at a time, so the result does not depend on
/// the thread count) tries its closest point, then half and a quarter of
/// the way, and takes the first that keeps every cell around it above
/// [`RETURN_FLOOR`] or its present minimum, whichever is lower; repeated
/// while nodes move, a few rounds. Being on Ω_s is worth more than quality
/// above the floor, which the quality stage afterwards raises again.
fn return_to_surface(
    mesh: &mut VolumeMesh,
    query: &dyn SurfaceQuery,
    nodes: &[usize],
    options: &FitOptions,
) {
    let node_cells = mesh.node_cells();
    let local_min = |mesh: &VolumeMesh, v: usize| {
        crate::fit::measure::local_min_quality(mesh, &node_cells, v as u32, options)
    };
    for _ in 0..4 {
        let mut moved = 0;
        for &v in nodes {
            let start = mesh.points[v];
            let Some(target) = query.closest_point(&start) else {
                continue;
            };
            if target.distance == 0.0 {
                continue;
            }
            let floor = local_min(mesh, v).min(RETURN_FLOOR);
            for t in [1.0, 0.5, 0.25] {
                mesh.points[v] = start + (target.point - start) * t;
                if local_min(mesh, v) > floor {
                    moved += 1;
                    break;
                }
                mesh.points[v] = start;
            }
        }
        if moved == 0 {
            break;
        }
    }
}

//! `hold_back`: the last line of the split method (see [`hold_back`]).

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{report, FitOptions};
use crate::mesh::VolumeMesh;
use crate::run::Progress;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The nodes held back, then relocation.
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    if run.prepared_points.len() != run.mesh.points.len() {
        // The connectivity changed since the preparation (flips kept): no
        // walk from the prepared positions is possible.
        return Ok(0);
    }
    let held = hold_back(
        &mut run.mesh,
        &run.prepared_points,
        run.options,
        run.progress,
    )?;
    run.held_back = held;
    let outcome = run.relocate()?;
    run.absorb(outcome);
    Ok(held.nodes.max(1))
}

/// What [`hold_back`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeldBack {
    /// Nodes returned part of the way to where the octree put them.
    pub nodes: usize,
    /// Of those, nodes of the mesh boundary: no longer on Ω_s.
    pub boundary_nodes: usize,
    /// The share of its fitted displacement each of them kept (the smallest over the regions).
    pub min_fraction_kept: f64,
}

/// The steps of the walk from the prepared mesh to the fitted one in
/// [`hold_back`]: every node may stop at any k/HOLD_BACK_STEPS of its move.
const HOLD_BACK_STEPS: usize = 20;

/// The least quality (as a share of the target scaled Jacobian) a step of
/// [`hold_back`] may leave a cell with.
const HOLD_BACK_MIN_QUALITY: f64 = 0.6;

/// The last line of the stage, for cells the quality stage and the repair
/// engine could not untangle (typically a boundary coarse against the
/// surface's folds). The mesh walks from the prepared positions (valid by
/// construction) to the fitted ones in [`HOLD_BACK_STEPS`] steps, one node at
/// a time free to stop: at each step every node not yet arrived takes the
/// next step of its own straight path; the nodes of a cell that this made
/// inverted go back to where they were (repeated until no touched cell is
/// inverted, which ends, at worst with the step undone) and try again at the
/// next step, when their neighbours may have made room. The mesh stays valid
/// throughout, and only the nodes whose own cells cannot follow are held
/// back, each by as little as the steps allow: where a tangle is local the
/// rest of the fit is kept whole. (An earlier version returned whole
/// regions, graded by rings, to a common fraction: on the cortex it held
/// back tens of thousands of nodes for a few hundred inverted cells.)
///
/// The price is boundary nodes off Ω_s, which the report counts and the
/// distance figures show. Deterministic: the order of the reverts does not
/// depend on the thread count.
pub(crate) fn hold_back(
    mesh: &mut VolumeMesh,
    prepared: &[crate::mesh::Point],
    options: &FitOptions,
    progress: &Progress,
) -> Result<HeldBack, FitError> {
    let node_cells = mesh.node_cells();
    let n = mesh.points.len();
    let fitted = mesh.points.clone();
    // A non-finite fitted position (seen from the repair engine) has no
    // path to walk: such a node stays where the preparation put it.
    let finite: Vec<bool> = fitted
        .iter()
        .map(|p| p.coords.iter().all(|c| c.is_finite()))
        .collect();
    let mut steps_taken = vec![0usize; n];
    for v in 0..n {
        if fitted[v] == prepared[v] {
            steps_taken[v] = HOLD_BACK_STEPS;
        }
    }
    mesh.points.copy_from_slice(prepared);
    // A step may not take a cell below this quality (nor below the quality
    // it had in the prepared mesh, if that was lower): the quality stage
    // after the walk cannot lift a cell whose nodes the walk pinned flat.
    let floor: Vec<f64> = (0..mesh.cells.len())
        .into_par_iter()
        .map(|c| {
            let cell = &mesh.cells[c];
            let q = crate::fit::measure::cell_quality(
                cell.kind,
                mesh.cell_points(cell).points(),
                options,
            );
            q.min(HOLD_BACK_MIN_QUALITY * options.min_scaled_jacobian)
        })
        .collect();
    let below_floor = |mesh: &VolumeMesh, c: u32| {
        let cell = &mesh.cells[c as usize];
        crate::fit::measure::cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
            < floor[c as usize]
            || crate::quality::jacobian::is_inverted(cell.kind, mesh.cell_points(cell).points())
    };
    let at_step = |v: usize, k: usize| {
        if k >= HOLD_BACK_STEPS {
            fitted[v]
        } else {
            prepared[v] + (fitted[v] - prepared[v]) * (k as f64 / HOLD_BACK_STEPS as f64)
        }
    };
    if !report::inverted_cells(mesh).is_empty() {
        return Err(FitError::PreparedInverted);
    }
    // The walk needs as many rounds as steps, plus a few for nodes that
    // were held up and catch up once their neighbours have moved.
    for _round in 0..2 * HOLD_BACK_STEPS {
        progress.checkpoint()?;
        let movers: Vec<u32> = (0..n as u32)
            .filter(|&v| steps_taken[v as usize] < HOLD_BACK_STEPS && finite[v as usize])
            .collect();
        if movers.is_empty() {
            break;
        }
        let mut moved = vec![false; n];
        for &v in &movers {
            let v = v as usize;
            mesh.points[v] = at_step(v, steps_taken[v] + 1);
            moved[v] = true;
        }
        let mut cells: Vec<u32> = movers
            .iter()
            .flat_map(|&v| node_cells.of(v).iter().copied())
            .collect();
        cells.sort_unstable();
        cells.dedup();
        loop {
            let bad: Vec<u32> = cells
                .par_iter()
                .copied()
                .filter(|&c| below_floor(mesh, c))
                .collect();
            if bad.is_empty() {
                break;
            }
            // Undo this step at every moved node of the inverted cells; the
            // cells they share are the next ones to look at.
            let mut undone: Vec<u32> = bad
                .iter()
                .flat_map(|&c| mesh.cells[c as usize].nodes().iter().copied())
                .filter(|&v| moved[v as usize])
                .collect();
            undone.sort_unstable();
            undone.dedup();
            if undone.is_empty() {
                // Every node of an inverted cell is where the previous,
                // valid, step left it: cannot happen unless that step was not.
                return Err(FitError::HoldBackInverted);
            }
            for &v in &undone {
                let v = v as usize;
                mesh.points[v] = at_step(v, steps_taken[v]);
                moved[v] = false;
            }
            cells = undone
                .iter()
                .flat_map(|&v| node_cells.of(v).iter().copied())
                .collect();
            cells.sort_unstable();
            cells.dedup();
        }
        let mut advanced = 0;
        for &v in &movers {
            if moved[v as usize] {
                steps_taken[v as usize] += 1;
                advanced += 1;
            }
        }
        if advanced == 0 {
            break;
        }
    }
    mesh.mark_boundary();
    let boundary = mesh.boundary_mask();
    let held: Vec<usize> = (0..n)
        .filter(|&v| steps_taken[v] < HOLD_BACK_STEPS || !finite[v])
        .collect();
    Ok(HeldBack {
        nodes: held.len(),
        boundary_nodes: held.iter().filter(|&&v| boundary[v]).count(),
        min_fraction_kept: held
            .iter()
            .map(|&v| steps_taken[v] as f64 / HOLD_BACK_STEPS as f64)
            .fold(1.0, f64::min),
    })
}

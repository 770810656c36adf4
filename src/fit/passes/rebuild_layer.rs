//! `rebuild_layer`: the buffer layer built again without the core cells
//! under the cells the quality stage left inverted, then relocated and
//! captured again.
//!
//! A tangle the relocation cannot undo sits where the core's boundary turns
//! too sharply for its pillars (two core nodes far apart projecting next to
//! each other, at a step between a big transition cell and small ones):
//! without the core cells there, and those sharing a node with them, the
//! layer stands on the smoother faces behind them.

use crate::fit::schedule::Run;
use crate::fit::FitError;
use crate::fit::{layer, report, TARGET_SPREAD_PASSES};

/// 1 when the layer was rebuilt, 0 when it could not be (no layer, or the
/// rebuilt mesh would exceed the node limit).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let inverted = report::inverted_cells(&run.mesh);
    let node_limit = run.node_limit;
    let Some(state) = run.layer.as_mut() else {
        return Ok(0);
    };
    let mut under = vec![false; state.source.mesh.points.len()];
    for &c in &inverted {
        for &n in state.source.mesh.cells[state.origin[c] as usize].nodes() {
            under[n as usize] = true;
        }
    }
    for (c, cell) in state.source.mesh.cells.iter().enumerate() {
        if cell.nodes().iter().any(|&n| under[n as usize]) {
            state.excluded[c] = true;
        }
    }
    let rebuilt = layer::build(
        &state.source,
        run.query,
        TARGET_SPREAD_PASSES,
        &state.excluded,
    )?;
    if rebuilt.mesh.points.len() > node_limit {
        return Ok(0);
    }
    let rebuilds = state.counts.rebuilds + 1;
    state.origin = rebuilt.origin;
    state.counts = layer::LayerCounts {
        rebuilds,
        ..rebuilt.counts
    };
    run.mesh = rebuilt.mesh;
    run.captured.clear();
    super::relocate::run(run)?;
    if report::inverted_cells(&run.mesh).is_empty() {
        super::capture::run(run)?;
    }
    Ok(1)
}

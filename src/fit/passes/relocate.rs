//! `relocate` and `relocate_few`: max-min node relocation
//! ([`crate::fit::untangle`]), boundary nodes sliding on Ω_s.

use crate::fit::schedule::Run;
use crate::fit::untangle;
use crate::fit::FitError;
use crate::fit::FitOptions;

/// The relocation sweeps of the split method before its first flips: past
/// them the relocation only nibbles at cells that need new connectivity,
/// which the first round of flips mends a hundred times faster. The final
/// minimum depends on the path chaotically (one sliver decides it); 4
/// sweeps did as well as 60 in 40% of the time, 6 and 8 worse at one
/// budget each (figures: docs/benchmarks.md, "Figures behind code comments").
pub(crate) const SWEEPS_BEFORE_FLIPS: usize = 4;

/// Relocation with the options' budget of sweeps; the nodes moved.
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let outcome = run.relocate()?;
    let moved = outcome.relocations;
    run.absorb(outcome);
    Ok(moved.max(1))
}

/// Relocation for [`SWEEPS_BEFORE_FLIPS`] sweeps at most.
pub(crate) fn run_few(run: &mut Run) -> Result<usize, FitError> {
    let few = FitOptions {
        max_quality_sweeps: run.options.max_quality_sweeps.min(SWEEPS_BEFORE_FLIPS),
        ..run.options.clone()
    };
    let outcome = untangle::improve(&mut run.mesh, run.surface, run.query, &few, run.progress)?;
    let moved = outcome.relocations;
    run.absorb(outcome);
    Ok(moved.max(1))
}

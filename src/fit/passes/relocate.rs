//! `relocate` and `relocate_few`: max-min node relocation
//! ([`crate::fit::untangle`]), boundary nodes sliding on Ω_s.

use crate::fit::schedule::Run;
use crate::fit::untangle;
use crate::fit::FitError;
use crate::fit::FitOptions;

/// The relocation sweeps of the split method before its first flips: past
/// them the relocation only nibbles at cells that need new connectivity (on
/// the cortex at 60k nodes, sweeps 6–22 took 45k → 33k poor cells, the
/// first round of flips 33k → 329). The final minimum depends on the path
/// chaotically (one sliver decides it), but 4 sweeps left the cortex at
/// 0.250 / 0.237 / 0.250 / 0.250 / 0.250 / 0.223 (3.7k / 10k / 17k / 30k /
/// 50k / 60k nodes) in 40% of the time of 60 sweeps (0.250 / – / 0.222 / –
/// / 0.250 / 0.222); 6 and 8 sweeps each left one budget near 0.17–0.21.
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

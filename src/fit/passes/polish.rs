//! `polish`: flips and relocation on the cells below the target
//! ([`crate::fit::flip::improve_with_flips`]), the minimum never falling.

use crate::fit::schedule::Run;
use crate::fit::FitError;

/// The flips made.
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    let before = run.quality();
    let flips_before = before.flips;
    let outcome = run.polish_from(before)?;
    let f = outcome.flips;
    let work = (f.two_three + f.three_two + f.edge_removals + f.boundary + f.collapses)
        .saturating_sub(
            flips_before.two_three
                + flips_before.three_two
                + flips_before.edge_removals
                + flips_before.boundary
                + flips_before.collapses,
        );
    run.quality = Some(outcome);
    Ok(work.max(1))
}

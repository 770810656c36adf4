//! `full_relocation_flips`: relocation with the whole budget of sweeps from
//! the fitted positions (the few sweeps before the flips were not enough: a
//! plate thinner than the cells), then the flips.

use crate::fit::schedule::Run;
use crate::fit::FitError;

/// What the flips did (0 when the options allow no more sweeps than the
/// first relocation had, or the flips left the mesh tangled).
pub(crate) fn run(run: &mut Run) -> Result<usize, FitError> {
    if run.options.max_quality_sweeps <= super::relocate::SWEEPS_BEFORE_FLIPS
        || run.fitted_points.len() != run.mesh.points.len()
    {
        return Ok(0);
    }
    run.mesh.points.clone_from(&run.fitted_points);
    let outcome = run.relocate()?;
    run.quality = Some(outcome);
    super::flips::run(run, false)
}

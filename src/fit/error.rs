//! Why the fitting stage could not give a valid mesh.

use crate::mesh::TopologyError;
use crate::repair::RepairError;
use crate::run::Cancelled;

use super::layer::LayerError;

/// The fitting stage's failures, each with its cause kept typed.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("invalid fitting option {field}: {message}")]
    InvalidOption {
        field: &'static str,
        message: String,
    },
    /// The surface to fit has no triangles.
    #[error("the surface to fit has no triangles")]
    EmptySurface,
    /// The mesh handed to the stage is not a valid volume mesh.
    #[error(transparent)]
    InvalidMesh(#[from] TopologyError),
    /// No buffer layer could be built ([`super::layer`]).
    #[error("surface fitting: {0}")]
    Layer(#[from] LayerError),
    /// The relaxation's conjugate gradients met a direction of zero or
    /// negative curvature (thesis 5.2.2's stiffness matrix is SPD unless a
    /// model element is degenerate).
    #[error("relaxation: the stiffness matrix is not positive definite (pᵀAp = {curvature:e} at iteration {iteration})")]
    NotPositiveDefinite { curvature: f64, iteration: usize },
    #[error("relaxation: conjugate gradients did not converge in {iterations} iterations")]
    NotConverged { iterations: usize },
    /// The hold-back walk needs a valid mesh to start from.
    #[error("surface fitting: the prepared mesh has an inverted cell")]
    PreparedInverted,
    /// The hold-back walk's previous step was not valid: a broken invariant.
    #[error("surface fitting: holding back left a cell inverted")]
    HoldBackInverted,
    /// The registration repair engine, run as the quality stage's second
    /// line, refused the mesh.
    #[error("repair after fitting: {0}")]
    Repair(RepairError),
    /// Every pass of the quality schedule ran and some cells stay inverted.
    #[error("surface fitting left {count} inverted cell(s) (first: cell {first}, a {kind}) that the quality stage could not untangle")]
    Inverted {
        count: usize,
        first: usize,
        kind: &'static str,
    },
    #[error("the job was cancelled")]
    Cancelled,
}

impl From<Cancelled> for FitError {
    fn from(_: Cancelled) -> Self {
        FitError::Cancelled
    }
}

impl From<RepairError> for FitError {
    fn from(e: RepairError) -> Self {
        match e {
            RepairError::Cancelled => FitError::Cancelled,
            other => FitError::Repair(other),
        }
    }
}

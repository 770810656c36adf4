//! The octree mesher (thesis 3.3, algorithm 4, appendix A): an octree over
//! the bounding box of Ω_s refined in the regions of interest under a hard
//! node budget, balanced to 1-irregular, turned into a conforming
//! mixed-element mesh by the transition templates.
//!
//! - [`lattice`]: integer lattice, octant and node keys (appendix A);
//! - [`tree`]: the linear octree and the split rules of table 3.1;
//! - [`balance`]: 1-irregular balancing with a worklist (algorithm 4);
//! - [`finalize`]: kept leaves, manifold repair, hanging patterns;
//! - [`refine`]: background level and budgeted RoI refinement (3.3.4);
//! - [`surface_refine`]: surface-feature refinement before the RoI (our addition, see there);
//! - [`assemble`]: transition templates per leaf, the [`crate::mesh::VolumeMesh`] (3.3.5);
//! - [`removal`]: template cells entirely outside Ω removed, boundary kept manifold.

pub mod assemble;
pub mod balance;
pub mod finalize;
pub mod lattice;
pub mod refine;
pub mod removal;
pub mod surface_refine;
pub mod tree;

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_mesh;

pub use lattice::{Lattice, Octant, LATTICE, MAX_LEVEL};

use crate::run::Cancelled;
use crate::transition::TransitionError;

/// Why the octree stages (refinement, balance, transitions) could not give a mesh.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OctreeError {
    #[error("a node budget of {budget} is below the {minimum} nodes the coarsest faithful mesh of this domain needs")]
    BudgetTooSmall { budget: usize, minimum: usize },
    #[error("a background level of {level} leaves at least {minimum} cells inside the domain, more than the node budget of {budget}: choose a coarser options.background_level")]
    LevelTooFine {
        level: u32,
        budget: usize,
        minimum: usize,
    },
    /// A leaf's hanging nodes form a pattern no template fills (the
    /// balance let a 2-irregular leaf through).
    #[error("octant at {origin:?} level {level}: transition refused: {reason}")]
    TransitionRefused {
        origin: [u32; 3],
        level: u8,
        reason: TransitionError,
    },
    #[error("octant at {origin:?} level {level}: a template point is not a node")]
    TemplatePointMissing { origin: [u32; 3], level: u8 },
    #[error("the job was cancelled")]
    Cancelled,
}

impl From<Cancelled> for OctreeError {
    fn from(_: Cancelled) -> Self {
        OctreeError::Cancelled
    }
}
pub use refine::{refine, Refined, StageFigures};
pub use tree::{Class, Domain, LeafInfo, Tree};

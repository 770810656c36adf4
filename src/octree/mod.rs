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
pub(crate) mod test_shapes;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_mesh;

pub use lattice::{Lattice, Octant, LATTICE, MAX_LEVEL};
pub use refine::{refine, Refined, StageFigures};
pub use tree::{Class, Domain, LeafInfo, Tree};

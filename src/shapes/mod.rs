//! Analytic shapes built in code for the tests, benches and examples: closed
//! outward triangle surfaces with known volumes, implicit shapes with their
//! surfaces, and hexahedral lattice meshes.
//!
//! The project's tests never depend on files outside the repository; every
//! test and bench builds its input here. The module sits just above
//! [`crate::surface`] and imports only [`crate::mesh`] and [`crate::surface`].
//!
//! - [`surfaces`] (re-exported here): triangle surfaces — spheres
//!   ([`icosphere`], [`uv_sphere`], [`star_sphere`], [`octahedron_sphere`]),
//!   tori, boxes, a plate with a hole, two bodies, folded phantoms.
//! - [`implicit`]: a signed function with its triangulation ([`implicit::Shape`]),
//!   what the fitting's tests measure distances against.
//! - [`lattices`] (re-exported here): hexahedral lattice meshes, whole blocks
//!   or the cells around an implicit shape.
//!
//! Where two builders give nearly the same shape (for example [`torus`] and
//! [`torus_48x24`]) both are kept because the tests' expected figures depend
//! on the exact vertices and triangle order; their doc comments say how they
//! differ.

pub mod implicit;
pub mod lattices;
pub mod surfaces;

pub use lattices::{lattice_around, lattice_block, lattice_mesh};
pub use surfaces::*;

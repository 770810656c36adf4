//! roimesh: region-of-interest octree meshing of organ surfaces and repair of
//! registered meshes, after F. Lobos, *Generation of FE meshes focused on a
//! particular region* (PhD thesis, 2009).
//!
//! The modules follow the pipeline and data flows one way:
//! [`surface`] (input triangles, validation, spatial queries) → [`roi`] →
//! [`octree`] (refine, balance) → [`transition`] (templates) → [`fit`]
//! (surface representation) → [`repair`] → [`quality`] (measures, report) →
//! [`io`] (formats). [`pipeline`] strings the stages together with progress and
//! cancellation; [`service`] (HTTP jobs) sits on top and nothing below knows it.
//! [`shapes`] builds the analytic test shapes (just above `surface`) that the
//! tests, benches and examples mesh.

pub mod fit;
pub mod io;
pub mod labels;
pub mod mesh;
pub mod octree;
pub mod pipeline;
pub mod quality;
pub mod repair;
pub mod roi;
pub mod run;
pub mod service;
pub mod shapes;
pub mod surface;
pub mod transition;

pub use mesh::{Cell, CellKind, CellTags, Point, Region, VolumeMesh};

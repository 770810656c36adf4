//! The passes of the quality stage, one file each, named as the report
//! names them; [`super::schedule`] runs them. Each takes the stage's
//! [`Run`](super::schedule::Run) and returns how much work it did (0: none,
//! which ends a repeated step).

pub(crate) mod capture;
pub(crate) mod edge_splits;
pub(crate) mod flips;
pub(crate) mod full_relocation;
pub(crate) mod hold_back;
pub(crate) mod peel;
pub(crate) mod polish;
pub(crate) mod rebuild_layer;
pub(crate) mod release;
pub(crate) mod relocate;
pub(crate) mod repair_engine;

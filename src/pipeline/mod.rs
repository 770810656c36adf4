//! Strings the stages together: surface → RoI → octree → balance → transitions
//! → fitting → quality, with progress and cancellation.

pub mod progress;

pub use progress::{CancelToken, Cancelled, Progress};

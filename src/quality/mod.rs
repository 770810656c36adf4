//! Quality measures of mixed-element meshes (thesis 1.3, 2.3.4, 3.2.1, 3.2.2,
//! 3.3.6, table 4.1) and Verdict's scaled Jacobian.
//!
//! One file per measure; [`cell`] evaluates them all for every cell and [`report`]
//! aggregates them into the [`QualityReport`] that `roimesh quality` prints and jobs serve.

pub mod aspect_ratio;
pub mod cell;
pub mod jacobian;
pub mod report;
pub mod scaled_jacobian;
pub mod volume;
pub mod warping;

pub use cell::{evaluate_cell, evaluate_cells, CellClass, CellQuality, DEFAULT_POOR_THRESHOLD};
pub use report::QualityReport;

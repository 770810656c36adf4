//! Quality measures of mixed-element meshes (thesis 1.3, 2.3.4, 3.2.1, 3.2.2,
//! 3.3.6, table 4.1) and Verdict's scaled Jacobian.

pub mod jacobian;
pub mod warping;

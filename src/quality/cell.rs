//! Every measure of one cell, and of all cells in parallel.

use crate::mesh::{CellKind, Point, VolumeMesh};
use crate::quality::aspect_ratio::aspect_ratio;
use crate::quality::jacobian::{corner_determinants, ratio_from_determinants};
use crate::quality::scaled_jacobian::scaled_jacobian;
use crate::quality::volume::cell_volume;
use crate::quality::warping::worst_warping_factor;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The Jacobian ratio at or above which a valid cell is poor: ANSYS' limit (3.2.1).
pub const DEFAULT_POOR_THRESHOLD: f64 = 30.0;

/// Table 4.1's classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CellClass {
    /// det J ≤ 0 at some corner (Jacobian ratio negative).
    Invalid,
    /// Valid, Jacobian ratio ≥ the threshold ("bad quality").
    Poor,
    /// Valid, Jacobian ratio below the threshold.
    Good,
}

/// The measures of one cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellQuality {
    pub kind: CellKind,
    /// Signed volume (exact; see [`crate::quality::volume`]).
    pub volume: f64,
    /// The smallest corner det J (3.2.1); ≤ 0 means invalid.
    pub min_det_j: f64,
    /// The cell's Jacobian ratio ([`crate::quality::jacobian::cell_jacobian_ratio`]).
    pub jacobian_ratio: f64,
    /// Verdict's scaled Jacobian ([`crate::quality::scaled_jacobian`]).
    pub scaled_jacobian: f64,
    /// The ARC of 3.3.6 ([`crate::quality::aspect_ratio`]).
    pub aspect_ratio: f64,
    /// The largest warping factor of its quadrilateral faces; 0 for tetrahedra.
    pub worst_warping_factor: f64,
    pub class: CellClass,
}

/// Evaluates one cell. `threshold` is the poor-quality Jacobian ratio (table 4.1: 30).
pub fn evaluate_cell(kind: CellKind, pts: &[Point], threshold: f64) -> CellQuality {
    let dets = corner_determinants(kind, pts);
    let min_det_j = dets.min();
    let jacobian_ratio = ratio_from_determinants(&dets);
    let class = if min_det_j <= 0.0 {
        CellClass::Invalid
    } else if jacobian_ratio >= threshold {
        CellClass::Poor
    } else {
        CellClass::Good
    };
    CellQuality {
        kind,
        volume: cell_volume(kind, pts),
        min_det_j,
        jacobian_ratio,
        scaled_jacobian: scaled_jacobian(kind, pts),
        aspect_ratio: aspect_ratio(kind, pts),
        worst_warping_factor: worst_warping_factor(kind, pts),
        class,
    }
}

/// Evaluates every cell of `mesh` in parallel; the result is in cell order and does not
/// depend on the number of threads (each cell is computed on its own).
///
/// The mesh's node indices must be in range, as [`VolumeMesh::check_topology`] ensures
/// (every reader calls it); an index out of range panics.
pub fn evaluate_cells(mesh: &VolumeMesh, threshold: f64) -> Vec<CellQuality> {
    mesh.cells
        .par_iter()
        .map(|cell| {
            let corners = mesh.cell_points(cell);
            evaluate_cell(cell.kind, corners.points(), threshold)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::jacobian::tests::{cube_side_2, reference_cells};

    #[test]
    fn ideal_cells_are_good_and_inverted_ones_invalid() {
        for (kind, pts) in reference_cells() {
            let q = evaluate_cell(kind, &pts, DEFAULT_POOR_THRESHOLD);
            assert_eq!(q.class, CellClass::Good, "{kind:?}");
            assert!(q.volume > 0.0);
            let mirrored: Vec<Point> = pts.iter().map(|p| Point::new(p.x, p.y, -p.z)).collect();
            let q = evaluate_cell(kind, &mirrored, DEFAULT_POOR_THRESHOLD);
            assert_eq!(q.class, CellClass::Invalid, "{kind:?}");
            assert!(q.jacobian_ratio < 0.0);
        }
    }

    #[test]
    fn figure_3_4_threshold_separates_poor_from_good() {
        // Figure 3.3's cube with A at a just above 1/3: Jac_A = 2/(3a − 1). Put it at 29.94
        // (figure 3.4's 29.9401 is acceptable) and at 30.
        let at_ratio = |r: f64| {
            let a = (2.0 / r + 1.0) / 3.0;
            let mut pts = cube_side_2();
            pts[6] = Point::new(a, a, a);
            evaluate_cell(CellKind::Hexahedron, &pts, DEFAULT_POOR_THRESHOLD)
        };
        let ok = at_ratio(29.9401);
        assert!((ok.jacobian_ratio - 29.9401).abs() < 1e-9);
        assert_eq!(ok.class, CellClass::Good);
        assert_eq!(at_ratio(30.5).class, CellClass::Poor);
    }

    use proptest::prelude::*;

    #[test]
    fn collapsed_cells_are_invalid_without_nan() {
        for kind in CellKind::ALL {
            let pts = vec![Point::new(1.0, 2.0, 3.0); kind.node_count()];
            let q = evaluate_cell(kind, &pts, DEFAULT_POOR_THRESHOLD);
            assert_eq!(q.class, CellClass::Invalid, "{kind:?}");
            assert_eq!(q.volume, 0.0);
            assert_eq!(q.jacobian_ratio, f64::NEG_INFINITY);
            assert_eq!(q.aspect_ratio, f64::INFINITY);
            for v in [q.scaled_jacobian, q.worst_warping_factor, q.min_det_j] {
                assert!(!v.is_nan(), "{kind:?}: {q:?}");
            }
        }
    }

    proptest! {
        /// Every measure but volume is invariant under rotation, uniform scaling and
        /// translation; volume scales with s³ and det J with s³ too.
        #[test]
        fn measures_are_similarity_invariant(
            kind_index in 0usize..4,
            jitter in proptest::collection::vec(-0.2f64..0.2, 24),
            axis in proptest::collection::vec(-1.0f64..1.0, 3),
            angle in 0.0f64..std::f64::consts::TAU,
            scale in 0.01f64..100.0,
            shift in proptest::collection::vec(-1e3f64..1e3, 3),
        ) {
            let (kind, mut pts) = reference_cells()[kind_index].clone();
            for (i, q) in pts.iter_mut().enumerate() {
                q.coords += nalgebra::Vector3::new(jitter[3 * i], jitter[3 * i + 1], jitter[3 * i + 2]);
            }
            let axis = nalgebra::Vector3::new(axis[0], axis[1], axis[2] + 1e-3);
            let rotation = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
            let shift = nalgebra::Vector3::new(shift[0], shift[1], shift[2]);
            let moved: Vec<Point> = pts.iter().map(|q| Point::from(rotation * q.coords * scale + shift)).collect();
            let a = evaluate_cell(kind, &pts, DEFAULT_POOR_THRESHOLD);
            let b = evaluate_cell(kind, &moved, DEFAULT_POOR_THRESHOLD);
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-7 * x.abs().max(1.0);
            prop_assert_eq!(a.class, b.class);
            prop_assert!(close(a.scaled_jacobian, b.scaled_jacobian), "{} {}", a.scaled_jacobian, b.scaled_jacobian);
            prop_assert!(close(a.jacobian_ratio, b.jacobian_ratio));
            prop_assert!(close(a.aspect_ratio, b.aspect_ratio));
            prop_assert!(close(a.worst_warping_factor, b.worst_warping_factor));
            prop_assert!(close(a.volume * scale.powi(3), b.volume));
            prop_assert!(close(a.min_det_j * scale.powi(3), b.min_det_j));
        }
    }
}

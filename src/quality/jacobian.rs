//! Corner Jacobian determinants (thesis 2.3.4 and 3.2.1).
//!
//! At a corner A of a cell, det J(A) is the triple product of the three cell
//! edges leaving A, ordered so that a valid cell gives a positive value: the
//! signed distance of A to the plane of its neighbours B, C, D (figure 3.2),
//! scaled by the area they span. A cell is invalid when any corner value is ≤ 0.
//!
//! The pyramid's apex has four edges, not three. We evaluate it as the apex
//! of a pyramid degenerated from a hexahedron evaluates at the cell centre:
//! the base's two principal axes (midpoint of edge 1-2 minus midpoint of edge
//! 3-0, and of 2-3 minus 0-1) and the vector from the base centroid to the
//! apex. A regular pyramid then has the same value at all five corners (a
//! Jacobian ratio of 1, the thesis' "perfect element"), and the apex value
//! turns negative exactly when the apex crosses the base's mean plane.

use crate::mesh::{CellKind, Point};
use nalgebra::Vector3;

/// For each corner: the three neighbours (local indices) whose edge vectors,
/// in this order, give a positive triple product in a valid cell.
pub fn corner_neighbours(kind: CellKind) -> &'static [[usize; 3]] {
    match kind {
        CellKind::Tetrahedron => &[[1, 2, 3], [2, 0, 3], [0, 1, 3], [0, 2, 1]],
        // The apex (4) is handled separately; see the module comment.
        CellKind::Pyramid => &[[1, 3, 4], [2, 0, 4], [3, 1, 4], [0, 2, 4]],
        CellKind::Prism => &[
            [1, 2, 3],
            [2, 0, 4],
            [0, 1, 5],
            [5, 4, 0],
            [3, 5, 1],
            [4, 3, 2],
        ],
        CellKind::Hexahedron => &[
            [1, 3, 4],
            [2, 0, 5],
            [3, 1, 6],
            [0, 2, 7],
            [7, 5, 0],
            [4, 6, 1],
            [5, 7, 2],
            [6, 4, 3],
        ],
    }
}

#[inline]
fn triple(a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>) -> f64 {
    a.dot(&b.cross(&c))
}

/// det J at corner `corner` of a cell with corner positions `pts` (VTK order).
#[inline]
pub fn corner_determinant(kind: CellKind, pts: &[Point], corner: usize) -> f64 {
    if kind == CellKind::Pyramid && corner == 4 {
        let axis_u = ((pts[1].coords + pts[2].coords) - (pts[3].coords + pts[0].coords)) * 0.5;
        let axis_v = ((pts[2].coords + pts[3].coords) - (pts[0].coords + pts[1].coords)) * 0.5;
        let centroid = (pts[0].coords + pts[1].coords + pts[2].coords + pts[3].coords) * 0.25;
        return triple(axis_u, axis_v, pts[4].coords - centroid);
    }
    let [b, c, d] = corner_neighbours(kind)[corner];
    let a = pts[corner];
    triple(pts[b] - a, pts[c] - a, pts[d] - a)
}

/// det J at every corner, in node order. The result holds `kind.node_count()` values.
#[inline]
pub fn corner_determinants(kind: CellKind, pts: &[Point]) -> CornerValues {
    let mut values = [0.0; 8];
    for (corner, v) in values.iter_mut().enumerate().take(kind.node_count()) {
        *v = corner_determinant(kind, pts, corner);
    }
    CornerValues {
        len: kind.node_count() as u8,
        values,
    }
}

/// One value per corner of a cell (at most eight).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CornerValues {
    len: u8,
    values: [f64; 8],
}

impl CornerValues {
    #[inline]
    pub fn as_slice(&self) -> &[f64] {
        &self.values[..self.len as usize]
    }
    #[inline]
    pub fn min(&self) -> f64 {
        self.as_slice()
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
    }
    #[inline]
    pub fn max(&self) -> f64 {
        self.as_slice()
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// A cell is invalid when det J ≤ 0 at any corner (thesis 1.3.2, 3.2.1).
/// A corner whose det J is not a finite number (a node at a non-finite
/// position) counts as invalid too: `min` would skip a NaN.
#[inline]
pub fn is_inverted(kind: CellKind, pts: &[Point]) -> bool {
    corner_determinants(kind, pts)
        .as_slice()
        .iter()
        .any(|&d| !(d.is_finite() && d > 0.0))
}

/// The Jacobian ratio at each corner, det J_max / det J_i (thesis 3.2.1).
///
/// Negative where det J_i < 0, as the thesis plots it (figure 3.3, right);
/// +∞ where det J_i = 0. The worst corner of a cell is the one with the
/// largest positive ratio when the cell is valid, any negative one when not.
#[inline]
pub fn jacobian_ratios(kind: CellKind, pts: &[Point]) -> CornerValues {
    let dets = corner_determinants(kind, pts);
    let max = dets.max();
    let mut out = dets;
    for v in out.values.iter_mut().take(kind.node_count()) {
        *v = if *v == 0.0 { f64::INFINITY } else { max / *v };
    }
    out
}

/// The cell's Jacobian ratio: its worst corner (thesis 3.2.1, tables 4.2–4.7).
///
/// - Valid cell (every det J_i > 0): the largest corner ratio, det J_max / det J_min ≥ 1.
/// - Invalid cell with some positive corner: the most negative corner ratio
///   det J_max / det J_i over the corners with det J_i < 0 (−∞ if some det J_i = 0).
///   In figure 3.3 only the moved corner turns negative, and this is its ratio.
/// - No positive corner at all (a fully inverted or flat cell): det J_max / det J_i would
///   be positive, hiding the invalidity, so the ratio is −∞.
///
/// So the ratio is negative exactly when the cell is invalid, as table 4.1 classifies
/// ("invalid: det J negative, Jac ratio negative").
pub fn cell_jacobian_ratio(kind: CellKind, pts: &[Point]) -> f64 {
    ratio_from_determinants(&corner_determinants(kind, pts))
}

/// [`cell_jacobian_ratio`] from already computed corner determinants.
pub fn ratio_from_determinants(dets: &CornerValues) -> f64 {
    let max = dets.max();
    let min = dets.min();
    if min > 0.0 {
        return max / min;
    }
    if max <= 0.0 {
        return f64::NEG_INFINITY;
    }
    dets.as_slice()
        .iter()
        .filter(|&&d| d <= 0.0)
        .map(|&d| if d == 0.0 { f64::NEG_INFINITY } else { max / d })
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    /// The cube of side 2 centred at 0 in VTK order; node 6 is (1,1,1), the thesis' node A.
    pub(crate) fn cube_side_2() -> Vec<Point> {
        vec![
            p(-1., -1., -1.),
            p(1., -1., -1.),
            p(1., 1., -1.),
            p(-1., 1., -1.),
            p(-1., -1., 1.),
            p(1., -1., 1.),
            p(1., 1., 1.),
            p(-1., 1., 1.),
        ]
    }

    /// Figure 3.3 with node A = (1,1,1) moved to (a,a,a).
    fn figure_3_3(a: f64) -> Vec<Point> {
        let mut pts = cube_side_2();
        pts[6] = p(a, a, a);
        pts
    }

    /// Reference cells of every kind with positive orientation in VTK order.
    pub(crate) fn reference_cells() -> Vec<(CellKind, Vec<Point>)> {
        let h = 3f64.sqrt() / 2.0;
        vec![
            (
                CellKind::Tetrahedron,
                vec![
                    p(0., 0., 0.),
                    p(1., 0., 0.),
                    p(0.5, h, 0.),
                    p(0.5, h / 3.0, (2.0f64 / 3.0).sqrt()),
                ],
            ),
            (
                CellKind::Pyramid,
                vec![
                    p(0., 0., 0.),
                    p(1., 0., 0.),
                    p(1., 1., 0.),
                    p(0., 1., 0.),
                    p(0.5, 0.5, 0.5),
                ],
            ),
            (
                CellKind::Prism,
                vec![
                    p(0., 0., 0.),
                    p(1., 0., 0.),
                    p(0.5, h, 0.),
                    p(0., 0., 1.),
                    p(1., 0., 1.),
                    p(0.5, h, 1.),
                ],
            ),
            (CellKind::Hexahedron, cube_side_2()),
        ]
    }

    #[test]
    fn moved_corner_of_figure_3_3_is_linear_in_a_and_vanishes_on_the_neighbours_plane() {
        // det J(A) = (B−A)·((C−A)×(D−A)) is affine in A; with B, C, D = (1,−1,1), (−1,1,1),
        // (1,1,−1) on the plane x+y+z = 1 it is 4·(3a − 1): zero at a = 1/3, 8 at a = 1.
        for i in 0..=380 {
            let a = -1.9 + 0.01 * i as f64;
            let dets = corner_determinants(CellKind::Hexahedron, &figure_3_3(a));
            let expected = 4.0 * (3.0 * a - 1.0);
            assert!(
                (dets.as_slice()[6] - expected).abs() < 1e-12,
                "a = {a}: det J(A) = {}",
                dets.as_slice()[6]
            );
            // The corners that do not touch A keep the undeformed value 2³ = 8 (3.2.1: det J(A)
            // "only depends on (and affects) the nodes connected to A").
            for corner in [0, 1, 3, 4] {
                assert_eq!(dets.as_slice()[corner], 8.0);
            }
            // Its three neighbours see A through one edge: 4(a + 1).
            for corner in [2, 5, 7] {
                assert!((dets.as_slice()[corner] - 4.0 * (a + 1.0)).abs() < 1e-12);
            }
        }
        let at_one = corner_determinants(CellKind::Hexahedron, &figure_3_3(1.0));
        assert_eq!(at_one.as_slice()[6], 8.0);
        assert_eq!(at_one.as_slice(), &[8.0; 8]);
    }

    #[test]
    fn a_node_at_a_non_finite_position_makes_its_cell_invalid() {
        assert!(!is_inverted(CellKind::Hexahedron, &cube_side_2()));
        for bad in [f64::NAN, f64::INFINITY] {
            let mut pts = cube_side_2();
            pts[6] = p(bad, 1.0, 1.0);
            assert!(is_inverted(CellKind::Hexahedron, &pts), "{bad}");
        }
    }

    #[test]
    fn figure_3_3_turns_invalid_exactly_when_a_crosses_one_third() {
        let eps = 1e-9;
        assert!(!is_inverted(
            CellKind::Hexahedron,
            &figure_3_3(1.0 / 3.0 + eps)
        ));
        assert!(is_inverted(CellKind::Hexahedron, &figure_3_3(1.0 / 3.0)));
        assert!(is_inverted(
            CellKind::Hexahedron,
            &figure_3_3(1.0 / 3.0 - eps)
        ));
        assert!(cell_jacobian_ratio(CellKind::Hexahedron, &figure_3_3(1.0 / 3.0 + eps)) > 1e8);
        assert!(cell_jacobian_ratio(CellKind::Hexahedron, &figure_3_3(1.0 / 3.0 - eps)) < -1e8);
    }

    #[test]
    fn jacobian_ratio_of_figure_3_3_as_plotted() {
        // Right panel of figure 3.3: Jac_A = det J_max / det J(A). For a < 1 the maximum is
        // an untouched corner (8), so Jac_A = 8 / (4(3a − 1)) = 2 / (3a − 1): negative below
        // a = 1/3, +∞ at it, decreasing to 1 at a = 1, and 1 beyond (A itself is the maximum).
        for i in 0..=380 {
            let a = -1.9 + 0.01 * i as f64;
            if (a - 1.0 / 3.0).abs() < 1e-6 {
                continue;
            }
            let ratios = jacobian_ratios(CellKind::Hexahedron, &figure_3_3(a));
            let expected = if a <= 1.0 { 2.0 / (3.0 * a - 1.0) } else { 1.0 };
            assert!(
                (ratios.as_slice()[6] - expected).abs() < 1e-9,
                "a = {a}: Jac_A = {}",
                ratios.as_slice()[6]
            );
        }
        // Exact points of the curve.
        let r = |a: f64| jacobian_ratios(CellKind::Hexahedron, &figure_3_3(a)).as_slice()[6];
        assert_eq!(r(1.0), 1.0);
        assert_eq!(r(-1.0), -0.5);
        assert!((r(0.5) - 4.0).abs() < 1e-12);
        assert!((r(-1.9) - 2.0 / (-6.7)).abs() < 1e-12);
        // The cell's worst ratio: for a > 1 the other corners lag behind A: (12a − 4) / 8.
        let cell = cell_jacobian_ratio(CellKind::Hexahedron, &figure_3_3(1.9));
        assert!((cell - (12.0 * 1.9 - 4.0) / 8.0).abs() < 1e-12);
        // For −1 < a < 1/3 only A is negative and the cell's ratio is its ratio.
        let cell = cell_jacobian_ratio(CellKind::Hexahedron, &figure_3_3(0.0));
        assert_eq!(cell, -2.0);
    }

    #[test]
    fn reference_cells_are_perfect_elements() {
        // 3.2.1: "a perfect element is achieved when all the nodes have the same det J".
        for (kind, pts) in reference_cells() {
            let dets = corner_determinants(kind, &pts);
            assert!(dets.min() > 0.0, "{kind:?} has a non-positive corner");
            assert!(
                (dets.max() / dets.min() - 1.0).abs() < 1e-12,
                "{kind:?}: corners {:?}",
                dets.as_slice()
            );
            assert!((cell_jacobian_ratio(kind, &pts) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn mirrored_cells_are_invalid_with_negative_ratio() {
        for (kind, pts) in reference_cells() {
            let mirrored: Vec<Point> = pts.iter().map(|q| p(q.x, q.y, -q.z)).collect();
            assert!(is_inverted(kind, &mirrored));
            assert_eq!(cell_jacobian_ratio(kind, &mirrored), f64::NEG_INFINITY);
        }
    }

    #[test]
    fn pyramid_apex_turns_negative_when_it_crosses_the_base() {
        let mut pts = reference_cells()[1].1.clone();
        for (h, sign) in [(0.3, 1.0), (1e-6, 1.0), (-1e-6, -1.0), (-0.4, -1.0)] {
            pts[4].z = h;
            let apex = corner_determinant(CellKind::Pyramid, &pts, 4);
            assert_eq!(apex.signum(), sign, "h = {h}");
            // For a unit base the apex value is the height itself.
            assert!((apex - h).abs() < 1e-15);
        }
    }
}

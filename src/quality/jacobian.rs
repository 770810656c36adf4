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
#[inline]
pub fn is_inverted(kind: CellKind, pts: &[Point]) -> bool {
    corner_determinants(kind, pts).min() <= 0.0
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

/// The cell's Jacobian ratio: its worst corner. For a valid cell the largest
/// ratio (≥ 1); for an invalid one the negative ratio of largest magnitude
/// (or −∞ for a zero corner with a negative maximum).
pub fn cell_jacobian_ratio(kind: CellKind, pts: &[Point]) -> f64 {
    let ratios = jacobian_ratios(kind, pts);
    let dets = corner_determinants(kind, pts);
    if dets.min() > 0.0 {
        ratios.max()
    } else {
        // Among the invalid corners the one the thesis' figure 3.3 reads: the most negative det J.
        let (worst, _) =
            dets.as_slice()
                .iter()
                .enumerate()
                .fold(
                    (0, f64::INFINITY),
                    |(wi, wv), (i, &v)| if v < wv { (i, v) } else { (wi, wv) },
                );
        let r = ratios.as_slice()[worst];
        if r.is_finite() {
            r
        } else {
            f64::NEG_INFINITY
        }
    }
}

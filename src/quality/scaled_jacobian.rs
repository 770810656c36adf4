//! The scaled Jacobian as the Verdict library defines it (what VTK's vtkMeshQuality,
//! ParaView and Cubit report), so that our numbers compare with theirs.
//!
//! Read from Verdict's `V_HexMetric.cpp`, `V_TetMetric.cpp`, `V_WedgeMetric.cpp` and
//! `V_PyramidMetric.cpp` as VTK 9.x ships them, and checked against vtkMeshQuality
//! itself (`scripts/vtk_quality_fixtures.py`, `tests/vtk_quality.rs`). Verdict's own
//! conventions are kept, including its sentinels: [`VERDICT_DBL_MAX`] (10³⁰) for a cell
//! with a zero-length edge or a collapsed tetrahedron, and 0 for any inverted pyramid.
//! Ideal cells give 1: the cube, the regular tetrahedron, the right prism on an
//! equilateral triangle and the pyramid whose apex is at height √2/2 over a unit base.

use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::corner_neighbours;
use nalgebra::Vector3;

/// Verdict's "zero": lengths and Jacobians below it count as degenerate.
pub const VERDICT_DBL_MIN: f64 = 1.0e-30;
/// Verdict's "infinity", returned for degenerate cells and used to clamp results.
pub const VERDICT_DBL_MAX: f64 = 1.0e30;

/// The scaled Jacobian of one cell with corners `pts` in VTK order.
pub fn scaled_jacobian(kind: CellKind, pts: &[Point]) -> f64 {
    match kind {
        CellKind::Tetrahedron => tet_scaled_jacobian([pts[0], pts[1], pts[2], pts[3]]),
        CellKind::Pyramid => pyramid_scaled_jacobian(pts),
        CellKind::Prism => wedge_scaled_jacobian(pts),
        CellKind::Hexahedron => hex_scaled_jacobian(pts),
    }
}

#[inline]
fn clamp_verdict(value: f64) -> f64 {
    if value > 0.0 {
        value.min(VERDICT_DBL_MAX)
    } else {
        value.max(-VERDICT_DBL_MAX)
    }
}

/// Triple product of three edge vectors divided by their lengths; `None` when an edge
/// has (Verdict's) zero length.
#[inline]
fn normalised_triple(a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>) -> Option<f64> {
    let (la, lb, lc) = (a.norm_squared(), b.norm_squared(), c.norm_squared());
    if la <= VERDICT_DBL_MIN || lb <= VERDICT_DBL_MIN || lc <= VERDICT_DBL_MIN {
        return None;
    }
    Some(a.dot(&b.cross(&c)) / (la * lb * lc).sqrt())
}

/// Verdict's `hex_scaled_jacobian`: the minimum over the eight corners and the cell
/// centre of det J divided by the lengths of the three vectors that span it. At a corner
/// these are its three edges (the same triple products as
/// [`crate::quality::jacobian::corner_determinant`]); at the centre the principal axes,
/// the differences of opposite face sums ((1+2+5+6) − (0+3+4+7) and so on).
pub fn hex_scaled_jacobian(pts: &[Point]) -> f64 {
    let c = |i: usize| pts[i].coords;
    let axes = [
        (c(1) + c(2) + c(5) + c(6)) - (c(0) + c(3) + c(4) + c(7)),
        (c(2) + c(3) + c(6) + c(7)) - (c(0) + c(1) + c(4) + c(5)),
        (c(4) + c(5) + c(6) + c(7)) - (c(0) + c(1) + c(2) + c(3)),
    ];
    let Some(mut min) = normalised_triple(axes[0], axes[1], axes[2]) else {
        return VERDICT_DBL_MAX;
    };
    for (corner, [b, cc, d]) in corner_neighbours(CellKind::Hexahedron).iter().enumerate() {
        let a = pts[corner];
        match normalised_triple(pts[*b] - a, pts[*cc] - a, pts[*d] - a) {
            Some(v) => min = min.min(v),
            None => return VERDICT_DBL_MAX,
        }
    }
    clamp_verdict(min)
}

/// Verdict's `tet_scaled_jacobian`: √2 · det J / L, where det J = 6V and L is the largest
/// product, over the four corners, of the lengths of the three edges meeting there
/// (raised to |det J| if smaller, so the value stays in [−√2, √2]). Verdict first divides
/// the edges by the diagonal of the cell's bounding box, which only matters for its
/// degeneracy threshold; we do the same so that threshold means the same thing.
pub fn tet_scaled_jacobian(pts: [Point; 4]) -> f64 {
    let mut lo = pts[0].coords;
    let mut hi = pts[0].coords;
    for q in &pts[1..] {
        lo = lo.inf(&q.coords);
        hi = hi.sup(&q.coords);
    }
    let mut scale = (hi - lo).norm();
    if scale < VERDICT_DBL_MIN {
        scale = 1.0;
    }
    let side0 = (pts[1] - pts[0]) / scale;
    let side1 = (pts[2] - pts[1]) / scale;
    let side2 = (pts[0] - pts[2]) / scale;
    let side3 = (pts[3] - pts[0]) / scale;
    let side4 = (pts[3] - pts[1]) / scale;
    let side5 = (pts[3] - pts[2]) / scale;
    let jacobian = side3.dot(&side2.cross(&side0));
    let [l0, l1, l2, l3, l4, l5] =
        [side0, side1, side2, side3, side4, side5].map(|s| s.norm_squared());
    let corner_products = [l0 * l2 * l3, l0 * l1 * l4, l1 * l2 * l5, l3 * l4 * l5];
    // Verdict keeps the first maximum; with `f64::max` ties are the same value anyway.
    let largest = corner_products
        .iter()
        .copied()
        .fold(corner_products[0], f64::max);
    let mut length_product = largest.sqrt();
    if length_product < jacobian.abs() {
        length_product = jacobian.abs();
    }
    if length_product < VERDICT_DBL_MIN {
        return VERDICT_DBL_MAX;
    }
    std::f64::consts::SQRT_2 * jacobian / length_product
}

/// Verdict's `wedge_scaled_jacobian`: the minimum over the six corners of det J divided
/// by the three edge lengths, times 2/√3 so that the right prism on an equilateral
/// triangle gives 1 (a right-angled triangle corner can reach 2/√3).
///
/// Verdict divides by the edge lengths unguarded; a corner with a zero-length edge
/// would give NaN or ±∞ there. We count such a corner as 0 (collapsed) instead.
pub fn wedge_scaled_jacobian(pts: &[Point]) -> f64 {
    let mut min = f64::INFINITY;
    for (corner, [b, c, d]) in corner_neighbours(CellKind::Prism).iter().enumerate() {
        let a = pts[corner];
        let value = normalised_triple(pts[*b] - a, pts[*c] - a, pts[*d] - a).unwrap_or(0.0);
        min = min.min(value);
    }
    clamp_verdict(min * 2.0 / 3f64.sqrt())
}

/// Verdict's `pyramid_scaled_jacobian`: the minimum tetrahedron scaled Jacobian of the
/// four corner tetrahedra (0,1,2,4), (0,2,3,4), (0,1,3,4), (1,2,3,4), times √2 so that the
/// pyramid with apex height √2/2 over a unit square is 1, folded back below 1 above it
/// (m > 1 gives 2 − m), and 0 for any inverted pyramid: Verdict reports no negative
/// pyramid values.
pub fn pyramid_scaled_jacobian(pts: &[Point]) -> f64 {
    let tets = [[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 3, 4], [1, 2, 3, 4]];
    let min = tets
        .iter()
        .map(|t| tet_scaled_jacobian(t.map(|i| pts[i])))
        .fold(f64::INFINITY, f64::min);
    if min <= 0.0 {
        return 0.0;
    }
    let scaled = min * 2.0 / std::f64::consts::SQRT_2;
    if scaled < 1.0 {
        scaled
    } else {
        1.0 - (scaled - 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::jacobian::tests::reference_cells;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    fn unit_pyramid(h: f64) -> Vec<Point> {
        vec![
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(1., 1., 0.),
            p(0., 1., 0.),
            p(0.5, 0.5, h),
        ]
    }

    #[test]
    fn ideal_cells_give_one() {
        for (kind, pts) in reference_cells() {
            if kind == CellKind::Pyramid {
                continue;
            }
            let sj = scaled_jacobian(kind, &pts);
            assert!((sj - 1.0).abs() < 1e-12, "{kind:?}: {sj}");
        }
        let ideal = scaled_jacobian(CellKind::Pyramid, &unit_pyramid(0.5f64.sqrt()));
        assert!((ideal - 1.0).abs() < 1e-12, "pyramid {ideal}");
    }

    #[test]
    fn pyramid_values_measured_on_vtk() {
        // field notes: h = 0.5 → 0.816 (exactly √(2/3)), h = 0.7071 → 1.0, inverted → 0.
        let half = scaled_jacobian(CellKind::Pyramid, &unit_pyramid(0.5));
        assert!((half - (2.0f64 / 3.0).sqrt()).abs() < 1e-12, "{half}");
        assert_eq!(scaled_jacobian(CellKind::Pyramid, &unit_pyramid(-0.3)), 0.0);
        // Above the ideal height the value folds back below 1.
        let tall = scaled_jacobian(CellKind::Pyramid, &unit_pyramid(2.0));
        assert!(tall < 1.0 && tall > 0.0, "{tall}");
    }

    #[test]
    fn inverted_cells_are_negative_except_pyramids() {
        for (kind, pts) in reference_cells() {
            let mirrored: Vec<Point> = pts.iter().map(|q| p(q.x, q.y, -q.z)).collect();
            let sj = scaled_jacobian(kind, &mirrored);
            if kind == CellKind::Pyramid {
                assert_eq!(sj, 0.0);
            } else {
                assert!((sj + 1.0).abs() < 1e-12, "{kind:?}: {sj}");
            }
        }
    }

    #[test]
    fn degenerate_cells_get_verdicts_sentinel() {
        let mut pts = crate::quality::jacobian::tests::cube_side_2();
        pts[1] = pts[0];
        assert_eq!(hex_scaled_jacobian(&pts), VERDICT_DBL_MAX);
        let flat = [p(0., 0., 0.), p(0., 0., 0.), p(0., 0., 0.), p(0., 0., 0.)];
        assert_eq!(tet_scaled_jacobian(flat), VERDICT_DBL_MAX);
    }

    #[test]
    fn right_corner_tetrahedron_and_octree_prism() {
        // The corner tetrahedron: det J = 1, the largest corner product is node 1's
        // 1·√2·√2 = 2, so √2/2.
        let tet = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)];
        assert!((tet_scaled_jacobian(tet) - 0.5f64.sqrt()).abs() < 1e-12);
        // Half a cube cut along a face diagonal: the 45° corners give sin 45° · 2/√3.
        let prism = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0., 1., 0.),
            p(0., 0., 1.),
            p(1., 0., 1.),
            p(0., 1., 1.),
        ];
        let expected = 0.5f64.sqrt() * 2.0 / 3f64.sqrt();
        assert!((wedge_scaled_jacobian(&prism) - expected).abs() < 1e-12);
    }
}

//! Signed cell volume, exact for the straight-edged cells of a mixed mesh.
//!
//! A cell is bounded by flat triangles and bilinear quadrilaterals (the faces the
//! trilinear / linear-prism / pyramid maps sweep). By the divergence theorem its signed
//! volume is V = ⅓ Σ_faces ∫ x·n dA. For a triangle (a, b, c) the integral is
//! (a+b+c)·((b−a)×(c−a))/6; for a bilinear patch (a, b, c, d) it is, exactly,
//! (a+b+c+d)·((c−a)×(d−b))/8 (the integrand is biquadratic; the closed form equals its
//! 2×2 Gauss rule). So V is exact, also with warped faces, and it equals ∫ det J of the
//! cell's isoparametric map, negative for an inverted cell.
//!
//! vtkCellSizeFilter sums the volumes of a tetrahedral decomposition instead; both agree
//! whenever the faces are planar, and our value does not depend on how a warped face is
//! split.

use crate::mesh::{CellKind, Point};
use nalgebra::Vector3;

/// The signed volume of one cell, corners `pts` in VTK order (positive when valid).
pub fn cell_volume(kind: CellKind, pts: &[Point]) -> f64 {
    // Integrate relative to the first corner: the result is translation invariant but
    // small differences of large coordinates lose digits.
    let origin = pts[0].coords;
    let rel = |i: usize| -> Vector3<f64> { pts[i].coords - origin };
    if kind == CellKind::Tetrahedron {
        return rel(1).dot(&rel(2).cross(&rel(3))) / 6.0;
    }
    let mut flux = 0.0;
    for face in kind.faces() {
        if face.len() == 3 {
            let (a, b, c) = (rel(face[0]), rel(face[1]), rel(face[2]));
            flux += (a + b + c).dot(&(b - a).cross(&(c - a))) / 6.0;
        } else {
            let (a, b, c, d) = (rel(face[0]), rel(face[1]), rel(face[2]), rel(face[3]));
            flux += (a + b + c + d).dot(&(c - a).cross(&(d - b))) / 8.0;
        }
    }
    flux / 3.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::jacobian::tests::reference_cells;
    use proptest::prelude::*;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    fn tet_volume(a: Point, b: Point, c: Point, d: Point) -> f64 {
        (b - a).dot(&(c - a).cross(&(d - a))) / 6.0
    }

    /// ∫ det J of the trilinear map by 2×2×2 Gauss, exact for a trilinear hexahedron.
    fn hex_volume_by_quadrature(pts: &[Point]) -> f64 {
        let signs: [[f64; 3]; 8] = [
            [-1., -1., -1.],
            [1., -1., -1.],
            [1., 1., -1.],
            [-1., 1., -1.],
            [-1., -1., 1.],
            [1., -1., 1.],
            [1., 1., 1.],
            [-1., 1., 1.],
        ];
        let g = 1.0 / 3f64.sqrt();
        let mut total = 0.0;
        for r in [-g, g] {
            for s in [-g, g] {
                for t in [-g, g] {
                    let mut jac = nalgebra::Matrix3::<f64>::zeros();
                    for (i, [a, b, c]) in signs.iter().enumerate() {
                        let d = Vector3::new(
                            a * (1. + b * s) * (1. + c * t),
                            b * (1. + a * r) * (1. + c * t),
                            c * (1. + a * r) * (1. + b * s),
                        ) / 8.0;
                        jac += pts[i].coords * d.transpose();
                    }
                    total += jac.determinant();
                }
            }
        }
        total
    }

    #[test]
    fn reference_cells_have_their_textbook_volumes() {
        let expected = [
            1.0 / (6.0 * 2f64.sqrt()), // regular tetrahedron of edge 1
            0.5 / 3.0,                 // unit base, height 1/2
            3f64.sqrt() / 4.0,         // equilateral triangle of side 1, height 1
            8.0,                       // cube of side 2
        ];
        for ((kind, pts), v) in reference_cells().into_iter().zip(expected) {
            assert!((cell_volume(kind, &pts) - v).abs() < 1e-12, "{kind:?}");
            let mirrored: Vec<Point> = pts.iter().map(|q| p(q.x, q.y, -q.z)).collect();
            assert!(
                (cell_volume(kind, &mirrored) + v).abs() < 1e-12,
                "{kind:?} mirrored"
            );
        }
    }

    #[test]
    fn warped_hexahedron_matches_its_isoparametric_volume() {
        // Node 6 of the unit cube lifted to z = 1.6: 1 + 0.6/4 = 1.15 (vtkCellSizeFilter
        // agrees for this one).
        let mut pts: Vec<Point> = vec![
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(1., 1., 0.),
            p(0., 1., 0.),
            p(0., 0., 1.),
            p(1., 0., 1.),
            p(1., 1., 1.6),
            p(0., 1., 1.),
        ];
        assert!((cell_volume(CellKind::Hexahedron, &pts) - 1.15).abs() < 1e-12);
        pts[2] = p(1.2, 1.3, -0.2);
        let exact = hex_volume_by_quadrature(&pts);
        assert!((cell_volume(CellKind::Hexahedron, &pts) - exact).abs() < 1e-12);
    }

    fn coordinate() -> impl Strategy<Value = f64> {
        -0.3f64..0.3
    }

    proptest! {
        #[test]
        fn perturbed_hexahedra_match_quadrature(offsets in proptest::collection::vec(coordinate(), 24)) {
            let mut pts = crate::quality::jacobian::tests::cube_side_2();
            for (i, q) in pts.iter_mut().enumerate() {
                *q += Vector3::new(offsets[3 * i], offsets[3 * i + 1], offsets[3 * i + 2]);
            }
            let v = cell_volume(CellKind::Hexahedron, &pts);
            prop_assert!((v - hex_volume_by_quadrature(&pts)).abs() < 1e-10);
        }

        #[test]
        fn planar_faced_pyramid_and_prism_equal_their_tetrahedra(
            offsets in proptest::collection::vec(coordinate(), 6),
        ) {
            // Moving only the apex keeps every face planar (the base stays flat).
            let mut pyramid = reference_cells()[1].1.clone();
            pyramid[4] += Vector3::new(offsets[0], offsets[1], offsets[2]);
            let by_tets = tet_volume(pyramid[0], pyramid[1], pyramid[2], pyramid[4])
                + tet_volume(pyramid[0], pyramid[2], pyramid[3], pyramid[4]);
            prop_assert!((cell_volume(CellKind::Pyramid, &pyramid) - by_tets).abs() < 1e-12);
            // A prism translated along a common vector stays planar-faced.
            let mut prism = reference_cells()[2].1.clone();
            let shift = Vector3::new(offsets[3], offsets[4], 1.0 + offsets[5]);
            for i in 0..3 {
                prism[i + 3] = prism[i] + shift;
            }
            let [a, b, c, d, e, f] = [0, 1, 2, 3, 4, 5].map(|i| prism[i]);
            let by_tets = tet_volume(a, b, c, d) + tet_volume(b, c, d, e) + tet_volume(c, d, e, f);
            prop_assert!((cell_volume(CellKind::Prism, &prism) - by_tets).abs() < 1e-12);
        }
    }
}

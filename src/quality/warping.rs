//! The warping factor of a quadrilateral face (thesis 3.2.2, after Luboz et al.).

use crate::mesh::{CellKind, Point};

/// WF = Σ |(n_i − avg)·n̂| / √area, where avg is the mean of the four nodes,
/// n̂ the unit normal of (n2 − n0) × (n3 − n1), and area the area of the face
/// projected onto the average plane (half the norm of that cross product).
/// 0 for a planar face; undefined faces (zero diagonals' cross product) give +∞.
///
/// The thesis writes n̂ = (n2 − n0) × (n3 − n1) without normalising it; only the unit
/// normal reproduces its figure 3.5 (peak 0.877383 at D_z = 2), so distances are true
/// distances to the average plane.
pub fn warping_factor(face: [Point; 4]) -> f64 {
    let avg = (face[0].coords + face[1].coords + face[2].coords + face[3].coords) * 0.25;
    let cross = (face[2] - face[0]).cross(&(face[3] - face[1]));
    let norm = cross.norm();
    if norm <= f64::MIN_POSITIVE {
        return f64::INFINITY;
    }
    let normal = cross / norm;
    // The projected quadrilateral's area is half the cross product of its diagonals.
    let area = 0.5 * norm;
    let distance_sum: f64 = face
        .iter()
        .map(|p| (p.coords - avg).dot(&normal).abs())
        .sum();
    distance_sum / area.sqrt()
}

/// The largest warping factor over the cell's quadrilateral faces: six for a hexahedron,
/// three for a prism, the base of a pyramid; 0 for a tetrahedron (3.2.2: "meaningless
/// for triangles").
pub fn worst_warping_factor(kind: CellKind, pts: &[Point]) -> f64 {
    kind.faces()
        .iter()
        .filter(|face| face.len() == 4)
        .map(|face| warping_factor([pts[face[0]], pts[face[1]], pts[face[2]], pts[face[3]]]))
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    /// Figure 3.5: the unit square on the xy plane with node D lifted to D_z.
    fn figure_3_5(dz: f64) -> [Point; 4] {
        [p(0., 0., 0.), p(1., 0., 0.), p(1., 1., 0.), p(0., 1., dz)]
    }

    #[test]
    fn planar_faces_have_zero_warping() {
        assert_eq!(warping_factor(figure_3_5(0.0)), 0.0);
        let tilted = [p(0., 0., 0.), p(2., 0., 1.), p(2., 3., 1.), p(0., 3., 0.)];
        assert!(warping_factor(tilted) < 1e-15);
    }

    #[test]
    fn figure_3_5_matches_the_closed_form_and_peaks_at_0_877383_for_dz_2() {
        // With D = (0,1,D) the normal is (D, −D, 2), every node lies D/(2|n|) from the
        // average plane and the projected area is |n|/2, so WF = 2√2·D / (2D² + 4)^{3/4};
        // its derivative vanishes where 2D² + 4 = 3D², i.e. at D = 2.
        let closed = |d: f64| 2.0 * 2f64.sqrt() * d / (2.0 * d * d + 4.0).powf(0.75);
        for i in 0..=1000 {
            let d = 0.01 * i as f64;
            assert!(
                (warping_factor(figure_3_5(d)) - closed(d)).abs() < 1e-12,
                "D_z = {d}"
            );
        }
        let peak = warping_factor(figure_3_5(2.0));
        assert!((peak - 0.877383).abs() < 5e-7, "peak {peak}");
        assert!(warping_factor(figure_3_5(1.99)) < peak);
        assert!(warping_factor(figure_3_5(2.01)) < peak);
        // "As D_z continues to increase, the WF of the face decreases."
        assert!(warping_factor(figure_3_5(10.0)) < warping_factor(figure_3_5(5.0)));
    }

    #[test]
    fn figure_3_6_as_written_gives_11_and_the_reading_that_gives_9() {
        // The thesis: a planar face ABCD of side 2 centred at the origin, A and C moved to
        // y = 5.5 and B, D to y = −5.5, "WF = 9". Only a face normal to y can be warped by
        // moving nodes in y, so the face is the square x, z ∈ {−1, 1}. The average plane is
        // y = 0, each node is 5.5 from it and the projected area is 4: the formula of 3.2.2
        // gives (4·5.5)/√4 = 11, not 9. The figure's 9 is (4·4.5)/√4: the face of side 2 on
        // y = 1 (a face of the cube of side 2 centred at 0) with A and C displaced by +4.5
        // (to y = 5.5) and B, D by −4.5 (to y = −3.5). The text and the figure thus disagree;
        // we keep the formula and check both readings.
        let literal = [
            p(-1., 5.5, -1.),
            p(1., -5.5, -1.),
            p(1., 5.5, 1.),
            p(-1., -5.5, 1.),
        ];
        assert!((warping_factor(literal) - 11.0).abs() < 1e-12);
        let displaced = [
            p(-1., 5.5, -1.),
            p(1., -3.5, -1.),
            p(1., 5.5, 1.),
            p(-1., -3.5, 1.),
        ];
        assert!((warping_factor(displaced) - 9.0).abs() < 1e-12);
        // "The WF will continue to increase indefinitely as the nodes move away."
        let far = [
            p(-1., 50., -1.),
            p(1., -50., -1.),
            p(1., 50., 1.),
            p(-1., -50., 1.),
        ];
        assert!((warping_factor(far) - 100.0).abs() < 1e-9);
    }

    #[test]
    fn warping_is_scale_and_start_node_invariant() {
        let face = [
            p(0., 0., 0.),
            p(1.3, 0.1, 0.2),
            p(1.1, 0.9, -0.3),
            p(-0.1, 1.2, 0.4),
        ];
        let wf = warping_factor(face);
        assert!(wf > 0.0);
        let scaled = face.map(|q| Point::from(q.coords * 7.5));
        assert!((warping_factor(scaled) - wf).abs() < 1e-12);
        let rotated = [face[1], face[2], face[3], face[0]];
        assert!((warping_factor(rotated) - wf).abs() < 1e-12);
    }

    #[test]
    fn worst_face_of_a_cell() {
        let mut cube = crate::quality::jacobian::tests::cube_side_2();
        assert_eq!(worst_warping_factor(CellKind::Hexahedron, &cube), 0.0);
        cube[6] = p(1., 1., 2.);
        let top = warping_factor([cube[4], cube[5], cube[6], cube[7]]);
        assert!(top > 0.0);
        assert!(worst_warping_factor(CellKind::Hexahedron, &cube) >= top);
        let tet = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)];
        assert_eq!(worst_warping_factor(CellKind::Tetrahedron, &tet), 0.0);
    }
}

//! The aspect ratio coefficient ARC of thesis 3.3.6 (figure 3.21, tables 4.8–4.14).
//!
//! 1 is the ideal; larger is more distorted; +∞ for a cell with a zero length (or, for a
//! tetrahedron, a non-positive volume).

use crate::mesh::{CellKind, Point};
use nalgebra::Vector3;

/// The normaliser of the tetrahedron's ARC: 6√2 = 8.485281…, the value for which the
/// equilateral tetrahedron gives exactly 1, as 3.3.6 states ("the value 1 corresponds
/// to an equilateral tetrahedra"). The thesis prints 8.47867, which would give
/// 6√2 / 8.47867 = 1.00078 for that tetrahedron and so contradicts its own statement;
/// 6√2 is also the normaliser of Verdict's `tet_aspect_gamma`, the same measure.
pub const TET_ARC_NORMALISER: f64 = 6.0 * std::f64::consts::SQRT_2;

/// The constant as the thesis prints it, kept for comparison (see [`TET_ARC_NORMALISER`]).
pub const THESIS_PRINTED_TET_ARC_NORMALISER: f64 = 8.47867;

/// The ARC of one cell, corners `pts` in VTK order.
pub fn aspect_ratio(kind: CellKind, pts: &[Point]) -> f64 {
    match kind {
        CellKind::Tetrahedron => tet_aspect_ratio(pts),
        CellKind::Hexahedron => hex_aspect_ratio(pts),
        CellKind::Pyramid => pyramid_aspect_ratio(pts),
        CellKind::Prism => prism_aspect_ratio(pts),
    }
}

/// ARC = ((1/6) Σ l_i²)^{3/2} / (6√2 · V) over the six edges; +∞ when V ≤ 0 (inverted or
/// flat: 3.3.6 uses the volume precisely so that slivers score badly).
pub fn tet_aspect_ratio(pts: &[Point]) -> f64 {
    let volume = (pts[1] - pts[0]).dot(&(pts[2] - pts[0]).cross(&(pts[3] - pts[0]))) / 6.0;
    if volume <= 0.0 {
        return f64::INFINITY;
    }
    let squares: f64 = CellKind::Tetrahedron
        .edges()
        .iter()
        .map(|[a, b]| (pts[*b] - pts[*a]).norm_squared())
        .sum();
    (squares / 6.0).powf(1.5) / (TET_ARC_NORMALISER * volume)
}

fn ratio_of_extremes(lengths: &[f64]) -> f64 {
    let longest = lengths.iter().copied().fold(0.0, f64::max);
    let shortest = lengths.iter().copied().fold(f64::INFINITY, f64::min);
    if shortest > 0.0 {
        longest / shortest
    } else {
        f64::INFINITY
    }
}

fn mean(pts: &[Point], ids: &[usize]) -> Vector3<f64> {
    ids.iter().map(|&i| pts[i].coords).sum::<Vector3<f64>>() / ids.len() as f64
}

/// Longest over shortest of the three distances between centres of opposite faces
/// (figure 3.21, left).
pub fn hex_aspect_ratio(pts: &[Point]) -> f64 {
    let pairs: [([usize; 4], [usize; 4]); 3] = [
        ([0, 3, 7, 4], [1, 2, 6, 5]),
        ([0, 1, 5, 4], [3, 2, 6, 7]),
        ([0, 1, 2, 3], [4, 5, 6, 7]),
    ];
    let lengths = pairs.map(|(a, b)| (mean(pts, &a) - mean(pts, &b)).norm());
    ratio_of_extremes(&lengths)
}

/// Three lengths (figure 3.21, middle): the two segments joining midpoints of opposite
/// base edges (0-1 to 2-3, 1-2 to 3-0) and the height of the apex, taken as its distance
/// to the base's mean plane: the plane through the base centroid with normal
/// (p2 − p0) × (p3 − p1), the average plane of 3.2.2. The distance is unsigned; a
/// pyramid with its apex below the base is invalid by det J, not by ARC.
pub fn pyramid_aspect_ratio(pts: &[Point]) -> f64 {
    let mid = |a: usize, b: usize| (pts[a].coords + pts[b].coords) * 0.5;
    let across_a = (mid(0, 1) - mid(2, 3)).norm();
    let across_b = (mid(1, 2) - mid(3, 0)).norm();
    let normal = (pts[2] - pts[0]).cross(&(pts[3] - pts[1]));
    let norm = normal.norm();
    let height = if norm > 0.0 {
        (pts[4].coords - mean(pts, &[0, 1, 2, 3]))
            .dot(&normal)
            .abs()
            / norm
    } else {
        0.0
    };
    ratio_of_extremes(&[across_a, across_b, height])
}

/// Three lengths (figure 3.21, right), from one quadrilateral face and the mean
/// triangle m_i = (p_i + p_{i+3})/2 of the two triangular faces: the two segments joining
/// midpoints of opposite edges of the quadrilateral, and the height of the mean triangle
/// over its edge that lies in that quadrilateral.
///
/// 3.3.6 says "any of the rectangular faces is selected". The three choices differ for a
/// non-equilateral triangle (half a cube cut along a diagonal gives 1 from either leg
/// face and 2 from the hypotenuse face), so "any" is read as "the best": the smallest
/// ratio over the three faces. The value then does not depend on how the cell's nodes
/// are numbered, and an octree prism scores like the cube it was cut from.
pub fn prism_aspect_ratio(pts: &[Point]) -> f64 {
    let mean_triangle = [0, 1, 2].map(|i| (pts[i].coords + pts[i + 3].coords) * 0.5);
    let doubled_area = (mean_triangle[1] - mean_triangle[0])
        .cross(&(mean_triangle[2] - mean_triangle[0]))
        .norm();
    let mid = |a: usize, b: usize| (pts[a].coords + pts[b].coords) * 0.5;
    // Quadrilateral faces (i, j, j+3, i+3) over triangle edge i-j, opposite vertex k.
    [(0, 1), (1, 2), (2, 0)]
        .iter()
        .map(|&(i, j)| {
            let across_height = (mid(i, j) - mid(i + 3, j + 3)).norm();
            let across_width = (mid(i, i + 3) - mid(j, j + 3)).norm();
            let base = (mean_triangle[j] - mean_triangle[i]).norm();
            let triangle_height = if base > 0.0 { doubled_area / base } else { 0.0 };
            ratio_of_extremes(&[across_height, across_width, triangle_height])
        })
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::jacobian::tests::{cube_side_2, reference_cells};

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    #[test]
    fn equilateral_tetrahedron_and_cube_give_one() {
        let tet = &reference_cells()[0].1;
        assert!((tet_aspect_ratio(tet) - 1.0).abs() < 1e-12);
        assert!((hex_aspect_ratio(&cube_side_2()) - 1.0).abs() < 1e-12);
        // With the constant as printed the equilateral tetrahedron would not give 1.
        let printed = TET_ARC_NORMALISER / THESIS_PRINTED_TET_ARC_NORMALISER;
        assert!((printed - 1.000780).abs() < 1e-6);
    }

    #[test]
    fn tetrahedra_slivers_and_inverted() {
        // The corner tetrahedron: Σl² = 3 + 3·2 = 9, V = 1/6: (1.5)^{3/2} / √2 = 1.299.
        let corner = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)];
        assert!((tet_aspect_ratio(&corner) - 1.5f64.powf(1.5) / 2f64.sqrt()).abs() < 1e-12);
        let sliver = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0., 1., 0.),
            p(0.5, 0.5, 1e-9),
        ];
        assert!(tet_aspect_ratio(&sliver) > 1e8);
        let flat = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(1., 1., 0.)];
        assert_eq!(tet_aspect_ratio(&flat), f64::INFINITY);
        let inverted = [corner[0], corner[2], corner[1], corner[3]];
        assert_eq!(tet_aspect_ratio(&inverted), f64::INFINITY);
    }

    #[test]
    fn box_hexahedron_is_its_side_ratio() {
        let pts: Vec<Point> = cube_side_2()
            .iter()
            .map(|q| p(q.x * 1.5, q.y * 0.5, q.z))
            .collect();
        assert!((hex_aspect_ratio(&pts) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn pyramid_lengths_are_base_widths_and_height() {
        let mut pts = reference_cells()[1].1.clone();
        // Unit base, apex at 1/2 (the octree pyramid: base a cube face, apex its centre).
        assert!((pyramid_aspect_ratio(&pts) - 2.0).abs() < 1e-12);
        pts[4].z = 1.0;
        assert!((pyramid_aspect_ratio(&pts) - 1.0).abs() < 1e-12);
        // An off-centre apex keeps its height.
        pts[4] = p(3.0, -2.0, 1.0);
        assert!((pyramid_aspect_ratio(&pts) - 1.0).abs() < 1e-12);
        pts[4] = p(0.5, 0.5, -0.25);
        assert!((pyramid_aspect_ratio(&pts) - 4.0).abs() < 1e-12);
        pts[4].z = 0.0;
        assert_eq!(pyramid_aspect_ratio(&pts), f64::INFINITY);
    }

    #[test]
    fn prism_from_a_cube_and_the_equilateral_prism() {
        // Half of the unit cube cut along a face diagonal: leg faces give lengths 1, 1, 1.
        let half_cube = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0., 1., 0.),
            p(0., 0., 1.),
            p(1., 0., 1.),
            p(0., 1., 1.),
        ];
        assert!((prism_aspect_ratio(&half_cube) - 1.0).abs() < 1e-12);
        // Every rotation of the node labels gives the same value.
        let rotated = [1, 2, 0, 4, 5, 3].map(|i| half_cube[i]);
        assert!((prism_aspect_ratio(&rotated) - 1.0).abs() < 1e-12);
        // Equilateral triangle of side 1, height 1: lengths 1, 1 and √3/2.
        let equilateral = &reference_cells()[2].1;
        assert!((prism_aspect_ratio(equilateral) - 2.0 / 3f64.sqrt()).abs() < 1e-12);
        // A flat prism.
        let mut flat = half_cube;
        for q in &mut flat[3..] {
            q.z = 0.0;
        }
        assert_eq!(prism_aspect_ratio(&flat), f64::INFINITY);
    }
}

//! The warping factor of a quadrilateral face (thesis 3.2.2, after Luboz et al.).

use crate::mesh::Point;

/// WF = Σ |(n_i − avg)·n̂| / √area, where avg is the mean of the four nodes,
/// n̂ the unit normal of (n2 − n0) × (n3 − n1), and area the area of the face
/// projected onto the average plane (half the norm of that cross product).
/// 0 for a planar face; undefined faces (zero diagonals' cross product) give +∞.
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

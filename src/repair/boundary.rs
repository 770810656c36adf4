//! How a boundary node may move during repair (thesis 3.2: after registration the
//! boundary nodes represent the patient's surface, so they must stay on it).
//!
//! A node's boundary faces are found locally: a face containing the node that no
//! other cell around the node shares is a boundary face (a face's second cell, if
//! any, shares all of its nodes, so it is among the node's cells). That avoids a
//! mesh-wide face table, which matters when only a few hundred nodes are repaired.
//!
//! Sliding keeps the node on the *input* surface: a move is first projected onto
//! the node's tangent space, then the result is snapped to the closest point of the
//! input boundary triangles around the node. The tangent space comes from the
//! area-weighted normal tensor T = Σ aₖ nₖ nₖᵀ of those triangles (eigenvalues
//! λ₁ ≥ λ₂ ≥ λ₃): one dominant normal is a smooth patch (slide in the plane ⟂ e₁);
//! two are a crease (slide along e₃); three are a corner, which never moves. The
//! tensor ignores the sign of the normals, so a patch folded by the registration
//! still reads as a plane.

use super::solve::is_positive;
use crate::mesh::{face_key, NodeCells, Point, VolumeMesh};
use nalgebra::{Matrix3, Vector3};

/// Below this λ/λ₁ a normal-tensor direction is noise: about a 15° fold between two faces.
const FEATURE_RATIO: f64 = 0.07;

/// What a node may do.
#[derive(Clone, Debug)]
pub(crate) enum Constraint {
    /// An interior node: any move.
    Free,
    /// Never moves (fixed boundary, a surface corner, or a node the caller locked).
    Fixed,
    /// Slides on the input surface: moves are projected onto the plane ⟂ `normal`.
    Plane {
        normal: Vector3<f64>,
        triangles: Vec<[Point; 3]>,
    },
    /// Slides along a crease of the input surface, direction `direction`.
    Line {
        direction: Vector3<f64>,
        triangles: Vec<[Point; 3]>,
    },
}

impl Constraint {
    pub(crate) fn is_fixed(&self) -> bool {
        matches!(self, Constraint::Fixed)
    }

    /// The part of a gradient or step the constraint allows.
    pub(crate) fn project_direction(&self, v: Vector3<f64>) -> Vector3<f64> {
        match self {
            Constraint::Free => v,
            Constraint::Fixed => Vector3::zeros(),
            Constraint::Plane { normal, .. } => v - normal * normal.dot(&v),
            Constraint::Line { direction, .. } => direction * direction.dot(&v),
        }
    }

    /// Puts a tentative position back on the input surface.
    pub(crate) fn snap(&self, p: Point) -> Point {
        match self {
            Constraint::Free | Constraint::Fixed => p,
            Constraint::Plane { triangles, .. } | Constraint::Line { triangles, .. } => {
                closest_point_on_triangles(p, triangles).unwrap_or(p)
            }
        }
    }
}

/// The boundary faces around `node` (global ids, outward), found from the node's cells only.
pub(crate) fn boundary_faces_at(
    mesh: &VolumeMesh,
    node_cells: &NodeCells,
    node: u32,
) -> Vec<Vec<u32>> {
    let mut faces: Vec<(crate::mesh::FaceKey, Vec<u32>)> = Vec::new();
    for &c in node_cells.of(node) {
        let cell = &mesh.cells[c as usize];
        for face in cell.kind.faces() {
            let ids: Vec<u32> = face.iter().map(|&l| cell.nodes()[l]).collect();
            if ids.contains(&node) {
                faces.push((face_key(&ids), ids));
            }
        }
    }
    faces.sort_by_key(|a| a.0);
    let mut out = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        if j - i == 1 {
            out.push(faces[i].1.clone());
        }
        i = j;
    }
    out
}

/// The constraint of one node for the chosen boundary treatment, from the input positions.
pub(crate) fn constraint_for(
    mesh: &VolumeMesh,
    input_points: &[Point],
    node_cells: &NodeCells,
    node: u32,
    slide: bool,
) -> Constraint {
    let faces = boundary_faces_at(mesh, node_cells, node);
    if faces.is_empty() {
        return Constraint::Free;
    }
    if !slide {
        return Constraint::Fixed;
    }
    // Fan each face from the node so that the triangles cover the whole face
    // around it even when the registration folded it.
    let mut triangles = Vec::new();
    for face in &faces {
        let k = face
            .iter()
            .position(|&n| n == node)
            .expect("face contains node");
        let ring: Vec<Point> = (0..face.len())
            .map(|s| input_points[face[(k + s) % face.len()] as usize])
            .collect();
        for s in 1..ring.len() - 1 {
            triangles.push([ring[0], ring[s], ring[s + 1]]);
        }
    }
    let mut tensor = Matrix3::zeros();
    for t in &triangles {
        let cross = (t[1] - t[0]).cross(&(t[2] - t[0]));
        let norm = cross.norm();
        if norm > 0.0 {
            tensor += cross * cross.transpose() / norm;
        }
    }
    let eigen = tensor.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let l1 = eigen.eigenvalues[order[0]];
    if !is_positive(l1) {
        return Constraint::Fixed;
    }
    let l2 = eigen.eigenvalues[order[1]] / l1;
    let l3 = eigen.eigenvalues[order[2]] / l1;
    let axis = |i: usize| -> Vector3<f64> { eigen.eigenvectors.column(order[i]).into_owned() };
    if l2 < FEATURE_RATIO {
        Constraint::Plane {
            normal: axis(0),
            triangles,
        }
    } else if l3 < FEATURE_RATIO {
        Constraint::Line {
            direction: axis(2),
            triangles,
        }
    } else {
        Constraint::Fixed
    }
}

/// The closest point to `p` on any of `triangles`; `None` for an empty list.
pub(crate) fn closest_point_on_triangles(p: Point, triangles: &[[Point; 3]]) -> Option<Point> {
    triangles
        .iter()
        .map(|t| closest_point_on_triangle(p, t[0], t[1], t[2]))
        .min_by(|a, b| (a - p).norm_squared().total_cmp(&(b - p).norm_squared()))
}

/// The closest point of triangle abc to p (Ericson, *Real-Time Collision
/// Detection*, 5.1.5), through the surface module's implementation.
pub(crate) fn closest_point_on_triangle(p: Point, a: Point, b: Point, c: Point) -> Point {
    Point::from(crate::surface::bvh::closest_on_triangle(
        &p.coords,
        &[a.coords, b.coords, c.coords],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_covers_face_edge_and_vertex_regions() {
        let a = Point::new(0., 0., 0.);
        let b = Point::new(2., 0., 0.);
        let c = Point::new(0., 2., 0.);
        let q = closest_point_on_triangle(Point::new(0.5, 0.5, 3.), a, b, c);
        assert!((q - Point::new(0.5, 0.5, 0.)).norm() < 1e-12);
        let q = closest_point_on_triangle(Point::new(1., -1., 1.), a, b, c);
        assert!((q - Point::new(1., 0., 0.)).norm() < 1e-12);
        let q = closest_point_on_triangle(Point::new(-1., -1., 0.), a, b, c);
        assert!((q - a).norm() < 1e-12);
        let q = closest_point_on_triangle(Point::new(2., 2., 0.), a, b, c);
        assert!((q - Point::new(1., 1., 0.)).norm() < 1e-12);
    }
}

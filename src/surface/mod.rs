//! Input surfaces: closed triangle meshes of an organ (Ω_s) or of a region of
//! interest; reading, validation and spatial queries.

use crate::mesh::Point;

/// A triangle surface as read from a file: vertices and index triples.
///
/// Nothing about it is trusted until it has been validated; after validation
/// it is closed, 2-manifold, consistently oriented with outward normals, and
/// free of degenerate triangles.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleSurface {
    pub vertices: Vec<Point>,
    pub triangles: Vec<[u32; 3]>,
}

impl TriangleSurface {
    pub fn new(vertices: Vec<Point>, triangles: Vec<[u32; 3]>) -> TriangleSurface {
        TriangleSurface {
            vertices,
            triangles,
        }
    }

    /// The corner positions of triangle `t`.
    #[inline]
    pub fn triangle(&self, t: usize) -> [Point; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }
}
pub mod bvh;

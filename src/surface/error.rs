//! Why a surface was refused: while reading, or while validating.

use super::SurfaceFormat;

/// An edge named in a validation error: its two vertex ids (after duplicate
/// vertices were merged; see [`super::validate`]) and their positions, so the
/// spot can be found in any viewer whatever its numbering.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeWitness {
    pub vertices: [u32; 2],
    pub positions: [[f64; 3]; 2],
}

impl std::fmt::Display for EdgeWitness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b] = self.vertices;
        let [p, q] = self.positions;
        write!(
            f,
            "{a}-{b} (from ({:.6}, {:.6}, {:.6}) to ({:.6}, {:.6}, {:.6}))",
            p[0], p[1], p[2], q[0], q[1], q[2]
        )
    }
}

/// Every way a surface can be refused. Indices are 0-based; triangle indices
/// are those of the file (triangulated polygons counted as their fan triangles).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SurfaceError {
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },

    #[error("cannot tell the surface format of {path}: give it explicitly or use the extension .off, .stl, .obj or .ply")]
    UnknownFormat { path: String },

    #[error("{format} parse error at {location}: {message}")]
    Parse {
        format: SurfaceFormat,
        /// "line N" for text formats, "byte N" for binary ones.
        location: String,
        message: String,
    },

    #[error("binary STL declares {declared} triangles, which needs {expected} bytes, but the file has {actual}: it is truncated or not an STL file")]
    StlSizeMismatch {
        declared: u64,
        expected: u64,
        actual: u64,
    },

    #[error("the surface is empty ({vertices} vertices, {triangles} triangles): nothing to mesh")]
    Empty { vertices: usize, triangles: usize },

    #[error("vertex {vertex} has a non-finite coordinate ({coordinate:?}); {count} vertices are affected: fix or remove them in the source mesh")]
    NonFiniteCoordinate {
        vertex: usize,
        coordinate: [f64; 3],
        count: usize,
    },

    #[error("triangle {triangle} refers to vertex {index}, but the surface has only {vertices} vertices ({count} triangles have indices out of range)")]
    IndexOutOfRange {
        triangle: usize,
        index: u32,
        vertices: usize,
        count: usize,
    },

    #[error("triangle {triangle} is degenerate ({reason}; corners {corners:?}); {count} triangles are degenerate: remove them or re-mesh the surface")]
    DegenerateTriangle {
        triangle: usize,
        reason: &'static str,
        corners: [[f64; 3]; 3],
        count: usize,
    },

    #[error("the surface is not closed: {count} edges belong to a single triangle, the first is {first} in triangle {triangle}; fill the holes before meshing")]
    OpenEdges {
        count: usize,
        first: EdgeWitness,
        triangle: usize,
    },

    #[error("the surface is not 2-manifold: {count} edges are shared by more than two triangles, the first is {first}, shared by {sharing} triangles (e.g. {triangles:?})")]
    NonManifoldEdges {
        count: usize,
        first: EdgeWitness,
        sharing: usize,
        triangles: Vec<usize>,
    },

    #[error("the orientation is inconsistent: {count} edges are traversed twice in the same direction, the first is {first} in triangles {triangles:?}; one of them is flipped")]
    InconsistentOrientation {
        count: usize,
        first: EdgeWitness,
        triangles: [usize; 2],
    },

    /// Two triangles meet other than along their shared edge or at their
    /// shared vertex (by more than `validate::INTERSECTION_TOLERANCE` of the
    /// diagonal): the surface passes through itself, so it bounds no
    /// well-defined volume and the mesher's inside test would leave a void
    /// where the parts overlap.
    #[error("the surface intersects itself: triangles {} and {} {how} near ({:.6}, {:.6}, {:.6}); {count} pair(s) of triangles intersect. The surface overlaps itself: union the parts or remove the overlap before meshing", .triangles[0], .triangles[1], .point[0], .point[1], .point[2])]
    SelfIntersection {
        /// The lowest such pair (lower index first).
        triangles: [usize; 2],
        /// How they meet: "cross each other", "lie in one plane and overlap",
        /// "share a corner and cross each other away from it", or "share a
        /// corner and overlap in one plane (the surface folds over onto itself)".
        how: &'static str,
        /// A point on both triangles (within the tolerance).
        point: [f64; 3],
        /// The corners of the two triangles, in the order of `triangles`
        /// (boxed: they would triple the size of every `SurfaceError`).
        corners: Box<[[[f64; 3]; 3]; 2]>,
        /// How many pairs of triangles intersect in all.
        count: usize,
    },

    #[error("the surface has {triangles} triangles, more than the {limit} this program indexes with 32-bit ids")]
    TooLarge { triangles: u64, limit: u64 },
}

impl SurfaceError {
    pub(crate) fn parse(
        format: SurfaceFormat,
        location: impl Into<String>,
        message: impl Into<String>,
    ) -> SurfaceError {
        SurfaceError::Parse {
            format,
            location: location.into(),
            message: message.into(),
        }
    }
}

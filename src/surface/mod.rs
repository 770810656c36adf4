//! Input surfaces: closed triangle meshes of an organ (Ω_s) or of a region of
//! interest; reading, validation and spatial queries.
//!
//! Reading ([`parse_surface`], [`read_surface`]) only decodes a file into a
//! [`TriangleSurface`]; nothing about it is trusted until [`validate`] has
//! turned it into a [`ValidSurface`] (closed, 2-manifold, consistently and
//! outward oriented, no degenerate triangles).

mod error;
mod obj;
mod off;
mod ply;
mod stl;
mod validate;

pub use error::{EdgeWitness, SurfaceError};
pub use off::to_off;
pub use ply::to_binary_ply;
pub use stl::to_binary_stl;
pub use validate::{
    validate, validate_with, Guarantees, SurfaceReport, ValidSurface, MERGE_TOLERANCE,
};

use crate::mesh::Point;
use std::path::Path;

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

    /// The signed volume enclosed by the triangles (divergence theorem:
    /// Σ a·(b×c)/6); positive for a closed surface whose normals point outwards.
    /// Only meaningful for a closed, consistently oriented surface.
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|&[a, b, c]| {
                let (a, b, c) = (
                    self.vertices[a as usize].coords,
                    self.vertices[b as usize].coords,
                    self.vertices[c as usize].coords,
                );
                a.dot(&b.cross(&c))
            })
            .sum::<f64>()
            / 6.0
    }

    /// The total area of the triangles.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                (b - a).cross(&(c - a)).norm() * 0.5
            })
            .sum()
    }
}

/// The surface file formats we read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SurfaceFormat {
    Off,
    Stl,
    Obj,
    Ply,
}

impl SurfaceFormat {
    pub const ALL: [SurfaceFormat; 4] = [
        SurfaceFormat::Off,
        SurfaceFormat::Stl,
        SurfaceFormat::Obj,
        SurfaceFormat::Ply,
    ];

    /// The format for a file extension (without the dot, any case).
    pub fn from_extension(ext: &str) -> Option<SurfaceFormat> {
        match ext.to_ascii_lowercase().as_str() {
            "off" => Some(SurfaceFormat::Off),
            "stl" => Some(SurfaceFormat::Stl),
            "obj" => Some(SurfaceFormat::Obj),
            "ply" => Some(SurfaceFormat::Ply),
            _ => None,
        }
    }

    /// The format for a path, from its extension.
    pub fn from_path(path: &Path) -> Option<SurfaceFormat> {
        path.extension()
            .and_then(|e| e.to_str())
            .and_then(SurfaceFormat::from_extension)
    }

    pub const fn name(self) -> &'static str {
        match self {
            SurfaceFormat::Off => "OFF",
            SurfaceFormat::Stl => "STL",
            SurfaceFormat::Obj => "OBJ",
            SurfaceFormat::Ply => "PLY",
        }
    }
}

impl std::fmt::Display for SurfaceFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Decodes a surface file held in memory. Polygons are triangulated as fans.
/// The result is not validated: call [`validate`] before using it.
pub fn parse_surface(bytes: &[u8], format: SurfaceFormat) -> Result<TriangleSurface, SurfaceError> {
    match format {
        SurfaceFormat::Off => off::parse(bytes),
        SurfaceFormat::Stl => stl::parse(bytes),
        SurfaceFormat::Obj => obj::parse(bytes),
        SurfaceFormat::Ply => ply::parse(bytes),
    }
}

/// Reads a surface file; the format is `format` or else the file's extension.
pub fn read_surface(
    path: &Path,
    format: Option<SurfaceFormat>,
) -> Result<TriangleSurface, SurfaceError> {
    let format = match format.or_else(|| SurfaceFormat::from_path(path)) {
        Some(f) => f,
        None => {
            return Err(SurfaceError::UnknownFormat {
                path: path.display().to_string(),
            })
        }
    };
    let bytes = std::fs::read(path).map_err(|e| SurfaceError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    parse_surface(&bytes, format)
}

/// How many records of at least `min_record_bytes` bytes the rest of the input
/// could hold: the cap on any preallocation driven by a count in a header.
#[inline]
pub(crate) fn capacity_hint(
    claimed: u64,
    remaining_bytes: usize,
    min_record_bytes: usize,
) -> usize {
    let possible = remaining_bytes / min_record_bytes.max(1);
    (claimed.min(possible as u64)) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_come_from_extensions_in_any_case() {
        assert_eq!(
            SurfaceFormat::from_extension("OFF"),
            Some(SurfaceFormat::Off)
        );
        assert_eq!(
            SurfaceFormat::from_path(Path::new("/a/b/brain.Stl")),
            Some(SurfaceFormat::Stl)
        );
        assert_eq!(
            SurfaceFormat::from_path(Path::new("x.ply")),
            Some(SurfaceFormat::Ply)
        );
        assert_eq!(
            SurfaceFormat::from_path(Path::new("x.obj")),
            Some(SurfaceFormat::Obj)
        );
        assert_eq!(SurfaceFormat::from_path(Path::new("x.vtu")), None);
        assert_eq!(SurfaceFormat::from_path(Path::new("noext")), None);
    }

    #[test]
    fn read_surface_without_a_known_extension_is_a_typed_error() {
        let err = read_surface(Path::new("/nonexistent/surface.xyz"), None).unwrap_err();
        assert!(matches!(err, SurfaceError::UnknownFormat { .. }), "{err}");
        let err = read_surface(Path::new("/nonexistent/surface.off"), None).unwrap_err();
        assert!(matches!(err, SurfaceError::Io { .. }), "{err}");
    }

    #[test]
    fn capacity_hint_never_exceeds_what_the_bytes_can_hold() {
        assert_eq!(capacity_hint(1_000_000_000_000, 60, 6), 10);
        assert_eq!(capacity_hint(3, 600, 6), 3);
        assert_eq!(capacity_hint(3, 600, 0), 3);
    }
}
pub mod bvh;

//! Wavefront OBJ through `tobj`: every object/group becomes part of one
//! surface, polygons are triangulated by tobj (fans), points, lines, normals,
//! texture coordinates and materials are ignored.

use super::{SurfaceError, SurfaceFormat, TriangleSurface};
use crate::mesh::Point;

pub(super) fn parse(bytes: &[u8]) -> Result<TriangleSurface, SurfaceError> {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let cleaned = positions_and_faces_only(bytes);
    let mut reader = std::io::BufReader::new(&cleaned[..]);
    // Materials never matter for meshing; a missing .mtl must not fail the read.
    let (models, _materials) = tobj::load_obj_buf(&mut reader, &options, |_| {
        Ok((Vec::new(), Default::default()))
    })
    .map_err(|e| SurfaceError::parse(SurfaceFormat::Obj, "body", obj_error(&e)))?;
    let mut surface = TriangleSurface::default();
    for model in &models {
        let mesh = &model.mesh;
        let base = surface.vertices.len() as u64;
        if mesh.positions.len() % 3 != 0 || mesh.indices.len() % 3 != 0 {
            return Err(SurfaceError::parse(
                SurfaceFormat::Obj,
                format!("object {:?}", model.name),
                "positions or indices are not a multiple of 3",
            ));
        }
        surface.vertices.extend(
            mesh.positions
                .chunks_exact(3)
                .map(|c| Point::new(c[0], c[1], c[2])),
        );
        for t in mesh.indices.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (slot, &i) in tri.iter_mut().zip(t) {
                let global = base + i as u64;
                *slot = u32::try_from(global).map_err(|_| {
                    SurfaceError::parse(
                        SurfaceFormat::Obj,
                        format!("object {:?}", model.name),
                        "more than 2^32 vertices",
                    )
                })?;
            }
            surface.triangles.push(tri);
        }
    }
    Ok(surface)
}

/// The OBJ with texture coordinates and normals removed (`vt`/`vn`/`vp`
/// records, and the `/t/n` parts of face corners). Meshing needs neither, and
/// tobj 4.0.5 panics on some out-of-range texture indices (an unchecked
/// `vt * 2` that overflows; found by the `obj` fuzz target), so they never
/// reach it.
fn positions_and_faces_only(bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len() + 1);
    for line in bytes.split_inclusive(|&b| b == b'\n') {
        let line = line.strip_suffix(b"\n").unwrap_or(line);
        let text = line.trim_ascii_start();
        let record = text
            .iter()
            .position(|b| b.is_ascii_whitespace())
            .map_or(text, |e| &text[..e]);
        match record {
            b"vt" | b"vn" | b"vp" => continue,
            b"f" => {
                out.push(b'f');
                for corner in text[1..]
                    .split(|b| b.is_ascii_whitespace())
                    .filter(|t| !t.is_empty())
                {
                    let end = corner
                        .iter()
                        .position(|&b| b == b'/')
                        .unwrap_or(corner.len());
                    out.push(b' ');
                    out.extend_from_slice(&corner[..end]);
                }
            }
            _ => out.extend_from_slice(line),
        }
        out.push(b'\n');
    }
    out
}

fn obj_error(e: &tobj::LoadError) -> String {
    format!("{e} (tobj reports no line number; check the v/f records)")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::validate;

    #[test]
    fn reads_quads_triangulated_across_two_groups() {
        let text = "# tetra + comment\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n\
                    o first\nf 1 3 2\nf 1 2 4\no second\nf 2 3 4\nf 3 1 4\n";
        let s = parse(text.as_bytes()).unwrap();
        assert_eq!(s.triangles.len(), 4);
        let v = validate(s).unwrap();
        assert!((v.report().enclosed_volume - 1.0 / 6.0).abs() < 1e-7);

        let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        assert_eq!(parse(quad.as_bytes()).unwrap().triangles.len(), 2);
    }

    /// The `obj` fuzz target's first crash: texture indices that made tobj's
    /// `vt * 2` overflow (a panic). Texture data is now stripped before tobj.
    #[test]
    fn fuzz_regression_texture_index_overflow() {
        let crash = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\no a 0 0 0\nf 1 3 2\n\
                      f 3/1 1/0 4/1\nvt 0 0\nf 1/9223372036854775807 2/-9223372036854775807 3\n\
                      f 1/4611686018427387904/1 2//3 4\n";
        let s = parse(crash).unwrap();
        assert_eq!(s.vertices.len(), 4);
        assert_eq!(s.triangles.len(), 4);
        let stripped = positions_and_faces_only(b"vt 1 2\nvn 0 0 1\nf 1/2/3 4//5 6\n");
        assert_eq!(stripped, b"f 1 4 6\n");
    }

    #[test]
    fn bad_obj_is_a_typed_error() {
        assert!(matches!(
            parse(b"v 0 0 x\nf 1 2 3\n"),
            Err(SurfaceError::Parse { .. })
        ));
    }
}

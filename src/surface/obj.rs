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
    let mut reader = std::io::BufReader::new(bytes);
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
                .map(|c| Point::new(c[0] as f64, c[1] as f64, c[2] as f64)),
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
        assert!((v.report.enclosed_volume - 1.0 / 6.0).abs() < 1e-7);

        let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        assert_eq!(parse(quad.as_bytes()).unwrap().triangles.len(), 2);
    }

    #[test]
    fn bad_obj_is_a_typed_error() {
        assert!(matches!(
            parse(b"v 0 0 x\nf 1 2 3\n"),
            Err(SurfaceError::Parse { .. })
        ));
    }
}

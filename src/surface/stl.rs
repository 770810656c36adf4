//! STL, ASCII and binary. Binary STL is an 80-byte header, a u32 triangle
//! count and 50-byte records; it is recognised by its exact size
//! (84 + 50·count), checked before anything is read, because many binary
//! exporters also begin their header with `solid`. ASCII goes through
//! `stl_io`. Binary records are decoded here directly: `stl_io` picks ASCII
//! for any file starting with `solid `, so it would misread those binaries, and
//! the record layout is fixed. STL shares no vertices; validation merges them.

use super::{SurfaceError, SurfaceFormat, TriangleSurface};
use crate::mesh::Point;

const HEADER: usize = 84;
const RECORD: usize = 50;

pub(super) fn parse(bytes: &[u8]) -> Result<TriangleSurface, SurfaceError> {
    if bytes.len() >= HEADER {
        let declared = u32::from_le_bytes(bytes[80..84].try_into().expect("4 bytes")) as u64;
        let expected = HEADER as u64 + RECORD as u64 * declared;
        if expected == bytes.len() as u64 {
            return Ok(parse_binary(&bytes[HEADER..]));
        }
        if !looks_ascii(bytes) {
            return Err(SurfaceError::StlSizeMismatch {
                declared,
                expected,
                actual: bytes.len() as u64,
            });
        }
    } else if !looks_ascii(bytes) {
        return Err(SurfaceError::parse(
            SurfaceFormat::Stl,
            format!("byte {}", bytes.len()),
            format!(
                "{} bytes is shorter than a binary STL header (84) and it is not ASCII STL (no `solid`)",
                bytes.len()
            ),
        ));
    }
    parse_ascii(bytes)
}

/// ASCII STL starts with `solid` and is text.
fn looks_ascii(bytes: &[u8]) -> bool {
    let start = bytes
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(bytes.len());
    bytes[start..].starts_with(b"solid")
        && std::str::from_utf8(&bytes[..bytes.len().min(1024)]).is_ok()
}

fn parse_binary(records: &[u8]) -> TriangleSurface {
    let n = records.len() / RECORD;
    let mut vertices = Vec::with_capacity(3 * n);
    let mut triangles = Vec::with_capacity(n);
    for (t, rec) in records.chunks_exact(RECORD).enumerate() {
        let f = |i: usize| {
            let o = 12 + 4 * i;
            f32::from_le_bytes(rec[o..o + 4].try_into().expect("4 bytes")) as f64
        };
        for c in 0..3 {
            vertices.push(Point::new(f(3 * c), f(3 * c + 1), f(3 * c + 2)));
        }
        let base = 3 * t as u32;
        triangles.push([base, base + 1, base + 2]);
    }
    TriangleSurface::new(vertices, triangles)
}

fn parse_ascii(bytes: &[u8]) -> Result<TriangleSurface, SurfaceError> {
    // stl_io insists on "solid " with a name on the first line; many files
    // write a bare "solid" or indent it, so the first line is normalised.
    let start = bytes
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(bytes.len());
    let first_end = bytes[start..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len(), |e| start + e + 1);
    let mut normalised = Vec::with_capacity(bytes.len() - first_end + 16);
    normalised.extend_from_slice(b"solid roimesh\n");
    normalised.extend_from_slice(&bytes[first_end..]);
    let mesh = stl_io::read_stl(&mut std::io::Cursor::new(normalised))
        .map_err(|e| SurfaceError::parse(SurfaceFormat::Stl, "ASCII body", e.to_string()))?;
    let vertices = mesh
        .vertices
        .iter()
        .map(|v| Point::new(v[0] as f64, v[1] as f64, v[2] as f64))
        .collect();
    let triangles = mesh
        .faces
        .iter()
        .map(|f| f.vertices.map(|i| i as u32))
        .collect();
    Ok(TriangleSurface::new(vertices, triangles))
}

/// Binary STL bytes of a surface (for tests, fuzz seeds and benchmarks).
pub fn to_binary_stl(surface: &TriangleSurface) -> Vec<u8> {
    let mut out = vec![0u8; HEADER];
    out[..20].copy_from_slice(b"roimesh binary STL  ");
    out[80..84].copy_from_slice(&(surface.triangles.len() as u32).to_le_bytes());
    for t in 0..surface.triangles.len() {
        let [a, b, c] = surface.triangle(t);
        let n = (b - a).cross(&(c - a)).normalize();
        for v in [n.x, n.y, n.z] {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        for p in [a, b, c] {
            for v in [p.x, p.y, p.z] {
                out.extend_from_slice(&(v as f32).to_le_bytes());
            }
        }
        out.extend_from_slice(&[0, 0]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;
    use crate::surface::validate;

    #[test]
    fn binary_round_trip_of_a_sphere_merges_back_to_the_shared_vertices() {
        let s = shapes::icosphere(Point::origin(), 1.0, 2);
        let bytes = to_binary_stl(&s);
        let read = parse(&bytes).unwrap();
        assert_eq!(read.triangles.len(), s.triangles.len());
        assert_eq!(read.vertices.len(), 3 * s.triangles.len());
        let v = validate(read).unwrap();
        assert_eq!(v.report().vertices, s.vertices.len());
        assert!(!v.report().flipped);
    }

    #[test]
    fn a_binary_header_starting_with_solid_is_still_binary() {
        let s = shapes::box_surface(Point::origin(), Point::new(1., 1., 1.));
        let mut bytes = to_binary_stl(&s);
        bytes[..6].copy_from_slice(b"solid ");
        assert_eq!(parse(&bytes).unwrap().triangles.len(), 12);
    }

    #[test]
    fn a_truncated_binary_stl_is_a_size_error() {
        let s = shapes::box_surface(Point::origin(), Point::new(1., 1., 1.));
        let bytes = to_binary_stl(&s);
        let e = parse(&bytes[..bytes.len() - 7]).unwrap_err();
        assert_eq!(
            e,
            SurfaceError::StlSizeMismatch {
                declared: 12,
                expected: 684,
                actual: 677
            }
        );
    }

    #[test]
    fn a_header_claiming_four_billion_triangles_is_refused_before_reading() {
        let mut bytes = vec![0u8; 84 + 50];
        bytes[80..84].copy_from_slice(&u32::MAX.to_le_bytes());
        match parse(&bytes).unwrap_err() {
            SurfaceError::StlSizeMismatch { declared, .. } => assert_eq!(declared, u32::MAX as u64),
            e => panic!("wrong error {e}"),
        }
        assert!(parse(b"\x00\x01").is_err());
    }

    #[test]
    fn ascii_stl_with_a_bare_solid_line_is_read() {
        let text = "solid\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n   vertex 0 1 0\n  endloop\n endfacet\nendsolid\n";
        let s = parse(text.as_bytes()).unwrap();
        assert_eq!(s.triangles.len(), 1);
        assert_eq!(s.vertices[1], Point::new(1., 0., 0.));
        let bad = "solid x\n facet normal 0 0 1\n  outer loop\n   vertex 0 0\n";
        assert!(matches!(
            parse(bad.as_bytes()),
            Err(SurfaceError::Parse { .. })
        ));
    }
}

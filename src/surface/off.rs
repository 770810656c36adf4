//! OFF (Object File Format, Geomview), ASCII: a header `OFF` (or `COFF`,
//! `NOFF`, ... whose extra per-vertex values are ignored), a counts line
//! `vertices faces edges` (possibly on the header line), the vertices, then
//! faces as `n i1 … in [colour]`, polygons triangulated as fans. `#` starts a
//! comment; blank lines are skipped. Hand-written: no maintained crate reads
//! OFF, and the format is a few lines of tokens.

use super::{capacity_hint, SurfaceError, SurfaceFormat, TriangleSurface};
use crate::mesh::Point;

fn err(line: usize, message: impl Into<String>) -> SurfaceError {
    SurfaceError::parse(SurfaceFormat::Off, format!("line {line}"), message)
}

/// The meaningful lines: (1-based line number, content without comment, byte offset after it).
struct Lines<'a> {
    bytes: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Lines<'a> {
    fn next_record(&mut self) -> Result<Option<(usize, &'a str)>, SurfaceError> {
        while self.pos < self.bytes.len() {
            let rest = &self.bytes[self.pos..];
            let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
            let raw = &rest[..end];
            self.pos += (end + 1).min(rest.len());
            self.line += 1;
            let raw = match raw.iter().position(|&b| b == b'#') {
                Some(c) => &raw[..c],
                None => raw,
            };
            let text = std::str::from_utf8(raw)
                .map_err(|_| {
                    err(
                        self.line,
                        "not text (invalid UTF-8); binary OFF is not supported",
                    )
                })?
                .trim();
            if !text.is_empty() {
                return Ok(Some((self.line, text)));
            }
        }
        Ok(None)
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
}

pub(super) fn parse(bytes: &[u8]) -> Result<TriangleSurface, SurfaceError> {
    let mut lines = Lines {
        bytes,
        pos: 0,
        line: 0,
    };
    let (line, header) = lines
        .next_record()?
        .ok_or_else(|| err(1, "empty file: expected the header OFF"))?;
    let mut tokens = header.split_whitespace();
    let keyword = tokens.next().unwrap_or("");
    let prefix = keyword
        .strip_suffix("OFF")
        .ok_or_else(|| err(line, format!("expected the header OFF, found {keyword:?}")))?;
    if !prefix.chars().all(|c| matches!(c, 'C' | 'N' | 'S' | 'T')) {
        return Err(err(
            line,
            format!("unsupported OFF variant {keyword:?} (only 3D OFF, COFF, NOFF, STOFF)"),
        ));
    }
    let mut counts: Vec<&str> = tokens.collect();
    let mut counts_line = line;
    if counts.is_empty() {
        let (l, text) = lines
            .next_record()?
            .ok_or_else(|| err(line + 1, "missing the counts line `vertices faces edges`"))?;
        counts = text.split_whitespace().collect();
        counts_line = l;
    }
    if counts.len() < 2 {
        return Err(err(
            counts_line,
            "the counts line needs at least `vertices faces`",
        ));
    }
    let count = |s: &str, what: &str| -> Result<u64, SurfaceError> {
        s.parse::<u64>().map_err(|_| {
            err(
                counts_line,
                format!("the {what} count {s:?} is not a non-negative integer"),
            )
        })
    };
    let n_vertices = count(counts[0], "vertex")?;
    let n_faces = count(counts[1], "face")?;

    // The shortest vertex line is "0 0 0\n" (6 bytes) and face line "3 0 1 2\n" (8):
    // the header's counts are believed only as far as the bytes left can hold.
    let mut vertices = Vec::with_capacity(capacity_hint(n_vertices, lines.remaining(), 6));
    for k in 0..n_vertices {
        let (l, text) = lines.next_record()?.ok_or_else(|| {
            err(
                lines.line,
                format!("the file ends after {k} of the {n_vertices} vertices the header declares"),
            )
        })?;
        let mut xyz = [0.0f64; 3];
        let mut it = text.split_whitespace();
        for (axis, slot) in xyz.iter_mut().enumerate() {
            let tok = it
                .next()
                .ok_or_else(|| err(l, format!("vertex {k} has {axis} coordinates, expected 3")))?;
            *slot = tok
                .parse::<f64>()
                .map_err(|_| err(l, format!("vertex {k}: {tok:?} is not a number")))?;
        }
        vertices.push(Point::new(xyz[0], xyz[1], xyz[2]));
    }

    let mut triangles = Vec::with_capacity(capacity_hint(n_faces, lines.remaining(), 8));
    let mut polygon: Vec<u32> = Vec::new();
    for k in 0..n_faces {
        let (l, text) = lines.next_record()?.ok_or_else(|| {
            err(
                lines.line,
                format!("the file ends after {k} of the {n_faces} faces the header declares"),
            )
        })?;
        let mut it = text.split_whitespace();
        let n_tok = it.next().unwrap_or("");
        let n: usize = n_tok.parse().map_err(|_| {
            err(
                l,
                format!("face {k}: the corner count {n_tok:?} is not an integer"),
            )
        })?;
        if n < 3 {
            return Err(err(
                l,
                format!("face {k} has {n} corners; a face needs at least 3"),
            ));
        }
        polygon.clear();
        for c in 0..n {
            let tok = it
                .next()
                .ok_or_else(|| err(l, format!("face {k} declares {n} corners but lists {c}")))?;
            polygon.push(tok.parse::<u32>().map_err(|_| {
                err(
                    l,
                    format!(
                        "face {k}: the vertex index {tok:?} is not a non-negative 32-bit integer"
                    ),
                )
            })?);
        }
        for c in 1..n - 1 {
            triangles.push([polygon[0], polygon[c], polygon[c + 1]]);
        }
    }
    Ok(TriangleSurface::new(vertices, triangles))
}

/// OFF text of a surface (for tests, fuzz seeds and benchmarks); `{:?}` of
/// f64 is the shortest text that reads back to the same value.
pub fn to_off(surface: &TriangleSurface) -> String {
    use std::fmt::Write;
    let mut out = String::with_capacity(32 * (surface.vertices.len() + surface.triangles.len()));
    let _ = writeln!(
        out,
        "OFF\n{} {} 0",
        surface.vertices.len(),
        surface.triangles.len()
    );
    for p in &surface.vertices {
        let _ = writeln!(out, "{:?} {:?} {:?}", p.x, p.y, p.z);
    }
    for [a, b, c] in &surface.triangles {
        let _ = writeln!(out, "3 {a} {b} {c}");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::{parse_surface, validate};

    const CUBE: &str = "OFF
# a unit cube with quads
8 6 12

0 0 0
1 0 0
1 1 0   # comment after data
0 1 0
0 0 1
1 0 1
1 1 1
0 1 1
4 0 3 2 1
4 4 5 6 7
4 0 1 5 4
4 1 2 6 5
4 2 3 7 6
4 3 0 4 7
";

    #[test]
    fn reads_comments_blank_lines_and_triangulates_quads() {
        let s = parse_surface(CUBE.as_bytes(), SurfaceFormat::Off).unwrap();
        assert_eq!(s.vertices.len(), 8);
        assert_eq!(s.triangles.len(), 12);
        assert_eq!(s.triangles[0], [0, 3, 2]);
        assert_eq!(s.triangles[1], [0, 2, 1]);
        let v = validate(s).unwrap();
        assert!((v.report().enclosed_volume - 1.0).abs() < 1e-12);
    }

    #[test]
    fn counts_on_the_header_line_and_colour_columns_are_accepted() {
        let text = "COFF 4 4 0\n0 0 0 1 0 0 1\n1 0 0 1 0 0 1\n0 1 0 1 0 0 1\n0 0 1 1 0 0 1\n\
                    3 0 2 1 255 0 0\n3 0 1 3\n3 1 2 3\n3 2 0 3\n";
        let s = parse(text.as_bytes()).unwrap();
        assert_eq!(s.triangles.len(), 4);
        assert!((validate(s).unwrap().report().enclosed_volume - 1.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn a_header_claiming_a_trillion_vertices_is_an_error_not_an_allocation() {
        let text = "OFF\n1000000000000 2000000000000 0\n0 0 0\n1 0 0\n";
        let e = parse(text.as_bytes()).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("ends after 2 of the 1000000000000 vertices"),
            "{msg}"
        );
    }

    #[test]
    fn malformed_lines_name_the_line() {
        let e = parse(b"OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n").unwrap_err();
        assert!(e.to_string().contains("line 4"), "{e}");
        let e = parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n").unwrap_err();
        assert!(
            e.to_string().contains("declares 4 corners but lists 3"),
            "{e}"
        );
        let e = parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 -2\n").unwrap_err();
        assert!(e.to_string().contains("line 6"), "{e}");
        assert!(parse(b"PLY\n").is_err());
        assert!(parse(b"").is_err());
        assert!(parse(b"4OFF\n").is_err());
        assert!(parse(b"OFF\n\xff\xfe").is_err());
    }

    #[test]
    fn to_off_reads_back_exactly() {
        let s = crate::surface::shapes::folded_sphere(Point::new(0.1, 0.2, 0.3), 1.7, 0.2, 3, 2);
        assert_eq!(parse(to_off(&s).as_bytes()).unwrap(), s);
    }

    #[test]
    fn an_index_out_of_range_is_left_for_validation_to_name() {
        let s = parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n").unwrap();
        assert!(matches!(
            validate(s).unwrap_err(),
            SurfaceError::IndexOutOfRange {
                triangle: 0,
                index: 7,
                vertices: 3,
                ..
            }
        ));
    }
}

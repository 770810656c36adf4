//! OFF (Object File Format, Geomview), ASCII: a header `OFF` (or `COFF`,
//! `NOFF`, ... whose extra per-vertex values are ignored), a counts line
//! `vertices faces edges` (possibly on the header line), the vertices, then
//! faces as `n i1 … in [colour]`, polygons triangulated as fans. `#` starts a
//! comment; blank lines are skipped. Hand-written: no maintained crate reads
//! OFF, and the format is a few lines of tokens.

use super::{SurfaceError, SurfaceFormat, TriangleSurface};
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
    /// The next line, without its comment and trimmed: `None` when it holds
    /// nothing, `Some(Err)` when it is not UTF-8. Call only while bytes remain.
    fn next_line(&mut self) -> Option<Result<&'a str, ()>> {
        let rest = &self.bytes[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        let raw = &rest[..end];
        self.pos += (end + 1).min(rest.len());
        self.line += 1;
        let raw = match raw.iter().position(|&b| b == b'#') {
            Some(c) => &raw[..c],
            None => raw,
        };
        match std::str::from_utf8(raw) {
            Ok(text) => {
                let text = text.trim();
                (!text.is_empty()).then_some(Ok(text))
            }
            Err(_) => Some(Err(())),
        }
    }

    fn next_record(&mut self) -> Result<Option<(usize, &'a str)>, SurfaceError> {
        while self.pos < self.bytes.len() {
            match self.next_line() {
                Some(Ok(text)) => return Ok(Some((self.line, text))),
                Some(Err(())) => {
                    return Err(err(
                        self.line,
                        "not text (invalid UTF-8); binary OFF is not supported",
                    ))
                }
                None => {}
            }
        }
        Ok(None)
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

    let (vertices, triangles) = body(
        bytes,
        lines.pos,
        lines.line,
        (n_vertices, n_faces),
        PIECE_BYTES,
    )?;
    Ok(TriangleSurface::new(vertices, triangles))
}

/// Vertices and the faces' triangles, in file order.
type Records = (Vec<Point>, Vec<[u32; 3]>);

/// The body's bytes one thread parses at a time (cut after a line break).
const PIECE_BYTES: usize = 1 << 20;

/// A piece of the body: its byte range, the line number before its first
/// line, and the index of its first record (vertices, then faces).
#[derive(Clone, Copy)]
struct Piece {
    start: usize,
    end: usize,
    line: usize,
    record: u64,
}

/// The vertices and faces after the counts line, parsed in parallel: the
/// text is cut into pieces at line breaks; a first pass counts each piece's
/// lines and records (so every piece knows its first line number and
/// whether its records are vertices or faces), a second parses them. The
/// result and every error are those of reading the records in order: the
/// first bad record of the file wins, and what follows the last face the
/// header declares is not read. Records are counted as [`Lines`] yields
/// them (a line that is not UTF-8 counts, since reading it is the error).
fn body(
    bytes: &[u8],
    start: usize,
    line: usize,
    (n_vertices, n_faces): (u64, u64),
    piece_bytes: usize,
) -> Result<Records, SurfaceError> {
    use rayon::prelude::*;
    let mut pieces = Vec::new();
    let mut from = start;
    while from < bytes.len() {
        let mut end = (from + piece_bytes.max(1)).min(bytes.len());
        if let Some(k) = bytes[end..].iter().position(|&b| b == b'\n') {
            end += k + 1;
        } else {
            end = bytes.len();
        }
        pieces.push(Piece {
            start: from,
            end,
            line: 0,
            record: 0,
        });
        from = end;
    }
    let counts: Vec<(usize, u64)> = pieces
        .par_iter()
        .map(|p| lines_and_records(&bytes[p.start..p.end]))
        .collect();
    let (mut next_line, mut next_record) = (line, 0u64);
    for (piece, (lines, records)) in pieces.iter_mut().zip(&counts) {
        piece.line = next_line;
        piece.record = next_record;
        next_line += lines;
        next_record += records;
    }
    let wanted = n_vertices.saturating_add(n_faces);
    let parsed: Vec<Result<Records, SurfaceError>> = pieces
        .par_iter()
        .zip(&counts)
        .filter(|(p, _)| p.record < wanted)
        .map(|(p, &(_, records))| {
            let mut lines = Lines {
                bytes: &bytes[p.start..p.end],
                pos: 0,
                line: p.line,
            };
            // Only the records the header wants: junk after the last face is not read.
            let records = records.min(wanted - p.record);
            let vertex_records = n_vertices.saturating_sub(p.record).min(records);
            let mut vertices = Vec::with_capacity(vertex_records as usize);
            let mut triangles = Vec::with_capacity((records - vertex_records) as usize);
            let mut polygon: Vec<u32> = Vec::new();
            let mut record = p.record;
            while record < wanted {
                let Some((l, text)) = lines.next_record()? else {
                    break;
                };
                if record < n_vertices {
                    vertices.push(vertex(l, record, text)?);
                } else {
                    face(l, record - n_vertices, text, &mut polygon, &mut triangles)?;
                }
                record += 1;
            }
            Ok((vertices, triangles))
        })
        .collect();
    // One allocation each for the whole surface, each piece freed once copied.
    let mut vertices = Vec::with_capacity(next_record.min(n_vertices) as usize);
    let mut triangles = Vec::with_capacity(
        parsed
            .iter()
            .map(|p| p.as_ref().map_or(0, |r| r.1.len()))
            .sum(),
    );
    for piece in parsed {
        let (v, t) = piece?;
        vertices.extend_from_slice(&v);
        triangles.extend_from_slice(&t);
    }
    if next_record < n_vertices {
        return Err(err(
            next_line,
            format!(
                "the file ends after {next_record} of the {n_vertices} vertices the header declares"
            ),
        ));
    }
    if next_record < wanted {
        return Err(err(
            next_line,
            format!(
                "the file ends after {} of the {n_faces} faces the header declares",
                next_record - n_vertices
            ),
        ));
    }
    Ok((vertices, triangles))
}

/// The lines and records of a piece, counted as [`Lines`] reads them but
/// without decoding pure ASCII lines (most of a file): such a line holds a
/// record when a byte before its comment is not whitespace (what
/// `str::trim` removes of ASCII: space and `\t` to `\r`).
fn lines_and_records(piece: &[u8]) -> (usize, u64) {
    let mut lines = 0;
    let mut records = 0;
    let mut rest = piece;
    while !rest.is_empty() {
        let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        let raw = &rest[..end];
        rest = &rest[(end + 1).min(rest.len())..];
        lines += 1;
        let raw = match raw.iter().position(|&b| b == b'#') {
            Some(c) => &raw[..c],
            None => raw,
        };
        let holds = if raw.is_ascii() {
            raw.iter()
                .any(|&b| b != b' ' && !(b'\t'..=b'\r').contains(&b))
        } else {
            std::str::from_utf8(raw).map_or(true, |text| !text.trim().is_empty())
        };
        records += u64::from(holds);
    }
    (lines, records)
}

/// Vertex `k` from its record: three coordinates, further columns ignored.
fn vertex(l: usize, k: u64, text: &str) -> Result<Point, SurfaceError> {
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
    Ok(Point::new(xyz[0], xyz[1], xyz[2]))
}

/// Face `k` from its record (`n i1 … in [colour]`), triangulated as a fan
/// into `triangles`; `polygon` is scratch space.
fn face(
    l: usize,
    k: u64,
    text: &str,
    polygon: &mut Vec<u32>,
    triangles: &mut Vec<[u32; 3]>,
) -> Result<(), SurfaceError> {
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
                format!("face {k}: the vertex index {tok:?} is not a non-negative 32-bit integer"),
            )
        })?);
    }
    for c in 1..n - 1 {
        triangles.push([polygon[0], polygon[c], polygon[c + 1]]);
    }
    Ok(())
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

    /// The records read one by one, as the parser did before it went parallel.
    fn serial(text: &[u8]) -> Result<TriangleSurface, SurfaceError> {
        let mut lines = Lines {
            bytes: text,
            pos: 0,
            line: 0,
        };
        lines.next_record()?;
        let (_, counts) = lines.next_record()?.unwrap();
        let n: Vec<u64> = counts
            .split_whitespace()
            .map(|c| c.parse().unwrap())
            .collect();
        let (mut vertices, mut triangles, mut polygon) = (vec![], vec![], vec![]);
        for k in 0..n[0] + n[1] {
            let Some((l, t)) = lines.next_record()? else {
                let what = if k < n[0] { "vertices" } else { "faces" };
                return Err(err(lines.line, format!("ends ({what})")));
            };
            if k < n[0] {
                vertices.push(vertex(l, k, t)?);
            } else {
                face(l, k - n[0], t, &mut polygon, &mut triangles)?;
            }
        }
        Ok(TriangleSurface::new(vertices, triangles))
    }

    #[test]
    fn pieces_of_any_size_read_what_one_pass_reads_and_fail_where_it_fails() {
        let s = crate::shapes::icosphere(Point::new(0.5, -1.0, 2.0), 1.3, 1);
        // Comments after data and on lines of their own, blank lines, and a
        // line of a non-breaking space (blank once trimmed), here and there.
        let mut text = String::new();
        for (i, line) in to_off(&s).lines().enumerate() {
            text.push_str(line);
            if i % 7 == 3 {
                text.push_str("  # after\n\n# own line\n\u{a0}");
            }
            text.push('\n');
        }
        let mut cases: Vec<Vec<u8>> = vec![text.clone().into_bytes()];
        let lines: Vec<&str> = text.lines().collect();
        for bad in [12, 30, lines.len() - 5] {
            let mut broken = lines.clone();
            broken[bad] = "1 x 0";
            cases.push((broken.join("\n") + "\n").into_bytes());
        }
        let mut not_utf8 = text.clone().into_bytes();
        let at = not_utf8.len() / 2;
        not_utf8.splice(at..at, *b"\xff\n");
        cases.push(not_utf8);
        let mut trailing = text.clone().into_bytes();
        trailing.extend_from_slice(b"garbage \xff after the last face\n");
        cases.push(trailing);
        cases.push(text.as_bytes()[..text.len() * 2 / 3].to_vec());
        cases.push(text.as_bytes()[..text.len() / 5].to_vec());
        for case in &cases {
            let one_pass = serial(case);
            for piece in [1, 7, 64, 500, usize::MAX / 2] {
                let mut lines = Lines {
                    bytes: case,
                    pos: 0,
                    line: 0,
                };
                lines.next_record().unwrap();
                let (_, counts) = lines.next_record().unwrap().unwrap();
                let n: Vec<u64> = counts
                    .split_whitespace()
                    .map(|c| c.parse().unwrap())
                    .collect();
                let got = body(case, lines.pos, lines.line, (n[0], n[1]), piece)
                    .map(|(v, t)| TriangleSurface::new(v, t));
                match (&one_pass, &got) {
                    (Ok(a), Ok(b)) => assert_eq!(a, b, "piece {piece}"),
                    (Err(a), Err(b)) => {
                        let line = |e: &SurfaceError| {
                            let m = e.to_string();
                            m[m.find("line ").unwrap()..]
                                .split(':')
                                .next()
                                .unwrap()
                                .to_string()
                        };
                        assert_eq!(line(a), line(b), "piece {piece}: {a} / {b}");
                    }
                    _ => panic!("piece {piece}: {one_pass:?} / {got:?}"),
                }
            }
            assert_eq!(parse(case).is_ok(), one_pass.is_ok());
        }
        assert_eq!(parse(cases[0].as_slice()).unwrap(), s);
    }

    #[test]
    fn counting_records_agrees_with_reading_them() {
        let cases: [&[u8]; 8] = [
            b"",
            b"\n\n",
            b"a\nb",
            b" \t\x0b\x0c\r \n# only a comment\n  1 2 3 # x\n",
            "\u{a0}\u{2003}\n\u{a0}x\n".as_bytes(),
            b"\xff\n\xfe#\n#\xff\n",
            b"\x1c\n\x0b\n",
            b"1\r\n2\r\n\r\n",
        ];
        for case in cases {
            let mut lines = Lines {
                bytes: case,
                pos: 0,
                line: 0,
            };
            let mut records = 0;
            while lines.pos < case.len() {
                records += u64::from(lines.next_line().is_some());
            }
            assert_eq!(lines_and_records(case), (lines.line, records), "{case:?}");
        }
    }

    #[test]
    fn to_off_reads_back_exactly() {
        let s = crate::shapes::folded_sphere(Point::new(0.1, 0.2, 0.3), 1.7, 0.2, 3, 2);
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

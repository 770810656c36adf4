//! PLY (Stanford polygon format): ASCII, binary little-endian and binary
//! big-endian. Only `vertex` (x, y, z) and `face` (`vertex_indices` or
//! `vertex_index` list) matter; every other element and property is decoded
//! and dropped, so files with normals, colours or extra elements still read.
//!
//! Hand-written rather than through `ply-rs` (0.1.3, its latest release, is
//! years old): it decodes every element into a `LinkedHashMap` keyed by
//! property name, one map per vertex, which is slow and memory-hungry for 10⁶
//! vertices. The part of PLY a triangle surface needs is small, and here every
//! count from the header is checked against the bytes left before anything is
//! allocated.

use super::{capacity_hint, SurfaceError, SurfaceFormat, TriangleSurface};
use crate::mesh::Point;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Clone, Debug)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    properties: Vec<Property>,
}

impl Element {
    /// The fewest bytes one instance can take (binary), or tokens×2 (ASCII "0 ").
    fn min_size(&self, ascii: bool) -> usize {
        self.properties
            .iter()
            .map(|p| match (&p.kind, ascii) {
                (_, true) => 2,
                (Kind::Scalar(s), false) => s.size(),
                (Kind::List { count, .. }, false) => count.size(),
            })
            .sum::<usize>()
            .max(1)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

fn err(location: impl Into<String>, message: impl Into<String>) -> SurfaceError {
    SurfaceError::parse(SurfaceFormat::Ply, location, message)
}

/// The header's elements, its encoding and the byte offset where the body starts.
fn parse_header(bytes: &[u8]) -> Result<(Vec<Element>, Encoding, usize), SurfaceError> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut next_line = |pos: &mut usize| -> Option<(usize, &[u8])> {
        if *pos >= bytes.len() {
            return None;
        }
        let rest = &bytes[*pos..];
        let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        *pos += (end + 1).min(rest.len());
        line_no += 1;
        let line = &rest[..end];
        Some((line_no, line.strip_suffix(b"\r").unwrap_or(line)))
    };
    match next_line(&mut pos) {
        Some((_, b"ply")) => {}
        _ => return Err(err("line 1", "expected the magic line `ply`")),
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let (n, raw) = next_line(&mut pos)
            .ok_or_else(|| err(format!("byte {pos}"), "the header has no `end_header`"))?;
        let at = format!("line {n}");
        let text = std::str::from_utf8(raw).map_err(|_| err(&at, "the header is not text"))?;
        let words: Vec<&str> = text.split_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => {
                encoding = Some(match *f {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::LittleEndian,
                    "binary_big_endian" => Encoding::BigEndian,
                    other => return Err(err(&at, format!("unknown format {other:?}"))),
                })
            }
            ["element", name, count] => {
                let count = count.parse::<u64>().map_err(|_| {
                    err(
                        &at,
                        format!("element {name}: count {count:?} is not a non-negative integer"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let e = elements
                    .last_mut()
                    .ok_or_else(|| err(&at, "a property before any element"))?;
                let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return Err(err(&at, format!("unknown list types {count:?} {item:?}")));
                };
                if !count.is_integer() {
                    return Err(err(&at, "a list count must have an integer type"));
                }
                e.properties.push(Property {
                    name: name.to_string(),
                    kind: Kind::List { count, item },
                });
            }
            ["property", ty, name] => {
                let e = elements
                    .last_mut()
                    .ok_or_else(|| err(&at, "a property before any element"))?;
                let ty =
                    Scalar::parse(ty).ok_or_else(|| err(&at, format!("unknown type {ty:?}")))?;
                e.properties.push(Property {
                    name: name.to_string(),
                    kind: Kind::Scalar(ty),
                });
            }
            ["end_header"] => break,
            _ => return Err(err(&at, format!("unexpected header line {text:?}"))),
        }
    }
    let encoding = encoding.ok_or_else(|| err("header", "no `format` line"))?;
    Ok((elements, encoding, pos))
}

/// Where the body's values come from.
enum Body<'a> {
    Ascii {
        bytes: &'a [u8],
        pos: usize,
        line: usize,
        tokens: std::str::SplitAsciiWhitespace<'a>,
    },
    Binary {
        bytes: &'a [u8],
        pos: usize,
        big_endian: bool,
    },
}

impl<'a> Body<'a> {
    fn location(&self) -> String {
        match self {
            Body::Ascii { line, .. } => format!("line {line}"),
            Body::Binary { pos, .. } => format!("byte {pos}"),
        }
    }

    fn remaining(&self) -> usize {
        match self {
            Body::Ascii { bytes, pos, .. } | Body::Binary { bytes, pos, .. } => bytes.len() - pos,
        }
    }

    /// ASCII: one element instance per line.
    fn start_instance(&mut self, what: &dyn Fn() -> String) -> Result<(), SurfaceError> {
        if let Body::Ascii {
            bytes,
            pos,
            line,
            tokens,
        } = self
        {
            loop {
                if *pos >= bytes.len() {
                    return Err(err(
                        format!("line {line}"),
                        format!("the file ends before {}", what()),
                    ));
                }
                let rest = &bytes[*pos..];
                let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
                *pos += (end + 1).min(rest.len());
                *line += 1;
                let text = std::str::from_utf8(&rest[..end])
                    .map_err(|_| err(format!("line {line}"), "not text"))?;
                if !text.trim().is_empty() {
                    *tokens = text.split_ascii_whitespace();
                    return Ok(());
                }
            }
        }
        Ok(())
    }

    fn value(&mut self, ty: Scalar, what: &dyn Fn() -> String) -> Result<f64, SurfaceError> {
        match self {
            Body::Ascii { line, tokens, .. } => {
                let tok = tokens
                    .next()
                    .ok_or_else(|| err(format!("line {line}"), format!("{} is missing", what())))?;
                let v: f64 = tok.parse().map_err(|_| {
                    err(
                        format!("line {line}"),
                        format!("{}: {tok:?} is not a number", what()),
                    )
                })?;
                if ty.is_integer() && v.fract() != 0.0 {
                    return Err(err(
                        format!("line {line}"),
                        format!("{}: {tok:?} is not an integer", what()),
                    ));
                }
                Ok(v)
            }
            Body::Binary {
                bytes,
                pos,
                big_endian,
            } => {
                let n = ty.size();
                if bytes.len() - *pos < n {
                    return Err(err(
                        format!("byte {pos}"),
                        format!("the file ends inside {}", what()),
                    ));
                }
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(&bytes[*pos..*pos + n]);
                if *big_endian {
                    b[..n].reverse();
                }
                *pos += n;
                Ok(match ty {
                    Scalar::I8 => b[0] as i8 as f64,
                    Scalar::U8 => b[0] as f64,
                    Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }
}

pub(super) fn parse(bytes: &[u8]) -> Result<TriangleSurface, SurfaceError> {
    let (elements, encoding, body_start) = parse_header(bytes)?;
    let body = &bytes[body_start..];
    let mut src = match encoding {
        Encoding::Ascii => Body::Ascii {
            bytes: body,
            pos: 0,
            line: bytes[..body_start].iter().filter(|&&b| b == b'\n').count(),
            tokens: "".split_ascii_whitespace(),
        },
        Encoding::LittleEndian | Encoding::BigEndian => Body::Binary {
            bytes: body,
            pos: 0,
            big_endian: encoding == Encoding::BigEndian,
        },
    };
    if !elements.iter().any(|e| e.name == "vertex") {
        return Err(err("header", "no `vertex` element"));
    }
    let ascii = encoding == Encoding::Ascii;
    let mut vertices: Vec<Point> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut polygon: Vec<u32> = Vec::new();
    for element in &elements {
        let is_vertex = element.name == "vertex";
        let is_face = element.name == "face";
        let axis = |n: &str| {
            element
                .properties
                .iter()
                .position(|p| p.name == n && matches!(p.kind, Kind::Scalar(_)))
        };
        let xyz = if is_vertex {
            match (axis("x"), axis("y"), axis("z")) {
                (Some(x), Some(y), Some(z)) => Some([x, y, z]),
                _ => return Err(err("header", "the vertex element lacks scalar x, y or z")),
            }
        } else {
            None
        };
        let indices = if is_face {
            Some(
                element
                    .properties
                    .iter()
                    .position(|p| {
                        (p.name == "vertex_indices" || p.name == "vertex_index")
                            && matches!(p.kind, Kind::List { .. })
                    })
                    .ok_or_else(|| err("header", "the face element has no vertex_indices list"))?,
            )
        } else {
            None
        };
        let cap = capacity_hint(element.count, src.remaining(), element.min_size(ascii));
        if is_vertex {
            vertices.reserve(cap);
        } else if is_face {
            triangles.reserve(cap);
        }
        for k in 0..element.count {
            src.start_instance(&|| format!("{} {k} of {}", element.name, element.count))?;
            let mut coords = [0.0f64; 3];
            for (pi, prop) in element.properties.iter().enumerate() {
                let what = || format!("{} {k} property {}", element.name, prop.name);
                match prop.kind {
                    Kind::Scalar(ty) => {
                        let v = src.value(ty, &what)?;
                        if let Some(axes) = xyz {
                            if let Some(a) = axes.iter().position(|&i| i == pi) {
                                coords[a] = v;
                            }
                        }
                    }
                    Kind::List { count, item } => {
                        let n = src.value(count, &what)?;
                        if n < 0.0 {
                            return Err(err(
                                src.location(),
                                format!("{}: negative list length", what()),
                            ));
                        }
                        let n = n as u64;
                        // ASCII lists end with their line; binary ones must fit the bytes left.
                        if !ascii && n.saturating_mul(item.size() as u64) > src.remaining() as u64 {
                            return Err(err(
                                src.location(),
                                format!(
                                    "{}: a list of {n} values runs past the end of the file",
                                    what()
                                ),
                            ));
                        }
                        let take = indices == Some(pi);
                        if take {
                            if n < 3 {
                                return Err(err(
                                    src.location(),
                                    format!("face {k} has {n} corners; a face needs at least 3"),
                                ));
                            }
                            if !item.is_integer() {
                                return Err(err(
                                    src.location(),
                                    "vertex indices must have an integer type",
                                ));
                            }
                            polygon.clear();
                        }
                        for _ in 0..n {
                            let v = src.value(item, &what)?;
                            if take {
                                if v < 0.0 || v > u32::MAX as f64 {
                                    return Err(err(
                                        src.location(),
                                        format!(
                                            "face {k}: vertex index {v} is negative or too large"
                                        ),
                                    ));
                                }
                                polygon.push(v as u32);
                            }
                        }
                        if take {
                            for c in 1..polygon.len() - 1 {
                                triangles.push([polygon[0], polygon[c], polygon[c + 1]]);
                            }
                        }
                    }
                }
            }
            if is_vertex {
                vertices.push(Point::new(coords[0], coords[1], coords[2]));
            }
        }
    }
    Ok(TriangleSurface::new(vertices, triangles))
}

/// Binary little-endian PLY bytes of a surface (for tests, fuzz seeds and benchmarks).
pub fn to_binary_ply(surface: &TriangleSurface) -> Vec<u8> {
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by roimesh\nelement vertex {}\n\
         property double x\nproperty double y\nproperty double z\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        surface.vertices.len(),
        surface.triangles.len()
    )
    .into_bytes();
    for p in &surface.vertices {
        for v in [p.x, p.y, p.z] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    for t in &surface.triangles {
        out.push(3);
        for &v in t {
            out.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;
    use crate::surface::validate;

    const ASCII_TETRA: &str = "ply\nformat ascii 1.0\ncomment a tetrahedron\n\
        element vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n\
        element face 4\nproperty list uchar int vertex_indices\n\
        element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n\
        0 0 0 255\n1 0 0 255\n0 1 0 255\n\n0 0 1 255\n3 0 2 1\n3 0 1 3\n3 1 2 3\n3 2 0 3\n0 1\n";

    #[test]
    fn reads_ascii_with_extra_properties_and_elements() {
        let s = parse(ASCII_TETRA.as_bytes()).unwrap();
        assert_eq!(s.vertices.len(), 4);
        assert_eq!(
            s.triangles,
            vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]]
        );
        assert!((validate(s).unwrap().report().enclosed_volume - 1.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn binary_little_endian_round_trip() {
        let s = shapes::torus(2.0, 0.5, 12, 8);
        assert_eq!(parse(&to_binary_ply(&s)).unwrap(), s);
    }

    #[test]
    fn binary_big_endian_and_quads() {
        let mut out = b"ply\r\nformat binary_big_endian 1.0\r\nelement vertex 4\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\nelement face 1\r\nproperty list uchar uint vertex_index\r\nend_header\n".to_vec();
        for p in [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]] {
            for v in p {
                out.extend_from_slice(&v.to_be_bytes());
            }
        }
        out.push(4);
        for i in 0u32..4 {
            out.extend_from_slice(&i.to_be_bytes());
        }
        let s = parse(&out).unwrap();
        assert_eq!(s.vertices[2], Point::new(1., 1., 0.));
        assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn a_header_claiming_a_trillion_vertices_is_an_error_not_an_allocation() {
        let text = "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\n\
                    property double x\nproperty double y\nproperty double z\nend_header\n\0\0\0\0";
        let e = parse(text.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("ends inside vertex 0"), "{e}");
        let text = "ply\nformat ascii 1.0\nelement vertex 1000000000000\n\
                    property double x\nproperty double y\nproperty double z\nend_header\n0 0 0\n";
        let e = parse(text.as_bytes()).unwrap_err();
        assert!(
            e.to_string()
                .contains("ends before vertex 1 of 1000000000000"),
            "{e}"
        );
    }

    #[test]
    fn a_list_longer_than_the_file_is_refused() {
        let mut out = b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n".to_vec();
        out.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = parse(&out).unwrap_err();
        assert!(e.to_string().contains("runs past the end"), "{e}");
    }

    #[test]
    fn bad_headers_name_the_line() {
        let e = parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n")
            .unwrap_err();
        assert!(e.to_string().contains("line 4"), "{e}");
        assert!(parse(b"ply\nformat ascii 1.0\n").is_err());
        assert!(parse(b"plx\n").is_err());
        assert!(parse(b"ply\nformat ascii 1.0\nelement face 1\nend_header\n").is_err());
        let e = parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 zero 0\n").unwrap_err();
        assert!(e.to_string().contains("line 8"), "{e}");
    }
}

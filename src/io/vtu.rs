//! VTK XML unstructured grid (`.vtu`), after VTK's "VTK File Formats"
//! document and what vtkXMLUnstructuredGridWriter really writes.
//!
//! Written by default as appended raw binary, uncompressed, UInt64 headers:
//! ParaView and VTK then read every array with one `memcpy`-like pass, no
//! base64 decoding and no inflating, which is the fastest to open (at the
//! price of larger files than VTK's zlib default). Arrays: Float64 points,
//! Int64 connectivity/offsets, UInt8 types; CellData `region` (0 rest, 1 RoI),
//! `roi_id` (0 rest, k the k-th RoI),
//! `on_boundary` (0/1), `valid` (0/1) and the Float64 quality fields
//! `scaled_jacobian`, `jacobian_ratio`, `aspect_ratio` ([`super::CellFields`]),
//! PointData `boundary` (0/1) and, for a repaired mesh, `displacement`
//! (Float64 × 3). Units and provenance: an XML comment after the declaration.
//!
//! Read: ASCII, inline base64 binary, appended raw and appended base64, each
//! optionally zlib-compressed (vtkZLibDataCompressor blocks), UInt32 or UInt64
//! headers, either byte order, any numeric array type, several pieces.

use super::{assemble, MeshReadError, Tags, VolumeFormat};
use crate::mesh::{Point, Region, VolumeMesh};
use base64::Engine;
use std::io::{Read, Write};

const F: VolumeFormat = VolumeFormat::Vtu;

/// How the arrays of a written VTU file are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VtuEncoding {
    /// Numbers as text inside each DataArray.
    Ascii,
    /// Base64 of (UInt64 byte count + raw bytes) inside each DataArray.
    InlineBase64,
    /// Raw bytes after `<AppendedData encoding="raw">_` (the default of [`super::write_volume`]).
    AppendedRaw,
}

enum Array {
    F64(Vec<f64>),
    I64(Vec<i64>),
    U8(Vec<u8>),
}

impl Array {
    fn type_name(&self) -> &'static str {
        match self {
            Array::F64(_) => "Float64",
            Array::I64(_) => "Int64",
            Array::U8(_) => "UInt8",
        }
    }
    fn bytes(&self) -> Vec<u8> {
        match self {
            Array::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Array::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Array::U8(v) => v.clone(),
        }
    }
    fn ascii(&self, out: &mut impl Write) -> std::io::Result<()> {
        match self {
            Array::F64(v) => {
                for c in v.chunks(3) {
                    for x in c {
                        write!(out, "{x:?} ")?;
                    }
                    writeln!(out)?;
                }
            }
            Array::I64(v) => {
                for c in v.chunks(16) {
                    for x in c {
                        write!(out, "{x} ")?;
                    }
                    writeln!(out)?;
                }
            }
            Array::U8(v) => {
                for c in v.chunks(32) {
                    for x in c {
                        write!(out, "{x} ")?;
                    }
                    writeln!(out)?;
                }
            }
        }
        Ok(())
    }
}

/// Writes VTU with the default encoding (appended raw).
/// Writes VTU with a chosen encoding and no annotations but the version.
pub fn write_vtu_with(
    mesh: &VolumeMesh,
    encoding: VtuEncoding,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let fields = super::CellFields::of(mesh);
    write(mesh, encoding, &super::Annotations::default(), &fields, out)
}

pub(super) fn write(
    mesh: &VolumeMesh,
    encoding: VtuEncoding,
    notes: &super::Annotations,
    fields: &super::CellFields,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let mask = mesh.boundary_mask();
    let mut connectivity = Vec::with_capacity(mesh.cells.len() * 8);
    let mut offsets = Vec::with_capacity(mesh.cells.len());
    for c in &mesh.cells {
        connectivity.extend(c.nodes().iter().map(|&n| n as i64));
        offsets.push(connectivity.len() as i64);
    }
    // (section, name, components, data)
    let mut arrays: Vec<(&str, &str, usize, Array)> = vec![
        (
            "PointData",
            "boundary",
            1,
            Array::U8(mask.iter().map(|&b| b as u8).collect()),
        ),
        (
            "CellData",
            "region",
            1,
            Array::U8(
                mesh.cells
                    .iter()
                    .map(|c| (c.tags.region == Region::Roi) as u8)
                    .collect(),
            ),
        ),
        (
            "CellData",
            "roi_id",
            1,
            Array::U8(mesh.cells.iter().map(|c| c.tags.roi_id).collect()),
        ),
        (
            "CellData",
            "on_boundary",
            1,
            Array::U8(
                mesh.cells
                    .iter()
                    .map(|c| c.tags.on_boundary as u8)
                    .collect(),
            ),
        ),
        ("CellData", "valid", 1, Array::U8(fields.valid.clone())),
    ];
    if let Some(displacement) = notes.displacement_of(mesh) {
        arrays.insert(
            1,
            (
                "PointData",
                "displacement",
                3,
                Array::F64(displacement.iter().flat_map(|d| [d.x, d.y, d.z]).collect()),
            ),
        );
    }
    let quality = fields
        .reals()
        .map(|(name, values)| ("CellData", name, 1, Array::F64(values.to_vec())));
    arrays.extend(quality);
    arrays.extend([
        (
            "Points",
            "Points",
            3,
            Array::F64(mesh.points.iter().flat_map(|p| [p.x, p.y, p.z]).collect()),
        ),
        ("Cells", "connectivity", 1, Array::I64(connectivity)),
        ("Cells", "offsets", 1, Array::I64(offsets)),
        (
            "Cells",
            "types",
            1,
            Array::U8(mesh.cells.iter().map(|c| c.kind.vtk_type()).collect()),
        ),
    ]);
    writeln!(out, r#"<?xml version="1.0"?>"#)?;
    // Units and provenance in a comment: VTK's string field data would say
    // it to ParaView, but meshio cannot read a VTU that has any ("Illegal
    // data type 'String'"). "--" may not appear inside a comment.
    writeln!(out, "<!-- {} -->", notes.comment())?;
    writeln!(
        out,
        r#"<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">"#
    )?;
    writeln!(out, "  <UnstructuredGrid>")?;
    writeln!(
        out,
        r#"    <Piece NumberOfPoints="{}" NumberOfCells="{}">"#,
        mesh.points.len(),
        mesh.cells.len()
    )?;
    let mut appended: Vec<u8> = Vec::new();
    let mut section = "";
    for (sec, name, ncomp, data) in &arrays {
        if *sec != section {
            if !section.is_empty() {
                writeln!(out, "      </{section}>")?;
            }
            match *sec {
                "PointData" => writeln!(out, r#"      <PointData Scalars="boundary">"#)?,
                "CellData" => writeln!(out, r#"      <CellData Scalars="region">"#)?,
                s => writeln!(out, "      <{s}>")?,
            }
            section = sec;
        }
        let ty = data.type_name();
        let comps = if *ncomp > 1 {
            format!(r#" NumberOfComponents="{ncomp}""#)
        } else {
            String::new()
        };
        match encoding {
            VtuEncoding::Ascii => {
                writeln!(
                    out,
                    r#"        <DataArray type="{ty}" Name="{name}"{comps} format="ascii">"#
                )?;
                data.ascii(out)?;
                writeln!(out, "        </DataArray>")?;
            }
            VtuEncoding::InlineBase64 => {
                let bytes = data.bytes();
                let mut block = (bytes.len() as u64).to_le_bytes().to_vec();
                block.extend_from_slice(&bytes);
                writeln!(
                    out,
                    r#"        <DataArray type="{ty}" Name="{name}"{comps} format="binary">"#
                )?;
                writeln!(
                    out,
                    "{}",
                    base64::engine::general_purpose::STANDARD.encode(&block)
                )?;
                writeln!(out, "        </DataArray>")?;
            }
            VtuEncoding::AppendedRaw => {
                writeln!(
                    out,
                    r#"        <DataArray type="{ty}" Name="{name}"{comps} format="appended" offset="{}"/>"#,
                    appended.len()
                )?;
                let bytes = data.bytes();
                appended.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
                appended.extend_from_slice(&bytes);
            }
        }
    }
    writeln!(out, "      </{section}>")?;
    writeln!(out, "    </Piece>")?;
    writeln!(out, "  </UnstructuredGrid>")?;
    if encoding == VtuEncoding::AppendedRaw {
        write!(out, "  <AppendedData encoding=\"raw\">\n   _")?;
        out.write_all(&appended)?;
        writeln!(out, "\n  </AppendedData>")?;
    }
    writeln!(out, "</VTKFile>")?;
    Ok(())
}

// ---------------------------------------------------------------- reading

#[derive(Clone, Copy, Debug, PartialEq)]
enum Section {
    None,
    Points,
    Cells,
    PointData,
    CellData,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Storage {
    Ascii,
    Binary,
    Appended(u64),
}

struct ArrayDesc {
    section: Section,
    piece: usize,
    name: String,
    ty: String,
    storage: Storage,
    /// Inline text (ASCII numbers or base64).
    text: Vec<u8>,
    /// Byte offset of the DataArray tag, for errors.
    at: u64,
}

#[derive(Clone, Copy)]
struct FileInfo {
    big_endian: bool,
    header_u64: bool,
    compressed: bool,
}

fn syntax(at: impl std::fmt::Display, message: impl Into<String>) -> MeshReadError {
    MeshReadError::Syntax {
        format: F,
        at: format!("byte {at}"),
        message: message.into(),
    }
}

use super::xml_attr as attr;

pub(super) fn read(bytes: &[u8]) -> Result<VolumeMesh, MeshReadError> {
    use quick_xml::events::Event;
    let mut reader = quick_xml::Reader::from_reader(bytes);
    reader.config_mut().trim_text(false);
    let mut buf = Vec::new();
    let mut info: Option<FileInfo> = None;
    let mut pieces: Vec<(u64, u64)> = Vec::new();
    let mut section = Section::None;
    let mut arrays: Vec<ArrayDesc> = Vec::new();
    let mut in_array = false;
    // Elements nested in a DataArray (VTK's InformationKey/Value) hold no array data.
    let mut nested = 0usize;
    let mut appended: Option<(usize, bool)> = None; // (start of data, base64?)
    loop {
        let pos = reader.buffer_position();
        let event = reader
            .read_event_into(&mut buf)
            .map_err(|e| syntax(reader.error_position(), format!("malformed XML: {e}")))?;
        match event {
            Event::Eof => break,
            Event::Start(ref e) | Event::Empty(ref e) => {
                let is_empty = matches!(event, Event::Empty(_));
                if in_array {
                    nested += usize::from(!is_empty);
                    buf.clear();
                    continue;
                }
                match e.name().as_ref() {
                    "VTKFile" => {
                        let ty = attr(e, "type").unwrap_or_default();
                        if ty != "UnstructuredGrid" {
                            return Err(syntax(
                                pos,
                                format!("the file is a VTK {ty:?}, not an UnstructuredGrid"),
                            ));
                        }
                        let compressed = match attr(e, "compressor").as_deref() {
                            None | Some("") => false,
                            Some("vtkZLibDataCompressor") => true,
                            Some(other) => {
                                return Err(syntax(pos, format!("compressor {other} is not supported (only vtkZLibDataCompressor); re-save with zlib or no compression")))
                            }
                        };
                        let header_u64 = match attr(e, "header_type").as_deref() {
                            None | Some("UInt32") => false,
                            Some("UInt64") => true,
                            Some(other) => {
                                return Err(syntax(pos, format!("unknown header_type {other}")))
                            }
                        };
                        let big_endian = attr(e, "byte_order").as_deref() == Some("BigEndian");
                        info = Some(FileInfo {
                            big_endian,
                            header_u64,
                            compressed,
                        });
                    }
                    "Piece" => {
                        let num = |k: &str| -> Result<u64, MeshReadError> {
                            attr(e, k)
                                .and_then(|v| v.trim().parse().ok())
                                .ok_or_else(|| syntax(pos, format!("Piece without a valid {k}")))
                        };
                        pieces.push((num("NumberOfPoints")?, num("NumberOfCells")?));
                    }
                    "Points" => section = Section::Points,
                    "Cells" => section = Section::Cells,
                    "PointData" => section = Section::PointData,
                    "CellData" => section = Section::CellData,
                    "DataArray" => {
                        let storage = match attr(e, "format").as_deref() {
                            Some("ascii") => Storage::Ascii,
                            Some("binary") => Storage::Binary,
                            Some("appended") => Storage::Appended(
                                attr(e, "offset")
                                    .and_then(|v| v.trim().parse().ok())
                                    .ok_or_else(|| {
                                        syntax(pos, "appended DataArray without a valid offset")
                                    })?,
                            ),
                            other => {
                                return Err(syntax(
                                    pos,
                                    format!(
                                    "DataArray format {other:?} is not ascii, binary or appended"
                                ),
                                ))
                            }
                        };
                        if section != Section::None && !pieces.is_empty() {
                            arrays.push(ArrayDesc {
                                section,
                                piece: pieces.len() - 1,
                                name: attr(e, "Name").unwrap_or_default(),
                                ty: attr(e, "type").unwrap_or_default(),
                                storage,
                                text: Vec::new(),
                                at: pos,
                            });
                            in_array = !is_empty;
                        }
                    }
                    "AppendedData" => {
                        let base64 = match attr(e, "encoding").as_deref() {
                            Some("raw") => false,
                            Some("base64") => true,
                            other => {
                                return Err(syntax(
                                    pos,
                                    format!("AppendedData encoding {other:?} is not raw or base64"),
                                ))
                            }
                        };
                        let after = reader.buffer_position() as usize;
                        let underscore = bytes[after.min(bytes.len())..]
                            .iter()
                            .position(|&b| b == b'_')
                            .ok_or_else(|| {
                                syntax(after, "AppendedData without the `_` that starts its data")
                            })?;
                        appended = Some((after + underscore + 1, base64));
                        break; // raw bytes follow: they are not XML
                    }
                    _ => {}
                }
            }
            Event::End(_) if in_array && nested > 0 => nested -= 1,
            Event::End(ref e) => match e.name().as_ref() {
                "Points" | "Cells" | "PointData" | "CellData" => section = Section::None,
                "DataArray" => in_array = false,
                _ => {}
            },
            Event::Text(ref t) if in_array && nested == 0 => {
                if let Some(a) = arrays.last_mut() {
                    a.text.extend_from_slice(t.as_bytes());
                }
            }
            Event::CData(ref t) if in_array && nested == 0 => {
                if let Some(a) = arrays.last_mut() {
                    a.text.extend_from_slice(AsRef::<str>::as_ref(t).as_bytes());
                }
            }
            _ => {}
        }
        buf.clear();
    }
    let info = info.ok_or_else(|| syntax(0, "no <VTKFile> element"))?;
    if pieces.is_empty() {
        return Err(syntax(0, "no <Piece> element"));
    }

    let inflation = Inflation::new(bytes.len());
    let mut points: Vec<Point> = Vec::new();
    let mut cells = Vec::new();
    let mut region: Option<Vec<Region>> = Some(Vec::new());
    let mut roi_id: Option<Vec<u8>> = Some(Vec::new());
    let mut on_boundary: Option<Vec<bool>> = Some(Vec::new());
    let mut boundary: Option<Vec<bool>> = Some(Vec::new());
    for (p, &(n_points, n_cells)) in pieces.iter().enumerate() {
        let find = |sec: Section, name: Option<&str>| {
            arrays
                .iter()
                .find(|a| a.piece == p && a.section == sec && name.is_none_or(|n| a.name == n))
        };
        // What each array can need, from the piece's counts: inflation stops
        // there, so a header's claim cannot make the reader allocate more.
        let decode = |a: &ArrayDesc, values: u64| {
            let need = values.saturating_mul(type_size(&a.ty).map_or(8, |(s, _)| s as u64));
            decode_array(a, bytes, appended, info, need, &inflation)
        };
        let base = points.len() as u64;
        let coords = match find(Section::Points, None) {
            Some(a) => decode(a, n_points.saturating_mul(3))?.floats(a)?,
            None if n_points == 0 => Vec::new(),
            None => return Err(syntax(0, format!("piece {p} has no Points array"))),
        };
        if coords.len() as u64 != n_points.saturating_mul(3) {
            return Err(syntax(
                0,
                format!(
                    "piece {p}: {} point coordinates for NumberOfPoints={n_points} (need 3 each)",
                    coords.len()
                ),
            ));
        }
        points.extend(coords.chunks_exact(3).map(|c| Point::new(c[0], c[1], c[2])));

        let need = |name: &str| {
            find(Section::Cells, Some(name))
                .ok_or_else(|| syntax(0, format!("piece {p} has no Cells/{name} array")))
        };
        let (conn_a, off_a, types_a) = (need("connectivity")?, need("offsets")?, need("types")?);
        let conn = decode(conn_a, n_cells.saturating_mul(MAX_CELL_NODES))?.ints(conn_a)?;
        let mut offsets = decode(off_a, n_cells.saturating_add(1))?.ints(off_a)?;
        let types = decode(types_a, n_cells)?.ints(types_a)?;
        if offsets.len() as u64 == n_cells + 1 && offsets.first() == Some(&0) {
            offsets.remove(0);
        }
        if offsets.len() as u64 != n_cells || types.len() as u64 != n_cells {
            return Err(syntax(
                off_a.at,
                format!(
                    "piece {p}: {} offsets and {} types for NumberOfCells={n_cells}",
                    offsets.len(),
                    types.len()
                ),
            ));
        }
        let mut kept = Vec::with_capacity(offsets.len());
        let mut start = 0i64;
        for (c, (&end, &ty)) in offsets.iter().zip(&types).enumerate() {
            if end < start || end as u64 > conn.len() as u64 {
                return Err(syntax(off_a.at, format!("cell {c}: offset {end} is not between {start} and the connectivity length {}", conn.len())));
            }
            let nodes: Vec<i64> = conn[start as usize..end as usize]
                .iter()
                .map(|&n| n.saturating_add(base as i64))
                .collect();
            start = end;
            let at = || format!("byte {} (types array)", types_a.at);
            if let Some(cell) = super::vtk_cell(F, at, cells.len() + kept.len(), ty, &nodes)? {
                kept.push((c, cell));
            }
        }
        let cell_flags = |name: &str| -> Result<Option<Vec<f64>>, MeshReadError> {
            match find(Section::CellData, Some(name)) {
                Some(a) => {
                    let v = decode(a, n_cells)?.floats(a)?;
                    if v.len() as u64 != n_cells {
                        return Err(syntax(
                            a.at,
                            format!("CellData {name} has {} values for {n_cells} cells", v.len()),
                        ));
                    }
                    Ok(Some(kept.iter().map(|&(c, _)| v[c]).collect()))
                }
                None => Ok(None),
            }
        };
        match (cell_flags("region")?, region.as_mut()) {
            (Some(v), Some(r)) => r.extend(v.iter().map(|&x| super::region_of(x))),
            _ => region = None,
        }
        match (cell_flags("roi_id")?, roi_id.as_mut()) {
            (Some(v), Some(r)) => {
                for &x in &v {
                    r.push(super::roi_id_of(x).ok_or_else(|| {
                        syntax(
                            "CellData roi_id",
                            format!("roi_id {x} is not an integer from 0 to 255"),
                        )
                    })?);
                }
            }
            _ => roi_id = None,
        }
        match (cell_flags("on_boundary")?, on_boundary.as_mut()) {
            (Some(v), Some(r)) => r.extend(v.iter().map(|&x| x != 0.0)),
            _ => on_boundary = None,
        }
        match (
            find(Section::PointData, Some("boundary")),
            boundary.as_mut(),
        ) {
            (Some(a), Some(b)) => {
                let v = decode(a, n_points)?.floats(a)?;
                if v.len() as u64 != n_points {
                    return Err(syntax(
                        a.at,
                        format!(
                            "PointData boundary has {} values for {n_points} points",
                            v.len()
                        ),
                    ));
                }
                b.extend(v.iter().map(|&x| x != 0.0));
            }
            _ => boundary = None,
        }
        cells.extend(kept.into_iter().map(|(_, c)| c));
    }
    // A mesh with no region array at all is all "rest": the default tag.
    assemble(
        F,
        points,
        cells,
        Tags {
            region,
            roi_id,
            on_boundary,
            boundary_nodes: boundary,
        },
    )
}

enum Values {
    Floats(Vec<f64>),
    Ints(Vec<i64>),
}

impl Values {
    fn floats(self, a: &ArrayDesc) -> Result<Vec<f64>, MeshReadError> {
        let _ = a;
        Ok(match self {
            Values::Floats(v) => v,
            Values::Ints(v) => v.into_iter().map(|x| x as f64).collect(),
        })
    }
    fn ints(self, a: &ArrayDesc) -> Result<Vec<i64>, MeshReadError> {
        match self {
            Values::Ints(v) => Ok(v),
            Values::Floats(v) => v
                .into_iter()
                .map(|x| {
                    if x.fract() == 0.0 && x.abs() < 9.0e15 {
                        Ok(x as i64)
                    } else {
                        Err(syntax(
                            a.at,
                            format!("array {} holds the non-integer {x}", a.name),
                        ))
                    }
                })
                .collect(),
        }
    }
}

fn type_size(ty: &str) -> Option<(usize, bool)> {
    Some(match ty {
        "Int8" | "UInt8" | "Char" => (1, false),
        "Int16" | "UInt16" => (2, false),
        "Int32" | "UInt32" => (4, false),
        "Int64" | "UInt64" => (8, false),
        "Float32" => (4, true),
        "Float64" => (8, true),
        _ => return None,
    })
}

fn decode_array(
    a: &ArrayDesc,
    bytes: &[u8],
    appended: Option<(usize, bool)>,
    info: FileInfo,
    need: u64,
    inflation: &Inflation,
) -> Result<Values, MeshReadError> {
    let limit = Limit { need, inflation };
    let (size, _) = type_size(&a.ty).ok_or_else(|| {
        syntax(
            a.at,
            format!("DataArray {} has the unknown type {:?}", a.name, a.ty),
        )
    })?;
    let raw: Vec<u8> = match a.storage {
        Storage::Ascii => return ascii_values(a),
        Storage::Binary => {
            let chars: Vec<u8> = a
                .text
                .iter()
                .copied()
                .filter(|b| !b.is_ascii_whitespace())
                .collect();
            from_base64_blocks(&chars, a, info, &limit)?
        }
        Storage::Appended(offset) => {
            let (start, base64) = appended.ok_or_else(|| {
                syntax(
                    a.at,
                    format!(
                        "DataArray {} is appended but the file has no AppendedData",
                        a.name
                    ),
                )
            })?;
            let from = (start as u64)
                .checked_add(offset)
                .filter(|&f| f <= bytes.len() as u64)
                .ok_or_else(|| {
                    syntax(
                        a.at,
                        format!(
                            "DataArray {} offset {offset} lies beyond the end of the file",
                            a.name
                        ),
                    )
                })? as usize;
            if base64 {
                let chars: Vec<u8> = bytes[from..]
                    .iter()
                    .copied()
                    .take_while(|&b| b != b'<')
                    .filter(|b| !b.is_ascii_whitespace())
                    .collect();
                from_base64_blocks(&chars, a, info, &limit)?
            } else {
                raw_blocks(&bytes[from..], a, info, from, &limit)?
            }
        }
    };
    if !raw.len().is_multiple_of(size) {
        return Err(syntax(
            a.at,
            format!(
                "DataArray {}: {} bytes is not a whole number of {}",
                a.name,
                raw.len(),
                a.ty
            ),
        ));
    }
    Ok(binary_values(&raw, &a.ty, info.big_endian))
}

fn ascii_values(a: &ArrayDesc) -> Result<Values, MeshReadError> {
    let (_, float) = type_size(&a.ty).expect("checked");
    let text =
        std::str::from_utf8(&a.text).map_err(|_| syntax(a.at, "ASCII DataArray is not text"))?;
    if float {
        text.split_ascii_whitespace()
            .map(|t| {
                t.parse::<f64>().map_err(|_| {
                    syntax(a.at, format!("DataArray {}: {t:?} is not a number", a.name))
                })
            })
            .collect::<Result<_, _>>()
            .map(Values::Floats)
    } else {
        text.split_ascii_whitespace()
            .map(|t| {
                t.parse::<i64>().map_err(|_| {
                    syntax(
                        a.at,
                        format!("DataArray {}: {t:?} is not an integer", a.name),
                    )
                })
            })
            .collect::<Result<_, _>>()
            .map(Values::Ints)
    }
}

fn binary_values(raw: &[u8], ty: &str, big_endian: bool) -> Values {
    macro_rules! conv {
        ($t:ty, $n:expr, $wrap:ident, $as:ty) => {
            Values::$wrap(
                raw.chunks_exact($n)
                    .map(|c| {
                        let mut b = [0u8; $n];
                        b.copy_from_slice(c);
                        let v = if big_endian {
                            <$t>::from_be_bytes(b)
                        } else {
                            <$t>::from_le_bytes(b)
                        };
                        v as $as
                    })
                    .collect(),
            )
        };
    }
    match ty {
        "Int8" | "Char" => conv!(i8, 1, Ints, i64),
        "UInt8" => conv!(u8, 1, Ints, i64),
        "Int16" => conv!(i16, 2, Ints, i64),
        "UInt16" => conv!(u16, 2, Ints, i64),
        "Int32" => conv!(i32, 4, Ints, i64),
        "UInt32" => conv!(u32, 4, Ints, i64),
        "Int64" => conv!(i64, 8, Ints, i64),
        // Values past i64::MAX wrap negative and are then refused as node ids.
        "UInt64" => conv!(u64, 8, Ints, i64),
        "Float32" => conv!(f32, 4, Floats, f64),
        _ => conv!(f64, 8, Floats, f64),
    }
}

fn header_word(b: &[u8], info: FileInfo) -> u64 {
    if info.header_u64 {
        let a: [u8; 8] = b[..8].try_into().expect("8 bytes");
        if info.big_endian {
            u64::from_be_bytes(a)
        } else {
            u64::from_le_bytes(a)
        }
    } else {
        let a: [u8; 4] = b[..4].try_into().expect("4 bytes");
        (if info.big_endian {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        }) as u64
    }
}

/// The compressed-data header: (uncompressed block size, last block size, compressed sizes).
type BlockHeader = (u64, u64, Vec<u64>);

fn parse_block_header(
    h: &[u8],
    info: FileInfo,
    a: &ArrayDesc,
    available: usize,
) -> Result<BlockHeader, MeshReadError> {
    let w = if info.header_u64 { 8 } else { 4 };
    let nblocks = header_word(h, info);
    // Each block takes at least one compressed byte and one header word.
    if nblocks.saturating_mul(w as u64 + 1) > available as u64 + 3 * w as u64 {
        return Err(syntax(
            a.at,
            format!(
                "DataArray {} declares {nblocks} compressed blocks, more than the data could hold",
                a.name
            ),
        ));
    }
    let block = header_word(&h[w..], info);
    let last = header_word(&h[2 * w..], info);
    let sizes = (0..nblocks as usize)
        .map(|i| header_word(&h[(3 + i) * w..], info))
        .collect();
    Ok((block, last, sizes))
}

fn inflate(
    data: &[u8],
    (block, last, sizes): &BlockHeader,
    a: &ArrayDesc,
    limit: &Limit,
) -> Result<Vec<u8>, MeshReadError> {
    // The header's claim, checked before anything is inflated: no more than
    // the piece's counts need, no more than the file's allowance leaves.
    let declared = match sizes.len() as u64 {
        0 => 0,
        n if *last != 0 => block.saturating_mul(n - 1).saturating_add(*last),
        n => block.saturating_mul(n),
    };
    if declared > limit.need {
        return Err(syntax(
            a.at,
            format!(
                "DataArray {}: its compressed blocks declare {declared} bytes, more than the piece's NumberOfPoints/NumberOfCells can need ({} bytes)",
                a.name, limit.need
            ),
        ));
    }
    limit.inflation.take(declared, a)?;
    let total: u64 = sizes.iter().fold(0u64, |s, &x| s.saturating_add(x));
    if total > data.len() as u64 {
        return Err(syntax(
            a.at,
            format!(
                "DataArray {}: compressed blocks of {total} bytes but only {} are left",
                a.name,
                data.len()
            ),
        ));
    }
    let mut out = Vec::new();
    let mut pos = 0usize;
    for (i, &cs) in sizes.iter().enumerate() {
        let want = if i + 1 == sizes.len() && *last != 0 {
            *last
        } else {
            *block
        };
        let chunk = &data[pos..pos + cs as usize];
        pos += cs as usize;
        let before = out.len();
        // Inflating grows `out` with what the data really holds, never by the header's claim.
        flate2::read::ZlibDecoder::new(chunk)
            .take(want.saturating_add(1))
            .read_to_end(&mut out)
            .map_err(|e| {
                syntax(
                    a.at,
                    format!("DataArray {}: block {i} does not inflate: {e}", a.name),
                )
            })?;
        if (out.len() - before) as u64 != want {
            return Err(syntax(
                a.at,
                format!(
                    "DataArray {}: block {i} inflates to {} bytes, the header says {want}",
                    a.name,
                    out.len() - before
                ),
            ));
        }
    }
    Ok(out)
}

/// The largest cell of the VTK formats read (the triquadratic hexahedron): what
/// one cell can add to the connectivity array.
const MAX_CELL_NODES: u64 = 27;

/// The most a VTU file inflates to, as a multiple of its size. Meshes
/// compress by 1.2–5x with zlib (coordinates barely; connectivity 3–5x; the
/// offsets and types arrays far more, but they are a small share of a file);
/// a file inflating past 32x its size is a decompression bomb.
pub const MAX_INFLATION_RATIO: u64 = 32;

/// Small files may inflate to this much whatever their ratio (a tiny mesh of
/// constant arrays compresses far beyond the ratio and is harmless).
pub const MIN_INFLATION_ALLOWANCE: u64 = 64 << 20;

/// No file inflates past this, whatever its size: 512 MiB holds a hexahedral
/// mesh of about 5 million cells with Int64 connectivity (the largest node
/// budget a server takes by default), and the reader's decoded arrays take
/// up to twice the inflated bytes again.
pub const MAX_INFLATED_BYTES: u64 = 512 << 20;

/// What the whole file may still inflate to ([`MAX_INFLATION_RATIO`]).
struct Inflation {
    left: std::cell::Cell<u64>,
    allowance: u64,
}

impl Inflation {
    fn new(file_bytes: usize) -> Inflation {
        let allowance = (file_bytes as u64)
            .saturating_mul(MAX_INFLATION_RATIO)
            .clamp(MIN_INFLATION_ALLOWANCE, MAX_INFLATED_BYTES);
        Inflation {
            left: std::cell::Cell::new(allowance),
            allowance,
        }
    }

    fn take(&self, bytes: u64, a: &ArrayDesc) -> Result<(), MeshReadError> {
        let left = self.left.get();
        if bytes > left {
            return Err(syntax(
                a.at,
                format!(
                    "DataArray {}: the file's compressed arrays would inflate to more than {} bytes ({MAX_INFLATION_RATIO} times its size, {MAX_INFLATED_BYTES} at most): refused as a decompression bomb",
                    a.name, self.allowance
                ),
            ));
        }
        self.left.set(left - bytes);
        Ok(())
    }
}

/// An array's bounds while it is decoded.
struct Limit<'a> {
    /// What the piece's counts let it hold (bytes).
    need: u64,
    inflation: &'a Inflation,
}

fn raw_blocks(
    data: &[u8],
    a: &ArrayDesc,
    info: FileInfo,
    at: usize,
    limit: &Limit,
) -> Result<Vec<u8>, MeshReadError> {
    let w = if info.header_u64 { 8 } else { 4 };
    let short = || {
        syntax(
            at,
            format!(
                "DataArray {}: the appended data ends inside its header",
                a.name
            ),
        )
    };
    if !info.compressed {
        if data.len() < w {
            return Err(short());
        }
        let n = header_word(data, info);
        if n > (data.len() - w) as u64 {
            return Err(syntax(
                at,
                format!(
                    "DataArray {} declares {n} bytes but only {} are left",
                    a.name,
                    data.len() - w
                ),
            ));
        }
        return Ok(data[w..w + n as usize].to_vec());
    }
    if data.len() < 3 * w {
        return Err(short());
    }
    let nblocks = header_word(data, info);
    let hb = (nblocks.saturating_add(3)).saturating_mul(w as u64);
    if hb > data.len() as u64 {
        return Err(short());
    }
    let header = parse_block_header(data, info, a, data.len())?;
    inflate(&data[hb as usize..], &header, a, limit)
}

/// Decodes base64 text holding a header then data. VTK encodes the header
/// and the data as separate base64 runs (so padding may sit in the middle),
/// and appended arrays follow each other in one text, so exactly the needed
/// characters are decoded. Inline arrays encoded as one run (some writers do)
/// are accepted too.
fn from_base64_blocks(
    chars: &[u8],
    a: &ArrayDesc,
    info: FileInfo,
    limit: &Limit,
) -> Result<Vec<u8>, MeshReadError> {
    let engine = &base64::engine::general_purpose::STANDARD;
    let bad =
        |e: base64::DecodeError| syntax(a.at, format!("DataArray {}: bad base64: {e}", a.name));
    let short = || {
        syntax(
            a.at,
            format!("DataArray {}: the base64 text ends early", a.name),
        )
    };
    let w = if info.header_u64 { 8 } else { 4 };
    let chars_for = |bytes: u64| bytes.div_ceil(3).saturating_mul(4);
    // The header's size: one word, or 3 + nblocks words when compressed.
    let header_bytes = if info.compressed {
        let first = chars_for(3 * w as u64) as usize;
        if chars.len() < first {
            return Err(short());
        }
        let head = engine.decode(&chars[..first]).map_err(bad)?;
        let nblocks = header_word(&head, info);
        if nblocks > chars.len() as u64 {
            return Err(syntax(
                a.at,
                format!(
                    "DataArray {} declares {nblocks} blocks, more than its text could hold",
                    a.name
                ),
            ));
        }
        (3 + nblocks as usize) * w
    } else {
        w
    };
    let hc = chars_for(header_bytes as u64) as usize;
    if chars.len() < hc {
        return Err(short());
    }
    // Header and data encoded as separate runs (the header's run is padded
    // or a whole number of base64 quanta) or as one run.
    let separate = header_bytes % 3 == 0 || chars[..hc].ends_with(b"=");
    let head = engine.decode(&chars[..hc]).map_err(bad)?;
    if head.len() < header_bytes {
        return Err(short());
    }
    let data_bytes = if info.compressed {
        let n = header_word(&head, info) as usize;
        (3..3 + n).fold(0u64, |s, i| {
            s.saturating_add(header_word(&head[i * w..], info))
        })
    } else {
        header_word(&head, info)
    };
    let too_short = || {
        syntax(
            a.at,
            format!(
                "DataArray {} declares {data_bytes} bytes but its base64 text is shorter",
                a.name
            ),
        )
    };
    let (header, data) = if separate {
        let dc = chars_for(data_bytes);
        if dc > (chars.len() - hc) as u64 {
            return Err(too_short());
        }
        let data = engine.decode(&chars[hc..hc + dc as usize]).map_err(bad)?;
        (head, data)
    } else {
        let tc = chars_for(data_bytes.saturating_add(header_bytes as u64));
        if tc > chars.len() as u64 {
            return Err(too_short());
        }
        let mut all = engine.decode(&chars[..tc as usize]).map_err(bad)?;
        let data = all.split_off(header_bytes);
        (all, data)
    };
    if info.compressed {
        let block_header = parse_block_header(&header, info, a, data.len())?;
        inflate(&data, &block_header, a, limit)
    } else {
        let n = header_word(&header, info);
        if n > data.len() as u64 {
            return Err(syntax(
                a.at,
                format!(
                    "DataArray {} declares {n} bytes but its base64 holds {}",
                    a.name,
                    data.len()
                ),
            ));
        }
        Ok(data[..n as usize].to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::samples::mixed_mesh;

    #[test]
    fn every_encoding_round_trips() {
        let mesh = mixed_mesh();
        for enc in [
            VtuEncoding::Ascii,
            VtuEncoding::InlineBase64,
            VtuEncoding::AppendedRaw,
        ] {
            let mut out = Vec::new();
            write_vtu_with(&mesh, enc, &mut out).unwrap();
            assert_eq!(read(&out).unwrap(), mesh, "{enc:?}");
        }
    }

    #[test]
    fn truncated_appended_data_is_a_typed_error() {
        let mut out = Vec::new();
        write_vtu_with(&mixed_mesh(), VtuEncoding::AppendedRaw, &mut out).unwrap();
        for cut in [out.len() / 2, out.len() - 40, 300] {
            assert!(read(&out[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn zlib_blocks_are_inflated_and_checked() {
        // Hand-build a compressed appended array in VTK's block format.
        let payload: Vec<u8> = (0..100u8).collect();
        let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        enc.write_all(&payload[..64]).unwrap();
        let b0 = enc.finish().unwrap();
        let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        enc.write_all(&payload[64..]).unwrap();
        let b1 = enc.finish().unwrap();
        let mut data = Vec::new();
        for w in [2u32, 64, 36, b0.len() as u32, b1.len() as u32] {
            data.extend_from_slice(&w.to_le_bytes());
        }
        data.extend_from_slice(&b0);
        data.extend_from_slice(&b1);
        let a = ArrayDesc {
            section: Section::Points,
            piece: 0,
            name: "x".into(),
            ty: "UInt8".into(),
            storage: Storage::Appended(0),
            text: Vec::new(),
            at: 0,
        };
        let info = FileInfo {
            big_endian: false,
            header_u64: false,
            compressed: true,
        };
        let inflation = Inflation::new(data.len());
        let limit = Limit {
            need: 100,
            inflation: &inflation,
        };
        assert_eq!(raw_blocks(&data, &a, info, 0, &limit).unwrap(), payload);
        // An array whose counts need fewer bytes than its blocks declare.
        let short = Limit {
            need: 99,
            inflation: &inflation,
        };
        let e = raw_blocks(&data, &a, info, 0, &short).unwrap_err();
        assert!(e.to_string().contains("declare 100 bytes"), "{e}");
        // The same as inline base64, header and data encoded separately as VTK does.
        let e = &base64::engine::general_purpose::STANDARD;
        let mut chars = e.encode(&data[..20]).into_bytes();
        chars.extend(e.encode(&data[20..]).into_bytes());
        assert_eq!(
            from_base64_blocks(&chars, &a, info, &limit).unwrap(),
            payload
        );
        // A header claiming a larger block than the data inflates to.
        let mut lying = data.clone();
        lying[8..12].copy_from_slice(&40u32.to_le_bytes());
        assert!(raw_blocks(&lying, &a, info, 0, &limit).is_err());
        // A header claiming 2^32 blocks.
        let mut lying = data.clone();
        lying[..4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(raw_blocks(&lying, &a, info, 0, &limit).is_err());
    }

    #[test]
    fn a_piece_claiming_a_trillion_points_is_refused_without_allocating() {
        let text = r#"<VTKFile type="UnstructuredGrid" version="1.0"><UnstructuredGrid><Piece NumberOfPoints="1000000000000" NumberOfCells="1000000000000"><Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">0 0 0</DataArray></Points></Piece></UnstructuredGrid></VTKFile>"#;
        let e = read(text.as_bytes()).unwrap_err();
        assert!(
            e.to_string().contains("NumberOfPoints=1000000000000"),
            "{e}"
        );
    }

    /// A compressed VTU of `points` points whose coordinates are all zero,
    /// compressed in one block: a few hundred kilobytes for millions of points.
    fn zero_points_vtu(points: u64, claimed_points: u64) -> Vec<u8> {
        let raw = points * 24;
        let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
        let chunk = vec![0u8; 1 << 20];
        let mut left = raw;
        while left > 0 {
            let n = left.min(chunk.len() as u64) as usize;
            enc.write_all(&chunk[..n]).unwrap();
            left -= n as u64;
        }
        let block = enc.finish().unwrap();
        let mut out = format!(
            r#"<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64" compressor="vtkZLibDataCompressor"><UnstructuredGrid><Piece NumberOfPoints="{claimed_points}" NumberOfCells="0"><Points><DataArray type="Float64" NumberOfComponents="3" format="appended" offset="0"/></Points></Piece></UnstructuredGrid><AppendedData encoding="raw">_"#
        )
        .into_bytes();
        for w in [1u64, raw, raw, block.len() as u64] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.extend_from_slice(&block);
        out.extend_from_slice(b"</AppendedData></VTKFile>");
        out
    }

    #[test]
    fn a_block_inflating_past_what_the_counts_need_is_refused_before_inflating() {
        // 4 million points' worth of zeros (96 MB) behind a piece of 8 points.
        let bomb = zero_points_vtu(4_000_000, 8);
        assert!(bomb.len() < 1 << 20, "{} bytes", bomb.len());
        let e = read(&bomb).unwrap_err().to_string();
        assert!(
            e.contains("declare 96000000 bytes") && e.contains("(192 bytes)"),
            "{e}"
        );
    }

    #[test]
    fn a_file_inflating_past_its_allowance_is_a_decompression_bomb() {
        // The counts are honest (4 million points), the file is ~400 kB: its
        // 96 MB would be ~240 times its size, past the 64 MiB floor.
        let bomb = zero_points_vtu(4_000_000, 4_000_000);
        let e = read(&bomb).unwrap_err().to_string();
        assert!(e.contains("decompression bomb"), "{e}");
        assert!(e.contains(&MIN_INFLATION_ALLOWANCE.to_string()), "{e}");
        // Below the allowance the same kind of file reads (all points at the origin).
        let fine = zero_points_vtu(1000, 1000);
        let e = read(&fine).unwrap_err().to_string();
        assert!(!e.contains("decompression"), "{e}");
    }

    #[test]
    fn the_inflation_allowance_grows_with_the_file_between_its_floor_and_ceiling() {
        assert_eq!(Inflation::new(1000).allowance, MIN_INFLATION_ALLOWANCE);
        assert_eq!(
            Inflation::new(10 << 20).allowance,
            (10 << 20) * MAX_INFLATION_RATIO
        );
        // A 22 MB file (the one that took a server down) may not reach 700 MB.
        assert_eq!(Inflation::new(22_000_000).allowance, MAX_INFLATED_BYTES);
        let inflation = Inflation::new(1000);
        let a = ArrayDesc {
            section: Section::Points,
            piece: 0,
            name: "Points".into(),
            ty: "Float64".into(),
            storage: Storage::Appended(0),
            text: Vec::new(),
            at: 0,
        };
        inflation.take(MIN_INFLATION_ALLOWANCE - 1, &a).unwrap();
        inflation.take(1, &a).unwrap();
        assert!(
            inflation.take(1, &a).is_err(),
            "the allowance is for the whole file"
        );
    }
}

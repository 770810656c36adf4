//! Legacy VTK (`.vtk`) unstructured grids, after VTK's "VTK File Formats".
//!
//! Written as ASCII version 3.0 (the layout every VTK, ParaView and meshio
//! reads): POINTS double, CELLS with per-cell counts, CELL_TYPES, then
//! CELL_DATA `region`, `roi_id`, `on_boundary`, `valid` and the quality fields
//! `scaled_jacobian`, `jacobian_ratio`, `aspect_ratio` (FIELD arrays; see
//! [`super::CellFields`]) and POINT_DATA `boundary` (int scalars) and, for
//! a repaired mesh, VECTORS `displacement`. Units and provenance: the title line.
//!
//! Read: ASCII and BINARY (big-endian, as the format prescribes), versions
//! before 5 (`CELLS n size` with counts) and 5.x (`OFFSETS`/`CONNECTIVITY`),
//! SCALARS and FIELD arrays (named `region`, `roi_id`, `on_boundary`, `boundary` are
//! restored, the rest skipped), METADATA blocks skipped.

use super::text::{parse_f64, Cursor};
use super::{assemble, MeshReadError, Tags, VolumeFormat};
use crate::mesh::{Point, Region, VolumeMesh};
use std::io::Write;

const F: VolumeFormat = VolumeFormat::Vtk;

pub(super) fn write(
    mesh: &VolumeMesh,
    notes: &super::Annotations,
    fields: &super::CellFields,
    out: &mut impl Write,
) -> std::io::Result<()> {
    writeln!(out, "# vtk DataFile Version 3.0")?;
    // Units and provenance in the title line (at most 256 characters): a
    // string FIELD array would be VTK's way, but meshio cannot read one.
    let title: String = notes.title().chars().take(255).collect();
    writeln!(out, "{title}")?;
    writeln!(out, "ASCII")?;
    writeln!(out, "DATASET UNSTRUCTURED_GRID")?;
    writeln!(out, "POINTS {} double", mesh.points.len())?;
    for p in &mesh.points {
        writeln!(out, "{:?} {:?} {:?}", p.x, p.y, p.z)?;
    }
    let size: usize = mesh.cells.iter().map(|c| 1 + c.nodes().len()).sum();
    writeln!(out, "CELLS {} {size}", mesh.cells.len())?;
    for c in &mesh.cells {
        write!(out, "{}", c.nodes().len())?;
        for n in c.nodes() {
            write!(out, " {n}")?;
        }
        writeln!(out)?;
    }
    writeln!(out, "CELL_TYPES {}", mesh.cells.len())?;
    for c in &mesh.cells {
        writeln!(out, "{}", c.kind.vtk_type())?;
    }
    // Two cell arrays go in a FIELD: VTK's legacy reader keeps only the first
    // SCALARS of a section unless ReadAllScalars is set, but reads every FIELD array.
    writeln!(out, "CELL_DATA {}", mesh.cells.len())?;
    writeln!(out, "FIELD FieldData 7")?;
    writeln!(out, "region 1 {} int", mesh.cells.len())?;
    for c in &mesh.cells {
        writeln!(out, "{}", (c.tags.region == Region::Roi) as u8)?;
    }
    writeln!(out, "roi_id 1 {} int", mesh.cells.len())?;
    for c in &mesh.cells {
        writeln!(out, "{}", c.tags.roi_id)?;
    }
    writeln!(out, "on_boundary 1 {} int", mesh.cells.len())?;
    for c in &mesh.cells {
        writeln!(out, "{}", c.tags.on_boundary as u8)?;
    }
    writeln!(out, "valid 1 {} int", mesh.cells.len())?;
    for v in &fields.valid {
        writeln!(out, "{v}")?;
    }
    for (name, values) in fields.reals() {
        writeln!(out, "{name} 1 {} double", mesh.cells.len())?;
        for x in values {
            writeln!(out, "{x:?}")?;
        }
    }
    writeln!(out, "POINT_DATA {}", mesh.points.len())?;
    writeln!(out, "SCALARS boundary int 1\nLOOKUP_TABLE default")?;
    for b in mesh.boundary_mask() {
        writeln!(out, "{}", b as u8)?;
    }
    if let Some(displacement) = notes.displacement_of(mesh) {
        writeln!(out, "VECTORS displacement double")?;
        for d in displacement {
            writeln!(out, "{:?} {:?} {:?}", d.x, d.y, d.z)?;
        }
    }
    Ok(())
}

/// The byte size of a legacy data type in BINARY files; None for unsupported ones.
fn type_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "unsigned_char" | "char" => 1,
        "unsigned_short" | "short" => 2,
        "unsigned_int" | "int" | "float" => 4,
        "unsigned_long" | "long" | "double" | "vtktypeint64" | "vtktypeuint64" | "vtkIdType" => 8,
        _ => return None,
    })
}

struct Reader<'a> {
    cur: Cursor<'a>,
    binary: bool,
}

impl<'a> Reader<'a> {
    fn word(&mut self, what: &str) -> Result<&'a str, MeshReadError> {
        let tok = self.cur.expect_token(what)?;
        std::str::from_utf8(tok).map_err(|_| self.cur.err(format!("{what}: not text")))
    }

    fn count(&mut self, what: &str) -> Result<u64, MeshReadError> {
        self.cur.parse::<u64>(what)
    }

    /// Skips a string array's `count` values: one line each in ASCII files.
    fn skip_strings(&mut self, count: u64, what: &str) -> Result<(), MeshReadError> {
        if self.binary {
            return Err(self.cur.err(format!(
                "{what}: string arrays in BINARY files are not supported; write the file as ASCII"
            )));
        }
        self.cur.skip_line();
        for _ in 0..count {
            if self.cur.line_text().is_none() {
                return Err(self
                    .cur
                    .err(format!("{what}: the file ends inside its {count} strings")));
            }
        }
        Ok(())
    }

    /// `count` values of type `ty`, as f64 (exact for every integer a mesh uses).
    fn values(&mut self, count: u64, ty: &str, what: &str) -> Result<Vec<f64>, MeshReadError> {
        let size = type_size(ty).ok_or_else(|| {
            self.cur
                .err(format!("{what}: data type {ty:?} is not supported"))
        })?;
        if self.binary {
            self.cur.skip_line();
            let n = count
                .checked_mul(size as u64)
                .filter(|&n| n <= self.cur.remaining() as u64)
                .ok_or_else(|| {
                    self.cur.err(format!(
                        "{what}: {count} values of {ty} need more bytes than the {} left: the file is truncated",
                        self.cur.remaining()
                    ))
                })? as usize;
            let raw = self.cur.take(n, what)?;
            let float = matches!(ty, "float" | "double");
            let unsigned = ty.starts_with("unsigned") || ty == "vtktypeuint64";
            Ok(raw
                .chunks_exact(size)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b[8 - size..].copy_from_slice(c);
                    let be = u64::from_be_bytes(b);
                    match (size, float, unsigned) {
                        (4, true, _) => f32::from_bits(be as u32) as f64,
                        (8, true, _) => f64::from_bits(be),
                        (_, false, true) => be as f64,
                        (s, false, false) => {
                            // Sign-extend from the type's width.
                            let shift = 64 - 8 * s as u32;
                            (((be << shift) as i64) >> shift) as f64
                        }
                        _ => f64::NAN,
                    }
                })
                .collect())
        } else {
            // Each ASCII value takes at least two bytes ("0 ").
            let mut v = Vec::with_capacity(super::super::surface::capacity_hint(
                count,
                self.cur.remaining(),
                2,
            ));
            for _ in 0..count {
                let tok = self.word(what)?;
                v.push(
                    parse_f64(tok)
                        .ok_or_else(|| self.cur.err(format!("{what}: {tok:?} is not a number")))?,
                );
            }
            Ok(v)
        }
    }

    fn ints(&mut self, count: u64, ty: &str, what: &str) -> Result<Vec<i64>, MeshReadError> {
        let v = self.values(count, ty, what)?;
        v.into_iter()
            .map(|x| {
                if x.fract() == 0.0 && x.abs() < 9.0e15 {
                    Ok(x as i64)
                } else {
                    Err(self.cur.err(format!("{what}: {x} is not an integer")))
                }
            })
            .collect()
    }

    /// Skips a METADATA block (lines up to the next blank one) if one comes next.
    fn skip_metadata(&mut self) {
        let save = (self.cur.pos, self.cur.line);
        if self.cur.token() == Some(b"METADATA") {
            self.cur.skip_line();
            while let Some(line) = self.cur.line_text() {
                if line.iter().all(|b| b.is_ascii_whitespace()) {
                    break;
                }
            }
        } else {
            (self.cur.pos, self.cur.line) = save;
        }
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Attach {
    None,
    Cells(u64),
    Points(u64),
}

pub(super) fn read(bytes: &[u8]) -> Result<VolumeMesh, MeshReadError> {
    let mut cur = Cursor::new(bytes, F);
    let header = cur.nonblank_line()?.ok_or_else(|| cur.err("empty file"))?.1;
    let version: f64 = header
        .strip_prefix("# vtk DataFile Version")
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| cur.err("the first line is not `# vtk DataFile Version x.y`"))?;
    let _title = cur.line_text();
    let encoding = cur.nonblank_line()?.map(|(_, t)| t.to_ascii_uppercase());
    let binary = match encoding.as_deref() {
        Some("ASCII") => false,
        Some("BINARY") => true,
        other => return Err(cur.err(format!("expected ASCII or BINARY, found {other:?}"))),
    };
    let mut r = Reader { cur, binary };
    let kw = r.word("DATASET")?;
    let kind = r.word("the dataset type")?;
    if kw != "DATASET" || kind != "UNSTRUCTURED_GRID" {
        return Err(r.cur.err(format!(
            "only DATASET UNSTRUCTURED_GRID is supported, found {kw} {kind}"
        )));
    }

    let mut points: Option<Vec<f64>> = None;
    let mut conn: Option<(Vec<i64>, Vec<i64>)> = None; // (offsets with leading 0, connectivity)
    let mut types: Option<Vec<i64>> = None;
    let mut cells_at = String::new();
    let mut attach = Attach::None;
    let mut found = Found::default();

    while let Some(tok) = r.cur.token() {
        let kw = String::from_utf8_lossy(tok).to_ascii_uppercase();
        match kw.as_str() {
            "POINTS" => {
                let n = r.count("the point count")?;
                let ty = r.word("the point type")?;
                points = Some(r.values(n.saturating_mul(3), ty, "POINTS")?);
                r.skip_metadata();
            }
            "CELLS" if version < 5.0 => {
                cells_at = r.cur.at();
                let n = r.count("the cell count")?;
                let size = r.count("the CELLS size")?;
                let flat = r.ints(size, "int", "CELLS")?;
                let mut offsets = vec![0i64];
                let mut connectivity = Vec::with_capacity(flat.len());
                let mut i = 0usize;
                for c in 0..n {
                    let k = *flat.get(i).ok_or_else(|| {
                        r.cur
                            .err(format!("CELLS: the list ends before cell {c} of {n}"))
                    })?;
                    if k < 0 || i as u64 + 1 + k as u64 > flat.len() as u64 {
                        return Err(r.cur.err(format!(
                            "CELLS: cell {c} claims {k} nodes, past the end of the list"
                        )));
                    }
                    connectivity.extend_from_slice(&flat[i + 1..i + 1 + k as usize]);
                    offsets.push(connectivity.len() as i64);
                    i += 1 + k as usize;
                }
                conn = Some((offsets, connectivity));
            }
            "CELLS" => {
                cells_at = r.cur.at();
                let n_offsets = r.count("the offsets count")?;
                let n_conn = r.count("the connectivity count")?;
                if r.word("OFFSETS")? != "OFFSETS" {
                    return Err(r.cur.err("expected OFFSETS"));
                }
                let ty = r.word("the offsets type")?;
                let offsets = r.ints(n_offsets, ty, "OFFSETS")?;
                if r.word("CONNECTIVITY")? != "CONNECTIVITY" {
                    return Err(r.cur.err("expected CONNECTIVITY"));
                }
                let ty = r.word("the connectivity type")?;
                let connectivity = r.ints(n_conn, ty, "CONNECTIVITY")?;
                conn = Some((offsets, connectivity));
            }
            "CELL_TYPES" => {
                let n = r.count("the cell type count")?;
                types = Some(r.ints(n, "int", "CELL_TYPES")?);
            }
            "CELL_DATA" => attach = Attach::Cells(r.count("the CELL_DATA count")?),
            "POINT_DATA" => attach = Attach::Points(r.count("the POINT_DATA count")?),
            "SCALARS"
            | "VECTORS"
            | "NORMALS"
            | "TENSORS"
            | "GLOBAL_IDS"
            | "PEDIGREE_IDS"
            | "TEXTURE_COORDINATES" => {
                let name = r.word("the array name")?.to_string();
                let (ncomp, ty) = match kw.as_str() {
                    "TEXTURE_COORDINATES" => {
                        let d = r.count("the texture dimension")?;
                        (d, r.word("the array type")?.to_string())
                    }
                    _ => {
                        let ty = r.word("the array type")?.to_string();
                        let ncomp = match kw.as_str() {
                            "VECTORS" | "NORMALS" => 3,
                            "TENSORS" => 9,
                            "SCALARS" => {
                                // An optional component count, then LOOKUP_TABLE.
                                let save = (r.cur.pos, r.cur.line);
                                let next = r
                                    .cur
                                    .token()
                                    .map(|t| String::from_utf8_lossy(t).into_owned());
                                match next.as_deref().map(|t| t.parse::<u64>()) {
                                    Some(Ok(k)) => {
                                        let save2 = (r.cur.pos, r.cur.line);
                                        if r.cur.token() == Some(b"LOOKUP_TABLE") {
                                            let _ = r.word("the lookup table name")?;
                                        } else {
                                            (r.cur.pos, r.cur.line) = save2;
                                        }
                                        k
                                    }
                                    _ if next.as_deref() == Some("LOOKUP_TABLE") => {
                                        let _ = r.word("the lookup table name")?;
                                        1
                                    }
                                    _ => {
                                        (r.cur.pos, r.cur.line) = save;
                                        1
                                    }
                                }
                            }
                            _ => 1,
                        };
                        (ncomp, ty)
                    }
                };
                let n = match attach {
                    Attach::Cells(n) | Attach::Points(n) => n,
                    Attach::None => {
                        return Err(r
                            .cur
                            .err(format!("{kw} {name} outside CELL_DATA/POINT_DATA")))
                    }
                };
                let v = r.values(n.saturating_mul(ncomp), &ty, &name)?;
                r.skip_metadata();
                store(&name, ncomp, v, attach, &mut found);
            }
            "COLOR_SCALARS" => {
                let _name = r.word("the array name")?;
                let k = r.count("the colour component count")?;
                let n = match attach {
                    Attach::Cells(n) | Attach::Points(n) => n,
                    Attach::None => 0,
                };
                let ty = if binary { "unsigned_char" } else { "float" };
                r.values(n.saturating_mul(k), ty, "COLOR_SCALARS")?;
            }
            "LOOKUP_TABLE" => {
                let _name = r.word("the lookup table name")?;
                let n = r.count("the lookup table size")?;
                let ty = if binary { "unsigned_char" } else { "float" };
                r.values(n.saturating_mul(4), ty, "LOOKUP_TABLE")?;
            }
            "FIELD" => {
                let _name = r.word("the field name")?;
                let k = r.count("the field array count")?;
                for _ in 0..k {
                    let name = r.word("the field array name")?.to_string();
                    let ncomp = r.count("the component count")?;
                    let ntuples = r.count("the tuple count")?;
                    let ty = r.word("the field array type")?.to_string();
                    if ty == "string" {
                        // Provenance and such: one encoded string per line, skipped.
                        r.skip_strings(ncomp.saturating_mul(ntuples), &name)?;
                        r.skip_metadata();
                        continue;
                    }
                    let v = r.values(ncomp.saturating_mul(ntuples), &ty, &name)?;
                    r.skip_metadata();
                    store(&name, ncomp, v, attach, &mut found);
                }
            }
            "METADATA" => {
                r.cur.skip_line();
                while let Some(line) = r.cur.line_text() {
                    if line.iter().all(|b| b.is_ascii_whitespace()) {
                        break;
                    }
                }
            }
            other => {
                return Err(r
                    .cur
                    .err(format!("unexpected keyword {:?}", super::text::clip(other))))
            }
        }
    }

    let coords = points.ok_or_else(|| r.cur.err("no POINTS section"))?;
    let (offsets, connectivity) = conn.ok_or_else(|| r.cur.err("no CELLS section"))?;
    let types = types.ok_or_else(|| r.cur.err("no CELL_TYPES section"))?;
    let n_cells = offsets.len().saturating_sub(1);
    if types.len() != n_cells {
        return Err(MeshReadError::Syntax {
            format: F,
            at: cells_at,
            message: format!("{n_cells} cells but {} cell types", types.len()),
        });
    }
    let mut cells = Vec::with_capacity(n_cells);
    let mut kept = Vec::with_capacity(n_cells);
    for c in 0..n_cells {
        let (a, b) = (offsets[c], offsets[c + 1]);
        if a < 0 || b < a || b as u64 > connectivity.len() as u64 {
            return Err(MeshReadError::Syntax {
                format: F,
                at: cells_at.clone(),
                message: format!(
                    "cell {c}: offsets {a}..{b} do not fit the {} connectivity entries",
                    connectivity.len()
                ),
            });
        }
        let at = || cells_at.clone();
        if let Some(cell) =
            super::vtk_cell(F, at, c, types[c], &connectivity[a as usize..b as usize])?
        {
            cells.push(cell);
            kept.push(c);
        }
    }
    let per_cell = |v: Option<Vec<f64>>| {
        v.filter(|v| v.len() == n_cells)
            .map(|v| kept.iter().map(|&c| v[c]).collect::<Vec<f64>>())
    };
    let roi_id = match per_cell(found.roi_id) {
        Some(v) => Some(
            v.into_iter()
                .map(|x| {
                    super::roi_id_of(x).ok_or_else(|| MeshReadError::Syntax {
                        format: F,
                        at: "CELL_DATA roi_id".into(),
                        message: format!("roi_id {x} is not an integer from 0 to 255"),
                    })
                })
                .collect::<Result<Vec<u8>, _>>()?,
        ),
        None => None,
    };
    let n_points = coords.len() / 3;
    let points: Vec<Point> = coords
        .chunks_exact(3)
        .map(|c| Point::new(c[0], c[1], c[2]))
        .collect();
    assemble(
        F,
        points,
        cells,
        Tags {
            region: per_cell(found.region).map(|v| v.into_iter().map(super::region_of).collect()),
            roi_id,
            on_boundary: per_cell(found.on_boundary)
                .map(|v| v.into_iter().map(|x| x != 0.0).collect()),
            boundary_nodes: found
                .boundary
                .filter(|v| v.len() == n_points)
                .map(|v| v.into_iter().map(|x| x != 0.0).collect()),
        },
    )
}

/// The tag arrays found so far (the last of a name wins).
#[derive(Default)]
struct Found {
    region: Option<Vec<f64>>,
    roi_id: Option<Vec<f64>>,
    on_boundary: Option<Vec<f64>>,
    boundary: Option<Vec<f64>>,
}

fn store(name: &str, ncomp: u64, v: Vec<f64>, attach: Attach, found: &mut Found) {
    if ncomp != 1 {
        return;
    }
    match (attach, name) {
        (Attach::Cells(_), "region") => found.region = Some(v),
        (Attach::Cells(_), "roi_id") => found.roi_id = Some(v),
        (Attach::Cells(_), "on_boundary") => found.on_boundary = Some(v),
        (Attach::Points(_), "boundary") => found.boundary = Some(v),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::samples::mixed_mesh;

    #[test]
    fn ascii_round_trip() {
        let mesh = mixed_mesh();
        let mut out = Vec::new();
        super::super::write_volume(&mesh, VolumeFormat::Vtk, &mut out).unwrap();
        assert_eq!(read(&out).unwrap(), mesh);
    }

    #[test]
    fn a_header_claiming_a_trillion_points_is_refused() {
        let text = "# vtk DataFile Version 3.0\nx\nBINARY\nDATASET UNSTRUCTURED_GRID\nPOINTS 1000000000000 double\n\0\0\0\0";
        let e = read(text.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        let text = "# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 1000000000000 double\n0 0 0\n";
        let e = read(text.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("ends where POINTS"), "{e}");
    }

    /// Fuzz-found (`vtk` target): an unknown keyword cut at byte 40 inside a
    /// multi-byte character panicked while building the error message.
    #[test]
    fn fuzz_regression_error_message_cut_inside_a_character() {
        let mut text =
            b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\n".to_vec();
        text.extend(vec![b'A'; 39]);
        text.extend("ٳٳ\n".as_bytes());
        let e = read(&text).unwrap_err();
        assert!(e.to_string().contains("unexpected keyword"), "{e}");
    }

    #[test]
    fn errors_carry_the_line() {
        let text = "# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 1 double\n0 zero 0\n";
        let e = read(text.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("line 6"), "{e}");
        let e =
            read(b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET STRUCTURED_POINTS\n").unwrap_err();
        assert!(e.to_string().contains("UNSTRUCTURED_GRID"), "{e}");
    }
}

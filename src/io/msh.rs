//! Gmsh MSH, ASCII: 4.1 written, 4.1 and 2.2 read (gmsh.info/doc, "MSH file format").
//!
//! Gmsh's first-order tetrahedron (4), hexahedron (5), prism (6) and pyramid (7)
//! number their nodes as VTK does, so no permutation is needed.
//!
//! Layout written: physical volumes "rest" (1), "roi" (2, every RoI), one
//! "roi_<k>" (100 + k) per RoI present and "on_boundary" (3), physical
//! surface "boundary" (4). One volume entity per (RoI id, on_boundary)
//! combination carries the region group, its RoI's group and "on_boundary"
//! where it applies, so every cell tag survives a round trip; the boundary faces, outward, are
//! triangle/quadrangle elements of surface entity 1. Element tags are the cell
//! index + 1 (boundary faces follow), node tags the node index + 1, so a reader
//! restores the original order. The boundary node set read back is the set of
//! nodes of the "boundary" faces (MSH has no node sets of its own). After
//! the elements: one `$ElementData` view per quality field (`valid`,
//! `scaled_jacobian`, `jacobian_ratio`, `aspect_ratio`) and a `$NodeData`
//! view `on_boundary` (and `displacement`, 3 components, for a repaired
//! mesh); the reader skips them. Units and provenance go in `$Comments`
//! (`roimesh_version 0.1.0`, `units mm`, `job_id ...`, one per line).

use super::text::{parse_f64, Cursor};
use super::{assemble, MeshReadError, Tags, VolumeFormat};
use crate::mesh::{Cell, CellKind, Point, Region, VolumeMesh};
use std::collections::HashMap;
use std::io::Write;

const F: VolumeFormat = VolumeFormat::Msh;

const PHYS_REST: i64 = 1;
const PHYS_ROI: i64 = 2;
const PHYS_ON_BOUNDARY: i64 = 3;
const PHYS_BOUNDARY: i64 = 4;

fn gmsh_type(kind: CellKind) -> u32 {
    match kind {
        CellKind::Tetrahedron => 4,
        CellKind::Hexahedron => 5,
        CellKind::Prism => 6,
        CellKind::Pyramid => 7,
    }
}

/// Physical tag of RoI k's group `roi_<k>`.
const PHYS_ROI_BASE: i64 = 100;

/// Volume entity tag of a cell: 1 + on_boundary bit + 2·roi_id (one entity
/// per combination, each carrying its groups).
fn entity_of(cell: &Cell) -> i64 {
    1 + cell.tags.on_boundary as i64 + 2 * i64::from(cell.tags.roi_id)
}

/// The physical groups of a volume entity ([`entity_of`]): the region's
/// (`rest` or `roi`), the RoI's own `roi_<k>`, and `on_boundary` where the
/// entity's cells have a boundary face.
fn groups_of(entity: i64) -> Vec<i64> {
    let (on_boundary, roi_id) = ((entity - 1) & 1 == 1, (entity - 1) / 2);
    let mut groups = vec![if roi_id > 0 { PHYS_ROI } else { PHYS_REST }];
    if roi_id > 0 {
        groups.push(PHYS_ROI_BASE + roi_id);
    }
    if on_boundary {
        groups.push(PHYS_ON_BOUNDARY);
    }
    groups
}

fn bbox(points: &[Point]) -> [f64; 6] {
    let mut b = [f64::MAX, f64::MAX, f64::MAX, f64::MIN, f64::MIN, f64::MIN];
    for p in points {
        for k in 0..3 {
            b[k] = b[k].min(p[k]);
            b[k + 3] = b[k + 3].max(p[k]);
        }
    }
    if points.is_empty() {
        b = [0.0; 6];
    }
    b
}

pub(super) fn write(
    mesh: &VolumeMesh,
    notes: &super::Annotations,
    fields: &super::CellFields,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let faces_and_cells = mesh.boundary_faces_and_cells();
    // Triangles first, then quadrangles: the order their element tags take.
    let mut faces: Vec<&Vec<u32>> = Vec::with_capacity(faces_and_cells.len());
    let mut face_cells: Vec<u32> = Vec::with_capacity(faces_and_cells.len());
    for size in [3, 4] {
        for (cell, face) in faces_and_cells.iter().filter(|(_, f)| f.len() == size) {
            faces.push(face);
            face_cells.push(*cell);
        }
    }
    writeln!(out, "$MeshFormat\n4.1 0 8\n$EndMeshFormat")?;
    // Units and provenance: the format's own place for free text (readers,
    // Gmsh's among them, skip a section they do not know).
    writeln!(out, "$Comments")?;
    for (key, value) in notes.provenance() {
        writeln!(out, "{key} {value}")?;
    }
    writeln!(out, "$EndComments")?;
    let mut volumes: Vec<i64> = mesh.cells.iter().map(entity_of).collect();
    volumes.sort_unstable();
    volumes.dedup();
    let roi_ids = mesh.roi_ids();
    writeln!(out, "$PhysicalNames\n{}", 4 + roi_ids.len())?;
    writeln!(out, "3 {PHYS_REST} \"rest\"\n3 {PHYS_ROI} \"roi\"\n3 {PHYS_ON_BOUNDARY} \"on_boundary\"\n2 {PHYS_BOUNDARY} \"boundary\"")?;
    for k in &roi_ids {
        writeln!(out, "3 {} \"roi_{k}\"", PHYS_ROI_BASE + i64::from(*k))?;
    }
    writeln!(out, "$EndPhysicalNames")?;
    let [x0, y0, z0, x1, y1, z1] = bbox(&mesh.points);
    writeln!(out, "$Entities")?;
    writeln!(
        out,
        "0 0 {} {}",
        usize::from(!faces.is_empty()),
        volumes.len()
    )?;
    if !faces.is_empty() {
        writeln!(
            out,
            "1 {x0:?} {y0:?} {z0:?} {x1:?} {y1:?} {z1:?} 1 {PHYS_BOUNDARY} 0"
        )?;
    }
    for &e in &volumes {
        let groups = groups_of(e);
        write!(
            out,
            "{e} {x0:?} {y0:?} {z0:?} {x1:?} {y1:?} {z1:?} {}",
            groups.len()
        )?;
        for g in groups {
            write!(out, " {g}")?;
        }
        writeln!(out, " 0")?;
    }
    writeln!(out, "$EndEntities")?;

    // All nodes in one block, classified on the first volume entity.
    let n = mesh.points.len();
    writeln!(out, "$Nodes")?;
    let node_entity = volumes.first().copied().unwrap_or(1);
    writeln!(out, "1 {n} {} {n}", n.min(1))?;
    writeln!(out, "3 {node_entity} 0 {n}")?;
    for i in 1..=n {
        writeln!(out, "{i}")?;
    }
    for p in &mesh.points {
        writeln!(out, "{:?} {:?} {:?}", p.x, p.y, p.z)?;
    }
    writeln!(out, "$EndNodes")?;

    // Blocks: per (entity, kind) for cells, per face size for the boundary.
    let mut blocks: Vec<((i64, u32), Vec<usize>)> = Vec::new();
    let mut index: HashMap<(i64, u32), usize> = HashMap::new();
    for (i, c) in mesh.cells.iter().enumerate() {
        let key = (entity_of(c), gmsh_type(c.kind));
        let b = *index.entry(key).or_insert_with(|| {
            blocks.push((key, Vec::new()));
            blocks.len() - 1
        });
        blocks[b].1.push(i);
    }
    let tris: Vec<&Vec<u32>> = faces.iter().copied().filter(|f| f.len() == 3).collect();
    let quads: Vec<&Vec<u32>> = faces.iter().copied().filter(|f| f.len() == 4).collect();
    let n_blocks = blocks.len() + usize::from(!tris.is_empty()) + usize::from(!quads.is_empty());
    let total = mesh.cells.len() + faces.len();
    writeln!(out, "$Elements")?;
    writeln!(out, "{n_blocks} {total} {} {total}", total.min(1))?;
    for ((entity, ty), cells) in &blocks {
        writeln!(out, "3 {entity} {ty} {}", cells.len())?;
        for &i in cells {
            write!(out, "{}", i + 1)?;
            for &v in mesh.cells[i].nodes() {
                write!(out, " {}", v + 1)?;
            }
            writeln!(out)?;
        }
    }
    let mut tag = mesh.cells.len();
    for (ty, list) in [(2, &tris), (3, &quads)] {
        if list.is_empty() {
            continue;
        }
        writeln!(out, "2 1 {ty} {}", list.len())?;
        for f in list.iter() {
            tag += 1;
            write!(out, "{tag}")?;
            for &v in f.iter() {
                write!(out, " {}", v + 1)?;
            }
            writeln!(out)?;
        }
    }
    writeln!(out, "$EndElements")?;
    write_cell_fields(mesh, fields, &face_cells, out)?;
    if let Some(displacement) = notes.displacement_of(mesh) {
        writeln!(out, "$NodeData")?;
        writeln!(
            out,
            "1\n\"displacement\"\n1\n0\n3\n0\n3\n{}",
            mesh.points.len()
        )?;
        for (i, d) in displacement.iter().enumerate() {
            writeln!(out, "{} {:?} {:?} {:?}", i + 1, d.x, d.y, d.z)?;
        }
        writeln!(out, "$EndNodeData")?;
    }
    Ok(())
}

/// The quality fields ([`super::CellFields`]) as `$ElementData` views over
/// every element: the volume elements (tags = cell index + 1) and then each
/// boundary face with the value of the cell it bounds (`face_cells`, in the
/// faces' tag order), so the boundary shows the quality under it and
/// readers that want a value per element (meshio) find one; the boundary
/// nodes as a `$NodeData` view `on_boundary` (0/1). Gmsh opens each as a
/// post-processing view to colour by.
fn write_cell_fields(
    mesh: &VolumeMesh,
    fields: &super::CellFields,
    face_cells: &[u32],
    out: &mut impl Write,
) -> std::io::Result<()> {
    // String tag: the name; real tag: the time; integer tags: time step,
    // components, entries (the format's "ElementData" section).
    let header = |out: &mut dyn Write, name: &str, entries: usize| {
        writeln!(out, "1\n\"{name}\"\n1\n0\n3\n0\n1\n{entries}")
    };
    let valid: Vec<f64> = fields.valid.iter().map(|&v| v as f64).collect();
    let mut views: Vec<(&str, &[f64])> = vec![("valid", &valid)];
    views.extend(fields.reals());
    for (name, values) in views {
        writeln!(out, "$ElementData")?;
        header(out, name, values.len() + face_cells.len())?;
        for (i, v) in values.iter().enumerate() {
            writeln!(out, "{} {v:?}", i + 1)?;
        }
        for (k, &cell) in face_cells.iter().enumerate() {
            writeln!(out, "{} {:?}", values.len() + k + 1, values[cell as usize])?;
        }
        writeln!(out, "$EndElementData")?;
    }
    writeln!(out, "$NodeData")?;
    header(out, "on_boundary", mesh.points.len())?;
    for (i, b) in mesh.boundary_mask().into_iter().enumerate() {
        writeln!(out, "{} {}", i + 1, b as u8)?;
    }
    writeln!(out, "$EndNodeData")
}

/// Writes Gmsh MSH 2.2 ASCII (for tools that only read the old format): the
/// element's first tag is its physical group (1 rest, 100 + k RoI k named
/// `roi_<k>`; boundary faces 4), the second its entity.
pub fn write_msh22(mesh: &VolumeMesh, out: &mut impl Write) -> std::io::Result<()> {
    let faces = mesh.boundary_faces();
    let roi_ids = mesh.roi_ids();
    writeln!(out, "$MeshFormat\n2.2 0 8\n$EndMeshFormat")?;
    writeln!(out, "$PhysicalNames\n{}", 2 + roi_ids.len())?;
    writeln!(
        out,
        "3 {PHYS_REST} \"rest\"\n2 {PHYS_BOUNDARY} \"boundary\""
    )?;
    for k in &roi_ids {
        writeln!(out, "3 {} \"roi_{k}\"", PHYS_ROI_BASE + i64::from(*k))?;
    }
    writeln!(out, "$EndPhysicalNames")?;
    writeln!(out, "$Nodes\n{}", mesh.points.len())?;
    for (i, p) in mesh.points.iter().enumerate() {
        writeln!(out, "{} {:?} {:?} {:?}", i + 1, p.x, p.y, p.z)?;
    }
    writeln!(
        out,
        "$EndNodes\n$Elements\n{}",
        mesh.cells.len() + faces.len()
    )?;
    for (i, c) in mesh.cells.iter().enumerate() {
        let phys = if c.tags.roi_id > 0 {
            PHYS_ROI_BASE + i64::from(c.tags.roi_id)
        } else {
            PHYS_REST
        };
        write!(
            out,
            "{} {} 2 {phys} {}",
            i + 1,
            gmsh_type(c.kind),
            entity_of(c)
        )?;
        for &v in c.nodes() {
            write!(out, " {}", v + 1)?;
        }
        writeln!(out)?;
    }
    for (k, f) in faces.iter().enumerate() {
        let ty = if f.len() == 3 { 2 } else { 3 };
        write!(out, "{} {ty} 2 {PHYS_BOUNDARY} 1", mesh.cells.len() + k + 1)?;
        for &v in f {
            write!(out, " {}", v + 1)?;
        }
        writeln!(out)?;
    }
    writeln!(out, "$EndElements")?;
    Ok(())
}

/// Gmsh element types: (dimension, node count) for the ones whose lines we may
/// skip or must refuse (GmshDefines.h); None for unknown ids.
fn gmsh_type_info(ty: i64) -> Option<(u8, usize)> {
    Some(match ty {
        15 => (0, 1),
        1 => (1, 2),
        8 => (1, 3),
        26 => (1, 4),
        27 => (1, 5),
        28 => (1, 6),
        2 => (2, 3),
        3 => (2, 4),
        9 => (2, 6),
        10 => (2, 9),
        16 => (2, 8),
        20 => (2, 9),
        21 => (2, 10),
        4 => (3, 4),
        5 => (3, 8),
        6 => (3, 6),
        7 => (3, 5),
        11 => (3, 10),
        12 => (3, 27),
        13 => (3, 18),
        14 => (3, 14),
        17 => (3, 20),
        18 => (3, 15),
        19 => (3, 13),
        29 => (3, 20),
        92 => (3, 64),
        _ => return None,
    })
}

fn kind_of(ty: i64) -> Option<CellKind> {
    match ty {
        4 => Some(CellKind::Tetrahedron),
        5 => Some(CellKind::Hexahedron),
        6 => Some(CellKind::Prism),
        7 => Some(CellKind::Pyramid),
        _ => None,
    }
}

/// What is decoded before the mesh is assembled.
#[derive(Default)]
struct Decoded {
    /// node tag → coordinates, in file order.
    nodes: Vec<(u64, Point)>,
    /// (element tag, kind, node tags, physical groups)
    cells: Vec<(u64, CellKind, Vec<u64>, Vec<i64>)>,
    /// node tags of boundary faces (physical "boundary" or any 2D element when no names).
    boundary_nodes: Vec<u64>,
    saw_boundary: bool,
    names: HashMap<(u8, i64), String>,
}

pub(super) fn read(bytes: &[u8]) -> Result<VolumeMesh, MeshReadError> {
    let mut cur = Cursor::new(bytes, F);
    let mut d = Decoded::default();
    let mut version = None;
    let mut entities: HashMap<(u8, i64), Vec<i64>> = HashMap::new();
    while let Some((line, text)) = cur.nonblank_line()? {
        match text {
            "$MeshFormat" => {
                let (_, t) = cur
                    .nonblank_line()?
                    .ok_or_else(|| cur.err("$MeshFormat is empty"))?;
                let w: Vec<&str> = t.split_whitespace().collect();
                if w.len() < 3 {
                    return Err(cur.err("$MeshFormat needs `version file-type data-size`"));
                }
                if w[1] != "0" {
                    return Err(cur.err("binary MSH is not supported: save as ASCII (Gmsh: -format msh41 without -bin)"));
                }
                version = Some(match w[0] {
                    "4.1" => 41,
                    "2.2" | "2.1" | "2" | "2.0" => 22,
                    v => {
                        return Err(cur.err(format!(
                            "MSH version {v} is not supported (4.1 and 2.2 are)"
                        )))
                    }
                });
                expect_end(&mut cur, "$EndMeshFormat")?;
            }
            "$PhysicalNames" => {
                let n: u64 = cur.parse("the physical name count")?;
                for _ in 0..n {
                    let dim: u8 = cur.parse("a physical dimension")?;
                    let tag: i64 = cur.parse("a physical tag")?;
                    let rest = cur.line_text().unwrap_or_default();
                    let name = String::from_utf8_lossy(rest)
                        .trim()
                        .trim_matches('"')
                        .to_string();
                    d.names.insert((dim, tag), name);
                }
                expect_end(&mut cur, "$EndPhysicalNames")?;
            }
            "$Entities" if version == Some(41) => {
                let counts: [u64; 4] = [
                    cur.parse("the point entity count")?,
                    cur.parse("the curve entity count")?,
                    cur.parse("the surface entity count")?,
                    cur.parse("the volume entity count")?,
                ];
                for (dim, &count) in counts.iter().enumerate() {
                    for _ in 0..count {
                        let tag: i64 = cur.parse("an entity tag")?;
                        let coords = if dim == 0 { 3 } else { 6 };
                        for _ in 0..coords {
                            let _: f64 = cur.parse("an entity bounding box")?;
                        }
                        let np: u64 = cur.parse("the physical tag count")?;
                        let mut phys = Vec::new();
                        for _ in 0..np {
                            phys.push(cur.parse::<i64>("a physical tag")?);
                        }
                        if dim > 0 {
                            let nb: u64 = cur.parse("the bounding entity count")?;
                            for _ in 0..nb {
                                let _: i64 = cur.parse("a bounding entity")?;
                            }
                        }
                        entities.insert((dim as u8, tag), phys);
                    }
                }
                expect_end(&mut cur, "$EndEntities")?;
            }
            "$Nodes" => match version {
                Some(41) => nodes41(&mut cur, &mut d)?,
                Some(_) => nodes22(&mut cur, &mut d)?,
                None => return Err(cur.err("$Nodes before $MeshFormat")),
            },
            "$Elements" => match version {
                Some(41) => elements41(&mut cur, &mut d, &entities)?,
                Some(_) => elements22(&mut cur, &mut d)?,
                None => return Err(cur.err("$Elements before $MeshFormat")),
            },
            t if t.starts_with("$End") => {
                return Err(MeshReadError::Syntax {
                    format: F,
                    at: format!("line {line}"),
                    message: format!("unexpected {t}"),
                })
            }
            t if t.starts_with('$') => {
                // An unknown section ($NodeData, $Periodic, ...): skip it.
                let end = format!("$End{}", &t[1..]);
                loop {
                    match cur.nonblank_line()? {
                        Some((_, l)) if l == end => break,
                        Some(_) => {}
                        None => return Err(cur.err(format!("{t} has no {end}"))),
                    }
                }
            }
            t => {
                return Err(MeshReadError::Syntax {
                    format: F,
                    at: format!("line {line}"),
                    message: format!("expected a $Section, found {:?}", super::text::clip(t)),
                })
            }
        }
    }
    if version.is_none() {
        return Err(cur.err("no $MeshFormat section: not a Gmsh MSH file"));
    }
    build(d)
}

fn expect_end(cur: &mut Cursor, end: &str) -> Result<(), MeshReadError> {
    match cur.nonblank_line()? {
        Some((_, t)) if t == end => Ok(()),
        Some((_, t)) => Err(cur.err(format!("expected {end}, found {:?}", super::text::clip(t)))),
        None => Err(cur.err(format!("the file ends before {end}"))),
    }
}

fn cap(count: u64, cur: &Cursor, min_bytes: usize) -> usize {
    crate::surface::capacity_hint(count, cur.remaining(), min_bytes)
}

fn nodes41(cur: &mut Cursor, d: &mut Decoded) -> Result<(), MeshReadError> {
    let blocks: u64 = cur.parse("the node block count")?;
    let total: u64 = cur.parse("the node count")?;
    let _: u64 = cur.parse("the minimum node tag")?;
    let _: u64 = cur.parse("the maximum node tag")?;
    d.nodes.reserve(cap(total, cur, 8));
    for _ in 0..blocks {
        let dim: u8 = cur.parse("the block's entity dimension")?;
        let _: i64 = cur.parse("the block's entity tag")?;
        let parametric: u8 = cur.parse("the parametric flag")?;
        let n: u64 = cur.parse("the block's node count")?;
        let mut tags = Vec::with_capacity(cap(n, cur, 2));
        for _ in 0..n {
            tags.push(cur.parse::<u64>("a node tag")?);
        }
        let extra = if parametric == 1 { dim as usize } else { 0 };
        for &t in &tags {
            let x = coord(cur)?;
            let y = coord(cur)?;
            let z = coord(cur)?;
            for _ in 0..extra {
                coord(cur)?;
            }
            d.nodes.push((t, Point::new(x, y, z)));
        }
    }
    expect_end(cur, "$EndNodes")
}

fn coord(cur: &mut Cursor) -> Result<f64, MeshReadError> {
    let tok = cur.expect_token("a coordinate")?;
    std::str::from_utf8(tok)
        .ok()
        .and_then(parse_f64)
        .ok_or_else(|| {
            cur.err(format!(
                "{:?} is not a coordinate",
                String::from_utf8_lossy(&tok[..tok.len().min(40)])
            ))
        })
}

fn nodes22(cur: &mut Cursor, d: &mut Decoded) -> Result<(), MeshReadError> {
    let n: u64 = cur.parse("the node count")?;
    d.nodes.reserve(cap(n, cur, 8));
    for _ in 0..n {
        let t: u64 = cur.parse("a node tag")?;
        let x = coord(cur)?;
        let y = coord(cur)?;
        let z = coord(cur)?;
        d.nodes.push((t, Point::new(x, y, z)));
    }
    expect_end(cur, "$EndNodes")
}

fn element_nodes(cur: &mut Cursor, n: usize) -> Result<Vec<u64>, MeshReadError> {
    (0..n)
        .map(|_| cur.parse::<u64>("an element node tag"))
        .collect()
}

fn is_boundary_group(d: &Decoded, phys: &[i64]) -> bool {
    phys.iter().any(|p| {
        d.names
            .get(&(2, *p))
            .is_some_and(|n| n.eq_ignore_ascii_case("boundary"))
    })
}

fn elements41(
    cur: &mut Cursor,
    d: &mut Decoded,
    entities: &HashMap<(u8, i64), Vec<i64>>,
) -> Result<(), MeshReadError> {
    let blocks: u64 = cur.parse("the element block count")?;
    let total: u64 = cur.parse("the element count")?;
    let _: u64 = cur.parse("the minimum element tag")?;
    let _: u64 = cur.parse("the maximum element tag")?;
    d.cells.reserve(cap(total, cur, 10));
    for _ in 0..blocks {
        let dim: u8 = cur.parse("the block's entity dimension")?;
        let entity: i64 = cur.parse("the block's entity tag")?;
        let ty: i64 = cur.parse("the block's element type")?;
        let n: u64 = cur.parse("the block's element count")?;
        let (tdim, nn) =
            gmsh_type_info(ty).ok_or_else(|| cur.err(format!("unknown Gmsh element type {ty}")))?;
        let phys = entities.get(&(dim, entity)).cloned().unwrap_or_default();
        for _ in 0..n {
            let tag: u64 = cur.parse("an element tag")?;
            match (tdim, kind_of(ty)) {
                (3, Some(kind)) => {
                    let nodes = element_nodes(cur, kind.node_count())?;
                    d.cells.push((tag, kind, nodes, phys.clone()));
                }
                (3, None) => {
                    return Err(MeshReadError::UnsupportedCell {
                        format: F,
                        at: cur.at(),
                        cell: d.cells.len(),
                        type_name: format!("Gmsh element type {ty} (higher order)"),
                    })
                }
                (2, _) => {
                    let nodes = element_nodes(cur, nn)?;
                    if is_boundary_group(d, &phys) {
                        d.saw_boundary = true;
                        d.boundary_nodes.extend(nodes);
                    }
                }
                _ => {
                    element_nodes(cur, nn)?;
                }
            }
        }
    }
    expect_end(cur, "$EndElements")
}

fn elements22(cur: &mut Cursor, d: &mut Decoded) -> Result<(), MeshReadError> {
    let n: u64 = cur.parse("the element count")?;
    d.cells.reserve(cap(n, cur, 10));
    for _ in 0..n {
        let tag: u64 = cur.parse("an element tag")?;
        let ty: i64 = cur.parse("an element type")?;
        let ntags: u64 = cur.parse("the element's tag count")?;
        let mut tags = Vec::with_capacity(cap(ntags, cur, 2));
        for _ in 0..ntags {
            tags.push(cur.parse::<i64>("an element tag value")?);
        }
        let (tdim, nn) =
            gmsh_type_info(ty).ok_or_else(|| cur.err(format!("unknown Gmsh element type {ty}")))?;
        let phys: Vec<i64> = tags.first().copied().into_iter().collect();
        match (tdim, kind_of(ty)) {
            (3, Some(kind)) => {
                let nodes = element_nodes(cur, kind.node_count())?;
                d.cells.push((tag, kind, nodes, phys));
            }
            (3, None) => {
                return Err(MeshReadError::UnsupportedCell {
                    format: F,
                    at: cur.at(),
                    cell: d.cells.len(),
                    type_name: format!("Gmsh element type {ty} (higher order)"),
                })
            }
            (2, _) => {
                let nodes = element_nodes(cur, nn)?;
                if is_boundary_group(d, &phys) {
                    d.saw_boundary = true;
                    d.boundary_nodes.extend(nodes);
                }
            }
            _ => {
                element_nodes(cur, nn)?;
            }
        }
    }
    expect_end(cur, "$EndElements")
}

/// k of a physical group named `roi_<k>` (1 ≤ k ≤ 255).
fn roi_number(name: &str) -> Option<u8> {
    let k: u8 = name
        .to_ascii_lowercase()
        .strip_prefix("roi_")?
        .parse()
        .ok()?;
    (k > 0).then_some(k)
}

fn build(mut d: Decoded) -> Result<VolumeMesh, MeshReadError> {
    let syntax = |m: String| MeshReadError::Syntax {
        format: F,
        at: "end of file".into(),
        message: m,
    };
    // Nodes and cells in tag order: the writer's tags are the original indices + 1.
    d.nodes.sort_by_key(|&(t, _)| t);
    if let Some(w) = d.nodes.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(syntax(format!("node tag {} is used twice", w[0].0)));
    }
    let index: HashMap<u64, u32> = d
        .nodes
        .iter()
        .enumerate()
        .map(|(i, &(t, _))| (t, i as u32))
        .collect();
    let lookup = |t: u64| {
        index.get(&t).copied().ok_or_else(|| {
            syntax(format!(
                "an element refers to node tag {t}, which $Nodes does not define"
            ))
        })
    };
    d.cells.sort_by_key(|c| c.0);
    let name = |p: &i64| d.names.get(&(3, *p)).map(|s| s.to_ascii_lowercase());
    let named = d
        .cells
        .iter()
        .any(|c| c.3.iter().any(|p| name(p).is_some()));
    let mut cells = Vec::with_capacity(d.cells.len());
    let mut region = Vec::with_capacity(d.cells.len());
    let mut roi_id = Vec::with_capacity(d.cells.len());
    let per_roi = d
        .names
        .iter()
        .any(|(&(dim, _), n)| dim == 3 && roi_number(n).is_some());
    let mut on_boundary = Vec::with_capacity(d.cells.len());
    let has_on_boundary_group = d
        .names
        .values()
        .any(|n| n.eq_ignore_ascii_case("on_boundary"));
    for (tag, kind, nodes, phys) in &d.cells {
        let ids: Vec<u32> = nodes.iter().map(|&t| lookup(t)).collect::<Result<_, _>>()?;
        let cell = Cell::new(*kind, &ids)
            .ok_or_else(|| syntax(format!("element {tag} has the wrong number of nodes")))?;
        cells.push(cell);
        let names: Vec<String> = phys.iter().filter_map(name).collect();
        region.push(
            if names.iter().any(|n| n == "roi" || roi_number(n).is_some()) {
                Region::Roi
            } else {
                Region::Rest
            },
        );
        roi_id.push(names.iter().find_map(|n| roi_number(n)).unwrap_or(0));
        let ob = names.iter().any(|n| n == "on_boundary");
        on_boundary.push(ob);
    }
    let points: Vec<Point> = d.nodes.iter().map(|&(_, p)| p).collect();
    let boundary = if d.saw_boundary && has_on_boundary_group {
        let mut mask = vec![false; points.len()];
        for &t in &d.boundary_nodes {
            mask[lookup(t)? as usize] = true;
        }
        Some(mask)
    } else {
        None
    };
    assemble(
        F,
        points,
        cells,
        Tags {
            region: named.then_some(region),
            roi_id: per_roi.then_some(roi_id),
            on_boundary: (boundary.is_some()).then_some(on_boundary),
            boundary_nodes: boundary,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::samples::{hex_block, mixed_mesh};

    #[test]
    fn quality_views_follow_the_elements_and_the_reader_skips_them() {
        let mesh = mixed_mesh();
        let mut out = Vec::new();
        super::super::write_volume(&mesh, VolumeFormat::Msh, &mut out).unwrap();
        let text = String::from_utf8(out.clone()).unwrap();
        let cells = crate::quality::evaluate_cells(&mesh, crate::quality::DEFAULT_POOR_THRESHOLD);
        let view = |name: &str| -> Vec<f64> {
            let at = text.find(&format!("\n\"{name}\"\n")).unwrap();
            text[at + 1..]
                .lines()
                .skip(7)
                .take_while(|l| !l.starts_with('$'))
                .map(|l| l.split_whitespace().nth(1).unwrap().parse().unwrap())
                .collect()
        };
        // The volume elements, then each boundary face with its cell's value.
        let mut sj: Vec<f64> = cells.iter().map(|q| q.scaled_jacobian).collect();
        let mut owners: Vec<(usize, u32)> = mesh
            .boundary_faces_and_cells()
            .into_iter()
            .map(|(c, f)| (f.len(), c))
            .collect();
        owners.sort_by_key(|&(size, _)| size);
        sj.extend(
            owners
                .iter()
                .map(|&(_, c)| cells[c as usize].scaled_jacobian),
        );
        assert_eq!(view("scaled_jacobian"), sj);
        assert_eq!(view("valid"), vec![1.0; sj.len()]);
        assert_eq!(view("on_boundary").len(), mesh.points.len());
        assert_eq!(read(&out).unwrap(), mesh);
    }

    #[test]
    fn msh41_round_trip_keeps_order_and_tags() {
        for mesh in [mixed_mesh(), hex_block(3)] {
            let mut out = Vec::new();
            super::super::write_volume(&mesh, VolumeFormat::Msh, &mut out).unwrap();
            assert_eq!(read(&out).unwrap(), mesh);
        }
    }

    #[test]
    fn msh22_round_trip_keeps_regions_and_recomputes_the_boundary() {
        let mesh = hex_block(3);
        let mut out = Vec::new();
        write_msh22(&mesh, &mut out).unwrap();
        assert_eq!(read(&out).unwrap(), mesh);
    }

    #[test]
    fn higher_order_volume_elements_are_refused_and_lines_skipped() {
        let text = "$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n4\n1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0 0 1\n$EndNodes\n\
                    $Elements\n2\n1 1 2 0 1 1 2\n2 4 2 0 1 1 2 3 4\n$EndElements\n";
        let m = read(text.as_bytes()).unwrap();
        assert_eq!(m.cells.len(), 1);
        assert_eq!(m.boundary_nodes.len(), 4);
        let text = text.replace("2 4 2 0 1 1 2 3 4", "2 11 2 0 1 1 2 3 4 1 2 3 4 1 2");
        assert!(matches!(
            read(text.as_bytes()),
            Err(MeshReadError::UnsupportedCell { .. })
        ));
    }

    /// Fuzz-found (`msh` target): a section line cut at byte 40 inside a
    /// multi-byte character panicked while building the error message.
    #[test]
    fn fuzz_regression_error_message_cut_inside_a_character() {
        let mut text = "$MeshFormat\n2.2 0 8\n$EndMeshFormat\nx".to_string();
        text.push_str(&"A".repeat(38));
        text.push_str("ٳٳ\n");
        let e = read(text.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("expected a $Section"), "{e}");
    }

    #[test]
    fn a_header_claiming_a_trillion_nodes_is_refused() {
        let text = "$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 1000000000000 1 1000000000000\n3 1 0 1000000000000\n1\n";
        let e = read(text.as_bytes()).unwrap_err();
        assert!(matches!(e, MeshReadError::Syntax { .. }), "{e}");
        let e = read(b"$MeshFormat\n4.1 1 8\n$EndMeshFormat\n").unwrap_err();
        assert!(e.to_string().contains("binary MSH"), "{e}");
        let e = read(b"$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n1\n1 0 0 0\n$EndNodes\n$Elements\n1\n1 4 0 1 2 3 9\n$EndElements\n").unwrap_err();
        assert!(e.to_string().contains("node tag 2"), "{e}");
    }
}

//! Abaqus / CalculiX input deck (`.inp`): `*NODE`, `*ELEMENT` per type,
//! `*ELSET` per type and region, `*NSET`s and element-face `*SURFACE`s of
//! the boundary, split into the RoI's part and the rest.
//!
//! Node order: Abaqus numbers C3D4, C3D6 and C3D8 with the first face
//! (1-2-3 or 1-2-3-4) ordered so that its right-hand normal points into the
//! element, towards node 4 / face 4-5-6 / face 5-6-7-8 (Abaqus Analysis
//! User's Guide, "Three-dimensional solid element library"; CalculiX's
//! manual, section 6.2); that is exactly VTK's convention for tetra, wedge
//! and hexahedron. Neither solver has a 5-node pyramid (CalculiX stops at
//! "C3D5 is an unknown element type"), so a pyramid is written as the
//! collapsed brick both accept: C3D8 with nodes 1-4 its base and 5-8 all its
//! apex; the reader turns such a brick back into a pyramid (and still reads
//! C3D5). The permutation tables below are the identity, kept explicit so
//! that the choice is visible and testable.
//!
//! Element ids are the cell index + 1 and node ids the node index + 1, so the
//! reader restores the original order. Sets written: one per type
//! (HEXAHEDRON, PRISM, PYRAMID, TETRAHEDRON, also given on `*ELEMENT`), ROI,
//! REST, ON_BOUNDARY, one per RoI (ROI_1, ROI_2, ...), one per type and
//! region (e.g. HEXAHEDRON_ROI); the node
//! sets BOUNDARY, BOUNDARY_ROI and BOUNDARY_REST (the nodes of the boundary
//! faces of RoI cells / of the other cells; a node on the line between them
//! is in both); the surfaces SURFACE_ROI and SURFACE_REST (`TYPE=ELEMENT`,
//! one `element, Sn` line per boundary face, Abaqus' face numbers). Empty
//! sets are left out.

use super::text::{parse_f64, Cursor};
use super::{assemble, MeshReadError, VolumeFormat};
use crate::mesh::{Cell, CellKind, FaceIndex, Point, Region, VolumeMesh};
use std::collections::HashMap;
use std::io::Write;

const F: VolumeFormat = VolumeFormat::Inp;

/// The INP deck's names for the sets roimesh writes (and reads back).
const INP_SETS: super::SetNames = super::SetNames {
    roi: "ROI",
    rest: "REST",
    roi_prefix: "ROI_",
    on_boundary: "ON_BOUNDARY",
    boundary: "BOUNDARY",
};

/// The element type written for a cell kind (a pyramid is a collapsed brick).
fn abaqus_type(kind: CellKind) -> &'static str {
    match kind {
        CellKind::Tetrahedron => "C3D4",
        CellKind::Pyramid => "C3D8",
        CellKind::Prism => "C3D6",
        CellKind::Hexahedron => "C3D8",
    }
}

/// Abaqus node position k holds VTK node `abaqus_from_vtk(kind)[k]`
/// (identity but for the pyramid's apex repeated as nodes 5-8; see the module doc).
fn abaqus_from_vtk(kind: CellKind) -> &'static [usize] {
    match kind {
        CellKind::Tetrahedron => &[0, 1, 2, 3],
        CellKind::Pyramid => &[0, 1, 2, 3, 4, 4, 4, 4],
        CellKind::Prism => &[0, 1, 2, 3, 4, 5],
        CellKind::Hexahedron => &[0, 1, 2, 3, 4, 5, 6, 7],
    }
}

/// Abaqus' face number of each face of [`CellKind::faces`] (C3D4: S1 1-2-3,
/// S2 1-4-2, S3 2-4-3, S4 3-4-1; C3D6: S1 1-2-3, S2 4-6-5, S3 1-4-5-2,
/// S4 2-5-6-3, S5 3-6-4-1; C3D8: S1 1-2-3-4, S2 5-8-7-6, S3 1-5-6-2,
/// S4 2-6-7-3, S5 3-7-8-4, S6 4-8-5-1). A pyramid's triangles are the
/// collapsed brick's side faces S3-S6; its top S2 is a point, never a face.
fn abaqus_face(kind: CellKind) -> &'static [u8] {
    match kind {
        CellKind::Tetrahedron => &[1, 2, 3, 4],
        CellKind::Pyramid => &[1, 3, 4, 5, 6],
        CellKind::Prism => &[1, 2, 3, 4, 5],
        CellKind::Hexahedron => &[1, 2, 3, 4, 5, 6],
    }
}

fn set_name(kind: CellKind) -> String {
    kind.name().to_ascii_uppercase()
}

/// A coordinate in at most 20 characters, the widest field CalculiX reads
/// (a longer one stops it at "*ERROR reading *NODE"): the shortest exact
/// form when it fits, else as many significant digits as fit (14 with a
/// two-digit exponent, 13 with a three-digit one).
fn coordinate(x: f64) -> String {
    let exact = format!("{x:?}");
    if exact.len() <= 20 {
        return exact;
    }
    (1..=16)
        .rev()
        .map(|digits| format!("{x:.digits$e}"))
        .find(|s| s.len() <= 20)
        .unwrap_or(exact)
}

fn write_ids(out: &mut impl Write, ids: &[usize]) -> std::io::Result<()> {
    // Abaqus reads at most 16 entries per data line.
    for chunk in ids.chunks(16) {
        let line: Vec<String> = chunk.iter().map(|i| i.to_string()).collect();
        writeln!(out, "{}", line.join(", "))?;
    }
    Ok(())
}

pub(super) fn write(
    mesh: &VolumeMesh,
    notes: &super::Annotations,
    out: &mut impl Write,
) -> std::io::Result<()> {
    writeln!(out, "*HEADING")?;
    writeln!(out, "{}", notes.title())?;
    for (key, value) in notes.provenance() {
        writeln!(out, "** {key}: {value}")?;
    }
    writeln!(out, "*NODE")?;
    for (i, p) in mesh.points.iter().enumerate() {
        writeln!(
            out,
            "{}, {}, {}, {}",
            i + 1,
            coordinate(p.x),
            coordinate(p.y),
            coordinate(p.z)
        )?;
    }
    for kind in CellKind::ALL {
        let of_kind: Vec<usize> = (0..mesh.cells.len())
            .filter(|&i| mesh.cells[i].kind == kind)
            .collect();
        if of_kind.is_empty() {
            continue;
        }
        writeln!(
            out,
            "*ELEMENT, TYPE={}, ELSET={}",
            abaqus_type(kind),
            set_name(kind)
        )?;
        for &i in &of_kind {
            let nodes = mesh.cells[i].nodes();
            write!(out, "{}", i + 1)?;
            for &k in abaqus_from_vtk(kind) {
                write!(out, ", {}", nodes[k] + 1)?;
            }
            writeln!(out)?;
        }
    }
    let mut sets = super::region_sets(mesh, &INP_SETS);
    for kind in CellKind::ALL {
        for (region, tag) in [(Region::Roi, "ROI"), (Region::Rest, "REST")] {
            sets.push((
                format!("{}_{tag}", set_name(kind)),
                super::cell_ids(mesh, &|c| c.kind == kind && c.tags.region == region),
            ));
        }
    }
    for (name, members) in sets.iter().filter(|(_, m)| !m.is_empty()) {
        writeln!(out, "*ELSET, ELSET={name}")?;
        write_ids(out, members)?;
    }
    if !mesh.boundary_nodes.is_empty() {
        writeln!(out, "*NSET, NSET=BOUNDARY")?;
        let ids: Vec<usize> = mesh
            .boundary_nodes
            .iter()
            .map(|&n| n as usize + 1)
            .collect();
        write_ids(out, &ids)?;
    }
    write_boundary_by_region(mesh, out)
}

/// The boundary faces of the RoI's cells and of the others: a node set and
/// an element-face surface each (what a solver fixes or loads).
fn write_boundary_by_region(mesh: &VolumeMesh, out: &mut impl Write) -> std::io::Result<()> {
    let faces = FaceIndex::new(mesh);
    for (region, tag) in [(Region::Roi, "ROI"), (Region::Rest, "REST")] {
        let mut nodes = Vec::new();
        let mut surface = Vec::new();
        for (c, cell) in mesh.cells.iter().enumerate() {
            if cell.tags.region != region {
                continue;
            }
            for (f, local) in cell.kind.faces().iter().enumerate() {
                if faces.used_once(c, f) {
                    surface.push((c + 1, abaqus_face(cell.kind)[f]));
                    nodes.extend(local.iter().map(|&l| cell.nodes()[l] as usize + 1));
                }
            }
        }
        if surface.is_empty() {
            continue;
        }
        nodes.sort_unstable();
        nodes.dedup();
        writeln!(out, "*NSET, NSET=BOUNDARY_{tag}")?;
        write_ids(out, &nodes)?;
        writeln!(out, "*SURFACE, NAME=SURFACE_{tag}, TYPE=ELEMENT")?;
        for (element, face) in surface {
            writeln!(out, "{element}, S{face}")?;
        }
    }
    Ok(())
}

/// The keyword of a `*KEYWORD, PARAM=VALUE, ...` line and its parameters (uppercase keys).
fn keyword(text: &str) -> (String, HashMap<String, String>) {
    let mut parts = text[1..].split(',');
    let kw = parts.next().unwrap_or("").trim().to_ascii_uppercase();
    let params = parts
        .filter_map(|p| {
            let mut kv = p.splitn(2, '=');
            let k = kv.next()?.trim().to_ascii_uppercase();
            let v = kv.next().unwrap_or("").trim().to_string();
            (!k.is_empty()).then_some((k, v))
        })
        .collect();
    (kw, params)
}

enum Block {
    Skip,
    Nodes,
    Elements(Option<CellKind>, String),
    Elset(String, bool),
    Nset(String, bool),
}

pub(super) fn read(bytes: &[u8]) -> Result<VolumeMesh, MeshReadError> {
    let mut cur = Cursor::new(bytes, F);
    let mut nodes: Vec<(u64, Point)> = Vec::new();
    let mut elements: Vec<(u64, CellKind, Vec<u64>)> = Vec::new();
    let mut elsets: HashMap<String, Vec<u64>> = HashMap::new();
    let mut nsets: HashMap<String, Vec<u64>> = HashMap::new();
    let mut block = Block::Skip;
    // Values of an element whose node list continues on the next line.
    let mut pending: Vec<u64> = Vec::new();
    let mut saw_keyword = false;
    while let Some((line, text)) = cur.nonblank_line()? {
        let err = |m: String| MeshReadError::Syntax {
            format: F,
            at: format!("line {line}"),
            message: m,
        };
        if text.starts_with("**") {
            continue;
        }
        if text.starts_with('*') {
            if !pending.is_empty() {
                return Err(err(
                    "an element's node list is cut short by a keyword".into()
                ));
            }
            saw_keyword = true;
            let (kw, params) = keyword(text);
            let generate = params.contains_key("GENERATE");
            block = match kw.as_str() {
                "NODE" => Block::Nodes,
                "ELEMENT" => {
                    let ty = params
                        .get("TYPE")
                        .cloned()
                        .unwrap_or_default()
                        .to_ascii_uppercase();
                    let base = ty.strip_prefix("DC3D").or_else(|| ty.strip_prefix("C3D"));
                    let kind = match base {
                        Some(rest) => {
                            let digits: String =
                                rest.chars().take_while(|c| c.is_ascii_digit()).collect();
                            match digits.as_str() {
                                "4" => Some(CellKind::Tetrahedron),
                                "5" => Some(CellKind::Pyramid),
                                "6" => Some(CellKind::Prism),
                                "8" => Some(CellKind::Hexahedron),
                                _ => {
                                    return Err(MeshReadError::UnsupportedCell {
                                        format: F,
                                        at: format!("line {line}"),
                                        cell: elements.len(),
                                        type_name: format!("Abaqus {ty}"),
                                    })
                                }
                            }
                        }
                        None => None, // shells, beams, surfaces: lower-dimensional, skipped
                    };
                    Block::Elements(
                        kind,
                        params
                            .get("ELSET")
                            .cloned()
                            .unwrap_or_default()
                            .to_ascii_uppercase(),
                    )
                }
                "ELSET" => Block::Elset(
                    params
                        .get("ELSET")
                        .cloned()
                        .unwrap_or_default()
                        .to_ascii_uppercase(),
                    generate,
                ),
                "NSET" => Block::Nset(
                    params
                        .get("NSET")
                        .cloned()
                        .unwrap_or_default()
                        .to_ascii_uppercase(),
                    generate,
                ),
                _ => Block::Skip,
            };
            continue;
        }
        if !saw_keyword {
            return Err(err(
                "data before any *KEYWORD: not an Abaqus input file".into()
            ));
        }
        let fields: Vec<&str> = text.split(',').map(str::trim).collect();
        let continued = text.trim_end().ends_with(',');
        let fields: Vec<&str> = if continued {
            fields[..fields.len() - 1].to_vec()
        } else {
            fields
        };
        let int = |s: &str| -> Result<u64, MeshReadError> {
            s.parse::<u64>()
                .map_err(|_| err(format!("{s:?} is not a positive integer id")))
        };
        match &block {
            Block::Skip => {}
            Block::Nodes => {
                if fields.len() < 4 {
                    return Err(err(format!(
                        "a node line needs `id, x, y, z`, found {} fields",
                        fields.len()
                    )));
                }
                let id = int(fields[0])?;
                let c: Vec<f64> = fields[1..4]
                    .iter()
                    .map(|s| parse_f64(s).ok_or_else(|| err(format!("{s:?} is not a coordinate"))))
                    .collect::<Result<_, _>>()?;
                nodes.push((id, Point::new(c[0], c[1], c[2])));
            }
            Block::Elements(kind, elset) => {
                for f in &fields {
                    if !f.is_empty() {
                        pending.push(int(f)?);
                    }
                }
                let Some(kind) = kind else {
                    if !continued {
                        pending.clear();
                    }
                    continue;
                };
                // C3D5 (older decks) has 5 nodes, a collapsed C3D8 pyramid 8.
                let declared = match kind {
                    CellKind::Hexahedron => 8,
                    other => other.node_count(),
                };
                let want = 1 + declared;
                if pending.len() > want {
                    return Err(err(format!(
                        "a C3D{declared} needs {declared} node ids, found {}",
                        pending.len() - 1
                    )));
                }
                if pending.len() == want {
                    let id = pending[0];
                    let abaqus = &pending[1..];
                    // A brick whose top face is one node is a pyramid.
                    let kind = match kind {
                        CellKind::Hexahedron
                            if abaqus[4..].iter().all(|&n| n == abaqus[4])
                                && !abaqus[..4].contains(&abaqus[4]) =>
                        {
                            CellKind::Pyramid
                        }
                        other => *other,
                    };
                    let vtk = if kind == CellKind::Pyramid {
                        abaqus[..5].to_vec()
                    } else {
                        let mut vtk = vec![0u64; kind.node_count()];
                        for (k, &v) in abaqus_from_vtk(kind).iter().enumerate() {
                            vtk[v] = abaqus[k];
                        }
                        vtk
                    };
                    elements.push((id, kind, vtk));
                    if !elset.is_empty() {
                        elsets.entry(elset.clone()).or_default().push(id);
                    }
                    pending.clear();
                } else if !continued {
                    return Err(err(format!(
                        "a C3D{declared} needs {declared} node ids, found {}",
                        pending.len().saturating_sub(1)
                    )));
                }
            }
            Block::Elset(name, generate) | Block::Nset(name, generate) => {
                let ids: Vec<u64> = fields
                    .iter()
                    .filter(|f| !f.is_empty())
                    .map(|f| int(f))
                    .collect::<Result<_, _>>()?;
                let target = if matches!(block, Block::Elset(..)) {
                    &mut elsets
                } else {
                    &mut nsets
                };
                let set = target.entry(name.clone()).or_default();
                if *generate {
                    let (a, b, s) = match ids.as_slice() {
                        [a, b] => (*a, *b, 1),
                        [a, b, s] => (*a, *b, *s),
                        _ => return Err(err("GENERATE needs `first, last[, step]`".into())),
                    };
                    if s == 0 || b < a {
                        return Err(err("GENERATE needs first ≤ last and a positive step".into()));
                    }
                    // Generated members are only kept for ids that exist, so the range cannot blow up memory.
                    let limit = (elements.len() + nodes.len()) as u64 + 1;
                    if (b - a) / s > limit.saturating_mul(4) {
                        return Err(err(format!(
                            "GENERATE {a}..{b} is far larger than the model"
                        )));
                    }
                    set.extend((a..=b).step_by(s as usize));
                } else {
                    set.extend(ids);
                }
            }
        }
    }
    if !pending.is_empty() {
        return Err(cur.err("the file ends inside an element's node list"));
    }
    if !saw_keyword {
        return Err(cur.err("no *KEYWORD lines: not an Abaqus input file"));
    }
    nodes.sort_by_key(|&(t, _)| t);
    if let Some(w) = nodes.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(cur.err(format!("node id {} is defined twice", w[0].0)));
    }
    let index: HashMap<u64, u32> = nodes
        .iter()
        .enumerate()
        .map(|(i, &(t, _))| (t, i as u32))
        .collect();
    elements.sort_by_key(|e| e.0);
    if let Some(w) = elements.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(cur.err(format!("element id {} is defined twice", w[0].0)));
    }
    let position: HashMap<u64, usize> =
        elements.iter().enumerate().map(|(i, e)| (e.0, i)).collect();
    let mut cells = Vec::with_capacity(elements.len());
    for (id, kind, ns) in &elements {
        let ids: Vec<u32> = ns
            .iter()
            .map(|t| {
                index.get(t).copied().ok_or_else(|| {
                    cur.err(format!(
                        "element {id} refers to node {t}, which *NODE does not define"
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        cells.push(
            Cell::new(*kind, &ids)
                .ok_or_else(|| cur.err(format!("element {id}: wrong node count")))?,
        );
    }
    let tags = super::tags_from_sets(
        &INP_SETS,
        &elsets,
        &nsets,
        &position,
        &index,
        elements.len(),
        nodes.len(),
    );
    assemble(F, nodes.into_iter().map(|(_, p)| p).collect(), cells, tags)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::samples::{hex_block, mixed_mesh};

    #[test]
    fn round_trip_with_sets() {
        for mesh in [mixed_mesh(), hex_block(3)] {
            let mut out = Vec::new();
            write(&mesh, &Default::default(), &mut out).unwrap();
            let text = String::from_utf8(out.clone()).unwrap();
            assert!(text.contains("*ELSET, ELSET=ROI"));
            assert!(text.contains("*NSET, NSET=BOUNDARY"));
            assert_eq!(read(&out).unwrap(), mesh);
        }
    }

    #[test]
    fn a_pyramid_is_written_as_a_collapsed_brick_and_read_back_as_a_pyramid() {
        let mesh = mixed_mesh();
        let mut out = Vec::new();
        write(&mesh, &Default::default(), &mut out).unwrap();
        let text = String::from_utf8(out.clone()).unwrap();
        assert!(!text.contains("C3D5"), "no solver has a 5-node pyramid");
        assert!(
            text.contains("*ELEMENT, TYPE=C3D8, ELSET=PYRAMID\n3, 5, 6, 7, 8, 11, 11, 11, 11\n"),
            "{text}"
        );
        assert_eq!(read(&out).unwrap(), mesh);
        // Decks written before still read.
        let old = text.replace(
            "*ELEMENT, TYPE=C3D8, ELSET=PYRAMID\n3, 5, 6, 7, 8, 11, 11, 11, 11\n",
            "*ELEMENT, TYPE=C3D5, ELSET=PYRAMID\n3, 5, 6, 7, 8, 11\n",
        );
        assert_eq!(read(old.as_bytes()).unwrap(), mesh);
        // A brick with another repeated node is not a pyramid: still refused.
        let bent = text.replace(
            "3, 5, 6, 7, 8, 11, 11, 11, 11",
            "3, 5, 6, 7, 8, 11, 11, 11, 5",
        );
        assert!(read(bent.as_bytes()).is_err());
    }

    /// The nodes of Abaqus face `Sn` of an element, from the manual's table
    /// (independent of [`abaqus_face`]), as sorted node ids.
    fn manual_face(abaqus_nodes: &[usize], face: u8) -> Vec<usize> {
        let table: &[&[usize]] = match abaqus_nodes.len() {
            4 => &[&[1, 2, 3], &[1, 4, 2], &[2, 4, 3], &[3, 4, 1]],
            6 => &[
                &[1, 2, 3],
                &[4, 6, 5],
                &[1, 4, 5, 2],
                &[2, 5, 6, 3],
                &[3, 6, 4, 1],
            ],
            _ => &[
                &[1, 2, 3, 4],
                &[5, 8, 7, 6],
                &[1, 5, 6, 2],
                &[2, 6, 7, 3],
                &[3, 7, 8, 4],
                &[4, 8, 5, 1],
            ],
        };
        let mut nodes: Vec<usize> = table[face as usize - 1]
            .iter()
            .map(|&k| abaqus_nodes[k - 1])
            .collect();
        nodes.sort_unstable();
        nodes.dedup();
        nodes
    }

    #[test]
    fn the_boundary_surfaces_name_every_boundary_face_once_by_its_abaqus_number() {
        for mesh in [mixed_mesh(), hex_block(3)] {
            let mut out = Vec::new();
            write(&mesh, &Default::default(), &mut out).unwrap();
            let text = String::from_utf8(out).unwrap();
            // Element id -> its Abaqus node list, from the deck itself.
            let mut elements = HashMap::new();
            let mut in_elements = false;
            let mut surfaces: Vec<(String, Vec<(usize, u8)>)> = Vec::new();
            for line in text.lines() {
                if line.starts_with('*') {
                    in_elements = line.starts_with("*ELEMENT");
                    if let Some(name) = line.strip_prefix("*SURFACE, NAME=") {
                        surfaces.push((name.split(',').next().unwrap().to_string(), vec![]));
                    } else if !line.starts_with("*SURFACE") {
                        if let Some(last) = surfaces.last_mut() {
                            if last.0 != "done" {
                                surfaces.push(("done".into(), vec![]));
                            }
                        }
                    }
                    continue;
                }
                let fields: Vec<&str> = line.split(',').map(str::trim).collect();
                if in_elements {
                    let ids: Vec<usize> = fields.iter().map(|f| f.parse().unwrap()).collect();
                    elements.insert(ids[0], ids[1..].to_vec());
                } else if let Some((name, faces)) = surfaces.last_mut() {
                    if name != "done" {
                        let face = fields[1].strip_prefix('S').unwrap().parse().unwrap();
                        faces.push((fields[0].parse().unwrap(), face));
                    }
                }
            }
            surfaces.retain(|(name, _)| name != "done");
            let names: Vec<&str> = surfaces.iter().map(|(n, _)| n.as_str()).collect();
            assert_eq!(names, ["SURFACE_ROI", "SURFACE_REST"]);
            let mut written: Vec<Vec<usize>> = surfaces
                .iter()
                .flat_map(|(name, faces)| {
                    let elements = &elements;
                    let mesh = &mesh;
                    faces.iter().map(move |&(e, f)| {
                        let region = if name == "SURFACE_ROI" {
                            Region::Roi
                        } else {
                            Region::Rest
                        };
                        assert_eq!(mesh.cells[e - 1].tags.region, region);
                        manual_face(&elements[&e], f)
                    })
                })
                .collect();
            let mut expected: Vec<Vec<usize>> = mesh
                .boundary_faces()
                .into_iter()
                .map(|f| {
                    let mut ids: Vec<usize> = f.iter().map(|&n| n as usize + 1).collect();
                    ids.sort_unstable();
                    ids
                })
                .collect();
            written.sort();
            expected.sort();
            assert_eq!(
                written, expected,
                "each boundary face once, by the manual's face numbers"
            );
            assert!(
                text.contains("*NSET, NSET=BOUNDARY_ROI")
                    && text.contains("*NSET, NSET=BOUNDARY_REST")
            );
        }
    }

    #[test]
    fn coordinates_fit_calculix_s_twenty_characters() {
        for x in [
            0.0,
            1.5,
            -2.563375911535104e-6,
            14.599143750736934,
            -1.234567890123456e-100,
            1.2345678901234567e300,
            f64::MIN_POSITIVE,
        ] {
            let text = coordinate(x);
            assert!(text.len() <= 20, "{text}");
            let back: f64 = text.parse().unwrap();
            assert!((back - x).abs() <= 1e-12 * x.abs(), "{x} -> {text}");
        }
        assert_eq!(coordinate(14.599143750736934), "14.599143750736934");
    }

    #[test]
    fn continuation_lines_generate_and_skipped_types() {
        let text = "*HEADING\nx\n*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 1, 1, 0\n4, 0, 1, 0\n5, 0, 0, 1\n6, 1, 0, 1\n7, 1, 1, 1\n8, 0, 1, 1\n\
                    *ELEMENT, TYPE=C3D8R\n1, 1, 2, 3, 4,\n5, 6, 7, 8\n*ELEMENT, TYPE=S4\n2, 1, 2, 3, 4\n*ELSET, ELSET=ROI, GENERATE\n1, 1, 1\n";
        let m = read(text.as_bytes()).unwrap();
        assert_eq!(m.cells.len(), 1);
        assert_eq!(m.cells[0].tags.region, Region::Roi);
        assert_eq!(m.boundary_nodes.len(), 8);
        let bad = text.replace("C3D8R", "C3D20");
        assert!(matches!(
            read(bad.as_bytes()),
            Err(MeshReadError::UnsupportedCell { .. })
        ));
        let e = read(b"*NODE\n1, 0, 0\n").unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = read(b"*ELSET, ELSET=A, GENERATE\n1, 1000000000000, 1\n").unwrap_err();
        assert!(e.to_string().contains("far larger"), "{e}");
    }
}

//! FEBio input deck (`.feb`, FEBio 4.0 format; FEBio user manual, chapter
//! "Free format input", and FEBio's own reader `FEBioMeshSection4.cpp`).
//!
//! FEBio numbers its linear solids as VTK does (reference coordinates in
//! `FESolidElementShape.cpp`): tet4 1 (0,0,0), 2 (1,0,0), 3 (0,1,0),
//! 4 (0,0,1); penta6 1-3 the triangle at t = −1 counter-clockwise seen from
//! 4-6 at t = +1; pyra5 1-4 the base (−1,−1,−1) … (−1,1,−1), 5 the apex;
//! hex8 1-4 the bottom counter-clockwise seen from 5-8. FEBio has the
//! 5-node pyramid since 2.7 (a collapsed brick's shape functions, 2×2×2
//! Gauss points), so pyramids are written as `pyra5`, not as bricks. FEBio
//! refuses a deck whose element has det J ≤ 0 at an integration point
//! ("Negative jacobian detected during domain initialization").
//!
//! Layout written: a comment with the provenance and units; `Module solid`;
//! a one-step static `Control`; one placeholder neo-Hookean material per
//! region (`roi`, `rest`; E = 1, v = 0.45 in the model's units: set them
//! before solving); `Mesh` with the nodes (`all`, id = index + 1), one
//! `Elements` block per region and type (`roi_hex8`, `rest_tet4`, ...;
//! element id = cell index + 1, so a reader restores the order), the
//! element sets `roi`, `rest`, `on_boundary` and one per RoI (`roi_1`,
//! `roi_2`, ...), the node sets `boundary`, `boundary_roi`, `boundary_rest`
//! and the surfaces `surface_roi`, `surface_rest` (the boundary faces as
//! `tri3`/`quad4`, counter-clockwise seen from outside: FEBio's normal is
//! x,r × x,s); `MeshDomains` with a `SolidDomain` per block. Empty sets are
//! left out (FEBio refuses them). A user adds `Boundary` and `Loads` and runs it.
//!
//! Read back: nodes, the four solid types (other solids refused, shells
//! skipped), and the sets above when present.

use super::{assemble, MeshReadError, VolumeFormat};
use crate::mesh::{Cell, CellKind, FaceIndex, Point, Region, VolumeMesh};
use std::collections::HashMap;
use std::io::Write;

const F: VolumeFormat = VolumeFormat::Feb;

/// FEBio's names for the sets roimesh writes (and reads back).
const FEB_SETS: super::SetNames = super::SetNames {
    roi: "roi",
    rest: "rest",
    roi_prefix: "roi_",
    on_boundary: "on_boundary",
    boundary: "boundary",
};

/// FEBio's element type name for a cell kind.
fn feb_type(kind: CellKind) -> &'static str {
    match kind {
        CellKind::Tetrahedron => "tet4",
        CellKind::Pyramid => "pyra5",
        CellKind::Prism => "penta6",
        CellKind::Hexahedron => "hex8",
    }
}

fn region_name(region: Region) -> &'static str {
    match region {
        Region::Roi => "roi",
        Region::Rest => "rest",
    }
}

/// Ids as FEBio's comma-separated text list.
fn id_list(ids: impl IntoIterator<Item = usize>) -> String {
    let mut text = String::new();
    for (i, id) in ids.into_iter().enumerate() {
        if i > 0 {
            text.push(',');
        }
        text.push_str(&id.to_string());
    }
    text
}

pub(super) fn write(
    mesh: &VolumeMesh,
    notes: &super::Annotations,
    out: &mut impl Write,
) -> std::io::Result<()> {
    writeln!(out, r#"<?xml version="1.0" encoding="ISO-8859-1"?>"#)?;
    // "--" may not appear inside an XML comment.
    let title = notes.comment();
    writeln!(
        out,
        "<!-- {title}. The materials are placeholders (E = 1, v = 0.45): set them, add Boundary and Loads, then run febio4. -->"
    )?;
    writeln!(out, r#"<febio_spec version="4.0">"#)?;
    writeln!(out, r#"  <Module type="solid"/>"#)?;
    writeln!(
        out,
        "  <Control>\n    <analysis>STATIC</analysis>\n    <time_steps>1</time_steps>\n    <step_size>1</step_size>\n    <solver type=\"solid\"/>\n  </Control>"
    )?;
    let regions: Vec<Region> = [Region::Roi, Region::Rest]
        .into_iter()
        .filter(|r| mesh.cells.iter().any(|c| c.tags.region == *r))
        .collect();
    writeln!(out, "  <Material>")?;
    for (i, region) in regions.iter().enumerate() {
        writeln!(
            out,
            "    <material id=\"{}\" name=\"{}\" type=\"neo-Hookean\">\n      <density>1</density>\n      <E>1</E>\n      <v>0.45</v>\n    </material>",
            i + 1,
            region_name(*region)
        )?;
    }
    writeln!(out, "  </Material>")?;
    writeln!(out, "  <Mesh>")?;
    writeln!(out, r#"    <Nodes name="all">"#)?;
    for (i, p) in mesh.points.iter().enumerate() {
        writeln!(
            out,
            r#"      <node id="{}">{:?},{:?},{:?}</node>"#,
            i + 1,
            p.x,
            p.y,
            p.z
        )?;
    }
    writeln!(out, "    </Nodes>")?;
    let mut blocks: Vec<(String, Region)> = Vec::new();
    for &region in &regions {
        for kind in CellKind::ALL {
            let name = format!("{}_{}", region_name(region), feb_type(kind));
            let mut any = false;
            for (i, cell) in mesh.cells.iter().enumerate() {
                if cell.kind != kind || cell.tags.region != region {
                    continue;
                }
                if !any {
                    writeln!(
                        out,
                        r#"    <Elements type="{}" name="{name}">"#,
                        feb_type(kind)
                    )?;
                    any = true;
                }
                writeln!(
                    out,
                    r#"      <elem id="{}">{}</elem>"#,
                    i + 1,
                    id_list(cell.nodes().iter().map(|&n| n as usize + 1))
                )?;
            }
            if any {
                writeln!(out, "    </Elements>")?;
                blocks.push((name, region));
            }
        }
    }
    let element_sets = super::region_sets(mesh, &FEB_SETS);
    for (name, ids) in element_sets.into_iter().filter(|(_, ids)| !ids.is_empty()) {
        writeln!(
            out,
            r#"    <ElementSet name="{name}">{}</ElementSet>"#,
            id_list(ids)
        )?;
    }
    if !mesh.boundary_nodes.is_empty() {
        writeln!(
            out,
            r#"    <NodeSet name="boundary">{}</NodeSet>"#,
            id_list(mesh.boundary_nodes.iter().map(|&n| n as usize + 1))
        )?;
    }
    write_boundary_by_region(mesh, out)?;
    writeln!(out, "  </Mesh>")?;
    writeln!(out, "  <MeshDomains>")?;
    for (name, region) in &blocks {
        writeln!(
            out,
            r#"    <SolidDomain name="{name}" mat="{}"/>"#,
            region_name(*region)
        )?;
    }
    writeln!(out, "  </MeshDomains>")?;
    writeln!(out, "</febio_spec>")?;
    Ok(())
}

/// The boundary faces of the RoI's cells and of the others: a node set and
/// a surface each (what a solver fixes or loads), faces outward.
fn write_boundary_by_region(mesh: &VolumeMesh, out: &mut impl Write) -> std::io::Result<()> {
    let faces = FaceIndex::new(mesh);
    for region in [Region::Roi, Region::Rest] {
        let mut nodes = Vec::new();
        let mut facets: Vec<Vec<usize>> = Vec::new();
        for (c, cell) in mesh.cells.iter().enumerate() {
            if cell.tags.region != region {
                continue;
            }
            for (f, local) in cell.kind.faces().iter().enumerate() {
                if faces.used_once(c, f) {
                    let facet: Vec<usize> = local
                        .iter()
                        .map(|&l| cell.nodes()[l] as usize + 1)
                        .collect();
                    nodes.extend(facet.iter().copied());
                    facets.push(facet);
                }
            }
        }
        if facets.is_empty() {
            continue;
        }
        let name = region_name(region);
        nodes.sort_unstable();
        nodes.dedup();
        writeln!(
            out,
            r#"    <NodeSet name="boundary_{name}">{}</NodeSet>"#,
            id_list(nodes)
        )?;
        writeln!(out, r#"    <Surface name="surface_{name}">"#)?;
        for (i, facet) in facets.into_iter().enumerate() {
            let tag = if facet.len() == 3 { "tri3" } else { "quad4" };
            writeln!(
                out,
                r#"      <{tag} id="{}">{}</{tag}>"#,
                i + 1,
                id_list(facet)
            )?;
        }
        writeln!(out, "    </Surface>")?;
    }
    Ok(())
}

// ---------------------------------------------------------------- reading

fn syntax(at: u64, message: impl Into<String>) -> MeshReadError {
    MeshReadError::Syntax {
        format: F,
        at: format!("byte {at}"),
        message: message.into(),
    }
}

use super::xml_attr as attr;

/// What the text being read belongs to.
#[derive(Clone, Debug, PartialEq)]
enum Holder {
    None,
    Node(u64),
    /// An element of the current `Elements` block.
    Elem(u64),
    ElementSet(String),
    NodeSet(String),
    /// Text that is not mesh data (materials, surfaces, ...).
    Other,
}

/// The kind of a FEBio solid type name: Ok(None) for shells and other
/// non-solids (skipped), Err(name) for solids roimesh does not support.
fn kind_of(type_name: &str) -> Result<Option<CellKind>, String> {
    Ok(Some(match type_name {
        "tet4" => CellKind::Tetrahedron,
        "pyra5" => CellKind::Pyramid,
        "penta6" => CellKind::Prism,
        "hex8" => CellKind::Hexahedron,
        "tri3" | "tri6" | "tri7" | "tri10" | "quad4" | "quad8" | "quad9" | "line2" | "line3"
        | "truss2" => return Ok(None),
        other => return Err(other.to_string()),
    }))
}

/// Integers of a comma- or space-separated list.
fn integers(text: &str, at: u64, what: &str) -> Result<Vec<u64>, MeshReadError> {
    text.split(|c: char| c == ',' || c.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<u64>().map_err(|_| {
                syntax(
                    at,
                    format!("{what}: {:?} is not an id", super::text::clip(t)),
                )
            })
        })
        .collect()
}

fn id_of(e: &quick_xml::events::BytesStart, at: u64, what: &str) -> Result<u64, MeshReadError> {
    attr(e, "id")
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| syntax(at, format!("{what} without a valid id")))
}

pub(super) fn read(bytes: &[u8]) -> Result<VolumeMesh, MeshReadError> {
    use quick_xml::events::Event;
    let mut reader = quick_xml::Reader::from_reader(bytes);
    let mut buf = Vec::new();
    let mut saw_root = false;
    let mut nodes: Vec<(u64, Point)> = Vec::new();
    // (element id, kind, node ids)
    let mut elements: Vec<(u64, CellKind, Vec<u64>)> = Vec::new();
    let mut element_sets: HashMap<String, Vec<u64>> = HashMap::new();
    let mut node_sets: HashMap<String, Vec<u64>> = HashMap::new();
    // The current Elements block's kind: None inside a skipped (shell) block.
    let mut block: Option<Option<CellKind>> = None;
    // Inside <Nodes>: a <node> elsewhere (MeshData's NodeData) is not a node.
    let mut in_nodes = false;
    let mut holder = Holder::None;
    let mut holder_at = 0u64;
    let mut text = String::new();
    loop {
        let at = reader.buffer_position();
        let event = reader
            .read_event_into(&mut buf)
            .map_err(|e| syntax(reader.error_position(), format!("malformed XML: {e}")))?;
        match event {
            Event::Eof => break,
            Event::Start(ref e) | Event::Empty(ref e) => {
                let empty = matches!(event, Event::Empty(_));
                let name = e.name().as_ref().to_string();
                let next = match name.as_str() {
                    "febio_spec" => {
                        saw_root = true;
                        match attr(e, "version").as_deref() {
                            Some("4.0") | Some("3.0") => {}
                            other => {
                                return Err(syntax(
                                    at,
                                    format!("febio_spec version {other:?} is not supported (4.0 and 3.0 are)"),
                                ))
                            }
                        }
                        Holder::None
                    }
                    "Elements" => {
                        let ty = attr(e, "type").unwrap_or_default();
                        let kind = kind_of(&ty).map_err(|ty| MeshReadError::UnsupportedCell {
                            format: F,
                            at: format!("byte {at}"),
                            cell: elements.len(),
                            type_name: format!("FEBio element type {ty}"),
                        })?;
                        block = (!empty).then_some(kind);
                        Holder::None
                    }
                    "Nodes" => {
                        in_nodes = !empty;
                        Holder::None
                    }
                    "node" if in_nodes => Holder::Node(id_of(e, at, "a node")?),
                    "elem" => match block {
                        Some(Some(_)) => Holder::Elem(id_of(e, at, "an element")?),
                        Some(None) => Holder::Other,
                        None => Holder::Other,
                    },
                    "ElementSet" => Holder::ElementSet(attr(e, "name").unwrap_or_default()),
                    "NodeSet" => Holder::NodeSet(attr(e, "name").unwrap_or_default()),
                    _ => Holder::Other,
                };
                if !empty {
                    holder = next;
                    holder_at = at;
                    text.clear();
                }
            }
            Event::GeneralRef(_) if !matches!(holder, Holder::None | Holder::Other) => {
                return Err(syntax(
                    at,
                    "an entity reference (&...;) inside mesh data: write the numbers and commas as they are",
                ));
            }
            Event::Text(ref t) if !matches!(holder, Holder::None | Holder::Other) => {
                let raw = std::str::from_utf8(t.as_bytes())
                    .map_err(|e| syntax(at, format!("text that is not UTF-8: {e}")))?;
                text.push_str(raw);
            }
            Event::End(ref e) => {
                match std::mem::replace(&mut holder, Holder::None) {
                    Holder::Node(id) => {
                        let values: Vec<f64> = text
                            .split(',')
                            .map(|v| super::text::parse_f64(v.trim()))
                            .collect::<Option<_>>()
                            .filter(|v: &Vec<f64>| v.len() == 3)
                            .ok_or_else(|| {
                                syntax(holder_at, format!("node {id}: expected x,y,z"))
                            })?;
                        nodes.push((id, Point::new(values[0], values[1], values[2])));
                    }
                    Holder::Elem(id) => {
                        if let Some(Some(kind)) = block {
                            let ids = integers(&text, holder_at, "an element's nodes")?;
                            if ids.len() != kind.node_count() {
                                return Err(syntax(
                                    holder_at,
                                    format!(
                                        "element {id} is a {} but has {} nodes, not {}",
                                        feb_type(kind),
                                        ids.len(),
                                        kind.node_count()
                                    ),
                                ));
                            }
                            elements.push((id, kind, ids));
                        }
                    }
                    Holder::ElementSet(name) => {
                        element_sets.insert(name, integers(&text, holder_at, "an element set")?);
                    }
                    Holder::NodeSet(name) => {
                        node_sets.insert(name, integers(&text, holder_at, "a node set")?);
                    }
                    Holder::None | Holder::Other => {}
                }
                match e.name().as_ref() {
                    "Elements" => block = None,
                    "Nodes" => in_nodes = false,
                    _ => {}
                }
                text.clear();
            }
            _ => {}
        }
        buf.clear();
    }
    if !saw_root {
        return Err(syntax(0, "no <febio_spec> element: not an FEBio deck"));
    }
    build(nodes, elements, element_sets, node_sets)
}

fn build(
    mut nodes: Vec<(u64, Point)>,
    mut elements: Vec<(u64, CellKind, Vec<u64>)>,
    element_sets: HashMap<String, Vec<u64>>,
    node_sets: HashMap<String, Vec<u64>>,
) -> Result<VolumeMesh, MeshReadError> {
    let fail = |message: String| MeshReadError::Syntax {
        format: F,
        at: "end of file".into(),
        message,
    };
    nodes.sort_by_key(|&(id, _)| id);
    if let Some(w) = nodes.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(fail(format!("node id {} is used twice", w[0].0)));
    }
    let index: HashMap<u64, u32> = nodes
        .iter()
        .enumerate()
        .map(|(i, &(id, _))| (id, i as u32))
        .collect();
    elements.sort_by_key(|e| e.0);
    if let Some(w) = elements.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(fail(format!("element id {} is used twice", w[0].0)));
    }
    let position: HashMap<u64, usize> =
        elements.iter().enumerate().map(|(i, e)| (e.0, i)).collect();
    let mut cells = Vec::with_capacity(elements.len());
    for (id, kind, ids) in &elements {
        let local: Vec<u32> = ids
            .iter()
            .map(|n| {
                index.get(n).copied().ok_or_else(|| {
                    fail(format!(
                        "element {id} refers to node {n}, which <Nodes> does not define"
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        cells.push(Cell::new(*kind, &local).expect("node count checked"));
    }
    let tags = super::tags_from_sets(
        &FEB_SETS,
        &element_sets,
        &node_sets,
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

    fn written(mesh: &VolumeMesh) -> String {
        let mut out = Vec::new();
        write(mesh, &super::super::Annotations::default(), &mut out).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn round_trip_keeps_cells_order_and_tags() {
        for mesh in [mixed_mesh(), hex_block(3)] {
            let text = written(&mesh);
            assert_eq!(read(text.as_bytes()).unwrap(), mesh);
        }
    }

    #[test]
    fn pyramids_are_pyra5_and_every_block_has_a_domain() {
        let text = written(&mixed_mesh());
        assert!(text.contains(r#"<Elements type="pyra5" name="roi_pyra5">"#));
        assert!(text.contains(r#"<elem id="3">5,6,7,8,11</elem>"#), "{text}");
        for block in ["roi_hex8", "roi_pyra5", "rest_penta6", "rest_tet4"] {
            assert!(
                text.contains(&format!(r#"<SolidDomain name="{block}" mat="#)),
                "{block}"
            );
        }
        assert!(text.contains(r#"<ElementSet name="roi_1">1</ElementSet>"#));
        assert!(text.contains(r#"<ElementSet name="roi_2">3</ElementSet>"#));
        assert!(text.contains(r#"<Surface name="surface_rest">"#));
    }

    #[test]
    fn mesh_data_nodes_are_not_mesh_nodes_and_a_disagreeing_set_is_refused() {
        let mut text = written(&mixed_mesh());
        text = text.replace(
            "</MeshDomains>",
            r#"</MeshDomains>
  <MeshData>
    <NodeData name="t" node_set="boundary"><node lid="1">1.5</node></NodeData>
  </MeshData>"#,
        );
        assert_eq!(read(text.as_bytes()).unwrap(), mixed_mesh());
        // The hexahedron (element 1) in RoI 1 but taken out of the roi set.
        let moved = text.replace(
            r#"<ElementSet name="roi">1,3</ElementSet>"#,
            r#"<ElementSet name="roi">3</ElementSet>"#,
        );
        assert_ne!(moved, text);
        let e = read(moved.as_bytes()).unwrap_err();
        assert!(
            e.to_string()
                .contains("cell 0: its region is rest but its roi_id is 1"),
            "{e}"
        );
    }

    #[test]
    fn solids_it_does_not_know_are_refused_and_shells_skipped() {
        let deck = r#"<febio_spec version="4.0"><Mesh><Nodes><node id="1">0,0,0</node></Nodes>
            <Elements type="tet10" name="a"><elem id="1">1,1,1,1,1,1,1,1,1,1</elem></Elements></Mesh></febio_spec>"#;
        let e = read(deck.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("tet10"), "{e}");
        let deck = r#"<febio_spec version="4.0"><Mesh><Nodes>
            <node id="1">0,0,0</node><node id="2">1,0,0</node><node id="3">0,1,0</node><node id="4">0,0,1</node></Nodes>
            <Elements type="quad4" name="s"><elem id="7">1,2,3,4</elem></Elements>
            <Elements type="tet4" name="t"><elem id="1">1,2,3,4</elem></Elements></Mesh></febio_spec>"#;
        let mesh = read(deck.as_bytes()).unwrap();
        assert_eq!(mesh.cells.len(), 1);
    }

    #[test]
    fn broken_decks_are_typed_errors() {
        for (deck, expect) in [
            ("<a/>", "febio_spec"),
            (r#"<febio_spec version="2.5"/>"#, "2.5"),
            (
                r#"<febio_spec version="4.0"><Mesh><Nodes><node id="1">0,0</node></Nodes></Mesh></febio_spec>"#,
                "x,y,z",
            ),
            (
                r#"<febio_spec version="4.0"><Mesh><Nodes><node>0,0,0</node></Nodes></Mesh></febio_spec>"#,
                "valid id",
            ),
            (
                r#"<febio_spec version="4.0"><Mesh><Nodes><node id="1">0,0,0</node></Nodes><Elements type="tet4" name="t"><elem id="1">1,2,3,4</elem></Elements></Mesh></febio_spec>"#,
                "node 2",
            ),
            (
                r#"<febio_spec version="4.0"><Mesh><Elements type="tet4" name="t"><elem id="1">1,2,3</elem></Elements></Mesh></febio_spec>"#,
                "3 nodes",
            ),
            (r#"<febio_spec version="4.0"><Mesh"#, "malformed"),
            (
                r#"<febio_spec version="4.0"><Mesh><Nodes><node id="1">0&#44;0,0</node></Nodes></Mesh></febio_spec>"#,
                "entity reference",
            ),
        ] {
            let e = read(deck.as_bytes()).unwrap_err();
            assert!(e.to_string().contains(expect), "{deck}: {e}");
        }
    }
}

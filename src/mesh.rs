//! The mixed-element volume mesh: nodes, cells of four kinds, their tags.
//!
//! One node-ordering convention holds everywhere inside the program: VTK's
//! (see `shared/notes/field-notes.md` and VTK's `vtkCellType.h`). A valid cell
//! has positive volume in VTK and ParaView:
//! - tetrahedron: (0,1,2) counter-clockwise seen from node 3;
//! - pyramid: base (0,1,2,3) counter-clockwise seen from the apex 4;
//! - prism (VTK's wedge): (0,1,2) counter-clockwise seen from (3,4,5), edges 0-3, 1-4, 2-5;
//! - hexahedron: (0,1,2,3) counter-clockwise seen from (4,5,6,7), edges 0-4, 1-5, 2-6, 3-7.
//!
//! Readers convert other conventions (Gmsh agrees with VTK for these four
//! first-order cells; Abaqus C3D8/C3D6/C3D4 agree as well) into this one.

use nalgebra::Point3;
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// A point in model space (millimetres for anatomical inputs).
pub type Point = Point3<f64>;

/// The four first-order cell kinds of a mixed-element mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CellKind {
    Tetrahedron,
    Pyramid,
    Prism,
    Hexahedron,
}

impl CellKind {
    pub const ALL: [CellKind; 4] = [
        CellKind::Hexahedron,
        CellKind::Prism,
        CellKind::Pyramid,
        CellKind::Tetrahedron,
    ];

    pub const fn node_count(self) -> usize {
        match self {
            CellKind::Tetrahedron => 4,
            CellKind::Pyramid => 5,
            CellKind::Prism => 6,
            CellKind::Hexahedron => 8,
        }
    }

    /// The VTK cell type id (`VTK_TETRA` = 10, `VTK_HEXAHEDRON` = 12, `VTK_WEDGE` = 13, `VTK_PYRAMID` = 14).
    pub const fn vtk_type(self) -> u8 {
        match self {
            CellKind::Tetrahedron => 10,
            CellKind::Hexahedron => 12,
            CellKind::Prism => 13,
            CellKind::Pyramid => 14,
        }
    }

    pub fn from_vtk_type(id: i64) -> Option<CellKind> {
        match id {
            10 => Some(CellKind::Tetrahedron),
            12 => Some(CellKind::Hexahedron),
            13 => Some(CellKind::Prism),
            14 => Some(CellKind::Pyramid),
            _ => None,
        }
    }

    /// The name used in reports and JSON (`"hexahedron"`, `"prism"`, ...).
    pub const fn name(self) -> &'static str {
        match self {
            CellKind::Tetrahedron => "tetrahedron",
            CellKind::Pyramid => "pyramid",
            CellKind::Prism => "prism",
            CellKind::Hexahedron => "hexahedron",
        }
    }

    /// The faces of the cell as local node indices, each ordered so that its
    /// right-hand normal points out of a valid cell.
    pub fn faces(self) -> &'static [&'static [usize]] {
        match self {
            CellKind::Tetrahedron => &[&[0, 2, 1], &[0, 1, 3], &[1, 2, 3], &[2, 0, 3]],
            CellKind::Pyramid => &[
                &[0, 3, 2, 1],
                &[0, 1, 4],
                &[1, 2, 4],
                &[2, 3, 4],
                &[3, 0, 4],
            ],
            CellKind::Prism => &[
                &[0, 2, 1],
                &[3, 4, 5],
                &[0, 1, 4, 3],
                &[1, 2, 5, 4],
                &[2, 0, 3, 5],
            ],
            CellKind::Hexahedron => &[
                &[0, 3, 2, 1],
                &[4, 5, 6, 7],
                &[0, 1, 5, 4],
                &[1, 2, 6, 5],
                &[2, 3, 7, 6],
                &[3, 0, 4, 7],
            ],
        }
    }

    /// The edges of the cell as pairs of local node indices.
    pub fn edges(self) -> &'static [[usize; 2]] {
        match self {
            CellKind::Tetrahedron => &[[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]],
            CellKind::Pyramid => &[
                [0, 1],
                [1, 2],
                [2, 3],
                [3, 0],
                [0, 4],
                [1, 4],
                [2, 4],
                [3, 4],
            ],
            CellKind::Prism => &[
                [0, 1],
                [1, 2],
                [2, 0],
                [3, 4],
                [4, 5],
                [5, 3],
                [0, 3],
                [1, 4],
                [2, 5],
            ],
            CellKind::Hexahedron => &[
                [0, 1],
                [1, 2],
                [2, 3],
                [3, 0],
                [4, 5],
                [5, 6],
                [6, 7],
                [7, 4],
                [0, 4],
                [1, 5],
                [2, 6],
                [3, 7],
            ],
        }
    }
}

/// Where a cell lies with respect to the regions of interest.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Region {
    /// Inside (or meeting) a region of interest: the finest cells.
    Roi,
    /// Everywhere else.
    #[default]
    Rest,
}

/// Tags a cell carries; the writers export them as element sets / physical groups.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CellTags {
    pub region: Region,
    /// Which region of interest the cell belongs to: 0 for none (the rest),
    /// k ≥ 1 for the k-th RoI given (`--roi` order, from 1); a cell that
    /// meets several carries the first. Nonzero exactly when `region` is
    /// [`Region::Roi`] (see [`CellTags::in_roi`]).
    pub roi_id: u8,
    /// The cell has a face on the mesh boundary.
    pub on_boundary: bool,
}

impl CellTags {
    /// The tags of a cell of RoI `roi_id` (0: of no RoI, the rest).
    pub fn in_roi(roi_id: u8) -> CellTags {
        CellTags {
            region: if roi_id == 0 {
                Region::Rest
            } else {
                Region::Roi
            },
            roi_id,
            on_boundary: false,
        }
    }
}

/// One cell: its kind and its node indices (the first `kind.node_count()` of `nodes`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Cell {
    pub kind: CellKind,
    nodes: [u32; 8],
    pub tags: CellTags,
}

impl Cell {
    /// A cell from its node indices; `None` when their number does not match the kind.
    pub fn new(kind: CellKind, nodes: &[u32]) -> Option<Cell> {
        if nodes.len() != kind.node_count() {
            return None;
        }
        let mut stored = [u32::MAX; 8];
        stored[..nodes.len()].copy_from_slice(nodes);
        Some(Cell {
            kind,
            nodes: stored,
            tags: CellTags::default(),
        })
    }

    pub fn tet(n: [u32; 4]) -> Cell {
        Cell::new(CellKind::Tetrahedron, &n).expect("four nodes")
    }
    pub fn pyramid(n: [u32; 5]) -> Cell {
        Cell::new(CellKind::Pyramid, &n).expect("five nodes")
    }
    pub fn prism(n: [u32; 6]) -> Cell {
        Cell::new(CellKind::Prism, &n).expect("six nodes")
    }
    pub fn hex(n: [u32; 8]) -> Cell {
        Cell::new(CellKind::Hexahedron, &n).expect("eight nodes")
    }

    pub fn with_tags(mut self, tags: CellTags) -> Cell {
        self.tags = tags;
        self
    }

    #[inline]
    pub fn nodes(&self) -> &[u32] {
        &self.nodes[..self.kind.node_count()]
    }

    #[inline]
    pub fn nodes_mut(&mut self) -> &mut [u32] {
        let n = self.kind.node_count();
        &mut self.nodes[..n]
    }
}

/// Do the (undirected) edges form one closed cycle? (A node's boundary faces
/// form one fan when their link edges do.)
pub(crate) fn is_one_cycle(edges: &[(u32, u32)]) -> bool {
    if edges.len() < 3 {
        return false;
    }
    let mut degree: HashMap<u32, u32> = HashMap::new();
    for &(a, b) in edges {
        *degree.entry(a).or_default() += 1;
        *degree.entry(b).or_default() += 1;
    }
    if degree.values().any(|&d| d != 2) {
        return false;
    }
    let mut remaining = edges.to_vec();
    let (start, mut current) = remaining.swap_remove(0);
    while current != start {
        let Some(i) = remaining
            .iter()
            .position(|&(a, b)| a == current || b == current)
        else {
            return false;
        };
        let (a, b) = remaining.swap_remove(i);
        current = if a == current { b } else { a };
    }
    remaining.is_empty()
}

/// A face key independent of orientation and starting node: its sorted node ids.
pub type FaceKey = ([u32; 4], u8);

/// The orientation-free key of a face given by global node ids (3 or 4 of them).
pub fn face_key(nodes: &[u32]) -> FaceKey {
    let mut key = [u32::MAX; 4];
    key[..nodes.len()].copy_from_slice(nodes);
    key[..nodes.len()].sort_unstable();
    (key, nodes.len() as u8)
}

/// Which faces of each cell no other cell uses: bit `f` of `mask[c]` is set
/// when face `f` of cell `c` is on the boundary. Found by sorting every face
/// by a packed key (its sorted node ids, unused slots `u32::MAX`) and keeping
/// the keys that occur once: a parallel sort instead of a hash map of
/// tuples, since the boundary is marked after every change of the fitting
/// stage's connectivity and a map was the largest single cost of the mesher
/// and of that stage at 150k cells.
pub(crate) struct FaceIndex {
    mask: Vec<u8>,
}

impl FaceIndex {
    pub(crate) fn new(mesh: &VolumeMesh) -> FaceIndex {
        let mut faces: Vec<(u128, u32)> = mesh
            .cells
            .par_iter()
            .enumerate()
            .flat_map_iter(|(c, cell)| {
                cell.kind.faces().iter().enumerate().map(move |(f, local)| {
                    (packed_face_key(cell, local), (c as u32) << 3 | f as u32)
                })
            })
            .collect();
        faces.par_sort_unstable_by_key(|&(key, _)| key);
        let mut mask = vec![0u8; mesh.cells.len()];
        let mut i = 0;
        while i < faces.len() {
            let mut j = i + 1;
            while j < faces.len() && faces[j].0 == faces[i].0 {
                j += 1;
            }
            if j == i + 1 {
                let at = faces[i].1;
                mask[(at >> 3) as usize] |= 1 << (at & 7);
            }
            i = j;
        }
        FaceIndex { mask }
    }

    /// Whether face `f` (its index in the kind's face list) of cell `c` is used by no other cell.
    #[inline]
    pub(crate) fn used_once(&self, c: usize, f: usize) -> bool {
        self.mask[c] & (1 << f) != 0
    }
}

/// Face `f` (local node indices) of `cell` as one integer: its sorted node
/// ids, 32 bits each, unused slots `u32::MAX`. Orientation-free, like [`face_key`].
#[inline]
pub(crate) fn packed_face_key(cell: &Cell, f: &[usize]) -> u128 {
    let mut k = [u32::MAX; 4];
    for (slot, &l) in k.iter_mut().zip(f.iter()) {
        *slot = cell.nodes()[l];
    }
    k[..f.len()].sort_unstable();
    k.iter()
        .enumerate()
        .fold(0u128, |acc, (i, &n)| acc | (u128::from(n) << (32 * i)))
}

/// A mixed-element volume mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VolumeMesh {
    pub points: Vec<Point>,
    pub cells: Vec<Cell>,
    /// Sorted ids of the nodes on the boundary surface (exported as a node set).
    pub boundary_nodes: Vec<u32>,
}

/// A structural problem of a mesh read from a file or handed in.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TopologyError {
    #[error("cell {cell} refers to node {node}, but the mesh has only {nodes} nodes")]
    NodeOutOfRange {
        cell: usize,
        node: u32,
        nodes: usize,
    },
    #[error("cell {cell} uses node {node} twice")]
    RepeatedNode { cell: usize, node: u32 },
    #[error("node {node} has a non-finite coordinate")]
    NonFinitePoint { node: usize },
    #[error("the mesh has no cells")]
    Empty,
}

impl VolumeMesh {
    /// The distinct RoI ids of the cells, ascending, without 0 (the rest).
    pub fn roi_ids(&self) -> Vec<u8> {
        let mut ids: Vec<u8> = self.cells.iter().map(|c| c.tags.roi_id).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.retain(|&k| k > 0);
        ids
    }

    pub fn new(points: Vec<Point>, cells: Vec<Cell>) -> VolumeMesh {
        VolumeMesh {
            points,
            cells,
            boundary_nodes: Vec::new(),
        }
    }

    /// The corner positions of one cell.
    #[inline]
    pub fn cell_points(&self, cell: &Cell) -> CellPoints {
        let mut pts = [Point::origin(); 8];
        for (slot, &n) in pts.iter_mut().zip(cell.nodes()) {
            *slot = self.points[n as usize];
        }
        CellPoints {
            kind: cell.kind,
            points: pts,
        }
    }

    /// Checks indices, repeated nodes and coordinates; what every reader calls before handing a mesh on.
    pub fn check_topology(&self) -> Result<(), TopologyError> {
        if self.cells.is_empty() {
            return Err(TopologyError::Empty);
        }
        if let Some(node) = self
            .points
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(TopologyError::NonFinitePoint { node });
        }
        for (i, cell) in self.cells.iter().enumerate() {
            let nodes = cell.nodes();
            for (k, &n) in nodes.iter().enumerate() {
                if n as usize >= self.points.len() {
                    return Err(TopologyError::NodeOutOfRange {
                        cell: i,
                        node: n,
                        nodes: self.points.len(),
                    });
                }
                if nodes[..k].contains(&n) {
                    return Err(TopologyError::RepeatedNode { cell: i, node: n });
                }
            }
        }
        Ok(())
    }

    /// Every face of every cell with the number of cells that share it.
    /// Faces used once are on the boundary; a conforming mesh uses no face more than twice.
    pub fn face_use(&self) -> FxHashMap<FaceKey, u32> {
        let mut uses: FxHashMap<FaceKey, u32> =
            FxHashMap::with_capacity_and_hasher(self.cells.len() * 4, Default::default());
        let mut buf = [0u32; 4];
        for cell in &self.cells {
            for face in cell.kind.faces() {
                for (b, &l) in buf.iter_mut().zip(face.iter()) {
                    *b = cell.nodes()[l];
                }
                *uses.entry(face_key(&buf[..face.len()])).or_insert(0) += 1;
            }
        }
        uses
    }

    /// The boundary faces (used by one cell), oriented outwards, as global node ids, in cell order.
    pub fn boundary_faces(&self) -> Vec<Vec<u32>> {
        self.boundary_faces_with(&FaceIndex::new(self))
    }

    /// The boundary faces as [`VolumeMesh::boundary_faces`] gives them, each
    /// with the index of the cell it bounds.
    pub fn boundary_faces_and_cells(&self) -> Vec<(u32, Vec<u32>)> {
        let faces = FaceIndex::new(self);
        self.cells
            .par_iter()
            .enumerate()
            .flat_map_iter(|(c, cell)| {
                let faces = &faces;
                cell.kind
                    .faces()
                    .iter()
                    .enumerate()
                    .filter(move |&(f, _)| faces.used_once(c, f))
                    .map(move |(_, local)| {
                        (c as u32, local.iter().map(|&l| cell.nodes()[l]).collect())
                    })
            })
            .collect()
    }

    /// [`VolumeMesh::boundary_faces`] with the face index of the current cells.
    pub(crate) fn boundary_faces_with(&self, faces: &FaceIndex) -> Vec<Vec<u32>> {
        self.cells
            .par_iter()
            .enumerate()
            .flat_map_iter(|(c, cell)| {
                cell.kind
                    .faces()
                    .iter()
                    .enumerate()
                    .filter(move |&(f, _)| faces.used_once(c, f))
                    .map(move |(_, local)| local.iter().map(|&l| cell.nodes()[l]).collect())
            })
            .collect()
    }

    /// Node → its neighbours along the edges of the boundary faces, sorted
    /// (empty for an inner node).
    pub fn boundary_neighbours(&self) -> Vec<Vec<u32>> {
        self.boundary_neighbours_with(&FaceIndex::new(self))
    }

    /// [`VolumeMesh::boundary_neighbours`] with the face index of the current cells.
    pub(crate) fn boundary_neighbours_with(&self, faces: &FaceIndex) -> Vec<Vec<u32>> {
        let mut neighbours = vec![Vec::new(); self.points.len()];
        for face in self.boundary_faces_with(faces) {
            for i in 0..face.len() {
                let (a, b) = (face[i], face[(i + 1) % face.len()]);
                neighbours[a as usize].push(b);
                neighbours[b as usize].push(a);
            }
        }
        neighbours.par_iter_mut().for_each(|list: &mut Vec<u32>| {
            list.sort_unstable();
            list.dedup();
        });
        neighbours
    }

    /// Boundary edges not shared by exactly two boundary faces: 0 when the
    /// boundary is a closed 2-manifold (as a conforming mesh of a solid needs).
    pub fn non_manifold_boundary_edges(&self) -> usize {
        let mut edge_uses: FxHashMap<(u32, u32), u32> = FxHashMap::default();
        for f in self.boundary_faces() {
            for i in 0..f.len() {
                let (a, b) = (f[i], f[(i + 1) % f.len()]);
                *edge_uses.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        edge_uses.values().filter(|&&u| u != 2).count()
    }

    /// Boundary nodes whose boundary faces do not form one fan (two sheets
    /// of the boundary meeting at the node, which the edge count cannot
    /// see): 0 when the boundary is a 2-manifold at its vertices too.
    pub fn non_manifold_boundary_nodes(&self) -> usize {
        // The link of a node: per boundary face through it, the face's cycle
        // without the node (one edge for a triangle, two for a quad).
        let mut link: FxHashMap<u32, Vec<(u32, u32)>> = FxHashMap::default();
        for f in self.boundary_faces() {
            let n = f.len();
            for k in 0..n {
                for s in 1..n - 1 {
                    link.entry(f[k])
                        .or_default()
                        .push((f[(k + s) % n], f[(k + s + 1) % n]));
                }
            }
        }
        link.values().filter(|edges| !is_one_cycle(edges)).count()
    }

    /// Recomputes `boundary_nodes` and every cell's `on_boundary` tag from the faces used once.
    pub fn mark_boundary(&mut self) {
        let faces = FaceIndex::new(self);
        self.mark_boundary_with(&faces);
    }

    /// [`VolumeMesh::mark_boundary`] with the face index of the current cells.
    pub(crate) fn mark_boundary_with(&mut self, faces: &FaceIndex) {
        let mut is_boundary = vec![false; self.points.len()];
        for (c, cell) in self.cells.iter_mut().enumerate() {
            cell.tags.on_boundary = faces.mask[c] != 0;
            if faces.mask[c] == 0 {
                continue;
            }
            for (f, local) in cell.kind.faces().iter().enumerate() {
                if faces.used_once(c, f) {
                    for &l in local.iter() {
                        is_boundary[cell.nodes()[l] as usize] = true;
                    }
                }
            }
        }
        self.boundary_nodes = (0..self.points.len() as u32)
            .filter(|&n| is_boundary[n as usize])
            .collect();
    }

    /// A flag per node: is it in `boundary_nodes`?
    pub fn boundary_mask(&self) -> Vec<bool> {
        let mut mask = vec![false; self.points.len()];
        for &n in &self.boundary_nodes {
            if let Some(m) = mask.get_mut(n as usize) {
                *m = true;
            }
        }
        mask
    }

    /// Drops nodes no cell uses and renumbers the rest in their order; returns the old→new map.
    pub fn remove_orphan_nodes(&mut self) -> Vec<Option<u32>> {
        let mut used = vec![false; self.points.len()];
        for cell in &self.cells {
            for &n in cell.nodes() {
                used[n as usize] = true;
            }
        }
        let mut map = vec![None; self.points.len()];
        let mut next = 0u32;
        let mut points = Vec::with_capacity(self.points.len());
        for (i, p) in self.points.iter().enumerate() {
            if used[i] {
                map[i] = Some(next);
                points.push(*p);
                next += 1;
            }
        }
        for cell in &mut self.cells {
            for n in cell.nodes_mut() {
                *n = map[*n as usize].expect("used node");
            }
        }
        self.boundary_nodes = self
            .boundary_nodes
            .iter()
            .filter_map(|&n| map.get(n as usize).copied().flatten())
            .collect();
        self.points = points;
        map
    }

    /// Node → the cells that use it, as compressed rows (offsets, cell ids).
    pub fn node_cells(&self) -> NodeCells {
        let mut counts = vec![0u32; self.points.len() + 1];
        for cell in &self.cells {
            for &n in cell.nodes() {
                counts[n as usize + 1] += 1;
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut cells = vec![0u32; *counts.last().unwrap_or(&0) as usize];
        for (c, cell) in self.cells.iter().enumerate() {
            for &n in cell.nodes() {
                let slot = &mut fill[n as usize];
                cells[*slot as usize] = c as u32;
                *slot += 1;
            }
        }
        NodeCells {
            offsets: counts,
            cells,
        }
    }

    /// The number of cells of each kind.
    pub fn count_by_kind(&self) -> [(CellKind, usize); 4] {
        let mut out = CellKind::ALL.map(|k| (k, 0));
        for cell in &self.cells {
            if let Some(slot) = out.iter_mut().find(|(k, _)| *k == cell.kind) {
                slot.1 += 1;
            }
        }
        out
    }
}

/// The cells around each node, in compressed-row form.
#[derive(Clone, Debug)]
pub struct NodeCells {
    offsets: Vec<u32>,
    cells: Vec<u32>,
}

impl NodeCells {
    pub fn of(&self, node: u32) -> &[u32] {
        let a = self.offsets[node as usize] as usize;
        let b = self.offsets[node as usize + 1] as usize;
        &self.cells[a..b]
    }
}

/// The corner positions of one cell, copied out of the mesh.
#[derive(Clone, Copy, Debug)]
pub struct CellPoints {
    pub kind: CellKind,
    points: [Point; 8],
}

impl CellPoints {
    pub fn new(kind: CellKind, pts: &[Point]) -> CellPoints {
        assert_eq!(pts.len(), kind.node_count(), "wrong number of corners");
        let mut points = [Point::origin(); 8];
        points[..pts.len()].copy_from_slice(pts);
        CellPoints { kind, points }
    }
    #[inline]
    pub fn points(&self) -> &[Point] {
        &self.points[..self.kind.node_count()]
    }
    #[inline]
    pub fn points_mut(&mut self) -> &mut [Point] {
        let n = self.kind.node_count();
        &mut self.points[..n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_cube() -> VolumeMesh {
        let p = |x, y, z| Point::new(x, y, z);
        VolumeMesh::new(
            vec![
                p(0., 0., 0.),
                p(1., 0., 0.),
                p(1., 1., 0.),
                p(0., 1., 0.),
                p(0., 0., 1.),
                p(1., 0., 1.),
                p(1., 1., 1.),
                p(0., 1., 1.),
            ],
            vec![Cell::hex([0, 1, 2, 3, 4, 5, 6, 7])],
        )
    }

    #[test]
    fn two_tetrahedra_sharing_only_a_corner_make_one_non_manifold_node() {
        let p = Point::new;
        let points = vec![
            p(0.0, 0.0, 0.0),
            p(1.0, 0.0, 0.0),
            p(0.0, 1.0, 0.0),
            p(0.0, 0.0, 1.0),
            p(-1.0, 0.0, 0.0),
            p(0.0, -1.0, 0.0),
            p(0.0, 0.0, -1.0),
        ];
        let one = VolumeMesh::new(points.clone(), vec![Cell::tet([0, 1, 2, 3])]);
        assert_eq!(one.non_manifold_boundary_nodes(), 0);
        let two = VolumeMesh::new(
            points,
            vec![Cell::tet([0, 1, 2, 3]), Cell::tet([0, 4, 6, 5])],
        );
        assert_eq!(two.non_manifold_boundary_edges(), 0);
        assert_eq!(two.non_manifold_boundary_nodes(), 1);
    }

    #[test]
    fn faces_point_outwards_for_every_kind() {
        // For each reference cell the face normal must point away from the centroid.
        let p = |x, y, z| Point::new(x, y, z);
        let refs: Vec<(CellKind, Vec<Point>)> = vec![
            (
                CellKind::Tetrahedron,
                vec![p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)],
            ),
            (
                CellKind::Pyramid,
                vec![
                    p(0., 0., 0.),
                    p(1., 0., 0.),
                    p(1., 1., 0.),
                    p(0., 1., 0.),
                    p(0.5, 0.5, 1.),
                ],
            ),
            (
                CellKind::Prism,
                vec![
                    p(0., 0., 0.),
                    p(1., 0., 0.),
                    p(0., 1., 0.),
                    p(0., 0., 1.),
                    p(1., 0., 1.),
                    p(0., 1., 1.),
                ],
            ),
            (CellKind::Hexahedron, unit_cube().points),
        ];
        for (kind, pts) in refs {
            let centroid = pts
                .iter()
                .fold(nalgebra::Vector3::zeros(), |a, q| a + q.coords)
                / pts.len() as f64;
            for face in kind.faces() {
                let a = pts[face[0]];
                let b = pts[face[1]];
                let c = pts[face[2]];
                let normal = (b - a).cross(&(c - a));
                let to_face = a.coords - centroid;
                assert!(
                    normal.dot(&to_face) > 0.0,
                    "{kind:?} face {face:?} points inwards"
                );
            }
        }
    }

    #[test]
    fn single_hex_has_six_boundary_faces_and_eight_boundary_nodes() {
        let mut mesh = unit_cube();
        assert_eq!(mesh.boundary_faces().len(), 6);
        mesh.mark_boundary();
        assert_eq!(mesh.boundary_nodes.len(), 8);
        assert!(mesh.cells[0].tags.on_boundary);
        // Every corner of a cube is joined to three others along face edges,
        // never across a face diagonal.
        for (v, ring) in mesh.boundary_neighbours().iter().enumerate() {
            assert_eq!(ring.len(), 3, "node {v}: {ring:?}");
            for &w in ring {
                let edge = mesh.points[v] - mesh.points[w as usize];
                assert!((edge.norm() - 1.0).abs() < 1e-12, "{v}–{w} is not an edge");
            }
        }
    }

    #[test]
    fn orphan_nodes_are_removed_and_cells_renumbered() {
        let mut mesh = unit_cube();
        mesh.points.insert(0, Point::new(9., 9., 9.));
        for n in mesh.cells[0].nodes_mut() {
            *n += 1;
        }
        mesh.remove_orphan_nodes();
        assert_eq!(mesh, unit_cube());
    }

    #[test]
    fn topology_errors_name_the_cell_and_node() {
        let mut mesh = unit_cube();
        mesh.cells.push(Cell::tet([0, 1, 2, 42]));
        assert_eq!(
            mesh.check_topology(),
            Err(TopologyError::NodeOutOfRange {
                cell: 1,
                node: 42,
                nodes: 8
            })
        );
    }
}

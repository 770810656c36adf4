//! The adjacency and cell conventions every fitting pass shares: which
//! nodes neighbour which, a tetrahedron's nodes, and how a quadrilateral
//! face is cut into triangles (one rule everywhere, so that faces the split,
//! the relaxation and the report cut separately still match).

use crate::mesh::{Cell, VolumeMesh};

/// The nodes joined to each node by a cell edge, sorted.
pub fn node_neighbours(mesh: &VolumeMesh) -> Vec<Vec<u32>> {
    let mut out = vec![Vec::new(); mesh.points.len()];
    for cell in &mesh.cells {
        let nodes = cell.nodes();
        for &[a, b] in cell.kind.edges() {
            out[nodes[a] as usize].push(nodes[b]);
            out[nodes[b] as usize].push(nodes[a]);
        }
    }
    for list in &mut out {
        list.sort_unstable();
        list.dedup();
    }
    out
}

/// The four nodes of a tetrahedron.
pub fn tet_nodes(cell: &Cell) -> [u32; 4] {
    let n = cell.nodes();
    [n[0], n[1], n[2], n[3]]
}

/// The two triangles of quadrilateral `q` (cyclic, oriented) cut along the
/// diagonal through its smallest id; both keep the quadrilateral's orientation.
pub fn cut_quad(q: [u32; 4]) -> [[u32; 3]; 2] {
    let k = (0..4).min_by_key(|&i| q[i]).expect("four nodes");
    let a = q[k];
    let b = q[(k + 1) % 4];
    let c = q[(k + 2) % 4];
    let d = q[(k + 3) % 4];
    [[a, b, c], [a, c, d]]
}

//! Steiner nodes: the edge splits of the quality stage, for the cells that
//! neither node relocation nor flips can mend.
//!
//! The residue of the fitted cortex's quality stage (measured at 8k–60k
//! nodes) is a few tetrahedra that stay inverted or flat whatever their
//! nodes do, because their connectivity forbids a good position:
//! - a **chord**, an edge between two boundary nodes that lies on no
//!   boundary face: where Ω_s is concave between its ends (a sulcus), or
//!   nearly flat across the fan of a boundary node it spans, the straight
//!   edge runs outside Ω or along Ω_s, and so do the tetrahedra around it,
//!   for every position of its ends on Ω_s; the flips keep it or trade it for
//!   another edge between the same boundary nodes;
//! - a flat tetrahedron whose inner nodes are each held by their other cells.
//!
//! The cure is the edge split of the mesh-improvement literature (Klingner &
//! Shewchuk 2007, "Aggressive tetrahedral mesh improvement", vertex
//! insertion): a new inner node at the midpoint of an edge of the cell, every
//! tetrahedron around the edge cut in two there. The halves keep their
//! parent's node order, hence its orientation and half its signed volume; no
//! boundary face changes (the edge is on none), and the new node is free, so
//! the relocation that follows can move it to where its cells are valid:
//! into Ω, off the chord. The edge split is the cell's chord if it has one;
//! else the longest edge along which the new node can raise both halves at
//! once: one whose ends' volume gradients point the same way (for a sliver,
//! its two crossing edges; for a flat cap, the edges of its base). Each split adds one node, so the caller gives the most it may add
//! (the node budget).

use super::topology::tet_nodes;
use crate::mesh::{Cell, CellKind, Point, VolumeMesh};
use rustc_hash::FxHashSet;

/// Splits one edge of every tetrahedron of `cells` (the others are skipped)
/// at its midpoint, as the module comment chooses it, where the cells around
/// that edge are all tetrahedra and none of them was cut already in this
/// call; adds at most `max_new_nodes` nodes and returns how many. The halves
/// replace their parent in place and append their twin, so no other cell's
/// index moves; the boundary stays as it was.
pub fn split_edges(mesh: &mut VolumeMesh, cells: &[usize], max_new_nodes: usize) -> usize {
    if max_new_nodes == 0 || cells.is_empty() {
        return 0;
    }
    let on_boundary = mesh.boundary_mask();
    let boundary_edges: FxHashSet<(u32, u32)> = mesh
        .boundary_faces()
        .iter()
        .flat_map(|f| (0..f.len()).map(move |k| edge_key(f[k], f[(k + 1) % f.len()])))
        .collect();
    // Node → cells, kept up to date by every split.
    let mut node_cells: Vec<Vec<u32>> = vec![Vec::new(); mesh.points.len()];
    for (c, cell) in mesh.cells.iter().enumerate() {
        for &n in cell.nodes() {
            node_cells[n as usize].push(c as u32);
        }
    }
    let mut order: Vec<usize> = cells
        .iter()
        .copied()
        .filter(|&c| mesh.cells[c].kind == CellKind::Tetrahedron)
        .collect();
    order.sort_unstable();
    order.dedup();
    // A cell is cut once per call: another edge of it is split next time, on the halves.
    let mut cut = vec![false; mesh.cells.len()];
    let mut split = 0;
    for c in order {
        if split == max_new_nodes {
            break;
        }
        if cut[c] {
            continue;
        }
        let nodes = tet_nodes(&mesh.cells[c]);
        let Some(edge) = edge_to_split(&mesh.points, nodes, &on_boundary, &boundary_edges) else {
            continue;
        };
        let (a, b) = edge;
        let star: Vec<u32> = node_cells[a as usize]
            .iter()
            .copied()
            .filter(|&s| mesh.cells[s as usize].nodes().contains(&b))
            .collect();
        if star
            .iter()
            .any(|&s| cut[s as usize] || mesh.cells[s as usize].kind != CellKind::Tetrahedron)
        {
            continue;
        }
        let m = mesh.points.len() as u32;
        mesh.points.push(nalgebra::center(
            &mesh.points[a as usize],
            &mesh.points[b as usize],
        ));
        node_cells.push(Vec::new());
        for &s in &star {
            let parent = mesh.cells[s as usize];
            let half = |from: u32| {
                Cell::tet(tet_nodes(&parent).map(|n| if n == from { m } else { n }))
                    .with_tags(parent.tags)
            };
            // s keeps a, c, d and takes m for b; its twin has b, c, d and m.
            mesh.cells[s as usize] = half(b);
            let twin = mesh.cells.len() as u32;
            mesh.cells.push(half(a));
            cut[s as usize] = true;
            cut.push(true);
            node_cells[b as usize].retain(|&x| x != s);
            node_cells[m as usize].extend([s, twin]);
            for &n in &tet_nodes(&parent) {
                if n != a {
                    node_cells[n as usize].push(twin);
                }
            }
        }
        split += 1;
    }
    split
}

/// The edge of tetrahedron `t` to split (module comment), if it has one
/// that is on no boundary face.
fn edge_to_split(
    points: &[Point],
    t: [u32; 4],
    on_boundary: &[bool],
    boundary_edges: &FxHashSet<(u32, u32)>,
) -> Option<(u32, u32)> {
    let p = t.map(|n| points[n as usize]);
    // ∂V/∂p_k: the area vector of the face opposite k, towards k.
    let mut gradient = [
        Point::origin().coords,
        (p[2] - p[0]).cross(&(p[3] - p[0])),
        (p[3] - p[0]).cross(&(p[1] - p[0])),
        (p[1] - p[0]).cross(&(p[2] - p[0])),
    ];
    gradient[0] = -(gradient[1] + gradient[2] + gradient[3]);
    // By (chord, the ends' gradients agree, length).
    type Key = (bool, bool, f64);
    let mut best: Option<(Key, (u32, u32))> = None;
    for &[i, j] in CellKind::Tetrahedron.edges() {
        let edge = edge_key(t[i], t[j]);
        if boundary_edges.contains(&edge) {
            continue;
        }
        let chord = on_boundary[t[i] as usize] && on_boundary[t[j] as usize];
        let scale = gradient[i].norm() * gradient[j].norm();
        let agreement = if scale > 0.0 {
            gradient[i].dot(&gradient[j]) / scale
        } else {
            0.0
        };
        let key = (chord, agreement > 0.0, (p[i] - p[j]).norm());
        if best.as_ref().is_none_or(|(k, _)| key > *k) {
            best = Some((key, edge));
        }
    }
    best.and_then(|((chord, agrees, _), edge)| (chord || agrees).then_some(edge))
}

fn edge_key(a: u32, b: u32) -> (u32, u32) {
    (a.min(b), a.max(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::measure::tet_volume;
    use crate::mesh::Point;

    /// Three tetrahedra around the edge 0–1, a closed fan: the edge is on
    /// no boundary face, its ends are on the boundary (every node is).
    fn chord_star() -> VolumeMesh {
        let points = vec![
            Point::new(0.0, 0.0, 0.0),
            Point::new(0.0, 0.0, 2.0),
            Point::new(1.0, 0.0, 1.0),
            Point::new(-0.5, 0.9, 1.0),
            Point::new(-0.5, -0.9, 1.0),
        ];
        let mut cells = Vec::new();
        for (p, q) in [(2, 3), (3, 4), (4, 2)] {
            let mut t = [0, 1, p, q];
            if tet_volume(&t.map(|n| points[n as usize])) < 0.0 {
                t.swap(2, 3);
            }
            cells.push(Cell::tet(t));
        }
        let mut mesh = VolumeMesh::new(points, cells);
        mesh.mark_boundary();
        mesh
    }

    #[test]
    fn a_chord_is_split_at_its_midpoint_into_two_halves_per_cell() {
        // Every node is on the boundary, the edge 0–1 on no boundary face.
        let mut mesh = chord_star();
        let volume: f64 = (0..3)
            .map(|c| tet_volume(mesh.cell_points(&mesh.cells[c]).points()))
            .sum();
        assert_eq!(split_edges(&mut mesh, &[0], 10), 1);
        assert_eq!(mesh.points.len(), 6);
        assert_eq!(mesh.points[5], Point::new(0.0, 0.0, 1.0));
        assert_eq!(mesh.cells.len(), 6);
        let mut after = 0.0;
        for cell in &mesh.cells {
            let v = tet_volume(mesh.cell_points(cell).points());
            assert!(v > 0.0, "a half lost its orientation: {cell:?}");
            after += v;
            // No half holds the whole chord any more.
            assert!(!(cell.nodes().contains(&0) && cell.nodes().contains(&1)));
        }
        assert!((after - volume).abs() < 1e-12);
        mesh.mark_boundary();
        assert_eq!(mesh.non_manifold_boundary_edges(), 0);
        // The new node is inner: the boundary faces are the old ones.
        assert!(!mesh.boundary_mask()[5]);
        assert_eq!(mesh.boundary_faces().len(), 6);
    }

    #[test]
    fn a_flat_cell_is_split_where_the_new_node_can_lift_both_halves() {
        let inner = [false; 4];
        let none = FxHashSet::default();
        let t = [0, 1, 2, 3];
        // A sliver: the edges 0–1 and 2–3 cross, seen from above.
        let sliver = [
            Point::new(0.0, 0.0, 0.0),
            Point::new(1.0, 1.0, 0.0),
            Point::new(1.0, 0.0, 0.05),
            Point::new(0.0, 1.0, 0.05),
        ];
        let edge = edge_to_split(&sliver, t, &inner, &none).unwrap();
        assert!(edge == (0, 1) || edge == (2, 3), "{edge:?}");
        // A cap: node 3 just above the base 0-1-2; the longest base edge.
        let cap = [
            Point::new(0.0, 0.0, 0.0),
            Point::new(2.0, 0.0, 0.0),
            Point::new(0.0, 1.0, 0.0),
            Point::new(0.5, 0.3, 0.02),
        ];
        assert_eq!(edge_to_split(&cap, t, &inner, &none), Some((1, 2)));
        // With 1–2 on a boundary face, the next base edge.
        let boundary: FxHashSet<(u32, u32)> = [(1, 2)].into_iter().collect();
        assert_eq!(edge_to_split(&cap, t, &inner, &boundary), Some((0, 1)));
    }

    #[test]
    fn splits_sharing_nodes_in_one_call_keep_the_mesh_conforming() {
        // A 3×3×3 block of hexahedra cut into tetrahedra: every cell asks for
        // a split, so many split edges share a node within one call (the
        // stars must follow the earlier splits).
        let mut mesh = crate::shapes::lattice_block(4, 4, 4);
        let all = vec![true; mesh.cells.len()];
        crate::fit::split::split_cells(&mut mesh, &all);
        mesh.mark_boundary();
        // Inner nodes jittered (deterministically) so that the cells choose
        // different edges.
        let inner = mesh.boundary_mask();
        for (k, p) in mesh.points.iter_mut().enumerate() {
            if !inner[k] {
                let h = |s: f64| 0.15 * (k as f64 * s).sin();
                p.coords += nalgebra::Vector3::new(h(12.9898), h(78.233), h(37.719));
            }
        }
        let volume = |mesh: &VolumeMesh| -> f64 {
            mesh.cells
                .iter()
                .map(|c| tet_volume(mesh.cell_points(c).points()))
                .sum()
        };
        let (nodes, faces, boundary_nodes) = (
            mesh.points.len(),
            mesh.boundary_faces().len(),
            mesh.boundary_nodes.clone(),
        );
        let before = volume(&mesh);
        let every: Vec<usize> = (0..mesh.cells.len()).collect();
        let split = split_edges(&mut mesh, &every, usize::MAX);
        assert!(split > 20, "{split}");
        assert_eq!(mesh.points.len(), nodes + split);
        mesh.check_topology().unwrap();
        mesh.mark_boundary();
        assert_eq!(mesh.boundary_faces().len(), faces);
        assert_eq!(mesh.boundary_nodes, boundary_nodes);
        assert_eq!(mesh.non_manifold_boundary_edges(), 0);
        assert!(mesh
            .cells
            .iter()
            .all(|c| tet_volume(mesh.cell_points(c).points()) > 0.0));
        assert!((volume(&mesh) - before).abs() < 1e-9 * before);
    }

    #[test]
    fn boundary_edges_and_the_budget_are_respected() {
        let mut mesh = chord_star();
        // Every edge of a lone tetrahedron is on a boundary face: nothing to split.
        let mut one = VolumeMesh::new(mesh.points.clone(), vec![mesh.cells[0]]);
        one.mark_boundary();
        assert_eq!(split_edges(&mut one, &[0], 10), 0);
        assert_eq!(split_edges(&mut mesh, &[0, 1, 2], 0), 0);
        assert_eq!(mesh.cells.len(), 3);
    }
}

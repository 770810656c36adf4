//! Boundary preparation (thesis 4.3.2): the cells whose nodes will move onto
//! Ω_s are split into tetrahedra, conformingly.
//!
//! One global rule fixes how every quadrilateral face is cut: along the
//! diagonal through its smallest node id, so both cells sharing a face cut it
//! the same way without talking to each other. A cell to split gets a new
//! centre node and is coned from it over its (cut) faces: a hexahedron gives
//! 12 tetrahedra, a prism 8, a pyramid 6, all positive for a convex cell. The
//! centre is what makes the projection repairable: every tetrahedron then has
//! a node that is not on the boundary, so a cell whose boundary nodes all land
//! on Ω_s can still be given volume by moving its centre inwards (coning from
//! a corner instead gives tetrahedra with four boundary nodes, flattened onto
//! Ω_s beyond repair).
//!
//! A cell that is kept but shares a cut quadrilateral with a split cell would
//! no longer conform. It is coned from a new centre node as well, but its
//! uncut quadrilaterals become pyramids, so the cutting does not spread
//! inwards. A pyramid whose base is cut needs no centre: it becomes two
//! tetrahedra.

use super::topology::cut_quad;
use crate::mesh::{face_key, Cell, CellKind, FaceIndex, FaceKey, Point, VolumeMesh};
use nalgebra::Vector3;
use rustc_hash::{FxHashMap, FxHashSet};

/// What the preparation did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SplitCounts {
    /// Cells cut into tetrahedra because they will move.
    pub split: usize,
    /// Kept cells re-coned to a centre node to stay conforming with a split neighbour.
    pub interface: usize,
    /// Cell centre nodes added.
    pub centre_nodes: usize,
    /// Face centre nodes added on inner faces whose nodes are all on the boundary.
    pub face_centre_nodes: usize,
}

/// The tetrahedron of an outward-oriented triangle face coned to an inner apex.
#[inline]
fn cone_tet(face: [u32; 3], apex: u32) -> Cell {
    Cell::tet([face[0], face[2], face[1], apex])
}

/// Splits every cell with `split[c]` into tetrahedra and re-cones its
/// kept neighbours across cut quadrilaterals (see the module comment). Tags
/// are inherited; boundary marks are recomputed.
pub fn split_cells(mesh: &mut VolumeMesh, split: &[bool]) -> SplitCounts {
    split_cells_indexed(mesh, split).0
}

/// [`split_cells`], also returning the face index of the split mesh (which
/// marking its boundary needs anyway) for the caller's further queries.
pub(crate) fn split_cells_indexed(
    mesh: &mut VolumeMesh,
    split: &[bool],
) -> (SplitCounts, FaceIndex) {
    let faces = FaceIndex::new(mesh);
    mesh.mark_boundary_with(&faces);
    let on_boundary = mesh.boundary_mask();
    // Inner faces that would leave an inner edge or triangle with only
    // boundary nodes get a face centre of their own (see `needs_face_centre`).
    let mut face_centres: FxHashMap<FaceKey, u32> = FxHashMap::default();
    let mut cut_faces: FxHashSet<FaceKey> = FxHashSet::default();
    for (cell, _) in mesh.cells.iter().zip(split).filter(|(_, &s)| s) {
        for face in cell.kind.faces() {
            if face.len() == 4 {
                let ids: Vec<u32> = face.iter().map(|&l| cell.nodes()[l]).collect();
                cut_faces.insert(face_key(&ids));
            }
        }
    }
    let mut counts = SplitCounts::default();
    for (c, cell) in mesh
        .cells
        .iter()
        .enumerate()
        .filter(|&(c, _)| split.get(c) == Some(&true))
    {
        for (f, face) in cell.kind.faces().iter().enumerate() {
            let ids: Vec<u32> = face.iter().map(|&l| cell.nodes()[l]).collect();
            let key = face_key(&ids);
            if !faces.used_once(c, f)
                && needs_face_centre(&ids, &on_boundary)
                && !face_centres.contains_key(&key)
            {
                let centre = ids
                    .iter()
                    .fold(Vector3::zeros(), |s, &n| s + mesh.points[n as usize].coords)
                    / ids.len() as f64;
                face_centres.insert(key, mesh.points.len() as u32);
                mesh.points.push(Point::from(centre));
                counts.face_centre_nodes += 1;
            }
        }
    }
    let mut out = Vec::with_capacity(mesh.cells.len() * 2);
    let old_cells = std::mem::take(&mut mesh.cells);
    for (cell, &cut) in old_cells.iter().zip(split) {
        let nodes = cell.nodes();
        let global_face = |face: &[usize]| -> Vec<u32> { face.iter().map(|&l| nodes[l]).collect() };
        let tags = cell.tags;
        if cell.kind == CellKind::Tetrahedron && !cut {
            out.push(*cell);
            continue;
        }
        let touched: Vec<bool> = cell
            .kind
            .faces()
            .iter()
            .map(|f| cut || (f.len() == 4 && cut_faces.contains(&face_key(&global_face(f)))))
            .collect();
        if !touched.iter().any(|&t| t) {
            out.push(*cell);
            continue;
        }
        if cut {
            counts.split += 1;
        } else {
            counts.interface += 1;
        }
        if cell.kind == CellKind::Pyramid && !cut {
            let base = global_face(cell.kind.faces()[0]);
            for tri in cut_quad([base[0], base[1], base[2], base[3]]) {
                out.push(cone_tet(tri, nodes[4]).with_tags(tags));
            }
            continue;
        }
        let centre_id = mesh.points.len() as u32;
        let centre = nodes
            .iter()
            .fold(Vector3::zeros(), |s, &n| s + mesh.points[n as usize].coords)
            / nodes.len() as f64;
        mesh.points.push(Point::from(centre));
        counts.centre_nodes += 1;
        for (face, &is_cut) in cell.kind.faces().iter().zip(&touched) {
            let ids = global_face(face);
            if let Some(&fc) = face_centres.get(&face_key(&ids)) {
                for i in 0..ids.len() {
                    let tri = [ids[i], ids[(i + 1) % ids.len()], fc];
                    out.push(cone_tet(tri, centre_id).with_tags(tags));
                }
            } else if ids.len() == 3 {
                out.push(cone_tet([ids[0], ids[1], ids[2]], centre_id).with_tags(tags));
            } else if is_cut {
                for tri in cut_quad([ids[0], ids[1], ids[2], ids[3]]) {
                    out.push(cone_tet(tri, centre_id).with_tags(tags));
                }
            } else {
                out.push(
                    Cell::pyramid([ids[0], ids[3], ids[2], ids[1], centre_id]).with_tags(tags),
                );
            }
        }
    }
    mesh.cells = out;
    let faces = FaceIndex::new(mesh);
    mesh.mark_boundary_with(&faces);
    (counts, faces)
}

/// Whether an inner face must be fanned around a centre of its own: when
/// its triangles would have three boundary nodes, or its cut diagonal would join
/// two boundary nodes. Once those nodes are on Ω_s such a triangle or edge is
/// a chord of the surface, and one of the two cells beside it is squeezed
/// between the chord and Ω_s with no inner node to give it volume.
fn needs_face_centre(ids: &[u32], on_boundary: &[bool]) -> bool {
    let b = |n: u32| on_boundary[n as usize];
    if ids.len() == 3 {
        return ids.iter().all(|&n| b(n));
    }
    let [t0, _] = cut_quad([ids[0], ids[1], ids[2], ids[3]]);
    b(t0[0]) && b(t0[2])
}

/// The cells that use at least one boundary node: exactly those the
/// projection moves, so those that must be cut.
pub fn cells_on_boundary(mesh: &VolumeMesh) -> Vec<bool> {
    let mask = mesh.boundary_mask();
    mesh.cells
        .iter()
        .map(|c| c.nodes().iter().any(|&n| mask[n as usize]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::measure::cell_volume;
    use crate::shapes::lattice_block;

    #[test]
    fn quad_cut_is_the_same_from_both_sides() {
        let from_one = cut_quad([7, 3, 9, 5]);
        let from_other = cut_quad([5, 9, 3, 7]);
        let diag = |t: [[u32; 3]; 2]| {
            let mut d = [t[0][0], t[0][2]];
            d.sort();
            d
        };
        assert_eq!(diag(from_one), [3, 5]);
        assert_eq!(diag(from_one), diag(from_other));
    }

    #[test]
    fn splitting_part_of_a_block_keeps_it_conforming_valid_and_of_equal_volume() {
        let mut mesh = lattice_block(4, 3, 3);
        let volume_before: f64 = mesh
            .cells
            .iter()
            .map(|c| cell_volume(c.kind, mesh.cell_points(c).points()))
            .sum();
        // A checkerboard forces every kind of interface.
        let split: Vec<bool> = (0..mesh.cells.len()).map(|c| c % 3 == 0).collect();
        let counts = split_cells(&mut mesh, &split);
        assert_eq!(counts.split, split.iter().filter(|&&s| s).count());
        assert!(counts.interface > 0 && counts.centre_nodes >= counts.split);
        let uses = mesh.face_use();
        assert!(uses.values().all(|&u| u <= 2));
        // The boundary is the box's: 2 triangles or one quad per unit square.
        let boundary_area: f64 = mesh
            .boundary_faces()
            .iter()
            .map(|f| {
                let p = |i: usize| mesh.points[f[i] as usize];
                let mut a = (p(1) - p(0)).cross(&(p(2) - p(0))).norm() / 2.0;
                if f.len() == 4 {
                    a += (p(2) - p(0)).cross(&(p(3) - p(0))).norm() / 2.0;
                }
                a
            })
            .sum();
        assert!((boundary_area - 2.0 * (12.0 + 12.0 + 9.0)).abs() < 1e-9);
        let mut volume_after = 0.0;
        for c in &mesh.cells {
            let v = cell_volume(c.kind, mesh.cell_points(c).points());
            assert!(v > 0.0, "{c:?} is not positive");
            volume_after += v;
        }
        assert!((volume_after - volume_before).abs() < 1e-9);
    }

    #[test]
    fn split_of_every_kind_is_positive() {
        // A prism and a pyramid cut alone.
        let p = |x, y, z| Point::new(x, y, z);
        // Node 0 (the smallest id) sits in the top face, so the cone starts there.
        let mut prism = VolumeMesh::new(
            vec![
                p(0., 0., 1.),
                p(0., 0., 0.),
                p(1., 0., 0.),
                p(0., 1., 0.),
                p(1., 0., 1.),
                p(0., 1., 1.),
            ],
            vec![Cell::prism([1, 2, 3, 0, 4, 5])],
        );
        split_cells(&mut prism, &[true]);
        assert_eq!(prism.cells.len(), 8);
        assert!(prism
            .cells
            .iter()
            .all(|c| cell_volume(c.kind, prism.cell_points(c).points()) > 0.0));
        let mut pyramid = VolumeMesh::new(
            vec![
                p(0.5, 0.5, 1.),
                p(0., 0., 0.),
                p(1., 0., 0.),
                p(1., 1., 0.),
                p(0., 1., 0.),
            ],
            vec![Cell::pyramid([1, 2, 3, 4, 0])],
        );
        split_cells(&mut pyramid, &[true]);
        assert_eq!(pyramid.cells.len(), 6);
        assert!(pyramid
            .cells
            .iter()
            .all(|c| cell_volume(c.kind, pyramid.cell_points(c).points()) > 0.0));
    }
}

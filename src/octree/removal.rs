//! Removal of template cells that lie entirely outside Ω (thesis 3.3.5: "as
//! they are split into simpler geometries, some of these new elements are
//! completely outside Ω and in consequence they are removed").
//!
//! Only cells of leaves that meet Ω_s can be outside. A cell is removed when
//! no triangle of Ω_s meets it (exact separating-axis test between the convex
//! cell and each triangle the BVH returns for the cell's box) and its
//! centroid is outside Ω. A removal must keep the boundary a closed
//! 2-manifold: while some boundary edge is not in exactly two boundary faces,
//! the removed cells around it are put back. Nodes no cell uses any more are
//! dropped.

use super::assemble::Assembled;
use super::finalize::Finalized;
use super::tree::Class;
use crate::mesh::{packed_face_key, Cell, CellKind, Point};
use crate::run::{Cancelled, Progress};
use crate::surface::bvh::{Aabb, Bvh};
use nalgebra::Vector3;
use rayon::prelude::*;

type V3 = Vector3<f64>;

/// Does the convex cell with corners `pts` meet the triangle (closed sets)?
/// Separating axes: the cell's face normals, the triangle's normal and the
/// cross products of cell edges with triangle edges.
pub fn convex_cell_meets_triangle(kind: CellKind, pts: &[Point], tri: &[V3; 3]) -> bool {
    let mut corners = [V3::zeros(); 8];
    for (c, q) in corners.iter_mut().zip(pts) {
        *c = q.coords;
    }
    let p = &corners[..pts.len()];
    let separated = |axis: V3| -> bool {
        let len = axis.norm();
        if len < 1e-300 {
            return false;
        }
        let (mut a0, mut a1) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in p {
            let d = axis.dot(v);
            a0 = a0.min(d);
            a1 = a1.max(d);
        }
        let (mut b0, mut b1) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in tri {
            let d = axis.dot(v);
            b0 = b0.min(d);
            b1 = b1.max(d);
        }
        // A relative tolerance keeps touching configurations "meeting".
        let eps = 1e-12 * len * (a1 - a0 + b1 - b0).abs().max(1e-300);
        a1 < b0 - eps || b1 < a0 - eps
    };
    for face in kind.faces() {
        let n = (p[face[1]] - p[face[0]]).cross(&(p[face[2]] - p[face[0]]));
        if separated(n) {
            return false;
        }
    }
    let te = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
    if separated(te[0].cross(&te[1])) {
        return false;
    }
    for e in kind.edges() {
        let ce = p[e[1]] - p[e[0]];
        for t in &te {
            if separated(ce.cross(t)) {
                return false;
            }
        }
    }
    true
}

/// The cell's face planes as (normal, min, max of the cell's projection),
/// relative to `origin`.
fn face_slabs(kind: CellKind, pts: &[Point], origin: &V3) -> ([(V3, f64, f64); 6], usize) {
    let mut slabs = [(V3::zeros(), 0.0, 0.0); 6];
    let mut count = 0;
    for face in kind.faces() {
        let n = (pts[face[1]] - pts[face[0]]).cross(&(pts[face[2]] - pts[face[0]]));
        let (lo, hi) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
                let d = n.dot(&(q.coords - origin));
                (lo.min(d), hi.max(d))
            });
        if count < slabs.len() {
            slabs[count] = (n, lo, hi);
            count += 1;
        }
    }
    (slabs, count)
}

/// Is the box clearly beyond one of the cell's face planes, so that no
/// triangle in it can meet the cell? "Clearly": by a margin a thousand times
/// the tolerance of [`convex_cell_meets_triangle`] plus the round-off of
/// absolute coordinates of size `magnitude`, so that this pruning never
/// drops a triangle that test would accept.
fn box_beyond_a_face(slabs: &[(V3, f64, f64)], origin: &V3, magnitude: f64, b: &Aabb) -> bool {
    let centre = b.centre() - origin;
    let half = (b.max - b.min) * 0.5;
    slabs.iter().any(|&(n, lo, hi)| {
        let c = n.dot(&centre);
        let r = n.x.abs() * half.x + n.y.abs() * half.y + n.z.abs() * half.z;
        let margin = n.norm() * (1e-9 * (hi - lo + 2.0 * r) + 1e-12 * magnitude);
        c + r < lo - margin || c - r > hi + margin
    })
}

/// Which template cells of surface leaves leave the mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RemovalRule {
    /// Cells that meet no triangle of Ω_s and whose centroid is outside Ω
    /// (the thesis' rule: the mesh covers Ω, its boundary lies outside).
    Untouched,
    /// Cells whose centroid is outside Ω, whether they meet Ω_s or not, for a
    /// mesh that will be fitted: its boundary then straddles Ω_s instead of
    /// enclosing it, so no kept cell is a thin shell outside Ω that the
    /// projection flattens (a cell barely touching Ω_s has its outer nodes
    /// land next to its inner ones).
    CentroidOutside,
}

fn centroid_outside(pts: &[Point], surface: &Bvh) -> bool {
    let centroid = pts.iter().fold(V3::zeros(), |a, q| a + q.coords) / pts.len() as f64;
    !surface.contains(&Point::from(centroid))
}

fn cell_outside(kind: CellKind, pts: &[Point], surface: &Bvh) -> bool {
    let mut bx = Aabb::empty();
    for q in pts {
        bx.grow(&q.coords);
    }
    // Most candidate cells touch Ω_s: the overlap test with early exit comes
    // first. Nodes beyond a face plane of the cell are skipped, so a cell in a
    // corner of its box does not test every triangle of a dense surface there.
    let origin = pts[0].coords;
    let (slabs, count) = face_slabs(kind, pts, &origin);
    let magnitude = bx.min.abs().max().max(bx.max.abs().max());
    if surface.any_in_box_pruned(
        &bx,
        |b| box_beyond_a_face(&slabs[..count], &origin, magnitude, b),
        |tri| convex_cell_meets_triangle(kind, pts, tri),
    ) {
        return false;
    }
    centroid_outside(pts, surface)
}

/// Boundary edges (as `min << 32 | max`) near a removed cell that are not in
/// exactly two boundary faces.
///
/// Only an edge with both ends on removed cells can change: every face and
/// every cell around such an edge holds both its ends, so counting over the
/// kept cells that touch a removed cell's node is exact for those edges.
pub(crate) fn bad_boundary_edges(cells: &[Cell], keep: &[bool], node_count: usize) -> Vec<u64> {
    let mut near = vec![false; node_count];
    for (c, _) in cells.iter().zip(keep).filter(|(_, &k)| !k) {
        for &n in c.nodes() {
            near[n as usize] = true;
        }
    }
    let near = &near;
    let touched: Vec<bool> = cells
        .par_iter()
        .zip(keep.par_iter())
        .map(|(c, &k)| k && c.nodes().iter().any(|&n| near[n as usize]))
        .collect();
    let keep = &touched[..];
    let edge_near = |e: u64| near[(e >> 32) as usize] && near[(e & 0xffff_ffff) as usize];
    let mut faces: Vec<u128> = cells
        .par_iter()
        .zip(keep.par_iter())
        .filter(|(_, &k)| k)
        .flat_map_iter(|(c, _)| c.kind.faces().iter().map(move |f| packed_face_key(c, f)))
        .collect();
    faces.par_sort_unstable();
    let mut edges: Vec<u64> = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j] == faces[i] {
            j += 1;
        }
        if j - i == 1 {
            let nodes: Vec<u32> = (0..4)
                .map(|s| (faces[i] >> (32 * s)) as u32)
                .filter(|&n| n != u32::MAX)
                .collect();
            // Sorted ids do not give the face's cycle; the cycle's edges are
            // what count. Recover them: a triangle has all three pairs; a quad's
            // cycle is found from its cell below, so keep the key for that pass.
            if nodes.len() == 3 {
                for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                    edges.push((u64::from(nodes[a]) << 32) | u64::from(nodes[b]));
                }
            }
        }
        i = j;
    }
    // Quads: walk the kept cells' quad faces that are on the boundary, in cycle order.
    let quad_edges: Vec<u64> = cells
        .par_iter()
        .zip(keep.par_iter())
        .filter(|(_, &k)| k)
        .flat_map_iter(|(c, _)| {
            let mut v = Vec::new();
            for f in c.kind.faces().iter().filter(|f| f.len() == 4) {
                let key = packed_face_key(c, f);
                let at = faces.partition_point(|&k| k < key);
                if faces.get(at + 1) != Some(&key) {
                    for k in 0..4 {
                        let (a, b) = (c.nodes()[f[k]], c.nodes()[f[(k + 1) % 4]]);
                        v.push((u64::from(a.min(b)) << 32) | u64::from(a.max(b)));
                    }
                }
            }
            v
        })
        .collect();
    edges.extend(quad_edges);
    edges.retain(|&e| edge_near(e));
    edges.par_sort_unstable();
    let mut bad = Vec::new();
    let mut i = 0;
    while i < edges.len() {
        let mut j = i + 1;
        while j < edges.len() && edges[j] == edges[i] {
            j += 1;
        }
        if j - i != 2 {
            bad.push(edges[i]);
        }
        i = j;
    }
    bad
}

/// Nodes of removed cells around which the kept cells' boundary faces do
/// not form one fan (their link edges one cycle): two sheets of the
/// boundary touching at a node, which the edge test cannot see. The
/// leaf-level repair of [`super::finalize`] does not cover removals of
/// template cells inside a leaf (measured: one such node on a folded sphere
/// under the thesis' rule), nor whole leaves' worth of cells (the fitted rule).
pub(crate) fn bad_boundary_nodes(cells: &[Cell], keep: &[bool], node_count: usize) -> Vec<u32> {
    let mut near = vec![false; node_count];
    for (c, _) in cells.iter().zip(keep).filter(|(_, &k)| !k) {
        for &n in c.nodes() {
            near[n as usize] = true;
        }
    }
    let near = &near;
    // Faces with a near node, from the kept cells that have one: every cell
    // sharing such a face has that node too, so the counts are exact.
    let mut faces: Vec<(u128, [u32; 4], u8)> = cells
        .par_iter()
        .zip(keep.par_iter())
        .filter(|(c, &k)| k && c.nodes().iter().any(|&n| near[n as usize]))
        .flat_map_iter(|(c, _)| {
            c.kind.faces().iter().filter_map(move |f| {
                let mut ordered = [u32::MAX; 4];
                for (slot, &l) in ordered.iter_mut().zip(f.iter()) {
                    *slot = c.nodes()[l];
                }
                ordered[..f.len()]
                    .iter()
                    .any(|&n| near[n as usize])
                    .then(|| (packed_face_key(c, f), ordered, f.len() as u8))
            })
        })
        .collect();
    faces.par_sort_unstable_by_key(|f| f.0);
    // Link edges (node, a, b) of the boundary faces at their near nodes.
    let mut link: Vec<(u32, u32, u32)> = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        if j - i == 1 {
            let (_, ordered, len) = faces[i];
            let len = len as usize;
            for k in 0..len {
                let v = ordered[k];
                if !near[v as usize] {
                    continue;
                }
                // The face's cycle without v: len − 2 edges.
                for s in 1..len - 1 {
                    let a = ordered[(k + s) % len];
                    let b = ordered[(k + s + 1) % len];
                    link.push((v, a.min(b), a.max(b)));
                }
            }
        }
        i = j;
    }
    link.par_sort_unstable();
    let mut bad = Vec::new();
    let mut i = 0;
    while i < link.len() {
        let mut j = i + 1;
        while j < link.len() && link[j].0 == link[i].0 {
            j += 1;
        }
        let edges: Vec<(u32, u32)> = link[i..j].iter().map(|e| (e.1, e.2)).collect();
        if !crate::mesh::is_one_cycle(&edges) {
            bad.push(link[i].0);
        }
        i = j;
    }
    bad
}

/// Removes the cells entirely outside Ω where the boundary stays a closed
/// 2-manifold; returns how many were removed.
pub fn remove_outside_cells(
    assembled: &mut Assembled,
    finalized: &Finalized,
    surface: &Bvh,
    rule: RemovalRule,
    progress: &Progress,
) -> Result<usize, Cancelled> {
    progress.report("removal", 0.0)?;
    let mesh = &assembled.mesh;
    // A leaf without hanging nodes is one hexahedron, which meets Ω_s like its
    // leaf: under the thesis' rule it is never outside.
    let candidate = |c: usize| {
        let leaf = assembled.cell_leaf[c] as usize;
        match rule {
            RemovalRule::Untouched => {
                finalized.leaves[leaf].1.class == Class::Surface
                    && !finalized.restored[leaf]
                    && finalized.patterns[leaf] != 0
            }
            // Leaves put back outside Ω for a manifold boundary too: their
            // cells stand off Ω_s by up to a leaf (20 mm on the cortex at
            // 17k nodes), where the fit cannot bring them; the cell-level
            // repair below keeps the boundary manifold instead.
            RemovalRule::CentroidOutside => finalized.leaves[leaf].1.class != Class::Inside,
        }
    };
    let outside: Vec<bool> = (0..mesh.cells.len())
        .into_par_iter()
        .map(|c| {
            candidate(c) && {
                let cell = &mesh.cells[c];
                let pts = mesh.cell_points(cell);
                match rule {
                    RemovalRule::Untouched => cell_outside(cell.kind, pts.points(), surface),
                    RemovalRule::CentroidOutside => centroid_outside(pts.points(), surface),
                }
            }
        })
        .collect();
    progress.checkpoint()?;
    let mut keep: Vec<bool> = outside.iter().map(|&o| !o).collect();
    if keep.iter().all(|&k| k) {
        return Ok(0);
    }
    // The mesh before removal is manifold (finalize repaired it), so every bad
    // edge comes from a removal and is fixed by putting cells back.
    loop {
        progress.checkpoint()?;
        let bad: Vec<u64> = bad_boundary_edges(&mesh.cells, &keep, mesh.points.len());
        let bad_nodes: Vec<u32> = if bad.is_empty() {
            bad_boundary_nodes(&mesh.cells, &keep, mesh.points.len())
        } else {
            Vec::new()
        };
        if bad.is_empty() && bad_nodes.is_empty() {
            break;
        }
        let restore: Vec<usize> = (0..mesh.cells.len())
            .into_par_iter()
            .filter(|&c| !keep[c])
            .filter(|&c| {
                let cell = &mesh.cells[c];
                cell.kind.edges().iter().any(|e| {
                    let (a, b) = (cell.nodes()[e[0]], cell.nodes()[e[1]]);
                    let key = (u64::from(a.min(b)) << 32) | u64::from(a.max(b));
                    bad.binary_search(&key).is_ok()
                }) || cell
                    .nodes()
                    .iter()
                    .any(|n| bad_nodes.binary_search(n).is_ok())
            })
            .collect();
        if restore.is_empty() {
            break;
        }
        for c in restore {
            keep[c] = true;
        }
    }
    let removed = keep.iter().filter(|&&k| !k).count();
    if removed == 0 {
        return Ok(0);
    }
    let mesh = &mut assembled.mesh;
    let mut k = keep.iter();
    mesh.cells.retain(|_| *k.next().expect("one flag per cell"));
    let mut k = keep.iter();
    assembled
        .cell_leaf
        .retain(|_| *k.next().expect("one flag per cell"));
    let map = mesh.remove_orphan_nodes();
    let mut lattice = vec![None; mesh.points.len()];
    for (old, new) in map.iter().enumerate() {
        if let Some(new) = new {
            lattice[*new as usize] = assembled.lattice_points[old];
        }
    }
    assembled.lattice_points = lattice;
    mesh.mark_boundary();
    progress.report("removal", 1.0)?;
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tri_box(tri: &[V3; 3]) -> Aabb {
        let mut b = Aabb::empty();
        tri.iter().for_each(|p| b.grow(p));
        b
    }

    #[test]
    fn a_box_beyond_the_slanted_face_is_pruned_one_across_it_is_not() {
        let p = |x: f64, y: f64, z: f64| Point::new(x, y, z);
        let tet = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)];
        let origin = tet[0].coords;
        let (slabs, n) = face_slabs(CellKind::Tetrahedron, &tet, &origin);
        assert_eq!(n, 4);
        let beyond = Aabb::new(V3::new(0.8, 0.8, 0.8), V3::new(0.9, 0.9, 0.9));
        assert!(box_beyond_a_face(&slabs[..n], &origin, 1.0, &beyond));
        let across = Aabb::new(V3::new(0.2, 0.2, 0.2), V3::new(0.5, 0.5, 0.5));
        assert!(!box_beyond_a_face(&slabs[..n], &origin, 1.0, &across));
        // Touching the face plane x + y + z = 1 from outside: never pruned.
        let touching = Aabb::new(V3::new(1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0), V3::repeat(0.9));
        assert!(!box_beyond_a_face(&slabs[..n], &origin, 1.0, &touching));
    }

    /// Unit cubes at integer corners, nodes numbered as they first appear.
    fn cubes(corners: &[[u32; 3]]) -> Vec<Cell> {
        let mut ids: std::collections::HashMap<[u32; 3], u32> = Default::default();
        corners
            .iter()
            .map(|&[x, y, z]| {
                let local = [
                    [0, 0, 0],
                    [1, 0, 0],
                    [1, 1, 0],
                    [0, 1, 0],
                    [0, 0, 1],
                    [1, 0, 1],
                    [1, 1, 1],
                    [0, 1, 1],
                ];
                let nodes: Vec<u32> = local
                    .iter()
                    .map(|d| {
                        let key = [x + d[0], y + d[1], z + d[2]];
                        let next = ids.len() as u32;
                        *ids.entry(key).or_insert(next)
                    })
                    .collect();
                Cell::new(CellKind::Hexahedron, &nodes).unwrap()
            })
            .collect()
    }

    #[test]
    fn two_cubes_left_touching_at_a_corner_are_a_bad_node_one_cube_is_not() {
        // A and B share only the corner (1,1,1) once C (sharing a face with
        // A and an edge with B) is removed; D is removed too.
        let cells = cubes(&[[0, 0, 0], [1, 1, 1], [1, 0, 0], [1, 1, 0]]);
        let corner = cells[0].nodes()[6];
        assert_eq!(cells[1].nodes()[0], corner);
        let nodes = 1 + cells.iter().flat_map(|c| c.nodes()).max().copied().unwrap() as usize;
        let bad = bad_boundary_nodes(&cells, &[true, true, false, false], nodes);
        assert!(bad.contains(&corner), "{bad:?}");
        // A single cube left: every node's boundary faces are one fan.
        let single = bad_boundary_nodes(&cells, &[true, false, false, false], nodes);
        assert!(single.is_empty(), "{single:?}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(256))]
        /// Whatever meets the cell (in the exact test) is never in a pruned box,
        /// far from the origin too.
        #[test]
        fn pruning_never_drops_a_triangle_that_meets_the_cell(
            corner in proptest::array::uniform3(-0.2..0.2f64),
            a in proptest::array::uniform3(-0.5..1.5f64),
            b in proptest::array::uniform3(-0.5..1.5f64),
            c in proptest::array::uniform3(-0.5..1.5f64),
            shift in -1e4..1e4f64, scale in 1e-3..1e2f64,
        ) {
            let s = |v: [f64; 3]| V3::new(v[0], v[1], v[2]) * scale + V3::repeat(shift);
            let tet: Vec<Point> = [[corner[0], corner[1], corner[2]], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]]
                .iter()
                .map(|&v| Point::from(s(v)))
                .collect();
            let tri = [s(a), s(b), s(c)];
            let origin = tet[0].coords;
            let (slabs, n) = face_slabs(CellKind::Tetrahedron, &tet, &origin);
            let magnitude = shift.abs() + 2.0 * scale;
            if convex_cell_meets_triangle(CellKind::Tetrahedron, &tet, &tri) {
                proptest::prop_assert!(!box_beyond_a_face(&slabs[..n], &origin, magnitude, &tri_box(&tri)));
            }
        }
    }
}

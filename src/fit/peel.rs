//! Peeling of boundary slivers: poor tetrahedra with two or three faces on
//! the boundary and every node on Ω_s, and poor tetrahedra with one
//! boundary face whose inner node is squeezed against it.
//!
//! Once the boundary lies on Ω_s, a tetrahedron whose four nodes are all on
//! the surface and two of whose faces are boundary faces is a sliver lying
//! along Ω_s (on a curved surface four surface points are nearly coplanar):
//! no relocation helps, since sliding its nodes on Ω_s keeps them coplanar,
//! and no flip among tetrahedra removes it without changing the boundary.
//! Removing it does change the boundary, by the sliver's thickness only:
//! its two inner faces become boundary faces whose nodes are on Ω_s
//! already. This is the "sliver peeling" step of boundary-conforming
//! tetrahedral meshers (e.g. Klingner & Shewchuk 2007, where boundary
//! slivers are removed when the domain allows it); we take a tetrahedron out
//! only when its quality is below the target and the boundary stays a closed
//! 2-manifold: every edge in exactly two boundary faces and the boundary
//! faces around every node forming one fan.
//!
//! A tetrahedron with one boundary face and an inner node pressed against
//! it (the typical poor cell left after fitting: no position of that node is
//! good for all its cells) goes the same way, its inner node moving onto Ω_s
//! as a new boundary node, when every other cell of that node is then valid
//! and better than the removed one.

use super::measure::cell_quality;
use super::FitOptions;
use crate::mesh::{CellKind, Point, VolumeMesh};
use rustc_hash::FxHashMap as HashMap;

/// The most peeling passes (each removes an independent set of slivers; a
/// removal exposes the cells behind, which the next pass may peel).
const MAX_PASSES: usize = 8;

fn sorted3(mut f: [u32; 3]) -> [u32; 3] {
    f.sort_unstable();
    f
}

/// Triangle faces of every cell with how many cells use them (a quad face
/// is never a tetrahedron's, so triangles are all the peeling needs).
fn triangle_uses(mesh: &VolumeMesh) -> HashMap<[u32; 3], u32> {
    let mut uses: HashMap<[u32; 3], u32> =
        HashMap::with_capacity_and_hasher(mesh.cells.len() * 2, Default::default());
    for cell in &mesh.cells {
        let n = cell.nodes();
        for f in cell.kind.faces().iter().filter(|f| f.len() == 3) {
            *uses
                .entry(sorted3([n[f[0]], n[f[1]], n[f[2]]]))
                .or_insert(0) += 1;
        }
    }
    uses
}

/// Is the set of boundary triangles around `node` one closed fan (its link
/// edges one cycle), or empty (the node no longer on the boundary)?
fn single_fan(node: u32, faces: &[[u32; 3]]) -> bool {
    let link: Vec<(u32, u32)> = faces
        .iter()
        .filter(|f| f.contains(&node))
        .map(|f| {
            let mut others = f.iter().copied().filter(|&v| v != node);
            (others.next().unwrap_or(node), others.next().unwrap_or(node))
        })
        .collect();
    link.is_empty() || crate::mesh::is_one_cycle(&link)
}

/// Removes the boundary slivers of the module comment; returns how many.
/// `on_surface` marks the nodes that lie on Ω_s (boundary nodes that reached
/// it). Nodes no cell uses any more are not dropped here: the caller does.
pub fn peel_boundary_slivers(
    mesh: &mut VolumeMesh,
    on_surface: &mut [bool],
    options: &FitOptions,
    project: &(dyn Fn(&Point) -> Option<Point> + Sync),
) -> usize {
    let mut removed_total = 0;
    for _ in 0..MAX_PASSES {
        let node_cells = mesh.node_cells();
        let uses = triangle_uses(mesh);
        let is_boundary = |f: [u32; 3]| uses.get(&sorted3(f)) == Some(&1);
        // Boundary triangles by node, for the fan checks.
        let mut around: HashMap<u32, Vec<[u32; 3]>> = HashMap::default();
        for (f, &u) in &uses {
            if u == 1 {
                for &v in f {
                    around.entry(v).or_default().push(*f);
                }
            }
        }
        let mut candidates: Vec<(f64, usize)> = mesh
            .cells
            .iter()
            .enumerate()
            .filter(|(_, c)| c.kind == CellKind::Tetrahedron)
            .filter(|(_, c)| {
                c.nodes()
                    .iter()
                    .filter(|&&v| !on_surface[v as usize])
                    .count()
                    <= 1
            })
            .filter_map(|(i, c)| {
                let q = cell_quality(c.kind, mesh.cell_points(c).points(), options);
                (q < options.min_scaled_jacobian).then_some((q, i))
            })
            .collect();
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut touched: std::collections::HashSet<u32> = std::collections::HashSet::new();
        let mut remove = vec![false; mesh.cells.len()];
        let mut removed = 0;
        for (_, i) in candidates {
            let n = mesh.cells[i].nodes();
            let t = [n[0], n[1], n[2], n[3]];
            if t.iter().any(|v| touched.contains(v)) {
                continue;
            }
            let faces: Vec<[u32; 3]> = CellKind::Tetrahedron
                .faces()
                .iter()
                .map(|f| sorted3([t[f[0]], t[f[1]], t[f[2]]]))
                .collect();
            let on_boundary: Vec<bool> = faces.iter().map(|&f| is_boundary(f)).collect();
            let count = on_boundary.iter().filter(|&&b| b).count();
            let inner: Vec<u32> = t
                .iter()
                .copied()
                .filter(|&v| !on_surface[v as usize])
                .collect();
            if let [d] = inner[..] {
                // The inner node pressed against the boundary: every
                // tetrahedron of it standing on a boundary face goes, and the
                // node moves onto Ω_s, if the boundary stays a closed
                // manifold and every remaining cell of the node is valid and
                // better than the worst that went.
                if count != 1 || around.contains_key(&d) {
                    continue;
                }
                let mut group: Vec<usize> = Vec::new();
                let mut group_ok = true;
                for &c in node_cells.of(d) {
                    let cell = &mesh.cells[c as usize];
                    if cell.kind != CellKind::Tetrahedron {
                        continue;
                    }
                    let m = cell.nodes();
                    let opposite: Vec<u32> = m.iter().copied().filter(|&v| v != d).collect();
                    if is_boundary([opposite[0], opposite[1], opposite[2]]) {
                        if m.iter().any(|v| touched.contains(v)) {
                            group_ok = false;
                        }
                        group.push(c as usize);
                    }
                }
                if !group_ok || group.is_empty() {
                    continue;
                }
                let mut gone: Vec<[u32; 3]> = Vec::new();
                let mut inner_faces: HashMap<[u32; 3], u32> = HashMap::default();
                for &c in &group {
                    let m = mesh.cells[c].nodes();
                    for f in CellKind::Tetrahedron.faces() {
                        let key = sorted3([m[f[0]], m[f[1]], m[f[2]]]);
                        if key.contains(&d) {
                            *inner_faces.entry(key).or_insert(0) += 1;
                        } else {
                            gone.push(key);
                        }
                    }
                }
                let new: Vec<[u32; 3]> = inner_faces
                    .iter()
                    .filter(|&(_, &k)| k == 1)
                    .map(|(f, _)| *f)
                    .collect();
                let mut nodes: Vec<u32> = group
                    .iter()
                    .flat_map(|&c| mesh.cells[c].nodes().iter().copied())
                    .collect();
                nodes.sort_unstable();
                nodes.dedup();
                let manifold = nodes.iter().all(|&v| {
                    let mut fan: Vec<[u32; 3]> = around
                        .get(&v)
                        .map(|fs| fs.iter().filter(|f| !gone.contains(f)).copied().collect())
                        .unwrap_or_default();
                    fan.extend(new.iter().filter(|f| f.contains(&v)));
                    single_fan(v, &fan)
                });
                if !manifold {
                    continue;
                }
                let worst = group
                    .iter()
                    .map(|&c| {
                        let cell = &mesh.cells[c];
                        cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
                    })
                    .fold(f64::INFINITY, f64::min);
                // Where on Ω_s the node goes: its closest point, or (often
                // better for the cells it keeps) the surface point nearest
                // the centre of its new boundary fan, or halfway between.
                let old = mesh.points[d as usize];
                let ring: Vec<u32> = new
                    .iter()
                    .flat_map(|f| f.iter().copied())
                    .filter(|&v| v != d)
                    .collect();
                let centre = ring.iter().fold(nalgebra::Vector3::zeros(), |a, &v| {
                    a + mesh.points[v as usize].coords
                }) / ring.len().max(1) as f64;
                let closest = project(&old);
                let fan_centre = project(&Point::from(centre));
                let halfway = match (closest, fan_centre) {
                    (Some(a), Some(b)) => project(&nalgebra::center(&a, &b)),
                    _ => None,
                };
                let mut best: Option<(f64, Point)> = None;
                for target in [closest, fan_centre, halfway].into_iter().flatten() {
                    mesh.points[d as usize] = target;
                    let mut least = f64::INFINITY;
                    for &c in node_cells.of(d) {
                        let c = c as usize;
                        if group.contains(&c) {
                            continue;
                        }
                        let cell = &mesh.cells[c];
                        let pts = mesh.cell_points(cell);
                        let q = if crate::quality::jacobian::is_inverted(cell.kind, pts.points()) {
                            f64::NEG_INFINITY
                        } else {
                            cell_quality(cell.kind, pts.points(), options)
                        };
                        least = least.min(q);
                    }
                    if least > worst && best.is_none_or(|(b, _)| least > b) {
                        best = Some((least, target));
                    }
                }
                let Some((_, target)) = best else {
                    mesh.points[d as usize] = old;
                    continue;
                };
                mesh.points[d as usize] = target;
                for &c in &group {
                    remove[c] = true;
                }
                removed += group.len();
                on_surface[d as usize] = true;
                touched.extend(nodes);
                continue;
            }
            if !(2..=3).contains(&count) {
                continue;
            }
            // The boundary after the removal, around the tet's nodes: the
            // tet's boundary faces go, its inner faces come.
            let ok = t.iter().all(|&v| {
                let mut fan: Vec<[u32; 3]> = around
                    .get(&v)
                    .map(|fs| fs.iter().filter(|f| !faces.contains(f)).copied().collect())
                    .unwrap_or_default();
                for (f, &b) in faces.iter().zip(&on_boundary) {
                    if !b && f.contains(&v) {
                        fan.push(*f);
                    }
                }
                // A node left in no boundary face would be left in no cell
                // only if the tet were its last; that node goes (fan empty
                // and not used elsewhere) — refuse it, keep it simple.
                single_fan(v, &fan)
            });
            if !ok {
                continue;
            }
            remove[i] = true;
            removed += 1;
            touched.extend(t);
        }
        if removed == 0 {
            break;
        }
        let mut k = remove.iter();
        mesh.cells
            .retain(|_| !*k.next().expect("one flag per cell"));
        removed_total += removed;
    }
    removed_total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Cell;

    /// A nearly flat square split into two tetrahedra coned to an apex
    /// below, with the sliver on the square's four corners on top: the
    /// sliver's two upper faces are boundary faces.
    #[test]
    fn a_flat_boundary_sliver_is_peeled_and_the_boundary_stays_closed() {
        let p = Point::new;
        // Square a b c d in z = 0 (a sliver when split along both diagonals),
        // apex e below it.
        let points = vec![
            p(0.0, 0.0, 0.0),
            p(1.0, 0.0, 0.0),
            p(1.0, 1.0, 0.02),
            p(0.0, 1.0, 0.0),
            p(0.5, 0.5, -0.8),
        ];
        // Lower cells: the square split along b-d, coned to e (orientation:
        // positive volume checked below); the sliver a b c d on top.
        let mut cells = vec![Cell::tet([0, 1, 3, 4]), Cell::tet([1, 2, 3, 4])];
        let sliver = Cell::tet([0, 1, 2, 3]);
        cells.push(sliver);
        let mut mesh = VolumeMesh::new(points, cells);
        for c in &mut mesh.cells {
            let pts = mesh.points.clone();
            let n = c.nodes();
            let v = crate::fit::measure::tet_volume(&[
                pts[n[0] as usize],
                pts[n[1] as usize],
                pts[n[2] as usize],
                pts[n[3] as usize],
            ]);
            if v < 0.0 {
                c.nodes_mut().swap(0, 1);
            }
        }
        let mut on_surface = vec![true; 5];
        let project = |p: &Point| Some(*p);
        let removed =
            peel_boundary_slivers(&mut mesh, &mut on_surface, &FitOptions::default(), &project);
        assert_eq!(removed, 1);
        assert_eq!(mesh.cells.len(), 2);
        mesh.check_topology().expect("closed manifold boundary");
        // A good tetrahedron is never peeled.
        assert_eq!(
            peel_boundary_slivers(&mut mesh, &mut on_surface, &FitOptions::default(), &project),
            0
        );
    }
}

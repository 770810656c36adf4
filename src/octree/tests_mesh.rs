//! The Must-show checks of the octree mesher on whole meshes: conformity,
//! closed 2-manifold boundary, no hanging node, no inverted cell, budget.
//! The whole pipeline's report, warnings, cancellation and determinism are
//! tested through the public API in `tests/pipeline_mesh.rs`.

use super::assemble::{assemble, uses_centre, Assembled};
use super::lattice::{LatticePoint, LATTICE};
use super::refine::refine;
use super::removal::{convex_cell_meets_triangle, remove_outside_cells, RemovalRule};
use super::tree::Domain;
use super::Lattice;
use crate::mesh::CellKind;
use crate::quality::jacobian::corner_determinants;
use crate::roi::Roi;
use crate::roi::RoiSpec;
use crate::run::Progress;
use crate::shapes;
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;
use std::collections::HashMap;

fn mesh(surface: &TriangleSurface, rois: &[RoiSpec], budget: usize) -> (Assembled, usize) {
    let bvh = Bvh::build(surface);
    let rois: Vec<Roi> = rois
        .iter()
        .enumerate()
        .map(|(i, r)| Roi::from_spec(r, i).unwrap())
        .collect();
    let b = bvh.bounds();
    let domain = Domain {
        lattice: Lattice::new(b.min, b.max, false),
        surface: &bvh,
        rois: &rois,
    };
    let progress = Progress::silent();
    let refined = refine(
        &domain,
        budget,
        None,
        &crate::octree::surface_refine::RefinePlan::OFF,
        &uses_centre,
        &progress,
    )
    .unwrap();
    let mut assembled = assemble(&domain.lattice, &refined.finalized, &progress).unwrap();
    assert_eq!(assembled.mesh.points.len(), refined.node_count);
    let removed = remove_outside_cells(
        &mut assembled,
        &refined.finalized,
        &bvh,
        RemovalRule::Untouched,
        &progress,
    )
    .unwrap();
    assert!(assembled.mesh.points.len() <= refined.node_count);
    // Removal never drops a node unless it drops a cell.
    assert!(removed > 0 || assembled.mesh.points.len() == refined.node_count);
    (assembled, refined.node_count)
}

/// Every check of the Must-show list on one mesh; returns (boundary faces, interior faces).
fn check_conforming(a: &Assembled, name: &str) -> (usize, usize) {
    let m = &a.mesh;
    m.check_topology().unwrap();
    // 1. No face used more than twice.
    let uses = m.face_use();
    let over: Vec<_> = uses.iter().filter(|(_, &n)| n > 2).collect();
    assert!(
        over.is_empty(),
        "{name}: {} faces used > 2 times",
        over.len()
    );
    // 2. The faces used once form a closed 2-manifold: every edge of a
    //    boundary face lies in exactly two boundary faces.
    let boundary = m.boundary_faces();
    let mut edge_count: HashMap<(u32, u32), u32> = HashMap::new();
    for f in &boundary {
        for k in 0..f.len() {
            let (x, y) = (f[k], f[(k + 1) % f.len()]);
            *edge_count.entry((x.min(y), x.max(y))).or_insert(0) += 1;
        }
    }
    let bad: Vec<_> = edge_count.iter().filter(|(_, &n)| n != 2).collect();
    assert!(
        bad.is_empty(),
        "{name}: {} boundary edges not in exactly two boundary faces, e.g. {:?}",
        bad.len(),
        bad.first()
    );
    // 3. No hanging node: no node at a dyadic point strictly inside a cell
    //    edge or at the centre of a cell face it does not use.
    let node_at: HashMap<LatticePoint, u32> = a
        .lattice_points
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (p, i as u32)))
        .collect();
    let probe = |pts: &[LatticePoint], weights: &[u64], denom: u64| -> Option<LatticePoint> {
        let mut q = [0u32; 3];
        for axis in 0..3 {
            let s: u64 = pts
                .iter()
                .zip(weights)
                .map(|(p, w)| u64::from(p[axis]) * w)
                .sum();
            if !s.is_multiple_of(denom) {
                return None;
            }
            q[axis] = (s / denom) as u32;
        }
        Some(q)
    };
    let mut hanging = 0;
    for cell in &m.cells {
        let lp: Vec<Option<LatticePoint>> = cell
            .nodes()
            .iter()
            .map(|&n| a.lattice_points[n as usize])
            .collect();
        for e in cell.kind.edges() {
            let (Some(p), Some(q)) = (lp[e[0]], lp[e[1]]) else {
                continue;
            };
            for (wp, wq) in [(1, 3), (2, 2), (3, 1)] {
                if let Some(x) = probe(&[p, q], &[wp, wq], 4) {
                    if node_at.contains_key(&x) {
                        hanging += 1;
                    }
                }
            }
        }
        for f in cell.kind.faces() {
            let pts: Option<Vec<LatticePoint>> = f.iter().map(|&l| lp[l]).collect();
            let Some(pts) = pts else { continue };
            let w = vec![1u64; pts.len()];
            if let Some(x) = probe(&pts, &w, pts.len() as u64) {
                if node_at.contains_key(&x) {
                    hanging += 1;
                }
            }
        }
    }
    assert_eq!(hanging, 0, "{name}: hanging nodes");
    // 4. No inverted cell: det J > 0 at every corner.
    let inverted = m
        .cells
        .iter()
        .filter(|c| corner_determinants(c.kind, m.cell_points(c).points()).min() <= 0.0)
        .count();
    assert_eq!(inverted, 0, "{name}: inverted cells");
    // 5. No orphan node.
    let mut used = vec![false; m.points.len()];
    for c in &m.cells {
        for &n in c.nodes() {
            used[n as usize] = true;
        }
    }
    assert!(used.iter().all(|&u| u), "{name}: orphan nodes");
    let interior = uses.values().filter(|&&n| n == 2).count();
    (boundary.len(), interior)
}

fn ball_roi() -> RoiSpec {
    RoiSpec::Sphere {
        centre: [0.3, 0.2, 0.1],
        radius: 0.35,
    }
}

#[test]
fn sphere_with_a_ball_roi_is_conforming_and_uses_the_budget() {
    let s = shapes::star_sphere([0.0; 3], 1.0);
    for budget in [2_000, 9_000] {
        let (a, planned) = mesh(&s, &[ball_roi()], budget);
        let (boundary, interior) = check_conforming(&a, "sphere");
        assert!(boundary > 100 && interior > 1000);
        assert!(a.mesh.points.len() <= planned && planned <= budget);
        assert!(
            a.mesh.points.len() as f64 >= 0.85 * budget as f64,
            "{}",
            a.mesh.points.len()
        );
        // Transitions produced mixed cells (prisms only occur for some patterns).
        let kinds = a.mesh.count_by_kind();
        for (kind, n) in kinds {
            assert!(kind == CellKind::Prism || n > 0, "{kinds:?}");
        }
    }
}

#[test]
fn torus_with_a_capsule_roi_is_conforming() {
    let s = shapes::torus_48x24(1.0, 0.35);
    let roi = RoiSpec::Capsule {
        a: [1.0, 0.0, 0.6],
        b: [0.9, 0.2, -0.1],
        radius: 0.2,
    };
    let (a, _) = mesh(&s, &[roi], 8_000);
    check_conforming(&a, "torus");
    assert!(a.mesh.points.len() <= 8_000 && a.mesh.points.len() >= 6_800);
}

#[test]
fn two_disjoint_bodies_with_a_box_roi_are_conforming() {
    let s = shapes::two_star_spheres();
    let roi = RoiSpec::Box {
        min: [-2.0, -0.5, -0.5],
        max: [-1.0, 0.5, 0.5],
    };
    let (a, _) = mesh(&s, &[roi], 7_000);
    check_conforming(&a, "two spheres");
    // Both bodies are meshed: nodes on both sides of the gap.
    assert!(a.mesh.points.iter().any(|p| p.x < -1.0));
    assert!(a.mesh.points.iter().any(|p| p.x > 1.0));
}

#[test]
fn thin_plate_and_folded_phantom_are_conforming() {
    let plate = shapes::box_surface(
        crate::mesh::Point::from([0.0, 0.0, 0.0]),
        crate::mesh::Point::from([4.0, 3.0, 0.07]),
    );
    let roi = RoiSpec::Sphere {
        centre: [1.0, 1.0, 0.0],
        radius: 0.5,
    };
    let (a, _) = mesh(&plate, &[roi], 6_000);
    check_conforming(&a, "plate");
    let phantom = shapes::folded_star_phantom();
    let rois = [
        RoiSpec::Capsule {
            a: [0.0, 0.0, 1.2],
            b: [0.2, 0.1, 0.2],
            radius: 0.15,
        },
        RoiSpec::Box {
            min: [-1.0, -0.4, -0.3],
            max: [-0.5, 0.3, 0.2],
        },
    ];
    let (a, _) = mesh(&phantom, &rois, 12_000);
    check_conforming(&a, "phantom");
    assert!(a.mesh.points.len() <= 12_000 && a.mesh.points.len() >= 10_200);
}

#[test]
fn mesh_volume_is_the_volume_of_the_kept_octants() {
    // The templates tile each octant exactly: the cell volumes add up to the
    // leaves' volume, whatever their transitions.
    let s = shapes::star_sphere([0.0; 3], 1.0);
    let bvh = Bvh::build(&s);
    let b = bvh.bounds();
    let rois = [Roi::from_spec(&ball_roi(), 0).unwrap()];
    let domain = Domain {
        lattice: Lattice::new(b.min, b.max, false),
        surface: &bvh,
        rois: &rois,
    };
    let p = Progress::silent();
    let refined = refine(
        &domain,
        5_000,
        None,
        &crate::octree::surface_refine::RefinePlan::OFF,
        &uses_centre,
        &p,
    )
    .unwrap();
    let a = assemble(&domain.lattice, &refined.finalized, &p).unwrap();
    let cells: f64 = a
        .mesh
        .cells
        .iter()
        .map(|c| crate::quality::volume::cell_volume(c.kind, a.mesh.cell_points(c).points()))
        .sum();
    let leaves: f64 = refined
        .finalized
        .leaves
        .iter()
        .map(|(o, _)| domain.lattice.octant_extent(o.level).product())
        .sum();
    assert!(
        (cells - leaves).abs() < 1e-9 * leaves,
        "{cells} vs {leaves}"
    );
    // The ball's volume is inside, and the leaves overshoot it only by the boundary layer.
    assert!(leaves > 4.0 / 3.0 * std::f64::consts::PI * 0.97);
    let _ = LATTICE;
}

#[test]
fn convex_cell_triangle_test_agrees_with_simple_cases() {
    use nalgebra::Vector3;
    let p = |x: f64, y: f64, z: f64| crate::mesh::Point::new(x, y, z);
    let tet = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)];
    let v = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
    // Through the tetrahedron.
    assert!(convex_cell_meets_triangle(
        CellKind::Tetrahedron,
        &tet,
        &[v(0.1, 0.1, -1.), v(0.1, 0.1, 2.), v(2., 2., 0.1)]
    ));
    // Beyond the slanted face x + y + z = 1: only that face's normal separates.
    assert!(!convex_cell_meets_triangle(
        CellKind::Tetrahedron,
        &tet,
        &[v(0.5, 0.5, 0.1), v(0.9, 0.3, 0.1), v(0.4, 0.4, 0.4)]
    ));
    // Inside the bounding box of the tetrahedron but outside it: the AABB test alone would keep it.
    assert!(!convex_cell_meets_triangle(
        CellKind::Tetrahedron,
        &tet,
        &[v(0.9, 0.9, 0.9), v(0.8, 0.9, 0.9), v(0.9, 0.8, 0.9)]
    ));
}

//! The Must-show checks of the octree mesher on whole meshes: conformity,
//! closed 2-manifold boundary, no hanging node, no inverted cell, budget,
//! determinism, cancellation.

use super::assemble::{assemble, uses_centre, Assembled};
use super::lattice::{LatticePoint, LATTICE};
use super::refine::refine;
use super::removal::{convex_cell_meets_triangle, remove_outside_cells, RemovalRule};
use super::test_shapes;
use super::tree::Domain;
use super::Lattice;
use crate::mesh::{CellKind, Region};
use crate::pipeline::mesh::run_mesh;
use crate::pipeline::{CancelToken, MeshOptions, MeshRequest, PipelineError, Progress, RoiSpec};
use crate::quality::jacobian::corner_determinants;
use crate::roi::Roi;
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
    let s = test_shapes::sphere([0.0; 3], 1.0);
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
    let s = test_shapes::torus(1.0, 0.35);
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
    let s = test_shapes::two_spheres();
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
    let plate = test_shapes::cuboid([0.0, 0.0, 0.0], [4.0, 3.0, 0.07]);
    let roi = RoiSpec::Sphere {
        centre: [1.0, 1.0, 0.0],
        radius: 0.5,
    };
    let (a, _) = mesh(&plate, &[roi], 6_000);
    check_conforming(&a, "plate");
    let phantom = test_shapes::folded_phantom();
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
    let s = test_shapes::sphere([0.0; 3], 1.0);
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

/// A request for the octree stages alone (the fitted pipeline is tested in
/// `pipeline::mesh`).
fn request(surface: TriangleSurface, rois: Vec<RoiSpec>, budget: usize) -> MeshRequest {
    MeshRequest {
        surface: crate::surface::validate(surface).expect("a valid test surface"),
        rois,
        node_budget: budget,
        options: MeshOptions {
            fit: None,
            ..MeshOptions::default()
        },
    }
}

#[test]
fn pipeline_reports_stages_types_roi_share_and_tags_roi_cells() {
    let s = test_shapes::sphere([0.0; 3], 1.0);
    let out = run_mesh(&request(s, vec![ball_roi()], 6_000), &Progress::silent()).unwrap();
    let r = &out.report;
    assert_eq!(r.nodes, out.mesh.points.len());
    assert!(r.nodes <= 6_000 && r.budget_used >= 0.85);
    let names: Vec<&str> = r.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "surface",
            "background",
            "refinement",
            "transitions",
            "removal"
        ]
    );
    // Like the thesis (3111 → 3046 nodes), removal takes a few nodes off.
    assert!(r.removed_cells > 0);
    assert!(r.stages[4].nodes < r.stages[3].nodes);
    assert_eq!(
        r.by_type.values().map(|t| t.count).sum::<usize>(),
        r.elements
    );
    let share: f64 = r.by_type.values().map(|t| t.volume_fraction).sum();
    assert!((share - 1.0).abs() < 1e-9);
    assert_eq!(r.invalid_elements, 0);
    assert!(
        r.roi_node_share > 0.3 && r.roi_node_share < 1.0,
        "{}",
        r.roi_node_share
    );
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    // RoI cells are the finest cells of the mesh.
    let size = |c: &crate::mesh::Cell| {
        let pts = out.mesh.cell_points(c);
        let p = pts.points();
        p.iter().map(|q| (q - p[0]).norm()).fold(0.0, f64::max)
    };
    let roi_hex_max = out
        .mesh
        .cells
        .iter()
        .filter(|c| c.tags.region == Region::Roi && c.kind == CellKind::Hexahedron)
        .map(size)
        .fold(0.0, f64::max);
    let rest_hex_min = out
        .mesh
        .cells
        .iter()
        .filter(|c| c.tags.region == Region::Rest && c.kind == CellKind::Hexahedron)
        .map(size)
        .fold(f64::INFINITY, f64::min);
    assert!(
        roi_hex_max <= rest_hex_min * 1.0001,
        "{roi_hex_max} > {rest_hex_min}"
    );
    assert!(out.mesh.cells.iter().any(|c| c.tags.on_boundary));
    // The fast boundary marking agrees with the mesh model's own.
    let mut reference = out.mesh.clone();
    reference.mark_boundary();
    assert_eq!(reference, out.mesh);
    // The report round-trips through JSON.
    let json = serde_json::to_string(r).unwrap();
    let back: crate::pipeline::mesh::MeshReport = serde_json::from_str(&json).unwrap();
    assert_eq!(back.nodes, r.nodes);
}

#[test]
fn a_roi_outside_the_domain_gives_a_warning() {
    let s = test_shapes::sphere([0.0; 3], 1.0);
    let far = RoiSpec::Sphere {
        centre: [5.0, 5.0, 5.0],
        radius: 0.5,
    };
    // In the bounding box but outside the ball: the corner region.
    let corner = RoiSpec::Box {
        min: [0.8, 0.8, 0.8],
        max: [1.0, 1.0, 1.0],
    };
    let out = run_mesh(
        &request(s, vec![ball_roi(), far, corner], 4_000),
        &Progress::silent(),
    )
    .unwrap();
    let w = &out.report.warnings;
    assert_eq!(w.len(), 2, "{w:?}");
    assert!(w[0].contains("region of interest 1"), "{w:?}");
    assert!(w[1].contains("region of interest 2"), "{w:?}");
}

#[test]
fn budget_too_small_names_the_minimum() {
    let s = test_shapes::sphere([0.0; 3], 1.0);
    let err = run_mesh(
        &request(s.clone(), vec![ball_roi()], 50),
        &Progress::silent(),
    )
    .unwrap_err();
    let PipelineError::BudgetTooSmall { budget, minimum } = err else {
        panic!("{err:?}")
    };
    assert_eq!(budget, 50);
    // The minimum itself is accepted and gives exactly that many nodes or fewer.
    let out = run_mesh(&request(s, vec![ball_roi()], minimum), &Progress::silent()).unwrap();
    assert!(out.report.nodes <= minimum && out.report.nodes as f64 >= 0.95 * minimum as f64);
}

#[test]
fn cancellation_inside_a_stage_returns_cancelled() {
    let s = test_shapes::folded_phantom();
    let token = CancelToken::new();
    let t = token.clone();
    let stages = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let seen = stages.clone();
    // Cancel as soon as the refinement stage reports: the stage must stop itself.
    let progress = Progress::new(
        move |stage, _| {
            seen.lock().unwrap().push(stage.to_string());
            if stage == "refinement" {
                t.cancel();
            }
        },
        token,
    );
    let err = run_mesh(&request(s, vec![ball_roi()], 200_000), &progress).unwrap_err();
    assert!(matches!(err, PipelineError::Cancelled), "{err:?}");
    let seen = stages.lock().unwrap();
    assert!(!seen.contains(&"transitions".to_string()), "{seen:?}");
}

#[test]
fn same_mesh_whatever_the_thread_count() {
    let s = test_shapes::folded_phantom();
    let go = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                run_mesh(
                    &request(s.clone(), vec![ball_roi()], 10_000),
                    &Progress::silent(),
                )
                .unwrap()
            })
    };
    let a = go(1);
    let b = go(2);
    assert_eq!(a.mesh, b.mesh);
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

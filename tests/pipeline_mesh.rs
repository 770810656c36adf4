//! The whole octree pipeline through the public API (`run_mesh` without the
//! fitting): its report, warnings, budget errors, cancellation and
//! determinism. Moved from the octree's unit tests, which test the stages.

use roimesh::pipeline::mesh::{run_mesh, MeshReport};
use roimesh::pipeline::{CancelToken, MeshOptions, MeshRequest, PipelineError, Progress, RoiSpec};
use roimesh::shapes;
use roimesh::surface::TriangleSurface;
use roimesh::{CellKind, Region};

fn ball_roi() -> RoiSpec {
    RoiSpec::Sphere {
        centre: [0.3, 0.2, 0.1],
        radius: 0.35,
    }
}

/// A request for the octree stages alone (the fitted pipeline is tested in
/// `pipeline::mesh`).
fn request(surface: TriangleSurface, rois: Vec<RoiSpec>, budget: usize) -> MeshRequest {
    MeshRequest {
        surface: roimesh::surface::validate(surface).expect("a valid test surface"),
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
    let s = shapes::star_sphere([0.0; 3], 1.0);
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
    let size = |c: &roimesh::Cell| {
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
    let back: MeshReport = serde_json::from_str(&json).unwrap();
    assert_eq!(back.nodes, r.nodes);
}

#[test]
fn a_roi_outside_the_domain_gives_a_warning() {
    let s = shapes::star_sphere([0.0; 3], 1.0);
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
    let s = shapes::star_sphere([0.0; 3], 1.0);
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
    let s = shapes::folded_star_phantom();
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
    let s = shapes::folded_star_phantom();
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

//! The fitting stage on shapes built in code (issue 4, "must show").

use super::passes::hold_back::hold_back;
use super::passes::release::release_tangles;
use super::topology::node_neighbours;
use super::*;
use crate::mesh::Point;
use crate::quality::jacobian::corner_determinants;
use crate::shapes;
use crate::shapes::implicit::{self, Shape};
use nalgebra::Vector3;

struct Limits {
    hausdorff: f64,
    volume: f64,
}

/// The quality floor a test holds the output to: the issue's target (scaled
/// Jacobian ≥ 0.2, tetrahedron ARC ≤ 20) where the stage reaches it, and the
/// measured value as a regression floor where it does not yet (see the report).
struct Floor {
    min_scaled_jacobian: f64,
    max_tet_aspect_ratio: f64,
}

const TARGET: Floor = Floor {
    min_scaled_jacobian: 0.2,
    max_tet_aspect_ratio: 20.0,
};

const SMOOTH: Limits = Limits {
    hausdorff: 0.01,
    volume: 0.03,
};

/// Fits the lattice of spacing `h` around `shape` and checks every promise of
/// the stage; returns the report for shape-specific checks.
fn fit_and_check(
    shape: &Shape,
    h: f64,
    strategy: FitStrategy,
    limits: Option<Limits>,
    floor: Floor,
) -> FitReport {
    let mesh = shapes::lattice_around(shape, h);
    let nodes = mesh.points.len();
    let options = FitOptions {
        strategy,
        ..FitOptions::default()
    };
    let (mesh, report) = fit_to_surface(mesh, &shape.surface, &options, &Progress::silent())
        .unwrap_or_else(|e| panic!("{strategy:?} on {nodes} nodes failed: {e}"));
    let summary = serde_json::to_string(&report).unwrap();
    let min_sj = report
        .after
        .iter()
        .map(|k| k.min_scaled_jacobian)
        .fold(f64::INFINITY, f64::min);
    let worst_tet_arc = report
        .after
        .iter()
        .filter(|k| k.kind == crate::mesh::CellKind::Tetrahedron)
        .map(|k| k.worst_aspect_ratio)
        .fold(1.0, f64::max);
    // Shown with --nocapture: the figures the floors below were set from.
    eprintln!(
        "fit {strategy:?}: {} nodes, min scaled Jacobian {min_sj:.4}, worst tet ARC {worst_tet_arc:.2}, Hausdorff {:.4}, volume {:+.4}, {:.2} s",
        report.nodes, report.hausdorff_relative, report.volume_error, report.seconds
    );
    // Conforming: no face used more than twice, the boundary closed.
    let uses = mesh.face_use();
    assert!(uses.values().all(|&u| u <= 2), "a face is used three times");
    assert_eq!(
        mesh.non_manifold_boundary_edges(),
        0,
        "the boundary is not closed 2-manifold"
    );
    assert_eq!(
        mesh.non_manifold_boundary_nodes(),
        0,
        "boundary sheets meet at a node"
    );
    // No inverted cell by corner det J, scaled Jacobian and ARC targets.
    for cell in &mesh.cells {
        let cp = mesh.cell_points(cell);
        assert!(
            corner_determinants(cell.kind, cp.points()).min() > 0.0,
            "{summary}"
        );
    }
    for row in &report.after {
        assert_eq!(row.inverted, 0, "{summary}");
        assert!(
            row.min_scaled_jacobian >= floor.min_scaled_jacobian,
            "{:?}: {summary}",
            row.kind
        );
        if row.kind == crate::mesh::CellKind::Tetrahedron {
            assert!(
                row.worst_aspect_ratio <= floor.max_tet_aspect_ratio,
                "{summary}"
            );
        }
    }
    assert!(report.boundary_to_surface.max_relative <= 1e-3, "{summary}");
    if let Some(limits) = limits {
        assert!(report.hausdorff_relative <= limits.hausdorff, "{summary}");
        assert!(report.volume_error.abs() <= limits.volume, "{summary}");
    }
    eprintln!("{strategy:?} on {nodes} input nodes: {summary}");
    report
}

fn centre() -> Point {
    Point::new(0.3, -0.2, 0.1)
}

#[test]
fn damped_projection_fits_a_sphere_grid() {
    let shape = implicit::sphere(centre(), 1.0);
    let report = fit_and_check(
        &shape,
        1.0 / 13.0,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
        // Measured 0.226.
        TARGET,
    );
    assert!(report.nodes > 10_000);
}

#[test]
fn damped_projection_fits_a_torus() {
    let shape = implicit::torus(centre(), 1.0, 0.4, 96);
    // Measured 0.226.
    fit_and_check(
        &shape,
        0.07,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
        TARGET,
    );
}

#[test]
fn damped_projection_fits_two_bodies() {
    let shape = implicit::union(
        implicit::sphere(Point::new(-0.8, 0.0, 0.0), 0.7),
        implicit::sphere(Point::new(0.7, 0.3, 0.1), 0.5),
    );
    let report = fit_and_check(
        &shape,
        0.06,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
        TARGET,
    );
    assert!(report.nodes > 10_000);
}

#[test]
fn an_inward_oriented_surface_fits_the_same() {
    let mut shape = implicit::sphere(centre(), 1.0);
    for t in &mut shape.surface.triangles {
        t.swap(1, 2);
    }
    fit_and_check(
        &shape,
        0.1,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
        TARGET,
    );
}

#[test]
fn options_read_from_json_and_bad_ones_are_refused() {
    let options: FitOptions =
        serde_json::from_str(r#"{"strategy": "relaxation", "max_steps": 8}"#).unwrap();
    assert_eq!(options.strategy, FitStrategy::Relaxation);
    assert_eq!(options.max_steps, 8);
    assert!(serde_json::from_str::<FitOptions>(r#"{"strategy": "magic"}"#).is_err());
    let shape = implicit::sphere(centre(), 1.0);
    let mesh = shapes::lattice_around(&shape, 0.4);
    let bad = FitOptions {
        max_steps: 0,
        ..FitOptions::default()
    };
    let err = fit_to_surface(mesh.clone(), &shape.surface, &bad, &Progress::silent()).unwrap_err();
    assert!(err.to_string().contains("max_steps"), "{err}");
    let empty = crate::surface::TriangleSurface::default();
    let err =
        fit_to_surface(mesh, &empty, &FitOptions::default(), &Progress::silent()).unwrap_err();
    assert_eq!(err, FitError::EmptySurface);
}

#[test]
fn a_cancelled_job_stops() {
    let shape = implicit::sphere(centre(), 1.0);
    let mesh = shapes::lattice_around(&shape, 0.2);
    let token = crate::run::CancelToken::new();
    token.cancel();
    let progress = Progress::new(|_, _| {}, token);
    let err = fit_to_surface(mesh, &shape.surface, &FitOptions::default(), &progress).unwrap_err();
    assert_eq!(err, FitError::Cancelled);
}
#[test]
fn damped_projection_fits_a_thin_tilted_plate() {
    // 2.7 cells thick; sharp edges, so no smooth-shape limits, but every
    // boundary node on it and the mesh valid.
    let shape = implicit::plate(centre(), Vector3::new(1.0, 0.7, 0.06), 0.3, 0.2, 8);
    // Measured 0.214.
    let report = fit_and_check(&shape, 0.045, FitStrategy::DampedProjection, None, TARGET);
    assert!(report.hausdorff_relative <= 0.03, "{report:?}");
    assert!(report.volume_error.abs() <= 0.06, "{report:?}");
}

#[test]
fn damped_projection_fits_a_folded_phantom() {
    let shape = implicit::folded_phantom(centre(), 1.0);
    // Measured 0.2225, ARC 4.32 (0.033 and 32.8 before the targets were
    // spread on Ω_s and untangling stopped inverting cells to lift others).
    let floor = TARGET;
    fit_and_check(
        &shape,
        1.0 / 13.0,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
        floor,
    );
}

#[test]
fn projection_and_relaxation_give_valid_meshes_too() {
    let shape = implicit::sphere(centre(), 1.0);
    // Measured 0.241 (relaxation) and 0.230 (projection).
    for strategy in [FitStrategy::Relaxation, FitStrategy::Projection] {
        let report = fit_and_check(&shape, 0.1, strategy, Some(SMOOTH), TARGET);
        if strategy == FitStrategy::Relaxation {
            let stats = report.relaxation.expect("relaxation statistics");
            assert_eq!(stats.steps, FitOptions::default().max_steps);
            assert!(stats.cg_iterations > 0);
        }
    }
}

#[test]
fn hold_back_returns_a_tangle_towards_the_valid_mesh() {
    // A lattice block split into tetrahedra, one inner node pushed through
    // its neighbours: the prepared positions are valid, the moved ones not.
    let prepared = prepare(shapes::lattice_block(8, 8, 8)).unwrap();
    let mut mesh = prepared.mesh;
    let valid = mesh.points.clone();
    let inner = (0..mesh.points.len())
        .find(|&v| {
            let p = mesh.points[v];
            (0..3).all(|a| p[a] > 3.5 && p[a] < 4.5)
        })
        .expect("an inner node");
    mesh.points[inner] += Vector3::new(1.7, 0.3, 0.2);
    // and a second tangle elsewhere, so regions are handled one at a time
    let other = (0..mesh.points.len())
        .find(|&v| {
            let p = mesh.points[v];
            p.x > 1.5 && p.x < 2.5 && p.y > 1.5 && p.y < 2.5 && p.z > 5.5 && p.z < 6.5
        })
        .expect("a second inner node");
    mesh.points[other] -= Vector3::new(0.0, 0.0, 1.4);
    assert!(!report::inverted_cells(&mesh).is_empty());
    let held = hold_back(
        &mut mesh,
        &valid,
        &FitOptions::default(),
        &Progress::silent(),
    )
    .unwrap();
    assert!(report::inverted_cells(&mesh).is_empty());
    assert!(held.nodes > 0);
    assert!(
        held.nodes < mesh.points.len(),
        "held back locally: {held:?}"
    );
    assert_eq!(held.boundary_nodes, 0);
    assert!(held.min_fraction_kept < 1.0);
    // Nodes far from both tangles keep their positions.
    let far = (0..mesh.points.len())
        .find(|&v| mesh.points[v].x < 0.5 && mesh.points[v].y > 7.5 && mesh.points[v].z < 0.5)
        .unwrap();
    assert_eq!(mesh.points[far], valid[far]);
}

#[test]
fn spread_targets_stay_on_the_surface_and_crowd_less() {
    // Closest points of the staircase around the phantom's folds crowd on
    // their ridges; spreading keeps every target on Ω_s and lifts the
    // shortest boundary edge relative to the mean (measured 0.180 → 0.637).
    let shape = implicit::folded_phantom(centre(), 1.0);
    let mut mesh = shapes::lattice_around(&shape, 1.0 / 13.0);
    mesh.mark_boundary();
    let index = Bvh::build(&shape.surface);
    let mut targets = project_boundary(&mesh, &index).unwrap();
    let shortest_over_mean = |targets: &[(u32, Point)]| {
        let mut at = vec![None; mesh.points.len()];
        for &(n, p) in targets {
            at[n as usize] = Some(p);
        }
        let mut lengths = Vec::new();
        for face in mesh.boundary_faces() {
            for i in 0..face.len() {
                let (a, b) = (face[i] as usize, face[(i + 1) % face.len()] as usize);
                lengths.push((at[a].unwrap() - at[b].unwrap()).norm());
            }
        }
        let mean = lengths.iter().sum::<f64>() / lengths.len() as f64;
        lengths.iter().copied().fold(f64::INFINITY, f64::min) / mean
    };
    let before = shortest_over_mean(&targets);
    spread_targets(
        &mesh.boundary_neighbours(),
        &mut targets,
        &index,
        TARGET_SPREAD_PASSES,
    );
    let after = shortest_over_mean(&targets);
    eprintln!("shortest boundary edge / mean: {before:.3} → {after:.3}");
    assert!(after > 3.0 * before, "{before} → {after}");
    for &(n, p) in &targets {
        let c = index.closest_point(&p).unwrap();
        assert!(c.2 < 1e-9, "target of node {n} off the surface by {}", c.2);
    }
}

#[test]
fn released_tangles_untangle_within_the_leash() {
    // A fitted phantom, then one boundary node pushed along the surface
    // across its neighbours: its cells invert. Released, they untangle, and
    // no node goes farther from Ω_s than the leash (0.3 of a mean edge).
    let shape = implicit::folded_phantom(centre(), 1.0);
    let h = 0.2;
    let prepared = prepare(shapes::lattice_around(&shape, h)).unwrap();
    let mut mesh = prepared.mesh;
    let index = Bvh::build(&shape.surface);
    let options = FitOptions {
        strategy: FitStrategy::Projection,
        ..FitOptions::default()
    };
    for (n, p) in project_boundary(&mesh, &index).unwrap() {
        mesh.points[n as usize] = p;
    }
    clear_inner_nodes(&mut mesh, &shape.surface, &index);
    untangle::improve(
        &mut mesh,
        &shape.surface,
        &index,
        &options,
        &Progress::silent(),
    )
    .unwrap();
    assert!(report::inverted_cells(&mesh).is_empty());
    mesh.mark_boundary();
    let node = mesh.boundary_nodes[mesh.boundary_nodes.len() / 2] as usize;
    let neighbours = node_neighbours(&mesh);
    let far = neighbours[node]
        .iter()
        .copied()
        .max_by(|&a, &b| {
            let d = |w: u32| (mesh.points[w as usize] - mesh.points[node]).norm();
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let pushed = mesh.points[node] + (mesh.points[far as usize] - mesh.points[node]) * 1.6;
    mesh.points[node] = index.closest_point(&pushed).unwrap().0;
    let tangled = report::inverted_cells(&mesh).len();
    assert!(tangled > 0, "the push must invert a cell");
    let (_, released) = release_tangles(
        &mut mesh,
        &shape.surface,
        &index,
        &options,
        &Progress::silent(),
    )
    .unwrap();
    eprintln!("{tangled} inverted → released {released:?}");
    assert!(report::inverted_cells(&mesh).is_empty(), "{released:?}");
    assert!(released.rings >= 1 && released.boundary_nodes > 0);
    assert!(released.off_surface <= released.boundary_nodes);
    for &n in &mesh.boundary_nodes {
        let d = index.closest_point(&mesh.points[n as usize]).unwrap().2;
        assert!(d <= 0.3 * 2.0 * h, "node {n} is {d} off the surface");
    }
}

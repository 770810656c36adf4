//! The fitting stage on shapes built in code (issue 4, "must show").

use super::testing::{self, Shape};
use super::*;
use crate::mesh::Point;
use crate::quality::jacobian::corner_determinants;

struct Limits {
    hausdorff: f64,
    volume: f64,
}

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
) -> FitReport {
    let mesh = testing::lattice_around(shape, h);
    let nodes = mesh.points.len();
    let options = FitOptions {
        strategy,
        ..FitOptions::default()
    };
    let (mesh, report) = fit_to_surface(mesh, &shape.surface, &options, &Progress::silent())
        .unwrap_or_else(|e| panic!("{strategy:?} on {nodes} nodes failed: {e}"));
    let summary = serde_json::to_string(&report).unwrap();
    // Conforming: no face used more than twice, the boundary closed.
    let uses = mesh.face_use();
    assert!(uses.values().all(|&u| u <= 2), "a face is used three times");
    let mut edge_uses: std::collections::HashMap<(u32, u32), u32> = Default::default();
    for f in mesh.boundary_faces() {
        for i in 0..f.len() {
            let (a, b) = (f[i], f[(i + 1) % f.len()]);
            *edge_uses.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    assert!(
        edge_uses.values().all(|&u| u == 2),
        "the boundary is not closed 2-manifold"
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
        assert!(row.min_scaled_jacobian >= 0.2, "{:?}: {summary}", row.kind);
        if row.kind == crate::mesh::CellKind::Tetrahedron {
            assert!(row.worst_aspect_ratio <= 20.0, "{summary}");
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
    let shape = testing::sphere(centre(), 1.0);
    let report = fit_and_check(
        &shape,
        1.0 / 13.0,
        FitStrategy::DampedProjection,
        Some(SMOOTH),
    );
    assert!(report.nodes > 10_000);
}

#[test]
fn damped_projection_fits_a_torus() {
    let shape = testing::torus(centre(), 1.0, 0.4, 96);
    fit_and_check(&shape, 0.07, FitStrategy::DampedProjection, Some(SMOOTH));
}

#[test]
fn damped_projection_fits_two_bodies() {
    let shape = testing::union(
        testing::sphere(Point::new(-0.8, 0.0, 0.0), 0.7),
        testing::sphere(Point::new(0.7, 0.3, 0.1), 0.5),
    );
    let report = fit_and_check(&shape, 0.06, FitStrategy::DampedProjection, Some(SMOOTH));
    assert!(report.nodes > 10_000);
}

#[test]
fn an_inward_oriented_surface_fits_the_same() {
    let mut shape = testing::sphere(centre(), 1.0);
    for t in &mut shape.surface.triangles {
        t.swap(1, 2);
    }
    fit_and_check(&shape, 0.1, FitStrategy::DampedProjection, Some(SMOOTH));
}

#[test]
fn options_read_from_json_and_bad_ones_are_refused() {
    let options: FitOptions =
        serde_json::from_str(r#"{"strategy": "relaxation", "max_steps": 8}"#).unwrap();
    assert_eq!(options.strategy, FitStrategy::Relaxation);
    assert_eq!(options.max_steps, 8);
    assert!(serde_json::from_str::<FitOptions>(r#"{"strategy": "magic"}"#).is_err());
    let shape = testing::sphere(centre(), 1.0);
    let mesh = testing::lattice_around(&shape, 0.4);
    let bad = FitOptions {
        max_steps: 0,
        ..FitOptions::default()
    };
    let err = fit_to_surface(mesh.clone(), &shape.surface, &bad, &Progress::silent()).unwrap_err();
    assert!(err.to_string().contains("max_steps"), "{err}");
    let empty = crate::surface::TriangleSurface::default();
    let err =
        fit_to_surface(mesh, &empty, &FitOptions::default(), &Progress::silent()).unwrap_err();
    assert_eq!(err.code(), "invalid_surface");
}

#[test]
fn a_cancelled_job_stops() {
    let shape = testing::sphere(centre(), 1.0);
    let mesh = testing::lattice_around(&shape, 0.2);
    let token = crate::pipeline::CancelToken::new();
    token.cancel();
    let progress = Progress::new(|_, _| {}, token);
    let err = fit_to_surface(mesh, &shape.surface, &FitOptions::default(), &progress).unwrap_err();
    assert_eq!(err.code(), "cancelled");
}

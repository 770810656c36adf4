//! Surface-fitting benchmark (issue 4): the three strategies on the cortex.
//!
//! Run: `cargo bench --bench fit`. Reads `cortex.off` and `cortex_roi.off`
//! from `$ROIMESH_DATA`, else from the first of `../shared/data`,
//! `../../shared/data`, `/work/shared/data` that exists, and says so when it
//! finds none. For each node budget it meshes the cortex with its RoI
//! (octree, balance, transitions) once, then fits that mesh with each
//! strategy and prints: time, mean and worst ARC per type, minimum scaled
//! Jacobian, two-sided Hausdorff distance and volume error over Ω_s, and the
//! share of nodes inside the RoI after fitting. `ROIMESH_FIT_BUDGETS=3700,17000`
//! picks the budgets, `ROIMESH_SURFACE_SHARE` the surface-feature refinement's
//! share of the budget (default: the fitted default; 0 turns it off).

use roimesh::fit::{fit_to_surface, FitOptions, FitReport, FitStrategy};
use roimesh::mesh::{Point, VolumeMesh};
use roimesh::pipeline::mesh::run_mesh;
use roimesh::pipeline::{MeshOptions, MeshRequest, Progress, RoiSpec};
use roimesh::surface::{read_surface, validate, TriangleSurface};
use std::path::PathBuf;
use std::time::Instant;

fn data_dir() -> Option<PathBuf> {
    if let Ok(d) = std::env::var("ROIMESH_DATA") {
        return Some(PathBuf::from(d));
    }
    ["../shared/data", "../../shared/data", "/work/shared/data"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.join("cortex.off").exists())
}

/// Inside a convex closed surface: behind every face plane (either orientation).
fn inside_convex(roi: &TriangleSurface, p: &Point) -> bool {
    let n = roi.vertices.len() as f64;
    let centre = roi
        .vertices
        .iter()
        .fold(nalgebra::Vector3::zeros(), |s, v| s + v.coords)
        / n;
    (0..roi.triangles.len()).all(|t| {
        let [a, b, c] = roi.triangle(t);
        let mut normal = (b - a).cross(&(c - a));
        if normal.dot(&(a.coords - centre)) < 0.0 {
            normal = -normal;
        }
        normal.dot(&(p - a)) <= 0.0
    })
}

fn roi_share(mesh: &VolumeMesh, roi: &TriangleSurface) -> f64 {
    let inside = mesh.points.iter().filter(|p| inside_convex(roi, p)).count();
    inside as f64 / mesh.points.len() as f64
}

fn row(strategy: FitStrategy, report: &FitReport, seconds: f64, share: f64) -> String {
    let mut per_type = String::new();
    for k in &report.after {
        per_type.push_str(&format!(
            "{} {}: mean {:.2} worst {:.2}; ",
            k.kind.name(),
            k.count,
            k.mean_aspect_ratio,
            k.worst_aspect_ratio
        ));
    }
    let min_sj = report
        .after
        .iter()
        .map(|k| k.min_scaled_jacobian)
        .fold(f64::INFINITY, f64::min);
    format!(
        "| {strategy:?} | {seconds:.2} s | {per_type}| {min_sj:.3} | {:.2}% | {:+.2}% | {:.1}% | {} |",
        100.0 * report.hausdorff_relative,
        100.0 * report.volume_error,
        100.0 * share,
        report.targets_met
    )
}

fn main() {
    let Some(dir) = data_dir() else {
        println!("fit bench: cortex.off not found (set ROIMESH_DATA or put the data at ../shared/data); nothing measured");
        return;
    };
    let surface = read_surface(&dir.join("cortex.off"), None).expect("cortex.off");
    let valid = validate(surface).expect("valid cortex");
    let surface = valid.surface().clone();
    let roi = read_surface(&dir.join("cortex_roi.off"), None).expect("cortex_roi.off");
    let budgets: Vec<usize> = std::env::var("ROIMESH_FIT_BUDGETS")
        .ok()
        .map(|s| s.split(',').filter_map(|b| b.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![3_700, 17_000]);
    println!(
        "cortex: {} triangles, data from {}, {} threads",
        surface.triangles.len(),
        dir.display(),
        rayon::current_num_threads()
    );
    // The octree is refined for a fitted mesh: the surface-feature stage at
    // its fitted default unless ROIMESH_SURFACE_SHARE says otherwise (0: off).
    let surface_share: f64 = std::env::var("ROIMESH_SURFACE_SHARE")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(roimesh::pipeline::DEFAULT_FITTED_SURFACE_SHARE);
    println!("surface-feature refinement share: {surface_share}");
    for budget in budgets {
        let request = MeshRequest {
            surface: valid.clone(),
            rois: vec![RoiSpec::Surface(roi.clone())],
            node_budget: budget,
            options: MeshOptions {
                surface_share: Some(surface_share),
                ..MeshOptions::default()
            },
        };
        let start = Instant::now();
        let meshed = run_mesh(&request, &Progress::silent()).expect("meshing the cortex");
        let mesh_seconds = start.elapsed().as_secs_f64();
        println!(
            "\nbudget {budget}: octree + balance + transitions {:.2} s, {} nodes, {} cells, RoI node share {:.1}%",
            mesh_seconds,
            meshed.mesh.points.len(),
            meshed.mesh.cells.len(),
            100.0 * roi_share(&meshed.mesh, &roi)
        );
        println!("| strategy | time | mean / worst ARC per type | min scaled Jacobian | Hausdorff / diagonal | volume error | RoI node share | targets met |");
        println!("|---|---|---|---|---|---|---|---|");
        for strategy in [
            FitStrategy::Projection,
            FitStrategy::DampedProjection,
            FitStrategy::Relaxation,
        ] {
            let options = FitOptions {
                strategy,
                ..FitOptions::default()
            };
            let start = Instant::now();
            match fit_to_surface(meshed.mesh.clone(), &surface, &options, &Progress::silent()) {
                Ok((mesh, report)) => {
                    let seconds = start.elapsed().as_secs_f64();
                    println!(
                        "{}",
                        row(strategy, &report, seconds, roi_share(&mesh, &roi))
                    );
                }
                Err(e) => println!("| {strategy:?} | failed: {e} |"),
            }
        }
    }
}

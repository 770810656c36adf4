//! Surface-fitting benchmark (issues 4 and 15): the four strategies on the cortex.
//!
//! Run: `cargo bench --bench fit`. Reads `cortex.off` and `cortex_roi.off`
//! from `$ROIMESH_DATA`, else from the first of `../shared/data`,
//! `../../shared/data`, `/work/shared/data` that exists, and says so when it
//! finds none. For each node budget and strategy it runs the product path
//! (`run_mesh` with fitting: the octree for a fitted mesh, the budget search,
//! the fit) and prints: the octree's time (the whole budget search, and one
//! build), the fit's (its preparation, the fitting proper, the quality stage),
//! mean and worst ARC per type, minimum scaled
//! Jacobian, two-sided Hausdorff distance and volume error over Ω_s, and the
//! share of nodes inside the RoI after fitting. `ROIMESH_FIT_BUDGETS=3700,17000`
//! picks the budgets, `ROIMESH_SURFACE_SHARE` the surface-feature refinement's
//! share of the budget (default: each strategy's own; 0 turns it off).

use roimesh::fit::{FitOptions, FitReport, FitStrategy};
use roimesh::mesh::{Point, VolumeMesh};
use roimesh::pipeline::mesh::run_mesh;
use roimesh::pipeline::{MeshOptions, MeshRequest, Progress, RoiSpec};
use roimesh::surface::{read_surface, validate, TriangleSurface};
use std::time::Instant;

mod common;
use common::data_dir;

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

/// The run's figures besides the fit report.
struct Run {
    nodes: usize,
    cells: usize,
    /// Everything before the fit: the budget search with its octree builds.
    before_fit_seconds: f64,
    /// One octree build of the chosen size: background, refinements
    /// (balancing included) and transitions, then the removal.
    octree_seconds: f64,
    removal_seconds: f64,
}

fn row(strategy: FitStrategy, run: &Run, report: &FitReport, share: f64) -> String {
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
    let t = report.timings;
    format!(
        "| {strategy:?} | {} | {} | {:.2} | {:.2} + {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {per_type}| {min_sj:.3} | {:.2}% | {:+.2}% | {:.1}% | {}",
        run.nodes,
        run.cells,
        run.before_fit_seconds,
        run.octree_seconds,
        run.removal_seconds,
        report.seconds,
        t.preparation,
        t.fitting,
        t.quality,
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
    let share_override: Option<f64> = std::env::var("ROIMESH_SURFACE_SHARE")
        .ok()
        .and_then(|s| s.trim().parse().ok());
    println!(
        "surface-feature refinement share: {}",
        share_override.map_or("each strategy's default".into(), |s| s.to_string())
    );
    for budget in budgets {
        println!(
            "\nbudget {budget} (the product path: octree for a fitted mesh, budget search, fit)"
        );
        println!("| strategy | nodes | cells | before fit s (budget search) | one octree build s (octree, balancing, transitions + removal) | fit s | preparation s | fitting s (projection, strategy, FE solve) | quality stage s | mean / worst ARC per type | min scaled Jacobian | Hausdorff / diagonal | volume error | RoI node share | targets met | held back (boundary) |");
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for strategy in FitStrategy::ALL {
            let request = MeshRequest {
                surface: valid.clone(),
                rois: vec![RoiSpec::Surface(roi.clone())],
                node_budget: budget,
                options: MeshOptions {
                    // Each strategy's own default share unless the variable gives one.
                    surface_share: share_override,
                    fit: Some(FitOptions {
                        strategy,
                        ..FitOptions::default()
                    }),
                    ..MeshOptions::default()
                },
            };
            let start = Instant::now();
            match run_mesh(&request, &Progress::silent()) {
                Ok(out) => {
                    let total = start.elapsed().as_secs_f64();
                    let report = out
                        .report
                        .fit
                        .as_ref()
                        .expect("a fitted run reports its fit");
                    let stage = |name: &str| {
                        out.report
                            .stages
                            .iter()
                            .filter(|s| s.name == name)
                            .map(|s| s.seconds)
                            .sum::<f64>()
                    };
                    let run = Run {
                        nodes: out.report.nodes,
                        cells: out.mesh.cells.len(),
                        before_fit_seconds: total - report.seconds,
                        octree_seconds: [
                            "background",
                            "surface refinement",
                            "refinement",
                            "transitions",
                        ]
                        .iter()
                        .map(|n| stage(n))
                        .sum(),
                        removal_seconds: stage("removal"),
                    };
                    println!(
                        "{} | {} ({}) |",
                        row(strategy, &run, report, roi_share(&out.mesh, &roi)),
                        report.held_back.nodes,
                        report.held_back.boundary_nodes
                    );
                }
                Err(e) => println!("| {strategy:?} | failed: {e} |"),
            }
        }
    }
}

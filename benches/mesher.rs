//! Octree mesher benchmark (issue 3, "Must show: performance and memory").
//!
//! Run: `cargo bench --bench mesher` (release profile). It reads
//! `cortex.off` and `cortex_roi.off` from `$ROIMESH_DATA`, else from the
//! first of `../shared/data`, `../../shared/data`, `/work/shared/data` that
//! exists, and says so when it finds none. It prints, per budget, nodes,
//! cells, the wall time of `run_mesh` on all threads and on one thread (the
//! peer C++ mesher: 0.15 s, 0.4 s, 2.8 s single-threaded for ~6k, 30k, 150k
//! cells) and, apart, of validating the surface as read (a job validates
//! once, when it reads its input; `run_mesh` takes the validated surface);
//! both times for the same budget on the cortex subdivided to ~400k
//! triangles (the peer: 9.5x slower); and the peak resident memory (VmHWM)
//! after the ~150k cell mesh.

use roimesh::pipeline::mesh::run_mesh;
use roimesh::pipeline::{MeshOptions, MeshRequest, Progress, RoiSpec};
use roimesh::surface::{read_surface, validate, TriangleSurface};
use std::time::Instant;

mod common;
use common::data_dir;

/// CPU seconds (user + system) of this process so far, from /proc/self/stat:
/// on a shared machine the wall time alone mixes in other jobs.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = [11, 12]
        .iter()
        .filter_map(|&i| fields.get(i).and_then(|f| f.parse::<f64>().ok()))
        .sum();
    ticks / 100.0
}

struct Run {
    nodes: usize,
    cells: usize,
    /// `run_mesh` on the validated surface.
    mesh_seconds: f64,
    /// `validate` of the surface as read (a job validates what it reads once).
    validation_seconds: f64,
    /// CPU seconds of validation and meshing.
    cpu_seconds: f64,
    roi_share: f64,
    stages: String,
}

impl Run {
    fn seconds(&self) -> f64 {
        self.validation_seconds + self.mesh_seconds
    }
}

fn run(surface: &TriangleSurface, roi: &TriangleSurface, budget: usize, threads: usize) -> Run {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    // Best of three: the machine is shared, the minimum is the least disturbed.
    let mut best: Option<Run> = None;
    for _ in 0..3 {
        let input = surface.clone();
        let cpu = cpu_seconds();
        let start = Instant::now();
        let valid = pool.install(|| validate(input)).expect("a valid surface");
        let validation_seconds = start.elapsed().as_secs_f64();
        let request = MeshRequest {
            surface: valid,
            rois: vec![RoiSpec::Surface(roi.clone())],
            node_budget: budget,
            options: MeshOptions::unfitted(),
        };
        let start = Instant::now();
        let out = pool
            .install(|| run_mesh(&request, &Progress::silent()))
            .expect("meshing the cortex");
        let mesh_seconds = start.elapsed().as_secs_f64();
        let cpu = cpu_seconds() - cpu;
        let trial = Run {
            nodes: out.report.nodes,
            cells: out.report.elements,
            mesh_seconds,
            validation_seconds,
            cpu_seconds: cpu,
            roi_share: out.report.roi_node_share,
            stages: out
                .report
                .stages
                .iter()
                .map(|s| format!("{} {:.3}s", s.name, s.seconds))
                .chain(std::iter::once(format!(
                    "{} trials",
                    out.report.budget_trials
                )))
                .collect::<Vec<_>>()
                .join(", "),
        };
        if best.as_ref().is_none_or(|b| trial.seconds() < b.seconds()) {
            best = Some(trial);
        }
    }
    best.expect("three runs")
}

fn rss_mb(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// One run in a fresh process state, recording the resident memory at every progress report.
fn memory_run(surface: &TriangleSurface, roi: &TriangleSurface, budget: usize) {
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::<(String, f64)>::new()));
    let sink = log.clone();
    let progress = Progress::new(
        move |stage, _| {
            let mut l = sink.lock().unwrap();
            if l.last().is_none_or(|(s, _)| s != stage) {
                l.push((stage.to_string(), rss_mb("VmRSS:")));
            }
        },
        roimesh::pipeline::CancelToken::new(),
    );
    let before = rss_mb("VmHWM:");
    let request = MeshRequest {
        surface: validate(surface.clone()).expect("a valid surface"),
        rois: vec![RoiSpec::Surface(roi.clone())],
        node_budget: budget,
        options: MeshOptions::unfitted(),
    };
    let out = run_mesh(&request, &progress).expect("meshing the cortex");
    let stages: Vec<String> = log
        .lock()
        .unwrap()
        .iter()
        .map(|(s, mb)| format!("{s} {mb:.0} MB"))
        .collect();
    println!(
        "memory: {} cells, {} nodes: peak resident {:.1} MB (before the run {before:.1} MB); at stage starts: {}",
        out.report.elements,
        out.report.nodes,
        rss_mb("VmHWM:"),
        stages.join(", ")
    );
}

fn main() {
    let Some(dir) = data_dir() else {
        println!("mesher bench: cortex.off not found (set ROIMESH_DATA or put the data at ../shared/data); nothing measured");
        return;
    };
    let surface = read_surface(&dir.join("cortex.off"), None).expect("cortex.off");
    let roi = read_surface(&dir.join("cortex_roi.off"), None).expect("cortex_roi.off");
    let threads = rayon::current_num_threads();
    memory_run(&surface, &roi, 115_000);
    println!(
        "cortex: {} triangles, RoI {} triangles, data from {}, {threads} threads",
        surface.triangles.len(),
        roi.triangles.len(),
        dir.display()
    );
    println!("Times: `run_mesh` on the validated surface (its `surface` stage is the BVH build); validation of the surface as read is timed apart (a job does it once, when it reads the file).");
    println!("| target cells | budget | nodes | cells | RoI node share | mesh {threads} threads (+ validation) | mesh 1 thread (CPU incl. validation) | peer 1 thread |");
    println!("|---|---|---|---|---|---|---|---|");
    let cases = [
        (6_000, 3_600, 0.15),
        (30_000, 21_000, 0.4),
        (150_000, 115_000, 2.8),
    ];
    for (target, budget, peer) in cases {
        let all = run(&surface, &roi, budget, threads);
        let one = run(&surface, &roi, budget, 1);
        println!(
            "| ~{target} | {budget} | {} | {} | {:.1}% | {:.3} s (+{:.3} s) | {:.3} s ({:.2} s) | {peer} s |",
            all.nodes,
            all.cells,
            100.0 * all.roi_share,
            all.mesh_seconds,
            all.validation_seconds,
            one.mesh_seconds,
            one.cpu_seconds
        );
        println!("  stages ({threads} threads): {}", all.stages);
    }
    let budget = cases[1].1;
    let mut fine = validate(surface.clone())
        .expect("valid cortex")
        .into_surface();
    while fine.triangles.len() < 400_000 {
        fine = roimesh::shapes::subdivide(&fine);
    }
    let t = Instant::now();
    let checked = validate(fine.clone()).expect("valid subdivided cortex");
    let validate_seconds = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let index = roimesh::surface::bvh::Bvh::build(checked.surface());
    println!(
        "  {} triangles: validation {:.3} s, BVH build {:.3} s ({} triangles indexed)",
        fine.triangles.len(),
        validate_seconds,
        t.elapsed().as_secs_f64(),
        index.triangle_count()
    );
    let coarse = run(&surface, &roi, budget, threads);
    let dense = run(&fine, &roi, budget, threads);
    for (r, n) in [
        (&coarse, surface.triangles.len()),
        (&dense, fine.triangles.len()),
    ] {
        println!(
            "  {n} triangles: validation {:.3} s; stages: {}",
            r.validation_seconds, r.stages
        );
    }
    println!(
        "input triangles {} -> {}: mesh {:.3} s -> {:.3} s ({:.2}x); validation + mesh {:.3} s -> {:.3} s ({:.2}x); the peer: 9.5x; nodes {} -> {}, cells {} -> {}",
        surface.triangles.len(),
        fine.triangles.len(),
        coarse.mesh_seconds,
        dense.mesh_seconds,
        dense.mesh_seconds / coarse.mesh_seconds,
        coarse.seconds(),
        dense.seconds(),
        dense.seconds() / coarse.seconds(),
        coarse.nodes,
        dense.nodes,
        coarse.cells,
        dense.cells
    );
}

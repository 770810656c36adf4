//! Whole `roimesh mesh` runs against the peer C++ implementation (issue 15).
//!
//! Run: `cargo bench --bench versus_peer`. Reads `cortex.off` and
//! `cortex_roi.off` as the other benches do (`$ROIMESH_DATA`, else
//! `../shared/data`, ...). With `ROIMESH_PEER=/path/to/mesher_roi` (the peer
//! built from its public source, which this project does not ship) it runs
//! the peer at `-r roi L -a 3` for L = 5, 6, 7 and meshes at the peer's node
//! counts; without it, at the counts the peer gave on the cortex (3,563,
//! 17,060, 103,361). For every run, as a whole process (read, validate,
//! mesh, write; the median wall time of `ROIMESH_REPEATS` runs, default 3;
//! peak resident memory of the child): nodes, budget used, the share of the
//! nodes inside or on the RoI polyhedron, the two-sided Hausdorff distance
//! over the surface's bounding-box diagonal (whole, and within the RoI: the
//! surface's vertices and the mesh's boundary nodes inside it), volume
//! error, inverted cells (any corner Jacobian ≤ 0, VTK's node order),
//! minimum scaled Jacobian (Verdict's), worst tetrahedron aspect ratio.
//! With the peer, a last table times it and ours in alternation at each
//! node count (the machine's drift then falls on both alike) and gives the
//! median ratio of the pairs.
//! `ROIMESH_SIZES=1` adds the input-size series: the cortex subdivided from
//! 6.3k to 403k triangles, fitted at the 17k budget, whole processes.
//! `ROIMESH_SHAPE=torus` runs the same comparison on a thin torus built in
//! code (`shapes::torus(1.0, 0.15, 96, 24)`, a ball RoI of radius 0.3 at
//! (1, 0, 0)), the peer at levels 3, 4, 5 (without it, at the 9,924 /
//! 16,124 / 61,963 nodes those gave).

use roimesh::fit::measure::aspect_ratio;
use roimesh::fit::report::surface_distances_within;
use roimesh::mesh::{CellKind, Point, VolumeMesh};
use roimesh::quality::jacobian::is_inverted;
use roimesh::quality::scaled_jacobian::scaled_jacobian;
use roimesh::roi::Roi;
use roimesh::surface::bvh::Bvh;
use roimesh::surface::{read_surface, validate, TriangleSurface};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

mod common;
use common::data_dir;

/// Runs a command to completion: wall seconds and the peak resident memory
/// (MB) the program printed of itself (ours: "peak memory N MB" on stderr;
/// the peer: "max resident memory N kB" on stdout), `None` if it failed. A
/// child's own figure, since the kernel's figure for a child (wait4's
/// ru_maxrss) includes the parent it was forked from.
fn timed(cmd: &mut Command) -> Option<(f64, f64)> {
    let start = Instant::now();
    let out = cmd.output().expect("spawn");
    let seconds = start.elapsed().as_secs_f64();
    if !out.status.success() {
        return None;
    }
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    let number_after = |key: &str| -> Option<f64> {
        let rest = &text[text.find(key)? + key.len()..];
        rest.split_whitespace().next()?.parse().ok()
    };
    let memory = number_after("peak memory ")
        .or_else(|| number_after("(max resident memory) ").map(|kb| kb / 1024.0))
        .unwrap_or(f64::NAN);
    Some((seconds, memory))
}

/// The median wall time and the largest peak memory of `repeats` runs.
fn median_run(repeats: usize, mut make: impl FnMut() -> Command) -> Option<(f64, f64)> {
    let mut times = Vec::new();
    let mut memory: f64 = 0.0;
    for _ in 0..repeats {
        let (t, m) = timed(&mut make())?;
        times.push(t);
        memory = memory.max(m);
    }
    times.sort_by(f64::total_cmp);
    Some((times[times.len() / 2], memory))
}

struct Figures {
    nodes: usize,
    cells: usize,
    roi_share: f64,
    hausdorff: f64,
    hausdorff_in_roi: f64,
    volume_error: f64,
    inverted: usize,
    min_scaled_jacobian: f64,
    worst_tet_arc: f64,
}

fn figures(mesh: &VolumeMesh, surface: &TriangleSurface, bvh: &Bvh, roi: &Roi) -> Figures {
    let mut mesh = mesh.clone();
    mesh.remove_orphan_nodes();
    mesh.mark_boundary();
    let in_roi = |p: &roimesh::mesh::Point| roi.contains(&p.coords);
    let (to_surface, to_boundary, within) =
        surface_distances_within(&mesh, surface, bvh, Some(&in_roi));
    let inside = mesh.points.iter().filter(|p| in_roi(p)).count();
    let mut inverted = 0;
    let mut min_sj = f64::INFINITY;
    let mut worst_arc: f64 = 0.0;
    let mut volume = 0.0;
    for c in &mesh.cells {
        let cp = mesh.cell_points(c);
        let pts = cp.points();
        if is_inverted(c.kind, pts) {
            inverted += 1;
        }
        min_sj = min_sj.min(scaled_jacobian(c.kind, pts));
        if c.kind == CellKind::Tetrahedron {
            worst_arc = worst_arc.max(aspect_ratio(c.kind, pts));
        }
        volume += roimesh::fit::measure::cell_volume(c.kind, pts);
    }
    let enclosed = roimesh::fit::report::enclosed_volume(surface);
    Figures {
        nodes: mesh.points.len(),
        cells: mesh.cells.len(),
        roi_share: inside as f64 / mesh.points.len() as f64,
        hausdorff: to_surface.max_relative.max(to_boundary.max_relative),
        hausdorff_in_roi: within.unwrap_or(0.0),
        volume_error: (volume - enclosed) / enclosed,
        inverted,
        min_scaled_jacobian: min_sj,
        worst_tet_arc: worst_arc,
    }
}

/// The peer reads a RoI surface as MDL only.
fn write_mdl(roi: &TriangleSurface, path: &Path) {
    let mut s = format!(
        "[Name, STRING]\nroi\n\n[Vertices, ARRAY1<POINT3D>]\n{}\n\n",
        roi.vertices.len()
    );
    for v in &roi.vertices {
        s.push_str(&format!("{} {} {}\n", v.x, v.y, v.z));
    }
    s.push_str(&format!(
        "\n[Triangles, ARRAY1<STRING>]\n{}\n\n",
        roi.triangles.len()
    ));
    for t in &roi.triangles {
        s.push_str(&format!("{} {} {} 0 0 0\n", t[0], t[1], t[2]));
    }
    std::fs::write(path, s).expect("write the RoI as MDL");
}

fn row(name: &str, seconds: f64, memory: f64, budget: usize, f: &Figures) -> String {
    format!(
        "| {name} | {:.3} | {memory:.0} | {} | {} | {:.1}% | {:.3} | {:.2}% | {:.2}% | {:+.2}% | {} | {:.3} | {:.2} |",
        seconds,
        f.nodes,
        f.cells,
        100.0 * f.nodes as f64 / budget as f64,
        f.roi_share,
        100.0 * f.hausdorff,
        100.0 * f.hausdorff_in_roi,
        100.0 * f.volume_error,
        f.inverted,
        f.min_scaled_jacobian,
        f.worst_tet_arc,
    )
}

fn main() {
    let work = tempfile::tempdir().expect("a temporary directory");
    // The input pair, the peer's levels for it, and the node counts those
    // levels gave when the peer is not run.
    let (label, surface_path, roi_path, levels, peer_counts) = match std::env::var("ROIMESH_SHAPE")
        .ok()
        .as_deref()
    {
        None => {
            let Some(dir) = data_dir() else {
                println!("versus_peer bench: cortex.off not found (set ROIMESH_DATA or put the data at ../shared/data); nothing measured");
                return;
            };
            (
                "cortex + RoI",
                dir.join("cortex.off"),
                dir.join("cortex_roi.off"),
                [5, 6, 7],
                vec![3_563, 17_060, 103_361],
            )
        }
        // A thin tube, built in code: the shape whose volume the layer
        // lost before the volume rebuild (issue 15).
        Some("torus") => {
            let surface_path = work.path().join("torus.off");
            write_off(&roimesh::shapes::torus(1.0, 0.15, 96, 24), &surface_path);
            let roi_path = work.path().join("torus_roi.off");
            let ball = roimesh::shapes::icosphere(Point::new(1.0, 0.0, 0.0), 0.3, 2);
            write_off(&ball, &roi_path);
            (
                    "torus (tube 0.15 on a ring of 1.0, 96 × 24) + a ball RoI of radius 0.3 at (1, 0, 0)",
                    surface_path,
                    roi_path,
                    [3, 4, 5],
                    vec![9_924, 16_124, 61_963],
                )
        }
        Some(other) => {
            println!("versus_peer bench: ROIMESH_SHAPE={other} is not a shape here (unset for the cortex, or torus)");
            return;
        }
    };
    let ours = PathBuf::from(env!("CARGO_BIN_EXE_roimesh"));
    let repeats: usize = std::env::var("ROIMESH_REPEATS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let surface = validate(read_surface(&surface_path, None).expect("the surface"))
        .expect("a valid surface")
        .surface()
        .clone();
    let roi_surface = read_surface(&roi_path, None).expect("the RoI surface");
    let roi = Roi::from_spec(&roimesh::pipeline::RoiSpec::Surface(roi_surface.clone()), 0)
        .expect("a valid RoI");
    let bvh = Bvh::build(&surface);
    let peer = std::env::var("ROIMESH_PEER").ok().map(PathBuf::from);
    println!(
        "{label}, whole processes, median of {repeats}; peer: {}",
        peer.as_ref()
            .map_or("not run (set ROIMESH_PEER)".into(), |p| p
                .display()
                .to_string())
    );
    println!("| run | s | peak MB | nodes | cells | budget used | RoI share | Hausdorff | in RoI | volume | inverted | min SJ | worst tet ARC |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut budgets = peer_counts;
    let mdl = work.path().join("roi.mdl");
    let peer_out = |level: u32| work.path().join(format!("peer{level}"));
    let peer_command = |peer: &Path, level: u32| {
        let mut c = Command::new(peer);
        c.arg("-o")
            .arg(&surface_path)
            .arg("-r")
            .arg(&mdl)
            .arg(level.to_string())
            .args(["-a", "3", "-v", "-u"])
            .arg(peer_out(level));
        c
    };
    let ours_out = |budget: usize| work.path().join(format!("ours{budget}.vtu"));
    let ours_command = |budget: usize, extra: Option<&str>| {
        let mut c = Command::new(&ours);
        c.arg("mesh")
            .arg("--surface")
            .arg(&surface_path)
            .arg("--roi")
            .arg(&roi_path)
            .arg("--node-budget")
            .arg(budget.to_string())
            .arg("--output")
            .arg(ours_out(budget))
            .arg("--report")
            .arg(work.path().join("report.json"));
        c.args(extra);
        c
    };
    if let Some(peer) = &peer {
        write_mdl(&roi_surface, &mdl);
        budgets.clear();
        for level in levels {
            let out = peer_out(level);
            let run = median_run(repeats, || peer_command(peer, level));
            let Some((seconds, memory)) = run else {
                println!("| peer L{level} | failed |");
                continue;
            };
            let mesh =
                roimesh::io::read_volume_file(&out.with_extension("vtk")).expect("the peer's VTK");
            let f = figures(&mesh, &surface, &bvh, &roi);
            budgets.push(f.nodes);
            println!(
                "{}",
                row(
                    &format!("peer -r roi {level} -a 3"),
                    seconds,
                    memory,
                    f.nodes,
                    &f
                )
            );
        }
    }
    for &budget in &budgets {
        for (name, extra) in [
            ("roimesh (fitted, defaults)", None),
            ("roimesh --no-fit", Some("--no-fit")),
        ] {
            let out = ours_out(budget);
            let run = median_run(repeats, || ours_command(budget, extra));
            let Some((seconds, memory)) = run else {
                println!("| {name} at {budget} | failed |");
                continue;
            };
            let mesh = roimesh::io::read_volume_file(&out).expect("our VTU");
            let f = figures(&mesh, &surface, &bvh, &roi);
            println!(
                "{}",
                row(&format!("{name} at {budget}"), seconds, memory, budget, &f)
            );
        }
    }
    // On a shared machine the speed drifts by tens of percent within
    // minutes, more than the gap between the two programs at 3.6k nodes:
    // the runs above (all of the peer's, then all of ours) can differ by
    // the drift alone. Here each of our runs follows one of the peer's at
    // the same node count, and each pair gives a ratio.
    if let Some(peer) = &peer {
        println!(
            "\ninterleaved: the peer's run, then ours (fitted) at its node count, {repeats} pairs"
        );
        println!("| level | nodes | peer s (median) | roimesh s (median) | roimesh / peer (median of the pairs) |");
        println!("|---|---|---|---|---|");
        for (&level, &budget) in levels.iter().zip(&budgets) {
            let mut pairs = Vec::new();
            for _ in 0..repeats {
                let (Some((p, _)), Some((o, _))) = (
                    timed(&mut peer_command(peer, level)),
                    timed(&mut ours_command(budget, None)),
                ) else {
                    break;
                };
                pairs.push((p, o));
            }
            if pairs.is_empty() {
                println!("| {level} | {budget} | failed |");
                continue;
            }
            let median = |mut v: Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            println!(
                "| {level} | {budget} | {:.3} | {:.3} | {:.2} |",
                median(pairs.iter().map(|p| p.0).collect()),
                median(pairs.iter().map(|p| p.1).collect()),
                median(pairs.iter().map(|p| p.1 / p.0).collect()),
            );
        }
    }
    if std::env::var("ROIMESH_SIZES").is_ok() {
        println!("\ninput size, fitted at 17,060 nodes (whole processes, median of {repeats})");
        println!("| triangles | s | peak MB | nodes | Hausdorff | min SJ | --no-fit s |");
        println!("|---|---|---|---|---|---|---|");
        let mut fine = surface.clone();
        for step in 0..4 {
            if step > 0 {
                fine = roimesh::shapes::subdivide(&fine);
            }
            let input = work.path().join(format!("cortex{step}.off"));
            write_off(&fine, &input);
            let out = work.path().join(format!("sized{step}.vtu"));
            let mesh_at_17k = |extra: &[&str]| {
                let mut c = Command::new(&ours);
                c.arg("mesh")
                    .arg("--surface")
                    .arg(&input)
                    .arg("--roi")
                    .arg(&roi_path)
                    .args(["--node-budget", "17060", "--output"])
                    .arg(&out)
                    .args(extra);
                c
            };
            let report = work.path().join("report.json");
            let run = median_run(repeats, || {
                let mut c = mesh_at_17k(&["--report"]);
                c.arg(&report);
                c
            });
            let Some((seconds, memory)) = run else {
                println!("| {} | failed |", fine.triangles.len());
                continue;
            };
            let mesh = roimesh::io::read_volume_file(&out).expect("our VTU");
            let f = figures(&mesh, &surface, &bvh, &roi);
            // The octree alone: what reading and validating the input costs.
            let unfitted = median_run(repeats, || mesh_at_17k(&["--no-fit"]));
            println!(
                "| {} | {seconds:.3} | {memory:.0} | {} | {:.2}% | {:.3} | {} |",
                fine.triangles.len(),
                f.nodes,
                100.0 * f.hausdorff,
                f.min_scaled_jacobian,
                unfitted.map_or("failed".into(), |(s, _)| format!("{s:.3}")),
            );
        }
    }
}

fn write_off(s: &TriangleSurface, path: &Path) {
    use std::io::Write;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    writeln!(w, "OFF\n{} {} 0", s.vertices.len(), s.triangles.len()).unwrap();
    for v in &s.vertices {
        writeln!(w, "{} {} {}", v.x, v.y, v.z).unwrap();
    }
    for t in &s.triangles {
        writeln!(w, "3 {} {} {}", t[0], t[1], t[2]).unwrap();
    }
}

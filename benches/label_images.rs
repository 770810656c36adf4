//! A 256³ label image to a 50k-node fitted mesh, against the same mesh from
//! the surface the labels give (issue 21's time target: at most 1 s more),
//! whole `roimesh mesh` processes, median of `ROIMESH_REPEATS` (3).
//!
//! The label image is the shared cortex (`../shared/data/cortex.off`)
//! voxelised on a 256³ grid of 0.7 mm voxels, with its RoI
//! (`cortex_roi.off`) as a surface file; without the shared data, a phantom
//! built here (a ball with a torus through it) on the same grid.
//!
//! `cargo bench --bench label_images`

use nalgebra::{Matrix3, Vector3};
use roimesh::labels::{write_nifti1, LabelImage};
use roimesh::surface::{read_surface, TriangleSurface};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

mod common;

const N: usize = 256;
const VOXEL: f64 = 0.7;

/// Inside-outside by parity along x: every triangle adds its crossing to
/// the rays through the voxel centres of (j, k) it covers.
fn voxelise(surface: &TriangleSurface, origin: Vector3<f64>) -> Vec<i32> {
    let mut crossings: Vec<Vec<f64>> = vec![Vec::new(); N * N];
    for t in 0..surface.triangles.len() {
        let [a, b, c] = surface.triangle(t).map(|p| (p.coords - origin) / VOXEL);
        let (lo_y, hi_y) = (a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y));
        let (lo_z, hi_z) = (a.z.min(b.z).min(c.z), a.z.max(b.z).max(c.z));
        for k in (lo_z.ceil().max(0.0) as usize)..=(hi_z.floor().min((N - 1) as f64) as usize) {
            for j in (lo_y.ceil().max(0.0) as usize)..=(hi_y.floor().min((N - 1) as f64) as usize) {
                // Barycentric coordinates of (j, k) in the triangle's (y, z) projection.
                let (y, z) = (j as f64 + 1e-7, k as f64 + 1e-7);
                let d = (b.y - a.y) * (c.z - a.z) - (c.y - a.y) * (b.z - a.z);
                if d.abs() < 1e-300 {
                    continue;
                }
                let u = ((y - a.y) * (c.z - a.z) - (c.y - a.y) * (z - a.z)) / d;
                let v = ((b.y - a.y) * (z - a.z) - (y - a.y) * (b.z - a.z)) / d;
                if u >= 0.0 && v >= 0.0 && u + v <= 1.0 {
                    crossings[j + N * k].push(a.x + u * (b.x - a.x) + v * (c.x - a.x));
                }
            }
        }
    }
    let mut labels = vec![0i32; N * N * N];
    for (ray, xs) in crossings.iter_mut().enumerate() {
        xs.sort_by(f64::total_cmp);
        let (j, k) = (ray % N, ray / N);
        for pair in xs.chunks_exact(2) {
            for i in
                (pair[0].ceil().max(0.0) as usize)..=(pair[1].floor().min((N - 1) as f64) as usize)
            {
                labels[i + N * (j + N * k)] = 1;
            }
        }
    }
    labels
}

fn timed(mut cmd: Command) -> (f64, String) {
    let start = Instant::now();
    let out = cmd.output().expect("spawn roimesh");
    let seconds = start.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{stderr}");
    (seconds, stderr)
}

fn peak_mb(stderr: &str) -> f64 {
    stderr
        .split("peak memory ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(f64::NAN)
}

fn main() {
    let work = tempfile::tempdir().expect("temp dir");
    let origin = Vector3::repeat(-0.5 * VOXEL * (N - 1) as f64);
    let (label, image, roi) = match common::data_dir() {
        Some(data) => {
            let cortex = read_surface(&data.join("cortex.off"), None).expect("cortex.off");
            let (lo, hi) = cortex.vertices.iter().fold(
                (Vector3::repeat(f64::MAX), Vector3::repeat(f64::MIN)),
                |(lo, hi), p| (lo.inf(&p.coords), hi.sup(&p.coords)),
            );
            let origin = (lo + hi) * 0.5 - Vector3::repeat(0.5 * VOXEL * (N - 1) as f64);
            let labels = voxelise(&cortex, origin);
            let mut image =
                LabelImage::sampled([1, 1, 1], Matrix3::identity() * VOXEL, origin, |_| 0);
            image.dims = [N, N, N];
            image.layers = vec![labels];
            (
                "the cortex voxelised",
                image,
                data.join("cortex_roi.off").display().to_string(),
            )
        }
        None => {
            let image = LabelImage::sampled([N; 3], Matrix3::identity() * VOXEL, origin, |p| {
                let ring = (p.x * p.x + p.y * p.y).sqrt() - 50.0;
                i32::from(p.norm() <= 60.0 || ring * ring + p.z * p.z <= 15.0 * 15.0)
            });
            (
                "a ball with a torus (phantom; no ../shared/data)",
                image,
                "sphere:50,0,0,12".to_string(),
            )
        }
    };
    let voxels = image.layers[0].iter().filter(|&&v| v != 0).count();
    let nii = work.path().join("labels.nii.gz");
    std::fs::write(&nii, write_nifti1(&image, true)).unwrap();
    let bytes = std::fs::metadata(&nii).unwrap().len();
    if let Ok(keep) = std::env::var("ROIMESH_KEEP") {
        // For profiling the runs by hand.
        std::fs::copy(&nii, Path::new(&keep).join("labels.nii.gz")).unwrap();
    }
    let ours = env!("CARGO_BIN_EXE_roimesh");
    let budget = "50000";
    let surface = work.path().join("labels_surface.ply");
    let mesh = |input: &Path, extra: &[&str], name: &str| {
        let mut c = Command::new(ours);
        c.args(["mesh", "--surface"]).arg(input).args([
            "--roi",
            &roi,
            "--node-budget",
            budget,
            "--output",
        ]);
        c.arg(work.path().join(format!("{name}.vtu")))
            .arg("--report")
            .arg(work.path().join(format!("{name}.json")));
        c.args(extra);
        c
    };
    // Once to write the surface the labels give.
    timed(mesh(
        &nii,
        &["--write-surface", surface.to_str().unwrap()],
        "first",
    ));
    let repeats: usize = std::env::var("ROIMESH_REPEATS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let median = |name: &str, input: &Path| {
        let mut runs: Vec<(f64, f64)> = (0..repeats)
            .map(|_| {
                let (s, err) = timed(mesh(input, &[], name));
                (s, peak_mb(&err))
            })
            .collect();
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        runs[runs.len() / 2]
    };
    let (label_s, label_mb) = median("from_labels", &nii);
    let (surface_s, surface_mb) = median("from_surface", &surface);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.path().join("from_labels.json")).unwrap())
            .unwrap();
    let other: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.path().join("from_surface.json")).unwrap())
            .unwrap();
    let organ = &report["label_image"]["organ"];
    println!("label_images bench: {label}, {N}³ voxels of {VOXEL} mm ({voxels} labelled, {:.1} MB .nii.gz), budget {budget}, median of {repeats}", bytes as f64 / 1e6);
    println!("| input | s | peak MB | nodes | Hausdorff (to the label surface) |");
    println!("|---|---|---|---|---|");
    for (name, s, mb, r) in [
        ("label image", label_s, label_mb, &report),
        ("its surface (PLY)", surface_s, surface_mb, &other),
    ] {
        println!(
            "| {name} | {s:.3} | {mb:.0} | {} | {:.3}% |",
            r["nodes"],
            100.0 * r["fit"]["hausdorff_relative"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!(
        "surface from the labels: {} triangles, {} component(s), {} dropped, {:.3} s in the extraction; same mesh both ways: {}; label image − surface = {:+.3} s",
        organ["triangles"], organ["components"], organ["dropped_components"], organ["seconds"].as_f64().unwrap_or(f64::NAN),
        report["nodes"] == other["nodes"] && report["elements"] == other["elements"],
        label_s - surface_s
    );
}

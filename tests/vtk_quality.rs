//! Our quality measures against VTK's own, on meshes VTK built and wrote.
//!
//! `scripts/vtk_quality_fixtures.py` generated `tests/data/vtk_quality/*.{vtu,json}` with
//! VTK 9.7: every cell type ideal, randomly perturbed, inverted and warped. The JSON holds
//! the exact points and cells of the written .vtu and vtkMeshQuality's / vtkCellSizeFilter's
//! numbers. Here we rebuild the mesh from the JSON and require the same scaled Jacobian
//! per cell and the same minimum per type (to 1e-9; the issue asks 1e-6, we measure ~1e-15)
//! and the same number of inverted cells.

use roimesh::quality::aspect_ratio::tet_aspect_ratio;
use roimesh::quality::{evaluate_cells, QualityReport, DEFAULT_POOR_THRESHOLD};
use roimesh::{Cell, CellKind, Point, VolumeMesh};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Deserialize)]
struct Fixture {
    vtk_version: String,
    points: Vec<[f64; 3]>,
    cells: Vec<FixtureCell>,
    scaled_jacobian: Vec<f64>,
    volume: Vec<f64>,
    tet_aspect_gamma: Vec<Option<f64>>,
    summary: BTreeMap<String, TypeSummary>,
}

#[derive(Deserialize)]
struct FixtureCell {
    vtk_type: i64,
    nodes: Vec<u32>,
    label: String,
}

#[derive(Deserialize)]
struct TypeSummary {
    count: usize,
    min_scaled_jacobian: f64,
    inverted_by_volume: usize,
    inverted_by_scaled_jacobian: usize,
}

const FIXTURES: [&str; 5] = ["hexahedron", "prism", "pyramid", "tetrahedron", "mixed"];

fn load(name: &str) -> (Fixture, VolumeMesh) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/vtk_quality")
        .join(format!("{name}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
    let fixture: Fixture = serde_json::from_str(&text).unwrap();
    assert!(
        fixture.vtk_version.starts_with('9'),
        "{}",
        fixture.vtk_version
    );
    let points = fixture
        .points
        .iter()
        .map(|&[x, y, z]| Point::new(x, y, z))
        .collect();
    let cells = fixture
        .cells
        .iter()
        .map(|c| {
            let kind = CellKind::from_vtk_type(c.vtk_type).expect("a 3D cell type");
            Cell::new(kind, &c.nodes).expect("node count")
        })
        .collect();
    let mesh = VolumeMesh::new(points, cells);
    mesh.check_topology().unwrap();
    (fixture, mesh)
}

#[test]
fn scaled_jacobian_of_every_cell_equals_vtk() {
    for name in FIXTURES {
        let (fixture, mesh) = load(name);
        let cells = evaluate_cells(&mesh, DEFAULT_POOR_THRESHOLD);
        let mut worst: f64 = 0.0;
        for (i, (ours, vtk)) in cells.iter().zip(&fixture.scaled_jacobian).enumerate() {
            let diff = (ours.scaled_jacobian - vtk).abs();
            assert!(
                diff <= 1e-9,
                "{name} cell {i} ({:?}, {}): ours {} VTK {vtk}",
                ours.kind,
                fixture.cells[i].label,
                ours.scaled_jacobian
            );
            worst = worst.max(diff);
        }
        eprintln!("{name}: largest scaled Jacobian difference to VTK {worst:.2e}");
    }
}

/// The values of the ASCII `DataArray` called `name` in a VTU text.
fn vtu_array(text: &str, name: &str) -> Vec<f64> {
    let open = format!(r#"Name="{name}""#);
    let start = text
        .find(&open)
        .unwrap_or_else(|| panic!("no array {name}"));
    let body = &text[start..];
    let body = &body[body.find('>').unwrap() + 1..body.find("</DataArray>").unwrap()];
    body.split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect()
}

/// The values of the legacy VTK FIELD array called `name`.
fn legacy_field(text: &str, name: &str) -> Vec<f64> {
    let mut lines = text
        .lines()
        .skip_while(|l| !l.starts_with(&format!("{name} 1 ")));
    let header = lines.next().unwrap_or_else(|| panic!("no field {name}"));
    let count: usize = header.split_whitespace().nth(2).unwrap().parse().unwrap();
    lines
        .take(count)
        .map(|l| l.trim().parse().unwrap())
        .collect()
}

#[test]
fn the_written_scaled_jacobian_field_equals_vtk_mesh_quality_per_cell() {
    // What ParaView colours by: the arrays in our VTU and legacy VTK files,
    // against vtkMeshQuality's numbers for the same cells.
    for name in FIXTURES {
        let (fixture, mesh) = load(name);
        let mut vtu = Vec::new();
        roimesh::io::write_vtu_with(&mesh, roimesh::io::VtuEncoding::Ascii, &mut vtu).unwrap();
        let vtu = String::from_utf8(vtu).unwrap();
        let mut legacy = Vec::new();
        roimesh::io::write_volume(&mesh, roimesh::io::VolumeFormat::Vtk, &mut legacy).unwrap();
        let legacy = String::from_utf8(legacy).unwrap();
        let inverted = |sj: &[f64]| sj.iter().filter(|&&v| v <= 0.0).count();
        for written in [
            vtu_array(&vtu, "scaled_jacobian"),
            legacy_field(&legacy, "scaled_jacobian"),
        ] {
            assert_eq!(written.len(), fixture.scaled_jacobian.len(), "{name}");
            for (i, (ours, vtk)) in written.iter().zip(&fixture.scaled_jacobian).enumerate() {
                assert!(
                    (ours - vtk).abs() <= 1e-6,
                    "{name} cell {i}: written {ours}, VTK {vtk}"
                );
            }
            assert_eq!(
                inverted(&written),
                inverted(&fixture.scaled_jacobian),
                "{name}"
            );
        }
        let valid = vtu_array(&vtu, "valid");
        let cells = evaluate_cells(&mesh, DEFAULT_POOR_THRESHOLD);
        for (v, q) in valid.iter().zip(&cells) {
            assert_eq!(*v == 1.0, q.min_det_j > 0.0, "{name}");
        }
        for field in ["jacobian_ratio", "aspect_ratio"] {
            assert_eq!(
                vtu_array(&vtu, field),
                legacy_field(&legacy, field),
                "{name} {field}"
            );
        }
    }
}

#[test]
fn volume_of_every_cell_equals_vtk_cell_size_filter() {
    for name in FIXTURES {
        let (fixture, mesh) = load(name);
        let cells = evaluate_cells(&mesh, DEFAULT_POOR_THRESHOLD);
        for (i, (ours, vtk)) in cells.iter().zip(&fixture.volume).enumerate() {
            assert!(
                (ours.volume - vtk).abs() <= 1e-9 * vtk.abs().max(1.0),
                "{name} cell {i} ({:?}, {}): ours {} VTK {vtk}",
                ours.kind,
                fixture.cells[i].label,
                ours.volume
            );
        }
    }
}

#[test]
fn report_gives_vtk_minimum_and_inverted_counts_per_type() {
    for name in FIXTURES {
        let (fixture, mesh) = load(name);
        let report = QualityReport::evaluate(&mesh, DEFAULT_POOR_THRESHOLD);
        assert_eq!(report.elements, fixture.cells.len());
        assert_eq!(report.by_type.len(), fixture.summary.len(), "{name}");
        for (type_name, vtk) in &fixture.summary {
            let ours = report
                .by_type
                .iter()
                .find(|(kind, _)| kind.name() == type_name)
                .map(|(_, t)| t)
                .unwrap_or_else(|| panic!("{name}: no {type_name} in our report"));
            assert_eq!(ours.count, vtk.count, "{name} {type_name}");
            assert!(
                (ours.scaled_jacobian.min - vtk.min_scaled_jacobian).abs() <= 1e-9,
                "{name} {type_name}: min scaled Jacobian ours {} VTK {}",
                ours.scaled_jacobian.min,
                vtk.min_scaled_jacobian
            );
            assert_eq!(
                ours.inverted_by_scaled_jacobian, vtk.inverted_by_scaled_jacobian,
                "{name} {type_name}: inverted by scaled Jacobian"
            );
            assert_eq!(
                ours.nonpositive_volume, vtk.inverted_by_volume,
                "{name} {type_name}: inverted by volume"
            );
            // Every cell VTK calls inverted is invalid by corner det J as well.
            assert!(ours.invalid >= vtk.inverted_by_volume, "{name} {type_name}");
        }
        // The fixtures do contain inverted cells of every type.
        assert!(report.inverted_by_scaled_jacobian > 0 && report.nonpositive_volume > 0);
    }
}

#[test]
fn tetrahedron_arc_equals_vtk_aspect_gamma_for_positive_volume() {
    let (fixture, mesh) = load("tetrahedron");
    let mut compared = 0;
    for (i, cell) in mesh.cells.iter().enumerate() {
        let corners = mesh.cell_points(cell);
        let ours = tet_aspect_ratio(corners.points());
        let gamma = fixture.tet_aspect_gamma[i].expect("a tetrahedron");
        if fixture.volume[i] > 0.0 {
            assert!(
                (ours - gamma).abs() <= 1e-9 * gamma,
                "cell {i}: {ours} vs {gamma}"
            );
            compared += 1;
        } else {
            // VTK takes |V|; 3.3.6's ARC uses the signed volume, so inverted is +∞.
            assert_eq!(ours, f64::INFINITY);
        }
    }
    assert!(compared > 20);
}

/// Runs `roimesh quality ARGS` and returns (success, stdout, stderr).
fn roimesh_quality(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_roimesh"))
        .arg("quality")
        .args(args)
        .output()
        .expect("run roimesh");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn roimesh_quality_on_vtk_written_files_matches_vtk() {
    // The .vtu files are VTK's own output at its default settings (appended, zlib,
    // Float32 points, Int64 connectivity).
    for name in FIXTURES {
        let (fixture, _) = load(name);
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/vtk_quality")
            .join(format!("{name}.vtu"));
        let (ok, stdout, stderr) = roimesh_quality(&[path.to_str().unwrap()]);
        assert!(ok, "{name}: {stderr}");
        let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(report["elements"], fixture.cells.len());
        assert_eq!(report["nodes"], fixture.points.len());
        for key in [
            "invalid_elements",
            "poor_elements",
            "worst_warping_factor",
            "by_type",
            "histogram",
        ] {
            assert!(report.get(key).is_some(), "{name}: no {key}");
        }
        let by_type = report["by_type"].as_object().unwrap();
        assert_eq!(by_type.len(), fixture.summary.len());
        for (type_name, vtk) in &fixture.summary {
            let ours = &by_type[type_name];
            assert_eq!(ours["count"], vtk.count);
            let min = ours["scaled_jacobian"]["min"].as_f64().unwrap();
            assert!(
                (min - vtk.min_scaled_jacobian).abs() <= 1e-9,
                "{name} {type_name}: {min} vs VTK {}",
                vtk.min_scaled_jacobian
            );
            assert_eq!(
                ours["inverted_by_scaled_jacobian"],
                vtk.inverted_by_scaled_jacobian
            );
            assert_eq!(ours["nonpositive_volume"], vtk.inverted_by_volume);
            for key in ["volume_fraction", "jacobian_ratio", "aspect_ratio"] {
                assert!(ours.get(key).is_some(), "{name} {type_name}: no {key}");
            }
        }
    }
}

#[test]
fn roimesh_quality_refuses_bad_input_with_a_message() {
    let (ok, _, stderr) = roimesh_quality(&["/nonexistent/mesh.vtu"]);
    assert!(!ok);
    assert!(stderr.contains("/nonexistent/mesh.vtu"), "{stderr}");
    let dir = tempfile::tempdir().unwrap();
    let truncated = dir.path().join("truncated.vtu");
    let vtu = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/vtk_quality/hexahedron.vtu"),
    )
    .unwrap();
    std::fs::write(&truncated, &vtu[..vtu.len() / 2]).unwrap();
    let (ok, stdout, stderr) = roimesh_quality(&[truncated.to_str().unwrap()]);
    assert!(!ok && stdout.is_empty());
    assert!(stderr.starts_with("roimesh: cannot read"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let good = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/vtk_quality/prism.vtu");
    let (ok, _, stderr) = roimesh_quality(&[good.to_str().unwrap(), "--threshold", "0.5"]);
    assert!(!ok);
    assert!(stderr.contains("threshold"), "{stderr}");
}

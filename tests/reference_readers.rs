//! Every format roimesh writes that a reference tool reads, opened by it
//! (issue 18): VTK 9 for VTU and legacy VTK (with vtkMeshQuality's scaled
//! Jacobian beside ours), Gmsh's Python API for MSH (one physical group per
//! RoI, the rest and the boundary), meshio for VTU, VTK, MSH and INP. (No
//! tool at hand reads FEBio decks: `tests/solver_decks.rs` checks them
//! against FEBio's documented rules and shape functions; CalculiX runs the INP.) The tools are
//! Python packages (`vtk`, `gmsh`, `meshio` from PyPI, installed by
//! `.ci/run`); `scripts/read_back.py` reads the files and prints what it
//! sees, the assertions are here. Without the packages the test is skipped,
//! except under CI (`CI=true`), where that is a failure.

use roimesh::io::{write_volume_annotated, Annotations, VolumeFormat};
use roimesh::pipeline::mesh::run_mesh;
use roimesh::pipeline::repair::run_repair;
use roimesh::pipeline::{
    MeshOptions, MeshRequest, Progress, RepairOptions, RepairRequest, RoiSpec,
};
use roimesh::{CellKind, Point, VolumeMesh};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

/// What `scripts/read_back.py` saw, or None when a tool is missing (outside CI).
fn read_back(dir: &Path) -> Option<Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/read_back.py");
    let run = Command::new("python3").arg(script).arg(dir).output();
    let missing = match &run {
        Ok(out) if out.status.code() == Some(3) => {
            Some(String::from_utf8_lossy(&out.stderr).into_owned())
        }
        Ok(_) => None,
        Err(e) => Some(format!("python3: {e}")),
    };
    if let Some(why) = missing {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "the reference readers are missing under CI ({why}): .ci/run installs vtk, gmsh and meshio"
        );
        eprintln!("skipped: {why} (pip install vtk gmsh meshio)");
        return None;
    }
    let out = run.unwrap();
    assert!(
        out.status.success(),
        "read_back.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("read_back.py prints JSON"))
}

fn write(mesh: &VolumeMesh, notes: &Annotations, path: &Path) {
    let format = VolumeFormat::from_path(path).unwrap();
    let mut file = std::fs::File::create(path).unwrap();
    write_volume_annotated(mesh, format, notes, &mut file).unwrap();
}

/// A fitted sphere with two RoIs (balls at x = ±30): every cell kind, RoI
/// ids 0, 1 and 2.
fn two_roi_mesh() -> (VolumeMesh, Annotations) {
    let sphere = roimesh::shapes::icosphere(Point::new(0.0, 0.0, 0.0), 40.0, 3);
    let request = MeshRequest {
        surface: roimesh::surface::validate(sphere).unwrap(),
        rois: vec![
            RoiSpec::Sphere {
                centre: [30.0, 0.0, 0.0],
                radius: 12.0,
            },
            RoiSpec::Sphere {
                centre: [-30.0, 0.0, 0.0],
                radius: 12.0,
            },
        ],
        node_budget: 5000,
        options: MeshOptions {
            units: Some("mm".into()),
            ..MeshOptions::default()
        },
    };
    let outcome = run_mesh(&request, &Progress::silent()).unwrap();
    (outcome.mesh, outcome.annotations)
}

fn count(value: &Value, key: &str) -> u64 {
    value.get(key).and_then(Value::as_u64).unwrap_or(0)
}

#[test]
fn vtk_gmsh_and_meshio_read_every_format_with_its_fields_and_groups() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, mut notes) = two_roi_mesh();
    notes.job_id = Some("3f1c2d9e-0000-4000-8000-000000000018".into());
    for format in VolumeFormat::ALL {
        write(
            &mesh,
            &notes,
            &dir.path().join(format!("mesh.{}", format.extension())),
        );
    }
    // A repaired mesh: interior nodes moved as a registration would, repaired.
    let mut moved = mesh.clone();
    let boundary = moved.boundary_mask();
    let mut shifted = 0;
    for (i, p) in moved.points.iter_mut().enumerate() {
        if !boundary[i] && i % 7 == 0 {
            p.x += 1.5 * ((i % 5) as f64 - 2.0);
            shifted += 1;
        }
    }
    let repaired = run_repair(
        &RepairRequest {
            mesh: moved,
            options: RepairOptions {
                units: Some("mm".into()),
                ..RepairOptions::default()
            },
        },
        &Progress::silent(),
    )
    .unwrap();
    let displacement = repaired
        .annotations
        .displacement
        .clone()
        .expect("a repair's displacement");
    let largest_displacement = displacement.iter().map(|d| d.norm()).fold(0.0, f64::max);
    assert!(
        largest_displacement > 0.0,
        "the repair moved {shifted} shifted nodes' cells"
    );
    write(
        &repaired.mesh,
        &repaired.annotations,
        &dir.path().join("repaired.vtu"),
    );

    let Some(seen) = read_back(dir.path()) else {
        return;
    };
    eprintln!(
        "VTK {} / Gmsh {} / meshio {}",
        seen["vtk_version"], seen["gmsh_version"], seen["meshio_version"]
    );
    let kinds = mesh.count_by_kind();
    let of = |kind: CellKind| {
        kinds
            .iter()
            .find(|(k, _)| *k == kind)
            .map_or(0, |(_, n)| *n) as u64
    };
    let (hex, prism, pyramid, tet) = (
        of(CellKind::Hexahedron),
        of(CellKind::Prism),
        of(CellKind::Pyramid),
        of(CellKind::Tetrahedron),
    );
    assert!(hex > 0 && prism > 0 && pyramid > 0 && tet > 0, "{kinds:?}");

    // VTK: both files, every cell, the RoIs told apart, our scaled Jacobian
    // vtkMeshQuality's to 1e-6.
    for key in ["vtu", "vtk"] {
        let v = &seen[key];
        assert_eq!(count(v, "cells"), mesh.cells.len() as u64, "{key}");
        assert_eq!(count(v, "points"), mesh.points.len() as u64, "{key}");
        for (name, n) in [
            ("hexahedron", hex),
            ("prism", prism),
            ("pyramid", pyramid),
            ("tetrahedron", tet),
        ] {
            assert_eq!(count(&v["types"], name), n, "{key} {name}");
        }
        assert_eq!(v["roi_ids"], serde_json::json!([0, 1, 2]), "{key}");
        let difference = v["scaled_jacobian_max_difference"].as_f64().unwrap();
        assert!(
            difference <= 1e-6,
            "{key}: scaled Jacobian off vtkMeshQuality's by {difference}"
        );
        for array in [
            "region",
            "roi_id",
            "on_boundary",
            "valid",
            "scaled_jacobian",
            "jacobian_ratio",
            "aspect_ratio",
        ] {
            assert!(
                v["cell_arrays"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|a| a == array),
                "{key} lacks {array}: {}",
                v["cell_arrays"]
            );
        }
        eprintln!(
            "VTK reads {key}: {} cells, roi_id {}, scaled Jacobian max |ours − vtkMeshQuality| {difference:.1e}, min {:.3}",
            v["cells"], v["roi_ids"], v["scaled_jacobian_min"]
        );
    }
    assert!(
        seen["vtk"]["title"].as_str().unwrap().contains("units mm"),
        "{}",
        seen["vtk"]["title"]
    );
    // The repaired mesh's displacement: a 3-vector per node, as ours.
    let r = &seen["repaired_vtu"];
    assert_eq!(count(r, "displacement_components"), 3);
    let theirs = r["displacement_max"].as_f64().unwrap();
    assert!(
        (theirs - largest_displacement).abs() < 1e-9,
        "{theirs} vs {largest_displacement}"
    );

    // Gmsh: one physical group per RoI, the rest and the boundary.
    let groups = &seen["msh"]["groups"];
    let elements = |name: &str| {
        groups
            .get(name)
            .unwrap_or_else(|| panic!("no physical group {name}: {groups}"))["elements"]
            .as_u64()
            .unwrap()
    };
    let by_roi = |k: u8| mesh.cells.iter().filter(|c| c.tags.roi_id == k).count() as u64;
    assert_eq!(elements("roi_1"), by_roi(1));
    assert_eq!(elements("roi_2"), by_roi(2));
    assert_eq!(elements("rest"), by_roi(0));
    assert_eq!(elements("roi"), by_roi(1) + by_roi(2));
    assert_eq!(elements("boundary"), mesh.boundary_faces().len() as u64);
    assert_eq!(groups["boundary"]["dim"], 2);
    assert_eq!(
        count(&seen["msh"], "views"),
        5,
        "four quality views and on_boundary"
    );
    eprintln!("Gmsh reads msh: physical groups {groups}");

    // meshio: every format it knows, every cell (its INP reader takes our
    // collapsed-brick pyramids as hexahedra).
    for key in ["vtu", "vtk", "msh", "inp"] {
        let m = &seen["meshio"][key];
        assert!(
            m.get("error").is_none(),
            "meshio cannot read {key}: {}",
            m["error"]
        );
        assert_eq!(count(m, "points"), mesh.points.len() as u64, "meshio {key}");
        let t = &m["types"];
        assert_eq!(count(t, "wedge"), prism, "meshio {key}");
        assert_eq!(count(t, "tetra"), tet, "meshio {key}");
        if key == "inp" {
            assert_eq!(count(t, "hexahedron"), hex + pyramid, "meshio {key}");
        } else {
            assert_eq!(count(t, "hexahedron"), hex, "meshio {key}");
            assert_eq!(count(t, "pyramid"), pyramid, "meshio {key}");
        }
    }
}

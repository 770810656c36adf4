//! Round trips through every format and cell type, and the file-level API.

use super::samples::{hex_block, mixed_mesh};
use super::*;
use crate::mesh::{CellTags, Point};

fn round_trip(mesh: &VolumeMesh, format: VolumeFormat) -> VolumeMesh {
    let mut out = Vec::new();
    write_volume(mesh, format, &mut out).unwrap();
    read_volume(&out, format).unwrap_or_else(|e| panic!("{format}: {e}"))
}

#[test]
fn every_format_round_trips_the_mixed_mesh_with_its_tags() {
    let mesh = mixed_mesh();
    assert_eq!(mesh.count_by_kind().map(|(_, n)| n), [1, 1, 1, 1]);
    for format in VolumeFormat::ALL {
        assert_eq!(round_trip(&mesh, format), mesh, "{format}");
    }
}

#[test]
fn every_format_round_trips_each_cell_kind_alone_and_odd_tags() {
    let full = mixed_mesh();
    for keep in 0..full.cells.len() {
        let mut mesh = VolumeMesh::new(full.points.clone(), vec![full.cells[keep]]);
        mesh.mark_boundary();
        for format in VolumeFormat::ALL {
            assert_eq!(
                round_trip(&mesh, format),
                mesh,
                "{format} {:?}",
                full.cells[keep].kind
            );
        }
    }
    // Tags that disagree with the topology (as a repaired mesh may carry) survive too.
    let mut mesh = hex_block(2);
    mesh.cells[3].tags = CellTags::in_roi(3);
    let topological = mesh.boundary_nodes.clone();
    mesh.boundary_nodes.retain(|&n| n % 3 != 0);
    for format in VolumeFormat::ALL {
        let back = round_trip(&mesh, format);
        if format == VolumeFormat::Msh {
            // MSH carries the boundary as faces: its node set is theirs.
            assert_eq!(back.cells, mesh.cells);
            assert_eq!(back.boundary_nodes, topological);
        } else {
            assert_eq!(back, mesh, "{format}");
        }
    }
}

#[test]
fn coordinates_survive_bit_for_bit() {
    let mut mesh = mixed_mesh();
    mesh.points[3] = Point::new(0.1 + 0.2, -1.0 / 3.0, 1e-17);
    for format in VolumeFormat::ALL {
        assert_eq!(round_trip(&mesh, format).points, mesh.points, "{format}");
    }
}

#[test]
fn formats_from_extensions_and_content() {
    assert_eq!(VolumeFormat::from_extension("VTU"), Some(VolumeFormat::Vtu));
    assert_eq!(
        VolumeFormat::from_path(Path::new("a/b.msh")),
        Some(VolumeFormat::Msh)
    );
    assert_eq!(VolumeFormat::from_path(Path::new("a/b.stl")), None);
    let mesh = mixed_mesh();
    for format in VolumeFormat::ALL {
        let mut out = Vec::new();
        write_volume(&mesh, format, &mut out).unwrap();
        assert_eq!(VolumeFormat::sniff(&out), Some(format));
        assert!(!format.media_type().is_empty());
    }
}

#[test]
fn files_are_written_atomically_and_read_back_by_extension_or_content() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = mixed_mesh();
    for format in VolumeFormat::ALL {
        let path = dir.path().join(format!("mesh.{}", format.extension()));
        write_volume_file(&mesh, &Default::default(), &path).unwrap();
        assert_eq!(read_volume_file(&path).unwrap(), mesh);
        let renamed = dir.path().join(format!("mesh_{}.data", format.name()));
        std::fs::rename(&path, &renamed).unwrap();
        assert_eq!(
            read_volume_file(&renamed).unwrap(),
            mesh,
            "sniffed {format}"
        );
    }
    // No temporary files are left behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    assert!(write_volume_file(&mesh, &Default::default(), &dir.path().join("mesh.xyz")).is_err());
    assert!(matches!(
        read_volume_file(&dir.path().join("missing.vtu")),
        Err(MeshReadError::Io { .. })
    ));
}

#[test]
fn readers_check_the_topology() {
    let mut mesh = mixed_mesh();
    mesh.points.truncate(11); // the tetrahedron's apex is gone
    for format in [VolumeFormat::Vtu, VolumeFormat::Vtk] {
        let mut out = Vec::new();
        write_volume(&mesh, format, &mut out).unwrap();
        match read_volume(&out, format) {
            Err(MeshReadError::Topology { source, .. }) => {
                assert!(
                    matches!(
                        source,
                        TopologyError::NodeOutOfRange {
                            cell: 3,
                            node: 11,
                            ..
                        }
                    ),
                    "{source}"
                )
            }
            other => panic!("{format}: {other:?}"),
        }
    }
}

#[test]
fn empty_and_garbage_inputs_are_typed_errors() {
    for format in VolumeFormat::ALL {
        for input in [
            &b""[..],
            b"\x00\xff\x10garbage",
            b"<VTKFile",
            b"# vtk DataFile Version 3.0\n",
        ] {
            assert!(read_volume(input, format).is_err(), "{format} {input:?}");
        }
    }
}

#[test]
fn every_format_carries_the_units_version_and_job_and_reads_back_the_same_mesh() {
    let mesh = mixed_mesh();
    let notes = Annotations {
        units: Some("mm".into()),
        job_id: Some("0d6f-42".into()),
        displacement: Some(
            (0..mesh.points.len())
                .map(|i| nalgebra::Vector3::new(i as f64, 0.5, -0.25))
                .collect(),
        ),
    };
    for format in VolumeFormat::ALL {
        let mut out = Vec::new();
        write_volume_annotated(&mesh, format, &notes, &mut out).unwrap();
        let text = String::from_utf8_lossy(&out).into_owned();
        let head: String = text.lines().take(12).collect::<Vec<_>>().join("\n");
        assert!(
            head.contains(ROIMESH_VERSION) && head.contains("mm") && head.contains("0d6f-42"),
            "{format}: {head}"
        );
        assert_eq!(read_volume(&out, format).unwrap(), mesh, "{format}");
        // The displacement, where the format has point vectors.
        match format {
            VolumeFormat::Vtu => {
                assert!(text.contains(r#"Name="displacement" NumberOfComponents="3""#))
            }
            VolumeFormat::Vtk => {
                assert!(text.contains("VECTORS displacement double\n0.0 0.5 -0.25\n1.0 0.5 -0.25\n"))
            }
            VolumeFormat::Msh => {
                assert!(text.contains("\"displacement\"\n1\n0\n3\n0\n3\n12\n1 0.0 0.5 -0.25\n"))
            }
            VolumeFormat::Inp | VolumeFormat::Feb => {}
        }
    }
    // Unstated units are "unknown"; a displacement of the wrong length is left out.
    let unknown = Annotations {
        displacement: Some(vec![nalgebra::Vector3::zeros(); 3]),
        ..Annotations::default()
    };
    let mut out = Vec::new();
    write_volume_annotated(&mesh, VolumeFormat::Vtk, &unknown, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert!(text.lines().nth(1).unwrap().contains("units unknown"));
    assert!(!text.contains("displacement"));
}

#[test]
fn units_are_short_plain_words() {
    for ok in ["mm", "m", "cm", "um", "in", "mm^3", "voxel_0.5mm", "m-s"] {
        assert_eq!(check_units(ok), Ok(()), "{ok}");
    }
    for bad in [
        "",
        "mm mm",
        "<b>",
        "m\"",
        "a--b",
        "m---",
        "µm",
        "m\n",
        &"m".repeat(33),
    ] {
        assert!(check_units(bad).is_err(), "{bad:?}");
    }
    // Written without the check, dashes and line breaks still make a
    // well-formed comment and a one-line title.
    let notes = Annotations {
        units: Some("m---\n*NODE".into()),
        job_id: Some("a--b".into()),
        displacement: None,
    };
    let comment = notes.comment();
    assert!(
        !comment.contains("--") && !comment.ends_with('-'),
        "{comment}"
    );
    assert!(!notes.title().contains('\n'), "{}", notes.title());
    for format in [VolumeFormat::Vtu, VolumeFormat::Feb] {
        let mut out = Vec::new();
        write_volume_annotated(&mixed_mesh(), format, &notes, &mut out).unwrap();
        assert_eq!(read_volume(&out, format).unwrap(), mixed_mesh(), "{format}");
    }
}

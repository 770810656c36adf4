//! Our VTU and legacy VTK readers on files VTK 9.7 itself wrote, in every
//! encoding (ASCII, base64, appended raw/base64, zlib with UInt32/UInt64
//! headers and several blocks, Float32 points as ParaView writes them, legacy
//! ASCII/BINARY in versions 4.2 and 5.1), with lower-dimensional cells that
//! must be skipped and a voxel that must become a hexahedron.
//!
//! `scripts/make_vtk_fixtures.py` generated `tests/data/vtk/*`; each JSON holds
//! what VTK reads back from its file (exact points, cells in our terms, region).

use roimesh::io::{read_volume_file, VolumeFormat};
use roimesh::{CellKind, Region, VolumeMesh};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
struct Expected {
    vtk_version: String,
    /// f64 bit patterns of the points (serde_json's default float parsing is
    /// not correctly rounded, so the decimal `points` are for reading only).
    points_bits: Vec<[u64; 3]>,
    cells: Vec<ExpectedCell>,
    region: Option<Vec<u8>>,
}

#[derive(Deserialize)]
struct ExpectedCell {
    kind: String,
    nodes: Vec<u32>,
}

const FIXTURES: [&str; 12] = [
    "xml_ascii.vtu",
    "xml_binary.vtu",
    "xml_binary_zlib_uint32.vtu",
    "xml_appended_raw.vtu",
    "xml_appended_base64.vtu",
    "xml_default_zlib.vtu",
    "xml_paraview_float32.vtu",
    "xml_no_tags_voxel.vtu",
    "legacy_ascii.vtk",
    "legacy_binary.vtk",
    "legacy_ascii_v42.vtk",
    "legacy_binary_v42.vtk",
];

fn dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/vtk")
}

#[test]
fn every_vtk_written_file_reads_as_vtk_reads_it() {
    for name in FIXTURES {
        let path = dir().join(name);
        let json = path.with_extension("json");
        let expected: Expected =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert!(expected.vtk_version.starts_with('9'));
        let mesh: VolumeMesh = read_volume_file(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        let points: Vec<[f64; 3]> = mesh.points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let expected_points: Vec<[f64; 3]> = expected
            .points_bits
            .iter()
            .map(|b| b.map(f64::from_bits))
            .collect();
        // Bit for bit, ASCII included: both sides parse the same text correctly rounded.
        assert_eq!(points, expected_points, "{name}: points");
        assert_eq!(mesh.cells.len(), expected.cells.len(), "{name}: cell count");
        for (k, (got, want)) in mesh.cells.iter().zip(&expected.cells).enumerate() {
            assert_eq!(got.kind.name(), want.kind, "{name}: cell {k} kind");
            assert_eq!(got.nodes(), &want.nodes[..], "{name}: cell {k} nodes");
        }
        match &expected.region {
            Some(region) => {
                let got: Vec<u8> = mesh
                    .cells
                    .iter()
                    .map(|c| (c.tags.region == Region::Roi) as u8)
                    .collect();
                assert_eq!(&got, region, "{name}: region");
            }
            None => assert!(mesh.cells.iter().all(|c| c.tags.region == Region::Rest)),
        }
        // No boundary data in VTK's files: it is computed from the faces used once.
        let mut recomputed = mesh.clone();
        recomputed.mark_boundary();
        assert_eq!(recomputed, mesh, "{name}: boundary");
        assert!(!mesh.boundary_nodes.is_empty());
    }
}

#[test]
fn the_fixtures_cover_every_kind_and_the_voxel_conversion() {
    let mesh = read_volume_file(&dir().join("xml_no_tags_voxel.vtu")).unwrap();
    let counts = mesh.count_by_kind();
    assert_eq!(
        counts
            .iter()
            .find(|(k, _)| *k == CellKind::Hexahedron)
            .unwrap()
            .1,
        2
    );
    for kind in [CellKind::Prism, CellKind::Pyramid, CellKind::Tetrahedron] {
        assert_eq!(counts.iter().find(|(k, _)| *k == kind).unwrap().1, 1);
    }
    // The converted voxel has positive volume in VTK's hexahedron order:
    // (1-0) × (3-0) points towards node 4.
    let hex = mesh.cells.last().unwrap();
    let p: Vec<_> = hex
        .nodes()
        .iter()
        .map(|&n| mesh.points[n as usize])
        .collect();
    let normal = (p[1] - p[0]).cross(&(p[3] - p[0]));
    assert!(normal.dot(&(p[4] - p[0])) > 0.0);
    let bytes = std::fs::read(dir().join("legacy_binary.vtk")).unwrap();
    assert_eq!(VolumeFormat::sniff(&bytes), Some(VolumeFormat::Vtk));
}

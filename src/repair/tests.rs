use super::synthetic::*;
use super::*;
use crate::mesh::VolumeMesh;

fn run(mesh: &mut VolumeMesh, threshold: f64, boundary: BoundaryNodes) -> RepairReport {
    let settings = RepairSettings {
        threshold,
        boundary,
        ..RepairSettings::default()
    };
    repair(mesh, &settings, &Progress::silent()).expect("repair runs")
}

#[test]
fn an_undeformed_grid_is_left_alone() {
    let mut mesh = hex_grid(3, 3, 3, 1.0);
    let report = run(&mut mesh, 30.0, BoundaryNodes::Slide);
    assert_eq!(report.displacement.nodes_moved, 0);
    assert_eq!(report.validity.regions_found, 0);
    assert_eq!(report.after.min_jacobian_ratio, 1.0);
}

/// The 3×3 hexahedra of thesis figure 3.7, built from its description: a 3×3×1
/// grid of unit cubes whose top-layer nodes 1, 2 and 3 a registration moved. The
/// text gives no coordinates, only that three cells become invalid with a worst
/// Jac_ratio of −3.06, so we push node 1 = (1,1,1) diagonally almost onto the
/// undeformed node (2,2,1), and let its neighbours 2 = (2,1,1) and 3 = (1,2,1)
/// follow part of the way; the moves are in the top plane, so sliding boundary
/// nodes keep the top face flat and the side faces between the cells twist
/// (worst WF 1.757; the thesis' figure has 1.886). Every node of a one-layer grid
/// is on the boundary, so the example runs with sliding boundary nodes.
fn figure_3_7() -> VolumeMesh {
    let mut mesh = hex_grid(3, 3, 1, 1.0);
    let node = |i, j, k| lattice_index(3, 3, i, j, k) as usize;
    mesh.points[node(1, 1, 1)] += nalgebra::Vector3::new(0.9, 0.9, 0.0);
    mesh.points[node(2, 1, 1)] += nalgebra::Vector3::new(0.7, 0.7, 0.0);
    mesh.points[node(1, 2, 1)] += nalgebra::Vector3::new(0.0, -0.38, 0.0);
    mesh
}

#[test]
fn figure_3_7_input_has_three_invalid_cells_worst_ratio_minus_3_06() {
    let table = JacobianTable::of(&figure_3_7(), 30.0);
    assert_eq!(table.invalid_cells, 3);
    assert!(
        (table.min_jacobian_ratio + 3.0547).abs() < 1e-3,
        "{table:?}"
    );
    assert!(
        (table.worst_warping_factor - 1.7567).abs() < 1e-3,
        "{table:?}"
    );
}

#[test]
fn figure_3_7_is_valid_after_the_validity_stage_and_below_each_threshold() {
    for threshold in [30.0, 2.0, 1.5] {
        let mut mesh = figure_3_7();
        let report = run(&mut mesh, threshold, BoundaryNodes::Slide);
        eprintln!(
            "threshold {threshold}: {}",
            serde_json::to_string(&report).unwrap()
        );
        assert_eq!(report.after_validity.invalid_cells, 0, "{report:?}");
        assert_eq!(report.after.invalid_cells, 0);
        assert_eq!(report.after.poor_cells, 0, "{report:?}");
        assert!(report.after.max_jacobian_ratio < threshold);
        assert!(report.validity.unrepaired.is_empty() && report.quality.unrepaired.is_empty());
        // The top face stays the plane z = 1 and the bottom one z = 0.
        for (n, p) in mesh.points.iter().enumerate() {
            let expected = if n < 16 { 0.0 } else { 1.0 };
            assert!(
                (p.z - expected).abs() < 1e-9,
                "node {n} left its face: {p:?}"
            );
        }
    }
}

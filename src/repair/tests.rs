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

/// A registered atlas: a smooth random field over the whole grid plus `pinches`
/// local folds in its interior, all seeded.
fn register(mesh: &mut VolumeMesh, seed: u64, pinches: usize, shift: (f64, f64)) {
    let mut rng = SplitMix64::new(seed);
    let (lo, hi) = bounds(mesh);
    let extent = (hi - lo).norm();
    SmoothField::random(&mut rng, 0.02 * extent, 0.3 * extent, 4).apply(mesh);
    for _ in 0..pinches {
        let centre = Point::new(
            rng.range(lo.x + 3.0, hi.x - 3.0),
            rng.range(lo.y + 3.0, hi.y - 3.0),
            rng.range(lo.z + 3.0, hi.z - 3.0),
        );
        let shift = rng.direction() * rng.range(shift.0, shift.1);
        pinch(mesh, centre, 0.8, shift);
    }
}

fn bounds(mesh: &VolumeMesh) -> (Point, Point) {
    let mut lo = mesh.points[0];
    let mut hi = mesh.points[0];
    for p in &mesh.points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    (lo, hi)
}

/// The nodes of the cells that are invalid or poor in `mesh`.
fn nodes_of_bad_cells(mesh: &VolumeMesh, threshold: f64) -> std::collections::BTreeSet<u32> {
    let mut out = std::collections::BTreeSet::new();
    for cell in &mesh.cells {
        let cp = mesh.cell_points(cell);
        if categorise(cell.kind, cp.points(), threshold) != Category::Good {
            out.extend(cell.nodes().iter().copied());
        }
    }
    out
}

/// Repairs a registered atlas and checks the claims on it.
fn check_registered_atlas(mut mesh: VolumeMesh, boundary: BoundaryNodes) -> RepairReport {
    let input = mesh.clone();
    let allowed_without_growth = nodes_of_bad_cells(&input, 30.0);
    let report = run(&mut mesh, 30.0, boundary);
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap());
    assert!(
        report.before.invalid_cells > 0,
        "the fixture must need repair"
    );
    assert_eq!(report.after.invalid_cells, 0, "{report:?}");
    assert_eq!(report.after.poor_cells, 0, "{report:?}");
    assert!(report.after.max_jacobian_ratio < 30.0);
    assert_eq!(report.after, JacobianTable::of(&mesh, 30.0));
    let grown: std::collections::BTreeSet<u32> = report
        .validity
        .growth
        .iter()
        .chain(&report.quality.growth)
        .flat_map(|g| g.added_nodes.iter().copied())
        .collect();
    for &n in &report.moved_nodes {
        assert!(
            allowed_without_growth.contains(&n) || grown.contains(&n),
            "node {n} moved although none of its cells was bad and no region grew onto it"
        );
    }
    assert_eq!(
        report.moved_nodes.len(),
        (0..mesh.points.len())
            .filter(|&n| mesh.points[n] != input.points[n])
            .count()
    );
    report
}

#[test]
fn registered_hexahedral_atlas_becomes_valid_and_good() {
    let mut mesh = hex_grid(20, 20, 20, 1.0);
    register(&mut mesh, 7, 60, (1.3, 1.7));
    let report = check_registered_atlas(mesh, BoundaryNodes::Slide);
    // Some folds left their bad nodes no room: regions grew (5.2.1) and still succeeded.
    assert!(!report.validity.growth.is_empty());
    assert!(report.validity.growth.iter().all(|g| g.repaired));
    // The pinches moved nodes by up to 1.7 edge lengths; the repair moves few
    // nodes (of 9261), by a fraction of one.
    let d = &report.displacement;
    assert!(d.nodes_moved < 200, "{d:?}");
    assert!(d.max_relative < 0.6 && d.mean_relative < 0.2, "{d:?}");
}

#[test]
fn the_prism_band_grid_is_conforming() {
    let (nx, ny, nz) = (6, 5, 4);
    let mut mesh = hex_grid_with_prism_band(nx, ny, nz, 1.0, 2..4);
    assert_eq!(mesh.cells.len(), 6 * 5 * 4 + 2 * 5 * 4);
    assert!(mesh.face_use().values().all(|&u| u <= 2));
    mesh.mark_boundary();
    let surface = (nx + 1) * (ny + 1) * (nz + 1) - (nx - 1) * (ny - 1) * (nz - 1);
    assert_eq!(mesh.boundary_nodes.len(), surface);
    assert_eq!(JacobianTable::of(&mesh, 30.0).max_jacobian_ratio, 1.0);
}

#[test]
fn registered_prism_band_atlas_becomes_valid_and_good() {
    let mut mesh = hex_grid_with_prism_band(20, 20, 12, 1.0, 4..8);
    register(&mut mesh, 11, 40, (1.3, 1.7));
    // And one fold inside the band, so that prisms are among the invalid cells.
    pinch(
        &mut mesh,
        Point::new(6.0, 10.0, 6.0),
        0.8,
        nalgebra::Vector3::new(1.2, 0.5, 0.3),
    );
    let invalid_prisms = mesh
        .cells
        .iter()
        .filter(|c| {
            c.kind == crate::mesh::CellKind::Prism
                && categorise(c.kind, mesh.cell_points(c).points(), 30.0) == Category::Invalid
        })
        .count();
    assert!(invalid_prisms > 0);
    let report = check_registered_atlas(mesh, BoundaryNodes::Fixed);
    let d = &report.displacement;
    assert!(d.nodes_moved < 60, "{d:?}");
    assert!(d.max_relative < 0.6 && d.mean_relative < 0.25, "{d:?}");
}

#[test]
fn results_do_not_depend_on_the_number_of_threads() {
    let mut input = hex_grid_with_prism_band(12, 12, 12, 1.0, 5..7);
    register(&mut input, 3, 12, (1.1, 1.4));
    let mut one = input.clone();
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let report_one = single.install(|| run(&mut one, 30.0, BoundaryNodes::Slide));
    let mut many = input.clone();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(4)
        .build()
        .unwrap();
    let report_many = pool.install(|| run(&mut many, 30.0, BoundaryNodes::Slide));
    assert!(report_one.validity.regions_found > 1);
    assert_eq!(one.points, many.points);
    assert_eq!(report_one, report_many);
}

/// Every boundary face of the input as triangles; a quadrilateral as both of its
/// splits, since a warped one is not one surface and a node slides on the split
/// through itself.
fn boundary_triangles(mesh: &VolumeMesh) -> Vec<[Point; 3]> {
    let mut out = Vec::new();
    for face in mesh.boundary_faces() {
        let p: Vec<Point> = face.iter().map(|&n| mesh.points[n as usize]).collect();
        let n = p.len();
        for start in 0..n {
            out.push([p[start], p[(start + 1) % n], p[(start + 2) % n]]);
        }
    }
    out
}

/// A curved block (smooth field) whose top face a registration pulled sideways at one node.
fn surface_pinch() -> VolumeMesh {
    let mut mesh = hex_grid(6, 6, 3, 1.0);
    let mut rng = SplitMix64::new(5);
    SmoothField::random(&mut rng, 0.3, 6.0, 3).apply(&mut mesh);
    let top = lattice_index(6, 6, 3, 3, 3) as usize;
    let neighbour = lattice_index(6, 6, 4, 3, 3) as usize;
    let towards = mesh.points[neighbour] - mesh.points[top];
    mesh.points[top] += towards * 1.3;
    mesh
}

#[test]
fn sliding_boundary_nodes_stay_on_the_input_surface() {
    let input = surface_pinch();
    let mut mesh = input.clone();
    let report = run(&mut mesh, 30.0, BoundaryNodes::Slide);
    assert!(report.before.invalid_cells > 0);
    assert_eq!(report.after.invalid_cells, 0, "{report:?}");
    assert_eq!(report.after.poor_cells, 0, "{report:?}");
    let triangles = boundary_triangles(&input);
    let mut mask = input.clone();
    mask.mark_boundary();
    let on_boundary = mask.boundary_mask();
    let mut moved_on_boundary = 0;
    for &n in &report.moved_nodes {
        if on_boundary[n as usize] {
            moved_on_boundary += 1;
            let p = mesh.points[n as usize];
            let q = boundary::closest_point_on_triangles(p, &triangles).unwrap();
            assert!(
                (p - q).norm() < 1e-9,
                "node {n} left the surface by {}",
                (p - q).norm()
            );
        }
    }
    assert!(
        moved_on_boundary > 0,
        "the pinched node is on the surface and must slide"
    );
}

#[test]
fn fixed_boundary_nodes_never_move() {
    let input = surface_pinch();
    let mut mesh = input.clone();
    let report = run(&mut mesh, 30.0, BoundaryNodes::Fixed);
    let mut marked = input.clone();
    marked.mark_boundary();
    for &n in &marked.boundary_nodes {
        assert_eq!(
            mesh.points[n as usize], input.points[n as usize],
            "boundary node {n} moved"
        );
    }
    // The pinched node cannot move, so its interior neighbours had to (5.2.1), or the
    // region is reported; either way nothing got worse.
    assert!(report.after.invalid_cells <= report.before.invalid_cells);
    assert!(report.after.invalid_cells == 0 || !report.validity.unrepaired.is_empty());
    assert!(!report.validity.growth.is_empty(), "{report:?}");
}

#[test]
fn a_region_without_movable_nodes_is_reported_not_looped_on() {
    // One inverted tetrahedron: every node is on the boundary and fixed.
    let mut mesh = VolumeMesh::new(
        vec![
            Point::new(0., 0., 0.),
            Point::new(1., 0., 0.),
            Point::new(0., 1., 0.),
            Point::new(0., 0., -1.),
        ],
        vec![crate::mesh::Cell::tet([0, 1, 2, 3])],
    );
    let input = mesh.clone();
    let report = run(&mut mesh, 30.0, BoundaryNodes::Fixed);
    assert_eq!(mesh.points, input.points);
    assert_eq!(report.validity.regions_found, 1);
    assert_eq!(report.validity.regions_repaired, 0);
    let unrepaired = &report.validity.unrepaired[0];
    assert_eq!(unrepaired.bad_nodes, vec![0, 1, 2, 3]);
    assert_eq!(unrepaired.cells, vec![0]);
    assert_eq!(unrepaired.rings_grown, 3);
    assert!(
        unrepaired.reason.contains("none of its nodes may move"),
        "{}",
        unrepaired.reason
    );
    assert!(unrepaired.worst_jacobian_ratio < 0.0);
    assert_eq!(report.after.invalid_cells, 1);
}

#[test]
fn locked_nodes_and_bad_settings() {
    let mut mesh = surface_pinch();
    let bad = RepairSettings {
        threshold: 1.0,
        ..RepairSettings::default()
    };
    assert_eq!(
        repair(&mut mesh, &bad, &Progress::silent()),
        Err(RepairError::InvalidThreshold(1.0))
    );
    let out_of_range = RepairSettings {
        locked_nodes: vec![1_000_000],
        ..RepairSettings::default()
    };
    assert!(matches!(
        repair(&mut mesh, &out_of_range, &Progress::silent()),
        Err(RepairError::LockedNodeOutOfRange {
            node: 1_000_000,
            ..
        })
    ));
    let token = crate::run::CancelToken::new();
    token.cancel();
    let cancelled = Progress::new(|_, _| {}, token);
    assert_eq!(
        repair(&mut mesh, &RepairSettings::default(), &cancelled),
        Err(RepairError::Cancelled)
    );
    // Locking every node leaves the mesh as it was and says why.
    let input = mesh.clone();
    let all = RepairSettings {
        locked_nodes: (0..mesh.points.len() as u32).collect(),
        ..RepairSettings::default()
    };
    let report = repair(&mut mesh, &all, &Progress::silent()).unwrap();
    assert_eq!(mesh.points, input.points);
    assert!(!report.validity.unrepaired.is_empty());
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

        /// Repair never makes a valid cell invalid, so never a valid mesh invalid
        /// and never more invalid cells than it was given.
        #[test]
        fn repair_never_invalidates_a_valid_cell(
            seed in any::<u64>(),
            jitter in 0.0f64..0.75,
            threshold in 1.5f64..40.0,
            slide in any::<bool>(),
            prisms in any::<bool>(),
        ) {
            let mut mesh = if prisms {
                hex_grid_with_prism_band(3, 3, 3, 1.0, 1..2)
            } else {
                hex_grid(3, 3, 3, 1.0)
            };
            let mut rng = SplitMix64::new(seed);
            for p in &mut mesh.points {
                *p += rng.direction() * (jitter * rng.unit());
            }
            let input = mesh.clone();
            let boundary = if slide { BoundaryNodes::Slide } else { BoundaryNodes::Fixed };
            let report = run(&mut mesh, threshold, boundary);
            prop_assert!(report.after.invalid_cells <= report.before.invalid_cells);
            for (i, cell) in mesh.cells.iter().enumerate() {
                let was = categorise(cell.kind, input.cell_points(cell).points(), threshold);
                let now = categorise(cell.kind, mesh.cell_points(cell).points(), threshold);
                if was != Category::Invalid {
                    prop_assert!(now != Category::Invalid, "cell {} became invalid", i);
                }
                if was == Category::Good {
                    prop_assert!(now == Category::Good, "good cell {} got worse", i);
                }
            }
        }
    }
}

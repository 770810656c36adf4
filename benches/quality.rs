//! The quality report of a ~1M-cell mixed mesh built in code: a perturbed structured
//! hexahedral grid with some cells split into prisms, tetrahedra and pyramids.
//!
//! `cargo bench --bench quality`

use criterion::{criterion_group, criterion_main, Criterion};
use roimesh::quality::{evaluate_cells, QualityReport, DEFAULT_POOR_THRESHOLD};
use roimesh::{Cell, CellKind, Point, VolumeMesh};
use std::hint::black_box;
use std::time::Duration;

/// A deterministic pseudo-random offset in [−1, 1] (SplitMix64); no need for a rand crate.
fn jitter(seed: u64) -> f64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

fn signed_volume(kind: CellKind, mesh: &VolumeMesh, nodes: &[u32]) -> f64 {
    let cell = Cell::new(kind, nodes).unwrap();
    roimesh::quality::volume::cell_volume(kind, mesh.cell_points(&cell).points())
}

/// `n`³ unit cubes; of every 20 cells, two are split into 2 prisms, two into 6 tetrahedra
/// (around the diagonal 0-6) and one into 6 pyramids around an added centre node. Nodes
/// are then moved by up to 20% of the spacing.
fn mixed_mesh(n: u32) -> VolumeMesh {
    let m = n + 1;
    let id = |x: u32, y: u32, z: u32| x + m * (y + m * z);
    let mut points = Vec::with_capacity((m * m * m) as usize + (n * n * n / 20) as usize);
    for z in 0..m {
        for y in 0..m {
            for x in 0..m {
                points.push(Point::new(x as f64, y as f64, z as f64));
            }
        }
    }
    let mut mesh = VolumeMesh::new(points, Vec::new());
    let tets = [
        [0, 1, 2, 6],
        [0, 2, 3, 6],
        [0, 3, 7, 6],
        [0, 7, 4, 6],
        [0, 4, 5, 6],
        [0, 5, 1, 6],
    ];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let h = [
                    id(x, y, z),
                    id(x + 1, y, z),
                    id(x + 1, y + 1, z),
                    id(x, y + 1, z),
                    id(x, y, z + 1),
                    id(x + 1, y, z + 1),
                    id(x + 1, y + 1, z + 1),
                    id(x, y + 1, z + 1),
                ];
                let index = x + n * (y + n * z);
                match index % 20 {
                    3 | 13 => {
                        mesh.cells
                            .push(Cell::prism([h[0], h[1], h[2], h[4], h[5], h[6]]));
                        mesh.cells
                            .push(Cell::prism([h[0], h[2], h[3], h[4], h[6], h[7]]));
                    }
                    7 | 17 => {
                        for t in tets {
                            let mut nodes = t.map(|i| h[i]);
                            if signed_volume(CellKind::Tetrahedron, &mesh, &nodes) < 0.0 {
                                nodes.swap(0, 1);
                            }
                            mesh.cells.push(Cell::tet(nodes));
                        }
                    }
                    11 => {
                        let centre = mesh.points.len() as u32;
                        mesh.points.push(Point::new(
                            x as f64 + 0.5,
                            y as f64 + 0.5,
                            z as f64 + 0.5,
                        ));
                        for face in CellKind::Hexahedron.faces() {
                            // Faces point outwards; a pyramid's base turns towards its apex.
                            mesh.cells.push(Cell::pyramid([
                                h[face[3]], h[face[2]], h[face[1]], h[face[0]], centre,
                            ]));
                        }
                    }
                    _ => mesh.cells.push(Cell::hex(h)),
                }
            }
        }
    }
    for (i, p) in mesh.points.iter_mut().enumerate() {
        let s = 3 * i as u64;
        p.x += 0.2 * jitter(s);
        p.y += 0.2 * jitter(s + 1);
        p.z += 0.2 * jitter(s + 2);
    }
    mesh
}

fn bench(c: &mut Criterion) {
    let mesh = mixed_mesh(82);
    let report = QualityReport::evaluate(&mesh, DEFAULT_POOR_THRESHOLD);
    let types: Vec<String> = report
        .by_type
        .iter()
        .map(|(k, t)| format!("{} {}", t.count, k.name()))
        .collect();
    eprintln!(
        "mesh: {} nodes, {} cells ({}); invalid {}, poor {}, min scaled Jacobian {:.3}; {} threads",
        report.nodes,
        report.elements,
        types.join(", "),
        report.invalid_elements,
        report.poor_elements,
        report.min_scaled_jacobian,
        rayon::current_num_threads()
    );
    let mut group = c.benchmark_group("quality");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    group.bench_function("report_1M_mixed", |b| {
        b.iter(|| QualityReport::evaluate(black_box(&mesh), DEFAULT_POOR_THRESHOLD))
    });
    group.bench_function("evaluate_cells_1M_mixed", |b| {
        b.iter(|| evaluate_cells(black_box(&mesh), DEFAULT_POOR_THRESHOLD))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

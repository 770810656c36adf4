//! Repair of a registered ~93k-cell mixed atlas (hexahedra with a band of prisms)
//! with about 1% bad cells: a smooth random field plus local pinches.
//!
//! `cargo bench --bench repair`
//!
//! With `../shared/data/femur.off` present it also prints a one-off check on a
//! hexahedral grid clipped to the femur (not timed by criterion).

use criterion::{criterion_group, criterion_main, Criterion};
use roimesh::pipeline::Progress;
use roimesh::repair::synthetic::{hex_grid_with_prism_band, pinch, SmoothField, SplitMix64};
use roimesh::repair::{repair, JacobianTable, RepairSettings};
use roimesh::{Cell, Point, VolumeMesh};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Seeded registration: a smooth field, then pinches until ≥ 1% of cells are bad.
fn registered_atlas() -> VolumeMesh {
    let n = 44;
    let mut mesh = hex_grid_with_prism_band(n, n, n, 1.0, 20..24);
    let mut rng = SplitMix64::new(2009);
    SmoothField::random(&mut rng, 0.8, 15.0, 4).apply(&mut mesh);
    let target = mesh.cells.len() / 100;
    loop {
        let table = JacobianTable::of(&mesh, 30.0);
        eprintln!(
            "bad cells: {} invalid + {} poor",
            table.invalid_cells, table.poor_cells
        );
        if table.invalid_cells + table.poor_cells >= target {
            break;
        }
        for _ in 0..100 {
            let c = Point::new(
                rng.range(3.0, n as f64 - 3.0),
                rng.range(3.0, n as f64 - 3.0),
                rng.range(3.0, n as f64 - 3.0),
            );
            pinch(&mut mesh, c, 0.8, rng.direction() * rng.range(1.3, 1.7));
        }
    }
    mesh
}

fn summary(label: &str, mesh: &VolumeMesh, seconds: f64) {
    let mut repaired = mesh.clone();
    let report = repair(
        &mut repaired,
        &RepairSettings::default(),
        &Progress::silent(),
    )
    .unwrap();
    println!(
        "{label}: {} cells, before: {} invalid, {} poor (Jac_ratio {:.3} .. {:.1}); after: {} invalid, {} poor (max {:.3}); \
         regions {}+{} (unrepaired {}+{}, grown {}+{}), nodes moved {}, max displacement {:.4} ({:.3} of the local edge), one run {:.3} s",
        mesh.cells.len(),
        report.before.invalid_cells,
        report.before.poor_cells,
        report.before.min_jacobian_ratio,
        report.before.max_jacobian_ratio,
        report.after.invalid_cells,
        report.after.poor_cells,
        report.after.max_jacobian_ratio,
        report.validity.regions_found,
        report.quality.regions_found,
        report.validity.unrepaired.len(),
        report.quality.unrepaired.len(),
        report.validity.growth.len(),
        report.quality.growth.len(),
        report.displacement.nodes_moved,
        report.displacement.max,
        report.displacement.max_relative,
        seconds,
    );
}

fn bench_repair(c: &mut Criterion) {
    let start = Instant::now();
    let mesh = registered_atlas();
    eprintln!("setup {:.2} s", start.elapsed().as_secs_f64());
    let start = Instant::now();
    let mut once = mesh.clone();
    repair(&mut once, &RepairSettings::default(), &Progress::silent()).unwrap();
    summary("synthetic atlas", &mesh, start.elapsed().as_secs_f64());
    if let Some(femur) = femur_atlas() {
        let start = Instant::now();
        let mut once = femur.clone();
        repair(&mut once, &RepairSettings::default(), &Progress::silent()).unwrap();
        summary("femur atlas", &femur, start.elapsed().as_secs_f64());
    }
    let mut group = c.benchmark_group("repair");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(8));
    group.bench_function("93k-cell atlas, 1% bad", |b| {
        b.iter(|| {
            let mut m = mesh.clone();
            black_box(repair(&mut m, &RepairSettings::default(), &Progress::silent()).unwrap())
        })
    });
    group.finish();
}

/// A 3 mm hexahedral grid clipped to `../shared/data/femur.off` (cells whose centre
/// is inside, by crossing counts along z), then registered like the synthetic atlas.
fn femur_atlas() -> Option<VolumeMesh> {
    let text = std::fs::read_to_string("../shared/data/femur.off")
        .or_else(|_| std::fs::read_to_string("/work/shared/data/femur.off"))
        .ok()
        .or_else(|| {
            eprintln!("femur.off not found in ../shared/data/: skipping the femur check");
            None
        })?;
    let mut tokens = text.split_whitespace().skip(1);
    let mut next = || tokens.next().and_then(|t| t.parse::<f64>().ok());
    let (nv, nf) = (next()? as usize, next()? as usize);
    next()?;
    let vertices: Vec<Point> = (0..nv)
        .map(|_| Some(Point::new(next()?, next()?, next()?)))
        .collect::<Option<_>>()?;
    let triangles: Vec<[usize; 3]> = (0..nf)
        .map(|_| {
            next()?;
            Some([next()? as usize, next()? as usize, next()? as usize])
        })
        .collect::<Option<_>>()?;
    let (mut lo, mut hi) = (vertices[0], vertices[0]);
    for v in &vertices {
        lo = lo.inf(v);
        hi = hi.sup(v);
    }
    let h = 3.0;
    let dims = (hi - lo) / h;
    let (nx, ny, nz) = (
        dims.x.ceil() as usize,
        dims.y.ceil() as usize,
        dims.z.ceil() as usize,
    );
    let id = |i: usize, j: usize, k: usize| (i + (nx + 1) * (j + (ny + 1) * k)) as u32;
    let mut points = Vec::new();
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                points.push(lo + nalgebra::Vector3::new(i as f64, j as f64, k as f64) * h);
            }
        }
    }
    let mut cells = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (lo.x + (i as f64 + 0.5) * h, lo.y + (j as f64 + 0.5) * h);
            let mut crossings: Vec<f64> = triangles
                .iter()
                .filter_map(|t| {
                    let [a, b, c] = t.map(|v| vertices[v]);
                    let d = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
                    if d.abs() < 1e-12 {
                        return None;
                    }
                    let u = ((b.x - x) * (c.y - y) - (c.x - x) * (b.y - y)) / d;
                    let v = ((c.x - x) * (a.y - y) - (a.x - x) * (c.y - y)) / d;
                    let w = 1.0 - u - v;
                    (u >= 0.0 && v >= 0.0 && w >= 0.0).then(|| u * a.z + v * b.z + w * c.z)
                })
                .collect();
            crossings.sort_by(f64::total_cmp);
            for k in 0..nz {
                let z = lo.z + (k as f64 + 0.5) * h;
                if crossings.iter().filter(|&&c| c < z).count() % 2 == 1 {
                    cells.push(Cell::hex([
                        id(i, j, k),
                        id(i + 1, j, k),
                        id(i + 1, j + 1, k),
                        id(i, j + 1, k),
                        id(i, j, k + 1),
                        id(i + 1, j, k + 1),
                        id(i + 1, j + 1, k + 1),
                        id(i, j + 1, k + 1),
                    ]));
                }
            }
        }
    }
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.remove_orphan_nodes();
    mesh.mark_boundary();
    let mut rng = SplitMix64::new(4);
    SmoothField::random(&mut rng, 2.0, 60.0, 4).apply(&mut mesh);
    let interior: Vec<u32> = {
        let mask = mesh.boundary_mask();
        (0..mesh.points.len() as u32)
            .filter(|&n| !mask[n as usize])
            .collect()
    };
    for _ in 0..25 {
        let centre = mesh.points[interior[(rng.unit() * interior.len() as f64) as usize] as usize];
        pinch(
            &mut mesh,
            centre,
            0.8 * h,
            rng.direction() * (rng.range(1.1, 1.4) * h),
        );
    }
    Some(mesh)
}

criterion_group!(benches, bench_repair);
criterion_main!(benches);

//! Reading and validating a ~400k-triangle surface built in code (a torus of
//! 409,600 triangles and the folded "brain" phantom of 327,680), through OFF
//! text, binary STL (whose 1.2M unshared vertices validation must merge) and
//! binary PLY; and the real cortex surface when `shared/data/cortex.off` is
//! found beside the project (it says so when it is not).
//!
//! `cargo bench --bench surface_io`

use criterion::{criterion_group, criterion_main, Criterion};
use roimesh::mesh::Point;
use roimesh::shapes;
use roimesh::surface::{
    parse_surface, read_surface, to_binary_ply, to_binary_stl, to_off, validate, SurfaceFormat,
    TriangleSurface,
};
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

fn inputs() -> Vec<(&'static str, TriangleSurface)> {
    vec![
        ("torus_409k", shapes::torus(60.0, 20.0, 640, 320)),
        (
            "folded_328k",
            shapes::folded_sphere(Point::new(0., 0., 0.), 70.0, 0.12, 6, 7),
        ),
    ]
}

fn cortex() -> Option<PathBuf> {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [
        manifest.join("../shared/data/cortex.off"),
        manifest.join("../../shared/data/cortex.off"),
    ]
    .into_iter()
    .find(|p| p.exists())
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("surface_io");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(4));
    for (name, surface) in inputs() {
        let n = surface.triangles.len();
        let files = [
            (SurfaceFormat::Off, to_off(&surface).into_bytes()),
            (SurfaceFormat::Stl, to_binary_stl(&surface)),
            (SurfaceFormat::Ply, to_binary_ply(&surface)),
        ];
        for (format, bytes) in &files {
            eprintln!("{name}: {n} triangles, {format} {} bytes", bytes.len());
            group.bench_function(format!("{name}/{format}/parse"), |b| {
                b.iter(|| parse_surface(black_box(bytes), *format).unwrap())
            });
            group.bench_function(format!("{name}/{format}/parse+validate"), |b| {
                b.iter(|| validate(parse_surface(black_box(bytes), *format).unwrap()).unwrap())
            });
        }
        group.bench_function(format!("{name}/validate_only"), |b| {
            b.iter(|| validate(black_box(surface.clone())).unwrap())
        });
    }
    match cortex() {
        Some(path) => {
            eprintln!("cortex: reading {}", path.display());
            group.bench_function("cortex.off/read+validate", |b| {
                b.iter(|| validate(read_surface(&path, None).unwrap()).unwrap())
            });
        }
        None => eprintln!("cortex: shared/data/cortex.off not found beside the project; skipped"),
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

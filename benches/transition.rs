//! Transition templates: the one-off table build (first `decompose` call)
//! and the per-octant lookup, over 100k octants drawn from all 6210 valid
//! patterns (what the octree asks for in a large run).
//!
//! `cargo bench --bench transition`

use criterion::{criterion_group, criterion_main, Criterion};
use roimesh::transition::{decompose, HangingPattern};
use std::hint::black_box;
use std::time::Instant;

fn bench(c: &mut Criterion) {
    let all = HangingPattern::all_valid();
    let start = Instant::now();
    let first = decompose(all[0]).unwrap();
    eprintln!(
        "transition table build (first decompose call): {:?}, {} cell(s) for the empty pattern",
        start.elapsed(),
        first.cells.len()
    );
    // 100k octants cycling through the patterns with a stride, so that
    // consecutive lookups do not hit the same table entries.
    let octants: Vec<HangingPattern> = (0..100_000usize)
        .map(|i| all[(i * 7919) % all.len()])
        .collect();
    c.bench_function("decompose 100k octants", |b| {
        b.iter(|| {
            let mut cells = 0usize;
            for &p in &octants {
                cells += decompose(black_box(p)).unwrap().cells.len();
            }
            black_box(cells)
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);

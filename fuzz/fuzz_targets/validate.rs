//! Validation of structured random surfaces: few vertices on a small integer
//! lattice (so duplicates, degenerate and non-manifold configurations are
//! common) and triangles whose indices may be out of range.
#![no_main]
use libfuzzer_sys::fuzz_target;
use roimesh::mesh::Point;
use roimesh::surface::{validate, TriangleSurface};

fuzz_target!(|data: &[u8]| {
    let Some((&n, rest)) = data.split_first() else {
        return;
    };
    let n = (n % 32) as usize;
    if rest.len() < 3 * n {
        return;
    }
    let (coords, tris) = rest.split_at(3 * n);
    let vertices: Vec<Point> = coords
        .chunks_exact(3)
        .map(|c| {
            let f = |b: u8| match b {
                255 => f64::NAN,
                254 => f64::INFINITY,
                b => (b % 8) as f64 * 0.5,
            };
            Point::new(f(c[0]), f(c[1]), f(c[2]))
        })
        .collect();
    let triangles: Vec<[u32; 3]> = tris
        .chunks_exact(3)
        .map(|t| [t[0] as u32 % 40, t[1] as u32 % 40, t[2] as u32 % 40])
        .collect();
    if let Ok(valid) = validate(TriangleSurface::new(vertices, triangles)) {
        // Invariants of a valid surface: one component is made outward, indices are in range.
        if valid.report.components == 1 {
            assert!(valid.report.enclosed_volume >= 0.0, "{:?}", valid.report);
        }
        let nv = valid.surface.vertices.len() as u32;
        assert!(valid.surface.triangles.iter().flatten().all(|&v| v < nv));
    }
});

//! Small closed surfaces built in code for the octree's tests (the project's
//! tests never read the anatomical files).
#![allow(dead_code)] // shapes used by tests of later stages too

use crate::mesh::Point;
use crate::surface::TriangleSurface;
use std::f64::consts::PI;

/// Flips every triangle when the enclosed volume is negative, so normals point out.
fn outward(mut s: TriangleSurface) -> TriangleSurface {
    let volume: f64 = (0..s.triangles.len())
        .map(|t| {
            let [a, b, c] = s.triangle(t);
            a.coords.dot(&b.coords.cross(&c.coords))
        })
        .sum();
    if volume < 0.0 {
        for t in &mut s.triangles {
            t.swap(1, 2);
        }
    }
    s
}

/// A closed grid surface from a map (u, v) ∈ [0,1)×[0,1] → point with poles
/// at v = 0 and v = 1 (sphere-like) — `radius(theta, phi)` in spherical coordinates.
pub fn star_shaped(
    centre: [f64; 3],
    rings: usize,
    segments: usize,
    radius: impl Fn(f64, f64) -> f64,
) -> TriangleSurface {
    let c = Point::new(centre[0], centre[1], centre[2]);
    let mut v = vec![c + nalgebra::Vector3::new(0.0, 0.0, radius(0.0, 0.0))];
    for r in 1..rings {
        let theta = PI * r as f64 / rings as f64;
        for s in 0..segments {
            let phi = 2.0 * PI * s as f64 / segments as f64;
            let rad = radius(theta, phi);
            v.push(
                c + nalgebra::Vector3::new(
                    rad * theta.sin() * phi.cos(),
                    rad * theta.sin() * phi.sin(),
                    rad * theta.cos(),
                ),
            );
        }
    }
    v.push(c - nalgebra::Vector3::new(0.0, 0.0, radius(PI, 0.0)));
    let south = (v.len() - 1) as u32;
    let ring = |r: usize, s: usize| (1 + (r - 1) * segments + s % segments) as u32;
    let mut t = Vec::new();
    for s in 0..segments {
        t.push([0, ring(1, s), ring(1, s + 1)]);
        t.push([south, ring(rings - 1, s + 1), ring(rings - 1, s)]);
    }
    for r in 1..rings - 1 {
        for s in 0..segments {
            t.push([ring(r, s), ring(r + 1, s), ring(r + 1, s + 1)]);
            t.push([ring(r, s), ring(r + 1, s + 1), ring(r, s + 1)]);
        }
    }
    outward(TriangleSurface::new(v, t))
}

pub fn sphere(centre: [f64; 3], radius: f64) -> TriangleSurface {
    star_shaped(centre, 24, 48, |_, _| radius)
}

/// A torus around the z axis.
pub fn torus(major: f64, minor: f64) -> TriangleSurface {
    let (n, m) = (48usize, 24usize);
    let mut v = Vec::new();
    for i in 0..n {
        let u = 2.0 * PI * i as f64 / n as f64;
        for j in 0..m {
            let w = 2.0 * PI * j as f64 / m as f64;
            let r = major + minor * w.cos();
            v.push(Point::new(r * u.cos(), r * u.sin(), minor * w.sin()));
        }
    }
    let id = |i: usize, j: usize| ((i % n) * m + j % m) as u32;
    let mut t = Vec::new();
    for i in 0..n {
        for j in 0..m {
            t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    outward(TriangleSurface::new(v, t))
}

/// An axis-aligned box surface (12 triangles).
pub fn cuboid(min: [f64; 3], max: [f64; 3]) -> TriangleSurface {
    let p = |i: usize| {
        Point::new(
            if i & 1 == 0 { min[0] } else { max[0] },
            if i & 2 == 0 { min[1] } else { max[1] },
            if i & 4 == 0 { min[2] } else { max[2] },
        )
    };
    let v: Vec<Point> = (0..8).map(p).collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut t = Vec::new();
    for q in quads {
        t.push([q[0], q[1], q[2]]);
        t.push([q[0], q[2], q[3]]);
    }
    outward(TriangleSurface::new(v, t))
}

/// Two disjoint balls.
pub fn two_spheres() -> TriangleSurface {
    let mut a = sphere([-1.5, 0.0, 0.0], 1.0);
    let b = sphere([1.6, 0.3, 0.1], 0.8);
    let offset = a.vertices.len() as u32;
    a.vertices.extend(b.vertices);
    a.triangles
        .extend(b.triangles.iter().map(|t| t.map(|x| x + offset)));
    a
}

/// A brain-like phantom: a ball with deep radial folds (sulci).
pub fn folded_phantom() -> TriangleSurface {
    star_shaped([0.0, 0.0, 0.0], 48, 96, |theta: f64, phi: f64| {
        1.0 + 0.22 * (6.0 * phi).sin() * theta.sin().powi(2) + 0.12 * (5.0 * theta).cos()
    })
}

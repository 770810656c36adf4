//! Closed, 2-manifold, outward-oriented triangle surfaces with known volumes,
//! for the tests of every stage.

use crate::mesh::Point;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use std::collections::HashMap;
use std::f64::consts::PI;

/// A latitude–longitude sphere: `n_lat` bands (≥ 2) between the poles, `n_lon`
/// meridians (≥ 3). Its triangles are uneven (slivers near the poles), unlike
/// [`icosphere`].
pub fn uv_sphere(centre: Point, radius: f64, n_lat: usize, n_lon: usize) -> TriangleSurface {
    let n_lat = n_lat.max(2);
    let n_lon = n_lon.max(3);
    let mut vertices = vec![centre + Vector3::new(0.0, 0.0, radius)];
    for i in 1..n_lat {
        let theta = PI * i as f64 / n_lat as f64;
        for j in 0..n_lon {
            let phi = 2.0 * PI * j as f64 / n_lon as f64;
            vertices.push(
                centre
                    + radius
                        * Vector3::new(
                            theta.sin() * phi.cos(),
                            theta.sin() * phi.sin(),
                            theta.cos(),
                        ),
            );
        }
    }
    vertices.push(centre - Vector3::new(0.0, 0.0, radius));
    let south = (vertices.len() - 1) as u32;
    let ring = |i: usize, j: usize| (1 + (i - 1) * n_lon + j % n_lon) as u32;
    let mut triangles = Vec::new();
    for j in 0..n_lon {
        triangles.push([0, ring(1, j), ring(1, j + 1)]);
    }
    for i in 1..n_lat - 1 {
        for j in 0..n_lon {
            let (a0, a1, b0, b1) = (
                ring(i, j),
                ring(i, j + 1),
                ring(i + 1, j),
                ring(i + 1, j + 1),
            );
            triangles.push([a0, b0, b1]);
            triangles.push([a0, b1, a1]);
        }
    }
    for j in 0..n_lon {
        triangles.push([south, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)]);
    }
    TriangleSurface::new(vertices, triangles)
}

/// A geodesic sphere: the icosahedron with every triangle split in four
/// `subdivisions` times, vertices pushed onto the sphere. 20·4^s triangles,
/// 10·4^s + 2 vertices, nearly equilateral everywhere.
pub fn icosphere(centre: Point, radius: f64, subdivisions: u32) -> TriangleSurface {
    let unit = unit_icosphere(subdivisions);
    TriangleSurface::new(
        unit.vertices
            .iter()
            .map(|p| centre + radius * p.coords)
            .collect(),
        unit.triangles,
    )
}

/// [`icosphere`] of radius 1 around the origin.
pub(crate) fn unit_icosphere(subdivisions: u32) -> TriangleSurface {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut vertices: Vec<Point> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|&[x, y, z]| Point::from(Vector3::new(x, y, z).normalize()))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    // Each face of a convex polyhedron around the origin faces outwards when
    // its normal agrees with its centroid's direction.
    for tri in &mut triangles {
        let [a, b, c] = tri.map(|v| vertices[v as usize]);
        if (b - a)
            .cross(&(c - a))
            .dot(&(a.coords + b.coords + c.coords))
            < 0.0
        {
            tri.swap(1, 2);
        }
    }
    for _ in 0..subdivisions {
        let mut midpoint: HashMap<(u32, u32), u32> = HashMap::new();
        let mut mid = |a: u32, b: u32, vertices: &mut Vec<Point>| -> u32 {
            *midpoint.entry((a.min(b), a.max(b))).or_insert_with(|| {
                let m = (vertices[a as usize].coords + vertices[b as usize].coords).normalize();
                vertices.push(Point::from(m));
                (vertices.len() - 1) as u32
            })
        };
        let mut next = Vec::with_capacity(triangles.len() * 4);
        for &[a, b, c] in &triangles {
            let ab = mid(a, b, &mut vertices);
            let bc = mid(b, c, &mut vertices);
            let ca = mid(c, a, &mut vertices);
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    TriangleSurface::new(vertices, triangles)
}

/// A torus around the z axis through the origin: tube centre radius
/// `major`, tube radius `minor`, `n` segments around z and `m` around the tube.
/// Its enclosed volume tends to 2π²·major·minor².
pub fn torus(major: f64, minor: f64, n: usize, m: usize) -> TriangleSurface {
    let (n, m) = (n.max(3), m.max(3));
    let mut vertices = Vec::with_capacity(n * m);
    for i in 0..n {
        let u = 2.0 * PI * i as f64 / n as f64;
        for j in 0..m {
            let v = 2.0 * PI * j as f64 / m as f64;
            let ring = major + minor * v.cos();
            vertices.push(Point::new(ring * u.cos(), ring * u.sin(), minor * v.sin()));
        }
    }
    let id = |i: usize, j: usize| ((i % n) * m + j % m) as u32;
    let mut triangles = Vec::with_capacity(2 * n * m);
    for i in 0..n {
        for j in 0..m {
            // ∂P/∂u × ∂P/∂v points out of the tube, so triangles that turn
            // from the u direction towards the v direction face outwards.
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
        }
    }
    TriangleSurface::new(vertices, triangles)
}

/// The surface of an axis-aligned box: 8 vertices, 12 triangles.
pub fn box_surface(min: Point, max: Point) -> TriangleSurface {
    let corner = |i: usize| {
        Point::new(
            if i & 1 == 0 { min.x } else { max.x },
            if i & 2 == 0 { min.y } else { max.y },
            if i & 4 == 0 { min.z } else { max.z },
        )
    };
    let vertices = (0..8).map(corner).collect();
    // Corner i has bit 0 = x, bit 1 = y, bit 2 = z; each face counter-clockwise seen from outside.
    let quads = [
        [0, 2, 3, 1], // z = min
        [4, 5, 7, 6], // z = max
        [0, 1, 5, 4], // y = min
        [2, 6, 7, 3], // y = max
        [0, 4, 6, 2], // x = min
        [1, 3, 7, 5], // x = max
    ];
    let mut triangles = Vec::with_capacity(12);
    for [a, b, c, d] in quads {
        triangles.push([a, b, c]);
        triangles.push([a, c, d]);
    }
    TriangleSurface::new(vertices, triangles)
}

/// A square plate with a round hole drilled through it: the plate
/// `[-half, half]² × [-thickness/2, thickness/2]`, the hole of `radius` on
/// the z axis, `segments` (rounded up to a multiple of 8, so the square's
/// corners are vertices) around it. Sharp edges along the plate's rim and
/// the hole's. Its volume is (4·half² − π·radius²)·thickness, less the
/// polygon's shortfall against the circle.
pub fn plate_with_hole(half: f64, thickness: f64, radius: f64, segments: usize) -> TriangleSurface {
    let n = segments.max(8).div_ceil(8) * 8;
    let z = [-0.5 * thickness, 0.5 * thickness];
    // Per level (bottom, top) and angle k: the hole's point, then the
    // square's point on the same ray.
    let mut vertices = Vec::with_capacity(4 * n);
    for &zk in &z {
        for k in 0..n {
            let a = 2.0 * PI * k as f64 / n as f64;
            let (s, c) = a.sin_cos();
            vertices.push(Point::new(radius * c, radius * s, zk));
            let scale = half / c.abs().max(s.abs());
            vertices.push(Point::new(scale * c, scale * s, zk));
        }
    }
    let hole = |level: usize, k: usize| (level * 2 * n + 2 * (k % n)) as u32;
    let rim = |level: usize, k: usize| hole(level, k) + 1;
    let mut triangles = Vec::with_capacity(8 * n);
    for k in 0..n {
        let j = k + 1;
        // Top (+z): counter-clockwise seen from above; the bottom reversed.
        triangles.push([hole(1, k), rim(1, k), rim(1, j)]);
        triangles.push([hole(1, k), rim(1, j), hole(1, j)]);
        triangles.push([hole(0, k), rim(0, j), rim(0, k)]);
        triangles.push([hole(0, k), hole(0, j), rim(0, j)]);
        // The rim faces out, the hole's wall in towards the axis.
        triangles.push([rim(0, k), rim(0, j), rim(1, j)]);
        triangles.push([rim(0, k), rim(1, j), rim(1, k)]);
        triangles.push([hole(0, k), hole(1, j), hole(0, j)]);
        triangles.push([hole(0, k), hole(1, k), hole(1, j)]);
    }
    TriangleSurface::new(vertices, triangles)
}

/// Midpoint subdivision: every triangle into four, the new vertices at the
/// edges' midpoints, so the surface keeps its shape exactly (what the
/// input-size benchmarks mesh: the same organ with more triangles).
pub fn subdivide(s: &TriangleSurface) -> TriangleSurface {
    let mut vertices = s.vertices.clone();
    let mut mid: std::collections::HashMap<(u32, u32), u32> = Default::default();
    let mut triangles = Vec::with_capacity(s.triangles.len() * 4);
    for t in &s.triangles {
        let mut m = [0u32; 3];
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            m[k] = *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                let p = nalgebra::center(&vertices[a as usize], &vertices[b as usize]);
                vertices.push(p);
                (vertices.len() - 1) as u32
            });
        }
        triangles.push([t[0], m[0], m[2]]);
        triangles.push([m[0], t[1], m[1]]);
        triangles.push([m[2], m[1], t[2]]);
        triangles.push([m[0], m[1], m[2]]);
    }
    TriangleSurface::new(vertices, triangles)
}

/// Two disjoint icospheres of the same radius (two components).
pub fn two_spheres(
    centre_a: Point,
    centre_b: Point,
    radius: f64,
    subdivisions: u32,
) -> TriangleSurface {
    let mut s = icosphere(centre_a, radius, subdivisions);
    let b = icosphere(centre_b, radius, subdivisions);
    let offset = s.vertices.len() as u32;
    s.vertices.extend(b.vertices);
    s.triangles
        .extend(b.triangles.iter().map(|t| t.map(|v| v + offset)));
    s
}

/// A brain-like phantom with folds: an icosphere whose radius is modulated,
/// r(θ, φ) = R·(1 + a·sin(kθ)·sin(kφ)) (θ from +z, φ around z). For a < 1 the
/// surface is star-shaped around the centre, hence free of self-intersections;
/// `folds` = k must be an integer so r is continuous across φ = ±π.
pub fn folded_sphere(
    centre: Point,
    radius: f64,
    amplitude: f64,
    folds: u32,
    subdivisions: u32,
) -> TriangleSurface {
    let unit = unit_icosphere(subdivisions);
    let k = folds as f64;
    let vertices = unit
        .vertices
        .iter()
        .map(|d| {
            let theta = d.z.clamp(-1.0, 1.0).acos();
            let phi = d.y.atan2(d.x);
            let r = radius * (1.0 + amplitude * (k * theta).sin() * (k * phi).sin());
            centre + r * d.coords
        })
        .collect();
    TriangleSurface::new(vertices, unit.triangles)
}

/// The exact volume inside [`folded_sphere`]'s analytic surface:
/// V = R³/3 · (4π + 3a²π(1 + 1/(4k² − 1))) (the odd powers of the modulation integrate to zero).
pub fn folded_sphere_volume(radius: f64, amplitude: f64, folds: u32) -> f64 {
    let k = folds as f64;
    radius.powi(3) / 3.0
        * (4.0 * PI + 3.0 * amplitude * amplitude * PI * (1.0 + 1.0 / (4.0 * k * k - 1.0)))
}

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

/// A closed latitude–longitude grid around `centre` whose radius varies with
/// direction: `radius(theta, phi)` in spherical coordinates (θ from +z), poles
/// at θ = 0 and π, `rings` bands and `segments` meridians; made outward if
/// needed. Unlike [`uv_sphere`], each pole's cap triangles are interleaved
/// (north, south, north, …) before the bands and the vertices are
/// `rad·sinθ·cosφ` rounded in that order, so even with a constant radius it is
/// not bit-identical to [`uv_sphere`].
pub fn star_shaped(
    centre: [f64; 3],
    rings: usize,
    segments: usize,
    radius: impl Fn(f64, f64) -> f64,
) -> TriangleSurface {
    let c = Point::new(centre[0], centre[1], centre[2]);
    let mut v = vec![c + Vector3::new(0.0, 0.0, radius(0.0, 0.0))];
    for r in 1..rings {
        let theta = PI * r as f64 / rings as f64;
        for s in 0..segments {
            let phi = 2.0 * PI * s as f64 / segments as f64;
            let rad = radius(theta, phi);
            v.push(
                c + Vector3::new(
                    rad * theta.sin() * phi.cos(),
                    rad * theta.sin() * phi.sin(),
                    rad * theta.cos(),
                ),
            );
        }
    }
    v.push(c - Vector3::new(0.0, 0.0, radius(PI, 0.0)));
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

/// A ball as a [`star_shaped`] grid of constant radius, 24 rings × 48
/// segments (1106 vertices, 2208 triangles): the octree tests' sphere. Not
/// bit-identical to `uv_sphere(centre, radius, 24, 48)` (see [`star_shaped`]).
pub fn star_sphere(centre: [f64; 3], radius: f64) -> TriangleSurface {
    star_shaped(centre, 24, 48, |_, _| radius)
}

/// A torus around the z axis, 48 segments around z and 24 around the tube:
/// the same vertices and triangles as `torus(major, minor, 48, 24)`, but each
/// quad's two triangles listed in the other order (the octree tests' torus).
pub fn torus_48x24(major: f64, minor: f64) -> TriangleSurface {
    let mut s = torus(major, minor, 48, 24);
    for pair in s.triangles.chunks_exact_mut(2) {
        pair.swap(0, 1);
    }
    outward(s)
}

/// Two disjoint [`star_sphere`] balls: radius 1 at (−1.5, 0, 0) and 0.8 at
/// (1.6, 0.3, 0.1) (the octree tests' two bodies; [`two_spheres`] is the
/// icosphere pair of equal radii).
pub fn two_star_spheres() -> TriangleSurface {
    let mut a = star_sphere([-1.5, 0.0, 0.0], 1.0);
    let b = star_sphere([1.6, 0.3, 0.1], 0.8);
    let offset = a.vertices.len() as u32;
    a.vertices.extend(b.vertices);
    a.triangles
        .extend(b.triangles.iter().map(|t| t.map(|x| x + offset)));
    a
}

/// A brain-like phantom around the origin: a [`star_shaped`] ball of radius
/// about 1, 48 rings × 96 segments, with deep radial folds (sulci),
/// r = 1 + 0.22·sin 6φ·sin²θ + 0.12·cos 5θ (the octree tests' phantom; unlike
/// [`folded_sphere`], a latitude–longitude grid with a different modulation).
pub fn folded_star_phantom() -> TriangleSurface {
    star_shaped([0.0, 0.0, 0.0], 48, 96, |theta: f64, phi: f64| {
        1.0 + 0.22 * (6.0 * phi).sin() * theta.sin().powi(2) + 0.12 * (5.0 * theta).cos()
    })
}

/// The octahedron's vertex directions, in the order its triangles name them
/// (the negative ones with negative zeros, as `-Vector3::x()` has them).
const OCTAHEDRON_AXES: [Vector3<f64>; 6] = [
    Vector3::new(1.0, 0.0, 0.0),
    Vector3::new(-1.0, -0.0, -0.0),
    Vector3::new(0.0, 1.0, 0.0),
    Vector3::new(-0.0, -1.0, -0.0),
    Vector3::new(0.0, 0.0, 1.0),
    Vector3::new(-0.0, -0.0, -1.0),
];

/// The octahedron's outward triangles over its vertices +x, −x, +y, −y, +z, −z.
const OCTAHEDRON_TRIANGLES: [[u32; 3]; 8] = [
    [0, 2, 4],
    [2, 1, 4],
    [1, 3, 4],
    [3, 0, 4],
    [2, 0, 5],
    [1, 2, 5],
    [3, 1, 5],
    [0, 3, 5],
];

/// The regular octahedron with its vertices `radius` from `centre` along
/// each axis, outward: a convex polyhedron (the thesis' RoI) with eight faces.
pub fn octahedron(centre: Point, radius: f64) -> TriangleSurface {
    let centre = centre.coords;
    let vertices = OCTAHEDRON_AXES
        .iter()
        .map(|p| Point::from(centre + p * radius))
        .collect();
    TriangleSurface::new(vertices, OCTAHEDRON_TRIANGLES.to_vec())
}

/// A sphere around the origin from the octahedron, every triangle split in
/// four `levels` times, new vertices projected onto the sphere: 8·4^levels
/// triangles (the BVH tests' sphere; unlike [`icosphere`], its triangles are
/// uneven — larger near the octahedron's faces' centres).
pub fn octahedron_sphere(radius: f64, levels: usize) -> TriangleSurface {
    let mut v: Vec<Vector3<f64>> = OCTAHEDRON_AXES.to_vec();
    let mut t: Vec<[u32; 3]> = OCTAHEDRON_TRIANGLES.to_vec();
    for _ in 0..levels {
        let mut mid = HashMap::new();
        let mut next = Vec::new();
        for tri in &t {
            let mut m = [0u32; 3];
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let key = (a.min(b), a.max(b));
                m[k] = *mid.entry(key).or_insert_with(|| {
                    v.push(((v[a as usize] + v[b as usize]) * 0.5).normalize());
                    (v.len() - 1) as u32
                });
            }
            next.push([tri[0], m[0], m[2]]);
            next.push([m[0], tri[1], m[1]]);
            next.push([m[2], m[1], tri[2]]);
            next.push([m[0], m[1], m[2]]);
        }
        t = next;
    }
    TriangleSurface::new(v.into_iter().map(|p| Point::from(p * radius)).collect(), t)
}

/// The cube [lo, hi]³, 8 vertices and 12 triangles (the BVH tests' cube):
/// unlike [`box_surface`], whose corner i has bit 0 = x, bit 1 = y, bit 2 = z,
/// its vertices run counter-clockwise around the bottom face, then the top,
/// and its triangles split the faces along other diagonals.
pub fn cube_surface(lo: f64, hi: f64) -> TriangleSurface {
    let p = |x: f64, y: f64, z: f64| Point::new(x, y, z);
    let v = vec![
        p(lo, lo, lo),
        p(hi, lo, lo),
        p(hi, hi, lo),
        p(lo, hi, lo),
        p(lo, lo, hi),
        p(hi, lo, hi),
        p(hi, hi, hi),
        p(lo, hi, hi),
    ];
    let t = vec![
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ];
    TriangleSurface::new(v, t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::validate;

    /// Closed, manifold, consistent, outward (validation neither fails nor flips), one component.
    fn assert_solid(s: &TriangleSurface, components: usize) -> f64 {
        let v = validate(s.clone()).expect("a valid closed surface");
        assert!(!v.report().flipped, "must be outward");
        assert_eq!(v.report().merged_vertices, 0, "no duplicate vertices");
        assert_eq!(v.report().components, components);
        assert_eq!(v.surface(), s, "validation must not change a clean shape");
        v.report().enclosed_volume
    }

    fn close(got: f64, want: f64, rel: f64) {
        assert!(
            (got - want).abs() <= rel * want.abs(),
            "got {got}, want {want} (±{rel})"
        );
    }

    #[test]
    fn uv_sphere_is_solid_with_the_ball_volume() {
        let s = uv_sphere(Point::new(1., -1., 2.), 3.0, 40, 80);
        assert_eq!(s.vertices.len(), 39 * 80 + 2);
        assert_eq!(s.triangles.len(), 2 * 80 * 39);
        close(assert_solid(&s, 1), 4.0 / 3.0 * PI * 27.0, 0.005);
    }

    #[test]
    fn icosphere_is_solid_with_the_ball_volume_and_radius() {
        let c = Point::new(0.5, 0.0, -2.0);
        let s = icosphere(c, 2.0, 4);
        assert_eq!(s.triangles.len(), 20 * 256);
        assert_eq!(s.vertices.len(), 10 * 256 + 2);
        for p in &s.vertices {
            assert!(((p - c).norm() - 2.0).abs() < 1e-12);
        }
        close(assert_solid(&s, 1), 4.0 / 3.0 * PI * 8.0, 0.005);
        // Euler characteristic of a sphere.
        let v = s.vertices.len() as i64;
        let f = s.triangles.len() as i64;
        assert_eq!(v - 3 * f / 2 + f, 2);
    }

    #[test]
    fn torus_is_solid_with_the_torus_volume() {
        let s = torus(3.0, 1.0, 96, 48);
        close(assert_solid(&s, 1), 2.0 * PI * PI * 3.0, 0.005);
        // Genus 1: V − E + F = 0.
        let v = s.vertices.len() as i64;
        let f = s.triangles.len() as i64;
        assert_eq!(v - 3 * f / 2 + f, 0);
    }

    #[test]
    fn box_surface_is_solid_with_its_exact_volume() {
        let s = box_surface(Point::new(-1., 0., 2.), Point::new(1., 3., 2.5));
        close(assert_solid(&s, 1), 2.0 * 3.0 * 0.5, 1e-12);
    }

    #[test]
    fn two_spheres_are_two_outward_components() {
        let s = two_spheres(Point::new(-3., 0., 0.), Point::new(3., 0., 0.), 1.0, 3);
        close(assert_solid(&s, 2), 2.0 * 4.0 / 3.0 * PI, 0.01);
    }

    #[test]
    fn folded_sphere_is_solid_with_its_analytic_volume() {
        let (r, a, k) = (60.0, 0.15, 5);
        let s = folded_sphere(Point::new(10., 20., 30.), r, a, k, 6);
        let v = assert_solid(&s, 1);
        close(v, folded_sphere_volume(r, a, k), 0.005);
        // The folds are real: the radius varies by ±a·R.
        let radii: Vec<f64> = s
            .vertices
            .iter()
            .map(|p| (p - Point::new(10., 20., 30.)).norm())
            .collect();
        let lo = radii.iter().cloned().fold(f64::MAX, f64::min);
        let hi = radii.iter().cloned().fold(f64::MIN, f64::max);
        assert!(
            lo < r * (1.0 - 0.9 * a) && hi > r * (1.0 + 0.9 * a),
            "{lo} {hi}"
        );
    }
}

//! Implicit shapes: a signed function (negative inside) with the triangle
//! surface of its boundary, for tests that measure how far a fitted mesh lies
//! from the exact shape.

use super::surfaces::unit_icosphere;
use crate::mesh::Point;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use std::collections::HashMap;

/// A closed shape: a signed function (negative inside) and its triangulation.
pub struct Shape {
    pub inside: Box<dyn Fn(&Point) -> f64>,
    pub surface: TriangleSurface,
}

/// A star-shaped body r(direction) around `centre`, triangulated as the unit
/// [`icosphere`](super::icosphere) of 4 subdivisions (5120 triangles) scaled by r.
fn star_shape(centre: Point, radius: impl Fn(&Vector3<f64>) -> f64 + 'static) -> Shape {
    let mut surface = unit_icosphere(4);
    for p in &mut surface.vertices {
        let d = p.coords;
        *p = centre + d * radius(&d);
    }
    Shape {
        inside: Box::new(move |p: &Point| {
            let d = p - centre;
            let r = d.norm();
            if r == 0.0 {
                return -1.0;
            }
            r - radius(&(d / r))
        }),
        surface,
    }
}

pub fn sphere(centre: Point, r: f64) -> Shape {
    star_shape(centre, move |_| r)
}

/// A sphere with six deep grooves around its axis and two around its waist:
/// concave folds a coarse lattice cannot follow by projection alone.
pub fn folded_phantom(centre: Point, r: f64) -> Shape {
    star_shape(centre, move |d| {
        let phi = d.y.atan2(d.x);
        r * (1.0
            - 0.18 * (0.5 + 0.5 * (6.0 * phi).cos()) * (1.0 - d.z * d.z)
            - 0.1 * (3.0 * d.z).sin().powi(2))
    })
}

/// A torus around the z axis.
pub fn torus(centre: Point, major: f64, minor: f64, segments: usize) -> Shape {
    let rings = segments;
    let sides = (segments / 2).max(8);
    let mut vertices = Vec::new();
    for i in 0..rings {
        let u = i as f64 / rings as f64 * std::f64::consts::TAU;
        for j in 0..sides {
            let v = j as f64 / sides as f64 * std::f64::consts::TAU;
            let r = major + minor * v.cos();
            vertices.push(centre + Vector3::new(r * u.cos(), r * u.sin(), minor * v.sin()));
        }
    }
    let id = |i: usize, j: usize| ((i % rings) * sides + (j % sides)) as u32;
    let mut triangles = Vec::new();
    for i in 0..rings {
        for j in 0..sides {
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Shape {
        inside: Box::new(move |p: &Point| {
            let d = p - centre;
            let q = (d.x * d.x + d.y * d.y).sqrt() - major;
            (q * q + d.z * d.z).sqrt() - minor
        }),
        surface: TriangleSurface::new(vertices, triangles),
    }
}

/// A box of half sizes `half`, rotated about z by `angle` and about x by
/// `tilt`, its faces cut into `divisions`² squares.
pub fn plate(centre: Point, half: Vector3<f64>, angle: f64, tilt: f64, divisions: usize) -> Shape {
    let rot = nalgebra::Rotation3::from_euler_angles(tilt, 0.0, angle);
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    let mut ids: HashMap<[i64; 3], u32> = HashMap::new();
    let n = divisions as i64;
    // Each face of the cube [-n, n]³ in integer coordinates, outward.
    for axis in 0..3 {
        for sign in [-1i64, 1] {
            let (u_axis, v_axis) = ((axis + 1) % 3, (axis + 2) % 3);
            for a in 0..2 * n {
                for b in 0..2 * n {
                    let corner = |da: i64, db: i64| {
                        let mut c = [0i64; 3];
                        c[axis] = sign * n;
                        c[u_axis] = -n + a + da;
                        c[v_axis] = -n + b + db;
                        c
                    };
                    let mut quad = [corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)];
                    if sign < 0 {
                        quad.reverse();
                    }
                    let q = quad.map(|c| {
                        *ids.entry(c).or_insert_with(|| {
                            let local = Vector3::new(
                                c[0] as f64 / n as f64 * half.x,
                                c[1] as f64 / n as f64 * half.y,
                                c[2] as f64 / n as f64 * half.z,
                            );
                            vertices.push(centre + rot * local);
                            (vertices.len() - 1) as u32
                        })
                    });
                    triangles.push([q[0], q[1], q[2]]);
                    triangles.push([q[0], q[2], q[3]]);
                }
            }
        }
    }
    let inverse = rot.inverse();
    Shape {
        inside: Box::new(move |p: &Point| {
            let l = inverse * (p - centre);
            (l.x.abs() - half.x)
                .max(l.y.abs() - half.y)
                .max(l.z.abs() - half.z)
        }),
        surface: TriangleSurface::new(vertices, triangles),
    }
}

/// Two disjoint bodies.
pub fn union(a: Shape, b: Shape) -> Shape {
    let offset = a.surface.vertices.len() as u32;
    let mut surface = a.surface;
    surface.vertices.extend(b.surface.vertices);
    surface
        .triangles
        .extend(b.surface.triangles.iter().map(|t| t.map(|i| i + offset)));
    let (fa, fb) = (a.inside, b.inside);
    Shape {
        inside: Box::new(move |p| fa(p).min(fb(p))),
        surface,
    }
}

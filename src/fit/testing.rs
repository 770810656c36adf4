//! Test inputs built in code: implicit shapes with their triangle surfaces and
//! the hexahedral lattice mesh of the cells that meet them, which is what the
//! octree gives without a RoI.

use crate::mesh::{Cell, Point, VolumeMesh};
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use std::collections::HashMap;

/// An `nx × ny × nz` block of unit hexahedra.
pub fn lattice_block(nx: usize, ny: usize, nz: usize) -> VolumeMesh {
    let keep = vec![true; nx * ny * nz];
    lattice_mesh(Point::origin(), 1.0, [nx, ny, nz], &keep)
}

/// The hexahedra of a lattice (origin, spacing, cells per axis) selected by `keep`.
pub fn lattice_mesh(origin: Point, h: f64, n: [usize; 3], keep: &[bool]) -> VolumeMesh {
    let mut ids: HashMap<[usize; 3], u32> = HashMap::new();
    let mut points = Vec::new();
    let mut cells = Vec::new();
    let mut node = |v: [usize; 3], points: &mut Vec<Point>| -> u32 {
        *ids.entry(v).or_insert_with(|| {
            points.push(origin + Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64) * h);
            (points.len() - 1) as u32
        })
    };
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                if !keep[i + n[0] * (j + n[1] * k)] {
                    continue;
                }
                let corners = [
                    [i, j, k],
                    [i + 1, j, k],
                    [i + 1, j + 1, k],
                    [i, j + 1, k],
                    [i, j, k + 1],
                    [i + 1, j, k + 1],
                    [i + 1, j + 1, k + 1],
                    [i, j + 1, k + 1],
                ];
                let c = corners.map(|v| node(v, &mut points));
                cells.push(Cell::hex(c));
            }
        }
    }
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.mark_boundary();
    mesh
}

/// A closed shape: a signed function (negative inside) and its triangulation.
pub struct Shape {
    pub inside: Box<dyn Fn(&Point) -> f64>,
    pub surface: TriangleSurface,
}

/// A unit icosahedron subdivided `levels` times, vertices on the unit sphere.
fn icosphere(levels: usize) -> TriangleSurface {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<Vector3<f64>> = [
        [-1., t, 0.],
        [1., t, 0.],
        [-1., -t, 0.],
        [1., -t, 0.],
        [0., -1., t],
        [0., 1., t],
        [0., -1., -t],
        [0., 1., -t],
        [t, 0., -1.],
        [t, 0., 1.],
        [-t, 0., -1.],
        [-t, 0., 1.],
    ]
    .iter()
    .map(|c| Vector3::new(c[0], c[1], c[2]).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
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
    for _ in 0..levels {
        let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
        let mut split = |a: u32, b: u32, v: &mut Vec<Vector3<f64>>| -> u32 {
            let key = (a.min(b), a.max(b));
            *mid.entry(key).or_insert_with(|| {
                v.push(((v[a as usize] + v[b as usize]) * 0.5).normalize());
                (v.len() - 1) as u32
            })
        };
        let mut next = Vec::with_capacity(f.len() * 4);
        for [a, b, c] in f {
            let ab = split(a, b, &mut v);
            let bc = split(b, c, &mut v);
            let ca = split(c, a, &mut v);
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = next;
    }
    TriangleSurface::new(v.into_iter().map(Point::from).collect(), f)
}

/// A star-shaped body r(direction) around `centre`.
fn star_shape(centre: Point, radius: impl Fn(&Vector3<f64>) -> f64 + 'static) -> Shape {
    let mut surface = icosphere(4);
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

/// The lattice cells of spacing `h` that have a corner inside the shape (so
/// that meet Ω), grown where needed so the boundary is a 2-manifold; what the
/// octree mesher gives without a RoI.
pub fn lattice_around(shape: &Shape, h: f64) -> VolumeMesh {
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for p in &shape.surface.vertices {
        lo = lo.inf(&p.coords);
        hi = hi.sup(&p.coords);
    }
    // A lattice offset that is not aligned with the shape's symmetry planes.
    let origin = Point::from(lo - Vector3::new(1.37, 1.61, 1.19) * h);
    let n = ((hi - origin.coords) / h).map(|x| x.ceil() as usize + 2);
    let n = [n.x, n.y, n.z];
    let cell = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    let mut inside_corner = vec![false; (n[0] + 1) * (n[1] + 1) * (n[2] + 1)];
    let vid = |i: usize, j: usize, k: usize| i + (n[0] + 1) * (j + (n[1] + 1) * k);
    for k in 0..=n[2] {
        for j in 0..=n[1] {
            for i in 0..=n[0] {
                let p = origin + Vector3::new(i as f64, j as f64, k as f64) * h;
                inside_corner[vid(i, j, k)] = (shape.inside)(&p) < 0.0;
            }
        }
    }
    let mut keep = vec![false; n[0] * n[1] * n[2]];
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                keep[cell(i, j, k)] = (0..8).any(|c| {
                    inside_corner[vid(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1))]
                });
            }
        }
    }
    // Around every interior lattice vertex, the kept cells and the empty ones
    // must each be face-connected; otherwise fill the vertex's eight cells.
    loop {
        let mut changed = false;
        for k in 1..n[2] {
            for j in 1..n[1] {
                for i in 1..n[0] {
                    let ids: Vec<usize> = (0..8)
                        .map(|c| {
                            cell(
                                i - 1 + (c & 1),
                                j - 1 + ((c >> 1) & 1),
                                k - 1 + ((c >> 2) & 1),
                            )
                        })
                        .collect();
                    let mask: u8 = (0..8).fold(0, |m, c| m | ((keep[ids[c]] as u8) << c));
                    if mask == 0 || mask == 0xff {
                        continue;
                    }
                    if components(mask) > 1 || components(!mask) > 1 {
                        for &c in &ids {
                            keep[c] = true;
                        }
                        changed = true;
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
    lattice_mesh(origin, h, n, &keep)
}

/// The number of face-connected components of the octants set in `mask`.
fn components(mask: u8) -> usize {
    let mut seen = 0u8;
    let mut count = 0;
    for start in 0..8 {
        if mask & (1 << start) == 0 || seen & (1 << start) != 0 {
            continue;
        }
        count += 1;
        let mut stack = vec![start];
        seen |= 1 << start;
        while let Some(c) = stack.pop() {
            for bit in [1, 2, 4] {
                let nb = c ^ bit;
                if mask & (1 << nb) != 0 && seen & (1 << nb) == 0 {
                    seen |= 1 << nb;
                    stack.push(nb);
                }
            }
        }
    }
    count
}

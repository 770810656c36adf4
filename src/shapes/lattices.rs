//! Hexahedral lattice meshes: blocks of unit cubes, the cells of a lattice
//! selected by a mask, and the cells around an implicit shape (what the octree
//! gives without a RoI).

use super::implicit::Shape;
use crate::mesh::{Cell, Point, VolumeMesh};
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

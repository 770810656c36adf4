//! Synthetic "registered atlases" for tests and benchmarks: structured hexahedral
//! grids (optionally with a band of prisms) deformed as a registration would deform
//! an atlas — a smooth displacement field over the whole mesh plus local pinches
//! where the match pulls a few nodes too far.

use crate::mesh::{Cell, Point, VolumeMesh};
use nalgebra::Vector3;

/// A small seeded generator (SplitMix64): enough for reproducible fixtures, and
/// not worth a dependency.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    /// A uniformly distributed unit vector.
    pub fn direction(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                self.range(-1., 1.),
                self.range(-1., 1.),
                self.range(-1., 1.),
            );
            let n = v.norm();
            if n > 1e-3 && n <= 1.0 {
                return v / n;
            }
        }
    }
}

/// The node id of grid point (i, j, k) of an (nx+1)×(ny+1)×(nz+1) lattice.
pub fn lattice_index(nx: usize, ny: usize, i: usize, j: usize, k: usize) -> u32 {
    (i + (nx + 1) * (j + (ny + 1) * k)) as u32
}

fn lattice_points(nx: usize, ny: usize, nz: usize, spacing: f64) -> Vec<Point> {
    let mut points = Vec::with_capacity((nx + 1) * (ny + 1) * (nz + 1));
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                points.push(Point::new(
                    i as f64 * spacing,
                    j as f64 * spacing,
                    k as f64 * spacing,
                ));
            }
        }
    }
    points
}

/// The eight lattice nodes of grid cell (i, j, k) in VTK hexahedron order.
fn hex_nodes(nx: usize, ny: usize, i: usize, j: usize, k: usize) -> [u32; 8] {
    let id = |di, dj, dk| lattice_index(nx, ny, i + di, j + dj, k + dk);
    [
        id(0, 0, 0),
        id(1, 0, 0),
        id(1, 1, 0),
        id(0, 1, 0),
        id(0, 0, 1),
        id(1, 0, 1),
        id(1, 1, 1),
        id(0, 1, 1),
    ]
}

/// An nx×ny×nz grid of cubes of side `spacing` from the origin, boundary marked.
pub fn hex_grid(nx: usize, ny: usize, nz: usize, spacing: f64) -> VolumeMesh {
    hex_grid_with_prism_band(nx, ny, nz, spacing, 0..0)
}

/// Like [`hex_grid`], but the cell columns `i ∈ band` are each split into two
/// prisms along the diagonal 0–2 of their bottom face (VTK wedge order). The
/// triangles face ±z, so a band runs through the whole height: a prism's
/// triangle then always meets another prism's or the boundary, and its
/// quadrilaterals meet hexahedra, and the mesh is conforming.
pub fn hex_grid_with_prism_band(
    nx: usize,
    ny: usize,
    nz: usize,
    spacing: f64,
    band: std::ops::Range<usize>,
) -> VolumeMesh {
    let points = lattice_points(nx, ny, nz, spacing);
    let mut cells = Vec::with_capacity(nx * ny * nz * 2);
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let h = hex_nodes(nx, ny, i, j, k);
                if band.contains(&i) {
                    cells.push(Cell::prism([h[0], h[1], h[2], h[4], h[5], h[6]]));
                    cells.push(Cell::prism([h[0], h[2], h[3], h[4], h[6], h[7]]));
                } else {
                    cells.push(Cell::hex(h));
                }
            }
        }
    }
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.mark_boundary();
    mesh
}

/// A smooth random displacement: a sum of a few plane waves of wavelength
/// ≥ `wavelength` and total amplitude ≤ `amplitude`, as the elastic part of a
/// registration produces.
#[derive(Clone, Debug)]
pub struct SmoothField {
    waves: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
}

impl SmoothField {
    pub fn random(
        rng: &mut SplitMix64,
        amplitude: f64,
        wavelength: f64,
        waves: usize,
    ) -> SmoothField {
        let waves = (0..waves)
            .map(|_| {
                let k =
                    rng.direction() * (std::f64::consts::TAU / (wavelength * rng.range(1.0, 2.0)));
                let a = rng.direction() * (amplitude / waves as f64);
                (k, a, rng.range(0.0, std::f64::consts::TAU))
            })
            .collect();
        SmoothField { waves }
    }

    pub fn displacement(&self, p: &Point) -> Vector3<f64> {
        self.waves
            .iter()
            .fold(Vector3::zeros(), |acc, (k, a, phase)| {
                acc + a * (k.dot(&p.coords) + phase).sin()
            })
    }

    /// Moves every node by the field.
    pub fn apply(&self, mesh: &mut VolumeMesh) {
        for p in &mut mesh.points {
            *p += self.displacement(p);
        }
    }
}

/// A local pinch: nodes within a Gaussian of width `radius` around `centre` are
/// pulled along `shift` (weight 1 at the centre). When |shift| / radius is above
/// about 1.2 the cells at the centre fold, as where a registration matched a few
/// surface points to the wrong place.
pub fn pinch(mesh: &mut VolumeMesh, centre: Point, radius: f64, shift: Vector3<f64>) {
    for p in &mut mesh.points {
        let r2 = (*p - centre).norm_squared() / (radius * radius);
        if r2 < 16.0 {
            *p += shift * (-r2).exp();
        }
    }
}

//! Vertex capture: boundary nodes moved onto the vertices of Ω_s that the
//! fitted boundary misses most.
//!
//! A fitted boundary is a set of facets between nodes on Ω_s; between its
//! nodes it cuts across whatever Ω_s does there, so its distance to Ω_s is
//! set by the input's vertices that stand out of (or into) the facets: a
//! bump narrower than a boundary face, a crease, a corner. Those are few,
//! and each is best followed by putting a node on it. This pass does that,
//! worst first: for every input vertex farther than a tolerance from the
//! boundary, the nearest node of the boundary triangle closest to it moves
//! onto it, if no cell around the node then falls below the quality floor
//! and the node has not captured a vertex already. It adds no node (the
//! budget is the user's) and needs no refinement, which costs tens of nodes
//! per surface leaf; what it cannot reach (a vertex far from every node, or
//! one whose node cannot move without spoiling a cell) stays for the
//! refinement to resolve. Captured nodes are returned so that relocation
//! afterwards leaves them where they are.
//!
//! A coarse input's crease (a cube's edge) has no vertex between its ends,
//! so the points of its creases are candidates too ([`Creases`]), at half
//! the boundary's mean edge apart: the cube's edges at 5,000 nodes, which
//! the layer rounds, put the volume 8.4% short and the boundary 6.2% of the
//! diagonal off; with them, 0.5% and 4.8% (2026-12-18, before the
//! tentative round of `crate::fit::passes::capture`).

use super::measure::local_min_quality;
use super::report::{boundary_surface, mean_edge_length};
use super::FitOptions;
use crate::mesh::{Point, VolumeMesh};
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// What vertex capture did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CaptureCounts {
    /// Input vertices and crease points farther than the tolerance from the
    /// boundary before the pass.
    pub vertices_off: usize,
    /// Boundary nodes moved onto one of them.
    pub captured: usize,
    /// Rounds run.
    pub rounds: usize,
}

impl CaptureCounts {
    /// The counts of another run of the pass added to these.
    pub fn add(&mut self, other: CaptureCounts) {
        self.vertices_off = self.vertices_off.max(other.vertices_off);
        self.captured += other.captured;
        self.rounds += other.rounds;
    }
}

/// The most input vertices a capture looks at.
const CAPTURE_SAMPLES: usize = 25_000;

/// Rounds of capture: after a round the boundary's facets change, and
/// vertices that were near a captured one may now be the farthest.
const ROUNDS: usize = 3;

/// Moves boundary nodes onto the input vertices farther than `tolerance`
/// (of the vertex's position) from the boundary (module comment).
/// `captured` marks the nodes already on a vertex (and is updated);
/// `mesh.boundary_nodes` must be current.
pub fn capture_vertices(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    options: &FitOptions,
    tolerance: &(dyn Fn(&Point) -> f64 + Sync),
    captured: &mut Vec<bool>,
) -> CaptureCounts {
    let node_cells = mesh.node_cells();
    let floor = options.min_scaled_jacobian;
    capture_with(
        mesh,
        surface,
        tolerance,
        captured,
        Candidates::All,
        &mut |mesh, n, target| {
            let local_min = |mesh: &VolumeMesh| local_min_quality(mesh, &node_cells, n, options);
            let before = mesh.points[n as usize];
            let quality_before = local_min(mesh);
            mesh.points[n as usize] = target;
            if local_min(mesh) >= floor.min(quality_before) {
                return true;
            }
            mesh.points[n as usize] = before;
            false
        },
    )
}

/// Which points of the input a capture tries to put nodes on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Candidates {
    /// Its vertices (evenly sampled beyond [`CAPTURE_SAMPLES`]) and its creases' points.
    All,
    /// The points and ends of its sharp, long creases only (longer than
    /// [`LONG_CREASE_SHARE`] of the diagonal, turning by more than
    /// [`SHARP_ANGLE_DEGREES`]): a machined edge (a cube's), not the fold
    /// of an organic surface.
    Creases,
}

/// [`capture_vertices`] on the `which` points, a node's move onto one
/// decided by `accept(mesh, node, point)`: it makes the move (and any
/// other it needs) and answers `true`, or leaves the mesh as it was and
/// answers `false`.
pub fn capture_with(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    tolerance: &(dyn Fn(&Point) -> f64 + Sync),
    captured: &mut Vec<bool>,
    which: Candidates,
    accept: &mut dyn FnMut(&mut VolumeMesh, u32, Point) -> bool,
) -> CaptureCounts {
    captured.resize(mesh.points.len(), false);
    let on_boundary = mesh.boundary_mask();
    let mut counts = CaptureCounts::default();
    let diagonal = super::report::diagonal(&surface.vertices);
    // The sharp, long creases are known before the boundary is built, which
    // most inputs then need not be: they have none.
    let sharp = match which {
        Candidates::All => None,
        Candidates::Creases => {
            let creases = Creases::longer_than(surface, LONG_CREASE_SHARE * diagonal)
                .sharper_than(SHARP_ANGLE_DEGREES);
            if creases.edges.is_empty() {
                return counts;
            }
            Some(creases)
        }
    };
    let mut boundary = boundary_surface(mesh);
    let spacing = EDGE_SAMPLE_SPACING * mean_edge_length(&boundary);
    let mut candidates: Vec<Point> = match sharp {
        // A finer input than this is sampled evenly (its vertices between
        // the coarse ones lie on the same facets and stand out no more).
        None => {
            let step = surface.vertices.len().div_ceil(CAPTURE_SAMPLES).max(1);
            let mut points: Vec<Point> = surface.vertices.iter().step_by(step).copied().collect();
            points.extend(Creases::longer_than(surface, spacing).points(surface, spacing));
            points
        }
        Some(creases) => {
            let mut points: Vec<Point> = creases
                .ends()
                .iter()
                .map(|&v| surface.vertices[v as usize])
                .collect();
            points.extend(creases.points(surface, spacing));
            points
        }
    };
    for round in 0..ROUNDS {
        if round > 0 {
            boundary = boundary_surface(mesh);
        }
        let index = Bvh::build(&boundary);
        let mut off: Vec<(f64, u32, u32)> = (0..candidates.len() as u32)
            .into_par_iter()
            .filter_map(|i| {
                let p = &candidates[i as usize];
                if index.closest_point_within(p, tolerance(p)).is_some() {
                    return None;
                }
                let (_, t, d) = index.closest_point(p)?;
                Some((d, i, t))
            })
            .collect();
        if round == 0 {
            counts.vertices_off = off.len();
        }
        if off.is_empty() {
            break;
        }
        counts.rounds = round + 1;
        off.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut moved_this_round = 0;
        for &(_, candidate, triangle) in &off {
            let target = candidates[candidate as usize];
            let mut nodes: Vec<u32> = boundary.triangles[triangle as usize].to_vec();
            nodes.sort_by(|&a, &b| {
                let da = (mesh.points[a as usize] - target).norm_squared();
                let db = (mesh.points[b as usize] - target).norm_squared();
                da.total_cmp(&db).then(a.cmp(&b))
            });
            for &n in &nodes {
                let n = n as usize;
                if captured[n] || !on_boundary[n] {
                    continue;
                }
                if accept(mesh, n as u32, target) {
                    captured[n] = true;
                    moved_this_round += 1;
                    break;
                }
            }
        }
        counts.captured += moved_this_round;
        if moved_this_round == 0 {
            break;
        }
        // In index order, so that ties sort the same on every run.
        off.sort_unstable_by_key(|&(_, i, _)| i);
        candidates = off
            .iter()
            .map(|&(_, i, _)| candidates[i as usize])
            .collect();
    }
    counts
}

/// [`capture_vertices`] samples the input's creases longer than this share
/// of the boundary's mean edge, at that spacing.
const EDGE_SAMPLE_SPACING: f64 = 0.5;

/// [`Candidates::Creases`] takes the creases longer than this share of
/// the input's bounding-box diagonal ...: a cube's edges are 58% of it, a
/// plate's sides 70%; the cortex's longest edge is under 5% of it.
pub const LONG_CREASE_SHARE: f64 = 0.1;

/// ... whose normals turn by more than this: a machined edge (a cube's,
/// a plate's rim: 90°), not an organic fold (22 of the cortex's 9,450
/// edges turn by more than 60°, 450 by more than 30°).
pub const SHARP_ANGLE_DEGREES: f64 = 60.0;

/// The angle between the normals of two triangles beyond which their
/// common edge is a crease: 30°, VTK's default feature angle
/// (`vtkFeatureEdges`). A faceted smooth surface (the test sphere, the
/// cortex) has none; a cube's edges, a plate's rim and hole do.
pub const FEATURE_ANGLE_DEGREES: f64 = 30.0;

/// The input's creases (edges where the normals turn by more than
/// [`FEATURE_ANGLE_DEGREES`]) longer than some length.
///
/// Between its nodes the fitted boundary cuts across Ω_s; at a crease of a
/// coarse input (a cube's edge, a plate's rim) it cuts the corner off, and
/// there is no vertex between the crease's ends for a node to be captured
/// on: the creases' points are where such an edge gets its nodes. Edges
/// that are not creases get none: on a faceted smooth surface a node
/// pulled onto a facet's edge leaves a wider gap where it was (the test
/// sphere's distance rose from 0.21% to 0.34% at 20k nodes when every long
/// edge was sampled). A fine input's edges are shorter than the boundary's
/// and give none.
struct Creases {
    /// Their ends, lower first, in increasing order.
    edges: Vec<[u32; 2]>,
    /// Per crease: the cosine of the angle between its triangles' normals.
    turns: Vec<f64>,
}

impl Creases {
    /// The creases longer than `length`.
    fn longer_than(surface: &TriangleSurface, length: f64) -> Creases {
        if length.is_nan() || length <= 0.0 {
            return Creases {
                edges: Vec::new(),
                turns: Vec::new(),
            };
        }
        // The long edges first (few, or none on a fine input), each once: a
        // closed, consistently oriented surface runs it from its lower vertex
        // to its higher in one triangle and back in the other.
        let long: Vec<([u32; 2], usize)> = surface
            .triangles
            .par_iter()
            .enumerate()
            .flat_map_iter(|(t, tri)| {
                (0..3).filter_map(move |k| {
                    let (a, b) = (tri[k], tri[(k + 1) % 3]);
                    let long = (surface.vertices[b as usize] - surface.vertices[a as usize]).norm();
                    (long > length).then_some(([a.min(b), a.max(b)], t))
                })
            })
            .collect();
        let mut sides: std::collections::HashMap<[u32; 2], [usize; 2]> =
            std::collections::HashMap::with_capacity(long.len() / 2);
        for &(edge, t) in &long {
            sides.entry(edge).or_insert([t, usize::MAX])[1] = t;
        }
        let normal = |t: usize| {
            let [a, b, c] = surface.triangle(t);
            (b - a).cross(&(c - a)).normalize()
        };
        let crease = FEATURE_ANGLE_DEGREES.to_radians().cos();
        let mut creases: Vec<([u32; 2], f64)> = sides
            .into_iter()
            .filter(|&(_, [s, t])| t != usize::MAX && s != t)
            .map(|(edge, [s, t])| (edge, normal(s).dot(&normal(t))))
            .filter(|&(_, turn)| turn < crease)
            .collect();
        creases.sort_unstable_by_key(|&(edge, _)| edge);
        Creases {
            edges: creases.iter().map(|c| c.0).collect(),
            turns: creases.iter().map(|c| c.1).collect(),
        }
    }

    /// Those of these creases whose normals turn by more than `degrees`.
    fn sharper_than(self, degrees: f64) -> Creases {
        let sharp = degrees.to_radians().cos();
        let (edges, turns) = self
            .edges
            .into_iter()
            .zip(self.turns)
            .filter(|&(_, turn)| turn < sharp)
            .unzip();
        Creases { edges, turns }
    }

    /// The creases' ends, each once, in increasing order.
    fn ends(&self) -> Vec<u32> {
        let mut ends: Vec<u32> = self.edges.iter().flatten().copied().collect();
        ends.sort_unstable();
        ends.dedup();
        ends
    }

    /// Points along the creases at most `spacing` apart, their ends left out.
    fn points(&self, surface: &TriangleSurface, spacing: f64) -> Vec<Point> {
        self.edges
            .iter()
            .flat_map(|&[a, b]| {
                let (pa, pb) = (surface.vertices[a as usize], surface.vertices[b as usize]);
                let pieces = ((pb - pa).norm() / spacing).ceil() as usize;
                (1..pieces).map(move |i| pa + (pb - pa) * (i as f64 / pieces as f64))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::layer::{build, Hints, Source, DEFAULT_CLEARANCE};
    use crate::fit::measure::cell_quality;
    use crate::shapes::{self, implicit};

    #[test]
    fn a_cube_has_twelve_creases_and_a_fine_sphere_none() {
        let cube = shapes::box_surface(Point::new(0.0, 0.0, 0.0), Point::new(1.0, 1.0, 1.0));
        let creases = Creases::longer_than(&cube, 0.1);
        // The face diagonals are long but flat.
        assert_eq!(creases.edges.len(), 12);
        assert!(
            creases.turns.iter().all(|&t| t.abs() < 1e-12),
            "{:?}",
            creases.turns
        );
        assert_eq!(creases.ends(), (0..8).collect::<Vec<u32>>());
        // Each unit edge cut into 4 pieces: 3 interior points on it.
        let points = creases.points(&cube, 0.25);
        assert_eq!(points.len(), 36);
        for p in &points {
            let on_faces = p.coords.iter().filter(|&&x| x == 0.0 || x == 1.0).count();
            assert_eq!(on_faces, 2, "{p:?} is not on an edge");
        }
        assert_eq!(creases.sharper_than(60.0).edges.len(), 12);
        assert!(Creases::longer_than(&cube, 1.5).edges.is_empty());
        let sphere = shapes::icosphere(Point::origin(), 1.0, 3);
        assert!(Creases::longer_than(&sphere, 1e-9).edges.is_empty());
    }

    #[test]
    fn a_bump_the_boundary_misses_gets_a_node_and_nothing_gets_worse() {
        let shape = implicit::sphere(Point::origin(), 1.0);
        let mut bumped = shape.surface.clone();
        // A vertex pushed out by 4% of the radius: a bump narrower than the
        // layer's faces (0.2 cells).
        let v = bumped.vertices.len() / 3;
        bumped.vertices[v] = Point::from(bumped.vertices[v].coords * 1.04);
        let bvh = Bvh::build(&bumped);
        let mesh = shapes::lattice_around(&shape, 0.2);
        let source = Source::new(mesh, &bvh, DEFAULT_CLEARANCE, &Hints::default());
        let mut mesh = build(&source, &bvh, 0, &[]).unwrap().mesh;
        let distance = |mesh: &VolumeMesh| {
            let index = Bvh::build(&boundary_surface(mesh));
            index.closest_point(&bumped.vertices[v]).unwrap().2
        };
        let before = distance(&mesh);
        assert!(before > 0.02, "{before}");
        let options = FitOptions::default();
        let worst = |mesh: &VolumeMesh| {
            mesh.cells
                .iter()
                .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), &options))
                .fold(f64::INFINITY, f64::min)
        };
        let quality_before = worst(&mesh);
        let mut captured = Vec::new();
        let counts = capture_vertices(&mut mesh, &bumped, &options, &|_| 0.01, &mut captured);
        assert!(
            counts.vertices_off >= 1 && counts.captured >= 1,
            "{counts:?}"
        );
        assert!(distance(&mesh) < 1e-12, "{}", distance(&mesh));
        assert_eq!(captured.iter().filter(|&&c| c).count(), counts.captured);
        // A capture never takes a cell below the target or the quality it had.
        assert!(worst(&mesh) >= quality_before.min(options.min_scaled_jacobian));
    }
}

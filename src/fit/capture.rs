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

use super::measure::local_min_quality;
use super::report::boundary_surface;
use super::FitOptions;
use crate::mesh::{Point, VolumeMesh};
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// What vertex capture did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CaptureCounts {
    /// Input vertices farther than the tolerance from the boundary before the pass.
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
    captured.resize(mesh.points.len(), false);
    let node_cells = mesh.node_cells();
    let on_boundary = mesh.boundary_mask();
    let floor = options.min_scaled_jacobian;
    let local_min =
        |mesh: &VolumeMesh, v: usize| local_min_quality(mesh, &node_cells, v as u32, options);
    let mut counts = CaptureCounts::default();
    // A finer input than this is sampled evenly (its vertices between the
    // coarse ones lie on the same facets and stand out no more).
    let step = surface.vertices.len().div_ceil(CAPTURE_SAMPLES).max(1);
    let mut candidates: Vec<u32> = (0..surface.vertices.len() as u32).step_by(step).collect();
    for round in 0..ROUNDS {
        let boundary = boundary_surface(mesh);
        let index = Bvh::build(&boundary);
        // The vertices off the boundary by more than the tolerance, with the
        // boundary triangle nearest to each; the bounded query dismisses the
        // rest cheaply. After the first round only the vertices that were
        // off are looked at again: a capture moves a node along Ω_s by less
        // than an edge, which brings the boundary nearer to the vertices
        // around it, seldom farther.
        let mut off: Vec<(f64, u32, u32)> = candidates
            .par_iter()
            .filter_map(|&i| {
                let p = &surface.vertices[i as usize];
                if index.closest_point_within(p, tolerance(p)).is_some() {
                    return None;
                }
                let (_, t, d) = index.closest_point(p)?;
                Some((d, i, t))
            })
            .collect();
        candidates = off.iter().map(|&(_, i, _)| i).collect();
        candidates.sort_unstable();
        if round == 0 {
            counts.vertices_off = off.len();
        }
        if off.is_empty() {
            break;
        }
        counts.rounds = round + 1;
        off.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut moved_this_round = 0;
        for &(_, vertex, triangle) in &off {
            let target = surface.vertices[vertex as usize];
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
                let before = mesh.points[n];
                let quality_before = local_min(mesh, n);
                mesh.points[n] = target;
                if local_min(mesh, n) >= floor.min(quality_before) {
                    captured[n] = true;
                    moved_this_round += 1;
                    break;
                }
                mesh.points[n] = before;
            }
        }
        counts.captured += moved_this_round;
        if moved_this_round == 0 {
            break;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::layer::{build, Hints, Source, DEFAULT_CLEARANCE};
    use crate::fit::measure::cell_quality;
    use crate::shapes::{self, implicit};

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

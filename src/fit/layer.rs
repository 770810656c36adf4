//! Boundary preparation by a buffer layer ("pillowing"): the octree mesh is
//! cut back to a core that lies strictly inside Ω, and one layer of cells is
//! grown from the core's boundary onto Ω_s.
//!
//! The thesis moves the nodes of the octree's boundary onto Ω_s (3.3.7,
//! figure 3.22) and admits the result: poor and inverted cells wherever the
//! staircase is far from the surface or turns a corner (4.3.2). The reason
//! is structural: a cell at an edge or corner of the staircase has two or
//! three faces on the boundary, and once their nodes lie on the (locally
//! flat) surface the cell is flat. A buffer layer removes the cause: every
//! layer cell has exactly one face on Ω_s, opposite a face of the core, so
//! putting the boundary on the surface stretches or shears cells but
//! flattens none. This is the standard remedy of grid-based hexahedral
//! meshing (Schneiders 1996; Maréchal 2009, "Advances in octree-based
//! all-hexahedral mesh generation"; Mitchell & Tautges' pillowing).
//!
//! - **Core**: the cells whose every node is inside Ω and at least
//!   `clearance` × its mean edge length away from Ω_s. The layer is then at
//!   least that thick everywhere, and the closest point of Ω_s to a core
//!   node is on its own side of the surface: the segment from an inside
//!   point to its closest surface point crosses no other part of Ω_s (any
//!   crossing would be closer), so two bodies or the two banks of a sulcus
//!   never swap nodes.
//! - **Manifold core**: the core's boundary must be a closed 2-manifold (a
//!   pillar per boundary node, one layer cell per boundary face, conforming
//!   side faces); where two core cells touch only along an edge or at a node,
//!   the core cells there are dropped until it is.
//! - **Layer**: each boundary node of the core gets a partner on Ω_s (its
//!   closest point, evened out along the surface by
//!   [`super::spread_targets`]); each boundary quadrilateral of the core
//!   becomes a hexahedron with its partners, each triangle a prism. Their
//!   side faces are shared by the layer cells on either side, so the mesh is
//!   conforming with no new cut faces, and the nodes added are exactly the
//!   core's boundary nodes.

use super::query::SurfaceQuery;
use crate::mesh::{Cell, FaceIndex, Point, VolumeMesh};
use crate::octree::removal::{bad_boundary_edges, bad_boundary_nodes};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The default clearance of the core from Ω_s, as a share of a node's mean
/// edge length: the layer is at least this thick.
pub const DEFAULT_CLEARANCE: f64 = 0.3;

/// What the layer preparation did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LayerCounts {
    /// Cells of the octree mesh kept as the core.
    pub core_cells: usize,
    /// Of the octree mesh's cells, those dropped so the core's boundary is a 2-manifold.
    pub dropped_for_manifold: usize,
    /// Layer cells: hexahedra (on the core's quadrilaterals) and prisms (on its triangles).
    pub layer_hexahedra: usize,
    pub layer_prisms: usize,
    /// Nodes the layer added on Ω_s (one per boundary node of the core).
    pub layer_nodes: usize,
    /// Times the layer was built again without the core cells under a
    /// tangle the quality stage could not undo.
    #[serde(default)]
    pub rebuilds: usize,
}

/// Why no layer could be built.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LayerError {
    #[error("no cell of the octree mesh lies inside the surface with the clearance the buffer layer needs: the cells are too coarse for the domain (refine it)")]
    EmptyCore,
}

/// Each node's mean incident edge length (0 for a node no cell uses).
pub fn mean_edge_lengths(mesh: &VolumeMesh) -> Vec<f64> {
    let mut sum = vec![0.0f64; mesh.points.len()];
    let mut count = vec![0u32; mesh.points.len()];
    for cell in &mesh.cells {
        let n = cell.nodes();
        for &[a, b] in cell.kind.edges() {
            let (a, b) = (n[a] as usize, n[b] as usize);
            let l = (mesh.points[a] - mesh.points[b]).norm();
            sum[a] += l;
            sum[b] += l;
            count[a] += 1;
            count[b] += 1;
        }
    }
    sum.iter()
        .zip(&count)
        .map(|(&s, &c)| if c > 0 { s / f64::from(c) } else { 0.0 })
        .collect()
}

/// What the octree already knows about the mesh, which spares the core's
/// selection most of its surface queries.
#[derive(Clone, Debug, Default)]
pub struct Hints {
    /// Per cell: it lies in an octant that meets Ω but not Ω_s (inside Ω,
    /// off the surface). Empty: unknown.
    pub cell_inside: Vec<bool>,
}

/// Per node: inside Ω and at least `clearance` × its mean edge length from Ω_s.
/// `inside` says which nodes are known to be inside Ω (a corner of an octant
/// inside Ω), so only the others need the inside test.
pub fn core_nodes(
    mesh: &VolumeMesh,
    query: &dyn SurfaceQuery,
    clearance: f64,
    inside: &[bool],
) -> Vec<bool> {
    let h = mean_edge_lengths(mesh);
    (0..mesh.points.len())
        .into_par_iter()
        .map(|v| {
            h[v] > 0.0
                && query
                    .closest_point_within(&mesh.points[v], clearance * h[v])
                    .is_none()
                && (inside.get(v) == Some(&true) || query.contains(&mesh.points[v]))
        })
        .collect()
}

/// The octree mesh with what the core's selection needs from Ω_s, computed
/// once: a layer can be rebuilt from it with more cells left out of the core.
#[derive(Clone, Debug)]
pub struct Source {
    pub mesh: VolumeMesh,
    /// Per cell: every node inside Ω with the clearance, and no part of Ω_s
    /// inside the cell (a sulcus or a gap narrower than the cell passes
    /// between core nodes).
    eligible: Vec<bool>,
}

impl Source {
    /// Classifies the nodes and cells of `mesh` (see [`core_nodes`]).
    pub fn new(
        mesh: VolumeMesh,
        query: &dyn SurfaceQuery,
        clearance: f64,
        hints: &Hints,
    ) -> Source {
        let mut inside = vec![false; mesh.points.len()];
        for (cell, _) in mesh
            .cells
            .iter()
            .zip(&hints.cell_inside)
            .filter(|(_, &i)| i)
        {
            for &n in cell.nodes() {
                inside[n as usize] = true;
            }
        }
        let core = core_nodes(&mesh, query, clearance, &inside);
        let eligible = (0..mesh.cells.len())
            .into_par_iter()
            .map(|c| {
                let cell = &mesh.cells[c];
                cell.nodes().iter().all(|&n| core[n as usize])
                    && (hints.cell_inside.get(c) == Some(&true)
                        || !query.meets_cell(cell.kind, mesh.cell_points(cell).points()))
            })
            .collect();
        Source { mesh, eligible }
    }
}

/// The cells of the core: the eligible ones not `excluded`, then dropped
/// around non-manifold boundary edges and nodes until the core's boundary is
/// a closed 2-manifold. Returns the flags and how many cells the manifold
/// repair dropped.
fn core_cells(source: &Source, excluded: &[bool]) -> (Vec<bool>, usize) {
    let mesh = &source.mesh;
    let mut keep: Vec<bool> = (0..mesh.cells.len())
        .map(|c| source.eligible[c] && excluded.get(c) != Some(&true))
        .collect();
    let mut dropped = 0;
    loop {
        let edges = bad_boundary_edges(&mesh.cells, &keep, mesh.points.len());
        let nodes = if edges.is_empty() {
            bad_boundary_nodes(&mesh.cells, &keep, mesh.points.len())
        } else {
            Vec::new()
        };
        if edges.is_empty() && nodes.is_empty() {
            break;
        }
        let drop: Vec<usize> = (0..mesh.cells.len())
            .into_par_iter()
            .filter(|&c| keep[c])
            .filter(|&c| {
                let cell = &mesh.cells[c];
                cell.kind.edges().iter().any(|e| {
                    let (a, b) = (cell.nodes()[e[0]], cell.nodes()[e[1]]);
                    let key = (u64::from(a.min(b)) << 32) | u64::from(a.max(b));
                    edges.binary_search(&key).is_ok()
                }) || cell.nodes().iter().any(|n| nodes.binary_search(n).is_ok())
            })
            .collect();
        if drop.is_empty() {
            break;
        }
        dropped += drop.len();
        for c in drop {
            keep[c] = false;
        }
    }
    (keep, dropped)
}

/// A layered mesh and where its cells came from.
#[derive(Clone, Debug)]
pub struct Layered {
    pub mesh: VolumeMesh,
    pub counts: LayerCounts,
    /// Per cell: the source cell it is (a core cell) or stands on (a layer cell).
    pub origin: Vec<u32>,
}

/// The core of `source` (without the `excluded` source cells) with a buffer
/// layer on it whose outer nodes are at their closest points of Ω_s, evened
/// out by `spread_passes` passes of [`super::spread_targets`] (module
/// comment). The result's boundary nodes are the layer's outer nodes.
pub fn build(
    source: &Source,
    query: &dyn SurfaceQuery,
    spread_passes: usize,
    excluded: &[bool],
) -> Result<Layered, LayerError> {
    let (keep, dropped) = core_cells(source, excluded);
    let mut origin: Vec<u32> = (0..keep.len() as u32)
        .filter(|&c| keep[c as usize])
        .collect();
    if origin.is_empty() {
        return Err(LayerError::EmptyCore);
    }
    let mut mesh = VolumeMesh::new(
        source.mesh.points.clone(),
        origin
            .iter()
            .map(|&c| source.mesh.cells[c as usize])
            .collect(),
    );
    mesh.remove_orphan_nodes();
    let faces = FaceIndex::new(&mesh);
    mesh.mark_boundary_with(&faces);
    let neighbours = mesh.boundary_neighbours_with(&faces);
    let mut targets: Vec<(u32, Point)> = mesh
        .boundary_nodes
        .par_iter()
        .map(|&v| {
            let p = mesh.points[v as usize];
            (v, query.closest_point(&p).map_or(p, |c| c.point))
        })
        .collect();
    super::spread_targets(&neighbours, &mut targets, query, spread_passes);
    let mut partner = vec![u32::MAX; mesh.points.len()];
    for &(v, t) in &targets {
        partner[v as usize] = mesh.points.len() as u32;
        mesh.points.push(t);
    }
    let mut counts = LayerCounts {
        core_cells: mesh.cells.len(),
        dropped_for_manifold: dropped,
        layer_nodes: targets.len(),
        ..LayerCounts::default()
    };
    let core_count = mesh.cells.len();
    let mut layer = Vec::new();
    for c in 0..core_count {
        let cell = mesh.cells[c];
        for (f, local) in cell.kind.faces().iter().enumerate() {
            if !faces.used_once(c, f) {
                continue;
            }
            // Faces are oriented outwards, and VTK wants a hexahedron's and a
            // prism's first face counter-clockwise seen from the opposite
            // one: the core face, seen from its partners on Ω_s.
            let n: Vec<u32> = local.iter().map(|&l| cell.nodes()[l]).collect();
            let p = |i: usize| partner[n[i] as usize];
            let new = if n.len() == 4 {
                counts.layer_hexahedra += 1;
                Cell::hex([n[0], n[1], n[2], n[3], p(0), p(1), p(2), p(3)])
            } else {
                counts.layer_prisms += 1;
                Cell::prism([n[0], n[1], n[2], p(0), p(1), p(2)])
            };
            layer.push(new.with_tags(cell.tags));
            origin.push(origin[c]);
        }
    }
    mesh.cells.extend(layer);
    mesh.mark_boundary();
    Ok(Layered {
        mesh,
        counts,
        origin,
    })
}

/// A vertex of Ω_s farther from a layered mesh's boundary than this share of
/// the boundary's local edge length is missed: not a chord between nodes on
/// Ω_s (a chord stays within a fraction of its length of any surface its
/// leaves' tolerance let through) but a part of Ω the core does not reach.
pub const MISS_FACTOR: f64 = 1.0;

/// The most vertices [`missed_vertices`] looks at: a larger surface is
/// sampled evenly (a missed part has many vertices).
const MISS_SAMPLES: usize = 20_000;

/// The vertices of Ω_s the boundary of `mesh` misses (see [`MISS_FACTOR`]),
/// each with half the local boundary edge length: the leaf size that
/// resolves it. `mesh.boundary_nodes` must be current.
pub fn missed_vertices(
    mesh: &VolumeMesh,
    surface: &crate::surface::TriangleSurface,
) -> Vec<(Point, f64)> {
    let Some(boundary) = BoundaryEdges::of(mesh) else {
        return Vec::new();
    };
    let step = surface.vertices.len().div_ceil(MISS_SAMPLES).max(1);
    surface
        .vertices
        .par_iter()
        .step_by(step)
        .filter_map(|p| {
            let (_, t, d) = boundary.index.closest_point(p)?;
            let local = boundary.local_edge(t);
            (d > MISS_FACTOR * local).then_some((*p, 0.5 * local))
        })
        .collect()
}

/// A layered mesh's boundary as triangles, with its spatial index and each
/// node's mean boundary edge length.
struct BoundaryEdges {
    surface: crate::surface::TriangleSurface,
    index: crate::surface::bvh::Bvh,
    mean_edge: Vec<f64>,
}

impl BoundaryEdges {
    /// `None` when the mesh has no boundary.
    fn of(mesh: &VolumeMesh) -> Option<BoundaryEdges> {
        let surface = super::report::boundary_surface(mesh);
        if surface.triangles.is_empty() {
            return None;
        }
        let mut edge = vec![(0.0f64, 0u32); mesh.points.len()];
        for t in &surface.triangles {
            for k in 0..3 {
                let (a, b) = (t[k] as usize, t[(k + 1) % 3] as usize);
                let l = (mesh.points[a] - mesh.points[b]).norm();
                edge[a].0 += l;
                edge[a].1 += 1;
                edge[b].0 += l;
                edge[b].1 += 1;
            }
        }
        let mean_edge = edge
            .into_iter()
            .map(|(sum, count)| sum / f64::from(count.max(1)))
            .collect();
        let index = crate::surface::bvh::Bvh::build(&surface);
        Some(BoundaryEdges {
            surface,
            index,
            mean_edge,
        })
    }

    /// The longest mean edge length among the nodes of boundary triangle `t`.
    fn local_edge(&self, t: u32) -> f64 {
        self.surface.triangles[t as usize]
            .iter()
            .map(|&n| self.mean_edge[n as usize])
            .fold(0.0, f64::max)
    }
}

/// A layered mesh enclosing less of Ω than this share of its volume gets
/// finer leaves where it falls short (see [`volume_shortfall`]) ...
pub const SHORTFALL_TRIGGER: f64 = 0.03;
/// ... enough of them to bring the shortfall down to about this share.
pub const SHORTFALL_AIM: f64 = 0.01;

/// Where a layered mesh encloses too little of Ω, the points of Ω_s to
/// resolve with half the local boundary edge, as [`missed_vertices`] gives
/// them; empty when the mesh's volume is within [`SHORTFALL_TRIGGER`] of
/// the volume inside Ω_s.
///
/// Why: every boundary node of a layered mesh is on Ω_s, so its boundary
/// is a set of chords, inside a convex stretch of Ω_s by the chords'
/// sagitta. Where Ω is a tube a few cells thick the core around its axis is
/// one or two cells wide and the chords few: a cross-section with eight
/// boundary nodes is an octagon, 10% short of the disc, whatever tolerance
/// the surface stage met (its error is the sagitta, a few percent of the
/// tube's radius). Half the leaf size there gives a core of several cells
/// and about twenty nodes around (1–2% short). The volume between Ω_s and
/// the boundary where Ω_s lies outside it is ∫ gap dA over those parts of
/// Ω_s; the vertices with the largest gaps are taken first until they hold
/// the share of that volume the mesh is short by beyond
/// [`SHORTFALL_AIM`]. Concave stretches (a sulcus the boundary bridges)
/// add volume and are not counted: a mesh whose bridged folds make up for
/// its chords is not short.
///
/// `volume_error` is the fit report's ((mesh − Ω) / Ω), already measured.
pub fn volume_shortfall(
    mesh: &VolumeMesh,
    surface: &crate::surface::TriangleSurface,
    volume_error: f64,
) -> Vec<(Point, f64)> {
    let shortfall = -volume_error;
    if !shortfall.is_finite() || shortfall <= SHORTFALL_TRIGGER {
        return Vec::new();
    }
    let Some(boundary) = BoundaryEdges::of(mesh) else {
        return Vec::new();
    };
    // A third of each incident triangle's area per vertex.
    let mut area = vec![0.0f64; surface.vertices.len()];
    for (t, tri) in surface.triangles.iter().enumerate() {
        let [a, b, c] = surface.triangle(t);
        let third = (b - a).cross(&(c - a)).norm() / 6.0;
        for &v in tri {
            area[v as usize] += third;
        }
    }
    let step = surface.vertices.len().div_ceil(MISS_SAMPLES).max(1);
    // (volume element, gap, point, needed leaf side) of the vertices
    // outside the mesh.
    let mut outside: Vec<(f64, f64, Point, f64)> = surface
        .vertices
        .par_iter()
        .enumerate()
        .step_by(step)
        .filter_map(|(v, p)| {
            let (q, t, gap) = boundary.index.closest_point(p)?;
            let [a, b, c] = boundary.surface.triangle(t as usize);
            let outward = (b - a).cross(&(c - a));
            ((p - q).dot(&outward) > 0.0).then(|| {
                (
                    gap * area[v] * step as f64,
                    gap,
                    *p,
                    0.5 * boundary.local_edge(t),
                )
            })
        })
        .collect();
    let outside_volume: f64 = outside.iter().map(|o| o.0).sum();
    if outside_volume <= 0.0 {
        return Vec::new();
    }
    let wanted = outside_volume * ((shortfall - SHORTFALL_AIM) / shortfall).clamp(0.0, 1.0);
    // Largest gaps first, and among them those on the coarsest leaves: a
    // leaf split costs about the same whatever its size, so the volume won
    // per node grows with it.
    outside.sort_by(|x, y| (y.1 * y.3).total_cmp(&(x.1 * x.3)));
    let mut taken = 0.0;
    // One point per cube of half its leaf side is enough to have the leaves
    // there split (each candidate leaf of the thin-part stage scans the
    // points in its slab).
    let mut seen = std::collections::HashSet::new();
    outside
        .into_iter()
        .take_while(|o| {
            let more = taken < wanted;
            taken += o.0;
            more
        })
        .filter(|(_, _, p, side)| {
            // Sides within a factor of two ask for the same leaf level.
            let level = side.log2().floor();
            let cube = 0.5 * level.exp2();
            seen.insert((
                level as i32,
                (p.x / cube).floor() as i64,
                (p.y / cube).floor() as i64,
                (p.z / cube).floor() as i64,
            ))
        })
        .map(|(_, _, p, side)| (p, side))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::jacobian::corner_determinants;
    use crate::shapes::{self, implicit};
    use crate::surface::bvh::Bvh;

    #[test]
    fn a_layer_on_a_lattice_ball_has_one_cell_per_core_face_and_no_inverted_cell() {
        let shape = implicit::sphere(Point::origin(), 1.0);
        let mesh = shapes::lattice_around(&shape, 0.2);
        let bvh = Bvh::build(&shape.surface);
        let source = Source::new(mesh, &bvh, DEFAULT_CLEARANCE, &Hints::default());
        let layered = build(&source, &bvh, 0, &[]).unwrap();
        let c = layered.counts;
        // Hexahedra only in a lattice: one layer cell per boundary quad of the
        // core, one node on Ω_s per boundary node of the core.
        assert_eq!(c.layer_prisms, 0);
        assert_eq!(layered.mesh.cells.len(), c.core_cells + c.layer_hexahedra);
        let mesh = &layered.mesh;
        assert_eq!(mesh.boundary_nodes.len(), c.layer_nodes);
        // The boundary is a closed 2-manifold and every boundary node is on
        // the sphere's facets (their radius at most 1).
        assert_eq!(mesh.non_manifold_boundary_edges(), 0);
        assert_eq!(mesh.non_manifold_boundary_nodes(), 0);
        for &n in &mesh.boundary_nodes {
            let r = mesh.points[n as usize].coords.norm();
            assert!(r <= 1.0 + 1e-9 && r > 0.98, "boundary node {n} at {r}");
        }
        // Every core node keeps its clearance: no core node within 0.3 of
        // its edge length (0.2) of the sphere.
        for (cell, &o) in mesh.cells.iter().zip(&layered.origin).take(c.core_cells) {
            assert!(source.eligible[o as usize]);
            for &n in cell.nodes() {
                let r = mesh.points[n as usize].coords.norm();
                assert!(r < 1.0 - DEFAULT_CLEARANCE * 0.2 + 1e-9, "core node at {r}");
            }
        }
        // Layered straight from a ball's lattice: nothing is inverted before
        // any relocation, and the layer cells point outwards.
        for cell in &mesh.cells {
            let cp = mesh.cell_points(cell);
            assert!(corner_determinants(cell.kind, cp.points()).min() > 0.0);
        }
        // Leaving cells out shrinks the core; its layer follows.
        let mut excluded = vec![false; source.mesh.cells.len()];
        excluded[layered.origin[0] as usize] = true;
        let again = build(&source, &bvh, 0, &excluded).unwrap();
        assert!(again.counts.core_cells < c.core_cells);
        assert_eq!(again.mesh.non_manifold_boundary_edges(), 0);
    }

    #[test]
    fn a_lattice_too_coarse_for_the_ball_has_no_core() {
        let shape = implicit::sphere(Point::origin(), 1.0);
        let mesh = shapes::lattice_around(&shape, 1.2);
        let bvh = Bvh::build(&shape.surface);
        let source = Source::new(mesh, &bvh, DEFAULT_CLEARANCE, &Hints::default());
        assert_eq!(
            build(&source, &bvh, 0, &[]).unwrap_err(),
            LayerError::EmptyCore
        );
    }

    #[test]
    fn a_missed_part_is_found_and_a_covered_surface_has_none() {
        let shape = implicit::sphere(Point::origin(), 1.0);
        let bvh = Bvh::build(&shape.surface);
        let mesh = shapes::lattice_around(&shape, 0.2);
        let source = Source::new(mesh, &bvh, DEFAULT_CLEARANCE, &Hints::default());
        let layered = build(&source, &bvh, 0, &[]).unwrap();
        assert!(missed_vertices(&layered.mesh, &shape.surface).is_empty());
        // A second, far sphere the mesh does not reach: all of it is missed.
        let far = implicit::sphere(Point::new(5.0, 0.0, 0.0), 1.0);
        let both = implicit::union(shape, far);
        let missed = missed_vertices(&layered.mesh, &both.surface);
        assert!(!missed.is_empty());
        assert!(missed.iter().all(|(p, _)| p.x > 3.0));
    }
}

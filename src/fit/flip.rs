//! Topological improvement of the tetrahedra for the quality stage.
//!
//! Node relocation ([`super::untangle`]) cannot mend a tetrahedron whose
//! connectivity is wrong for where its nodes have to be: after fitting, the
//! typical poor cell is a tetrahedron with three nodes on Ω_s and an inner
//! node squashed against that boundary triangle (measured on the cortex), and
//! no position of the inner node is good for all its cells at once. The cure
//! is the one of Freitag & Ollivier-Gooch (1997, "Tetrahedral mesh
//! improvement using swapping and smoothing") and Klingner & Shewchuk (2007,
//! "Aggressive tetrahedral mesh improvement"): alternate smoothing with flips.
//!
//! The flips here, all among tetrahedra only (a face a tetrahedron shares
//! with a pyramid, prism or hexahedron is never replaced, so the mesh stays
//! conforming), are:
//! - the 2-3 flip: two tetrahedra sharing an interior face become three
//!   around the edge joining their opposite nodes;
//! - edge removal (Shewchuk 2002, "Two discrete optimization algorithms for
//!   the topological improvement of tetrahedral meshes"): the n tetrahedra
//!   around an interior edge of degree n ≤ [`MAX_RING`] become 2(n − 2), by the
//!   triangulation of the ring of its neighbours that maximises the minimum
//!   quality (dynamic programming over the ring polygon); n = 3 is the 3-2 flip;
//! - the same on a boundary edge whose tetrahedra form an open fan (two
//!   tetrahedra: the boundary 2-2 flip), which re-diagonalises the two
//!   boundary triangles of that edge; allowed only where those triangles are
//!   nearly coplanar, so the new boundary, whose nodes are the old ones on
//!   Ω_s, still approximates Ω_s;
//! - the edge collapse of an inner node onto a neighbour (the cells with
//!   both go, the others of the node take the neighbour instead), under the
//!   link condition: for a node squeezed between boundary sheets, where a
//!   part of Ω is thinner than the cells and every cell of the node is flat.
//!   It removes a node (the mesh is renumbered);
//! - the same collapse of a boundary node onto a boundary neighbour along a
//!   boundary edge, where every boundary triangle it changes keeps its
//!   orientation within [`MAX_BOUNDARY_FOLD_DEGREES`] (so the boundary, whose
//!   remaining nodes are on Ω_s, still follows Ω_s): for a flat tetrahedron
//!   lying along Ω_s with one boundary face.
//!
//! A flip is taken only when every new tetrahedron is positively oriented and
//! the minimum `cell_quality` of the new tetrahedra is strictly above that of
//! the ones they replace, so the mesh minimum never drops. Validity follows
//! from the orientation: the new tetrahedra have the same boundary as the old
//! ones, so when all are positive they tile the same cavity exactly once.
//! The orientation is derived combinatorially (from the parity of the old
//! cells' node orders), never by swapping nodes until a volume is positive.
//!
//! A pass visits the tetrahedra below the target worst first (ties by cell
//! index), and for each takes the best improving flip among those of its four
//! faces and six edges and the collapses of its inner nodes; passes repeat while flips happen. The pass is
//! sequential, so the result does not depend on the thread count; its
//! adjacency (node → cells) is built once per call and kept up to date by
//! every flip, so a flip costs the size of its nodes' neighbourhoods.

use super::measure::cell_quality;
use super::report::{FlipCounts, QualityOutcome};
use super::topology::tet_nodes;
use super::untangle;
use super::{report, FitOptions};
use crate::fit::FitError;
use crate::mesh::{Cell, CellKind, Point, VolumeMesh};
use crate::run::Progress;
use crate::surface::TriangleSurface;
use rayon::prelude::*;

use super::query::SurfaceQuery;

/// The largest ring (the degree of an interior edge, or the nodes of a
/// boundary edge's open fan) an edge removal triangulates; beyond it the
/// new tetrahedra are rarely better and the search grows as its cube.
pub const MAX_RING: usize = 7;

/// Passes over the poor tetrahedra in one call of [`flip_tetrahedra`].
const MAX_PASSES: usize = 8;

/// The most cells around a node an edge collapse rebuilds.
const MAX_COLLAPSE_STAR: usize = 64;

/// Rounds of (flips, node relocation) in [`improve_with_flips`].
const MAX_ROUNDS: usize = 4;

/// The relocation sweeps of one round after flips.
const ROUND_SWEEPS: usize = 12;

/// How far apart (in degrees) the normals of the boundary triangles a
/// boundary flip replaces, and of the ones it makes, may be.
pub const MAX_BOUNDARY_FOLD_DEGREES: f64 = 10.0;

/// A flip must raise the local minimum quality by more than this, so float
/// noise never counts as progress and passes end.
const MIN_GAIN: f64 = 1e-9;

/// Which flip a candidate is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FlipKind {
    TwoThree,
    ThreeTwo,
    EdgeRemoval,
    Boundary,
    Collapse,
}

/// A flip ready to apply: the cells it removes, the tetrahedra (VTK order,
/// positive) it adds with the removed cell whose tags each takes, and the
/// minimum quality of those.
#[derive(Clone, Debug)]
struct Candidate {
    kind: FlipKind,
    removed: Vec<u32>,
    added: Vec<([u32; 4], usize)>,
    new_min: f64,
}

/// For the tetrahedron with local node `k` as apex: the opposite face,
/// ordered so its right-hand normal points away from the apex (the outward
/// face of `CellKind::Tetrahedron::faces`).
const FACE_AWAY_FROM: [[usize; 3]; 4] = [[1, 2, 3], [2, 0, 3], [0, 1, 3], [0, 2, 1]];

/// Whether `order` is an even permutation of the nodes of `tet` (so a
/// tetrahedron written in `order` has the orientation of `tet`).
fn is_even_permutation(tet: [u32; 4], order: [u32; 4]) -> bool {
    let position = order.map(|n| tet.iter().position(|&m| m == n).unwrap_or(usize::MAX));
    let mut inversions = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if position[i] > position[j] {
                inversions += 1;
            }
        }
    }
    inversions % 2 == 0
}

/// The mesh under flipping: cells that die are marked, new ones appended.
struct Workspace<'a> {
    points: &'a [Point],
    options: &'a FitOptions,
    cells: Vec<Cell>,
    alive: Vec<bool>,
    quality: Vec<f64>,
    /// The alive cells of each node.
    node_cells: Vec<Vec<u32>>,
    boundary_flips: bool,
    min_fold_cosine: f64,
    on_boundary: Vec<bool>,
}

impl<'a> Workspace<'a> {
    fn new(mesh: &'a VolumeMesh, options: &'a FitOptions, boundary_flips: bool) -> Self {
        let quality = mesh
            .cells
            .par_iter()
            .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
            .collect();
        let mut node_cells = vec![Vec::new(); mesh.points.len()];
        for (c, cell) in mesh.cells.iter().enumerate() {
            for &n in cell.nodes() {
                node_cells[n as usize].push(c as u32);
            }
        }
        Workspace {
            points: &mesh.points,
            options,
            cells: mesh.cells.clone(),
            alive: vec![true; mesh.cells.len()],
            quality,
            node_cells,
            boundary_flips,
            min_fold_cosine: MAX_BOUNDARY_FOLD_DEGREES.to_radians().cos(),
            on_boundary: mesh.boundary_mask(),
        }
    }

    fn tet_quality(&self, t: [u32; 4]) -> f64 {
        let pts = t.map(|n| self.points[n as usize]);
        cell_quality(CellKind::Tetrahedron, &pts, self.options)
    }

    /// The alive cells using every node of `nodes`.
    fn cells_with(&self, nodes: &[u32]) -> Vec<u32> {
        let first = &self.node_cells[nodes[0] as usize];
        first
            .iter()
            .copied()
            .filter(|&c| {
                let cn = self.cells[c as usize].nodes();
                nodes[1..].iter().all(|n| cn.contains(n))
            })
            .collect()
    }

    /// Whether some cell uses both nodes (an edge, or a face diagonal of a
    /// quadrilateral: either way a new edge there would not conform).
    fn joined(&self, u: u32, v: u32) -> bool {
        self.node_cells[u as usize]
            .iter()
            .any(|&c| self.cells[c as usize].nodes().contains(&v))
    }

    fn apply(&mut self, candidate: &Candidate) {
        let tags: Vec<_> = candidate
            .removed
            .iter()
            .map(|&c| self.cells[c as usize].tags)
            .collect();
        for &c in &candidate.removed {
            self.alive[c as usize] = false;
            for &n in self.cells[c as usize].nodes() {
                self.node_cells[n as usize].retain(|&x| x != c);
            }
        }
        for &(t, source) in &candidate.added {
            let c = self.cells.len() as u32;
            self.cells.push(Cell::tet(t).with_tags(tags[source]));
            self.alive.push(true);
            self.quality.push(self.tet_quality(t));
            for &n in &t {
                self.node_cells[n as usize].push(c);
            }
        }
    }

    /// The 2-3 flip of the face of tetrahedron `c` opposite its local node `k`.
    fn two_three(&self, c: u32, k: usize) -> Option<Candidate> {
        let t = tet_nodes(&self.cells[c as usize]);
        let apex = t[k];
        let face = FACE_AWAY_FROM[k].map(|i| t[i]);
        let sharing = self.cells_with(&face);
        if sharing.len() != 2 {
            return None; // a boundary face
        }
        let other = *sharing.iter().find(|&&d| d != c)?;
        let other_cell = &self.cells[other as usize];
        if other_cell.kind != CellKind::Tetrahedron {
            return None; // shared with a pyramid: never replaced
        }
        let far = *other_cell.nodes().iter().find(|n| !face.contains(n))?;
        if self.joined(apex, far) {
            return None;
        }
        // `face` is counter-clockwise seen from `far`, so around the new edge
        // (apex, far) its nodes run the way of a positive (a, b, x, y).
        let added: Vec<([u32; 4], usize)> = (0..3)
            .map(|i| ([apex, far, face[i], face[(i + 1) % 3]], 0))
            .collect();
        let new_min = added
            .iter()
            .map(|&(n, _)| self.tet_quality(n))
            .fold(f64::INFINITY, f64::min);
        let old_min = self.quality[c as usize].min(self.quality[other as usize]);
        (new_min > old_min + MIN_GAIN && new_min > 0.0).then(|| Candidate {
            kind: FlipKind::TwoThree,
            removed: vec![c, other],
            added,
            new_min,
        })
    }

    /// Removes the edge (a, b): interior (a closed ring of tetrahedra) or,
    /// with boundary flips on, on the boundary (an open fan).
    fn edge_removal(&self, a: u32, b: u32) -> Option<Candidate> {
        let around = self.cells_with(&[a, b]);
        if around.len() > MAX_RING
            || around
                .iter()
                .any(|&c| self.cells[c as usize].kind != CellKind::Tetrahedron)
        {
            return None;
        }
        // Each tetrahedron, written as a positive (a, b, x, y), is the arc x → y of the ring.
        let mut arcs: Vec<(u32, u32)> = Vec::with_capacity(around.len());
        for &c in &around {
            let t = tet_nodes(&self.cells[c as usize]);
            let mut rest = t.iter().copied().filter(|&n| n != a && n != b);
            let (x, y) = (rest.next()?, rest.next()?);
            arcs.push(if is_even_permutation(t, [a, b, x, y]) {
                (x, y)
            } else {
                (y, x)
            });
        }
        let next = |x: u32| arcs.iter().find(|arc| arc.0 == x).map(|arc| arc.1);
        let start = arcs.iter().find(|arc| !arcs.iter().any(|o| o.1 == arc.0));
        let closed = start.is_none();
        let mut ring = vec![start.unwrap_or(&arcs[0]).0];
        while ring.len() <= arcs.len() {
            let Some(y) = next(*ring.last()?) else { break };
            if y == ring[0] {
                break;
            }
            if ring.contains(&y) {
                return None; // not a simple ring: leave it alone
            }
            ring.push(y);
        }
        let expected = if closed { arcs.len() } else { arcs.len() + 1 };
        if ring.len() != expected
            || ring.len() < 3
            || (closed && next(ring[ring.len() - 1]) != Some(ring[0]))
        {
            return None;
        }
        if !closed && (!self.boundary_flips || !self.flat_boundary_pair(a, b, &ring)) {
            return None;
        }
        let old_min = around
            .iter()
            .map(|&c| self.quality[c as usize])
            .fold(f64::INFINITY, f64::min);
        let (new_min, triangles) = self.best_triangulation(a, b, &ring, closed)?;
        if !(new_min > old_min + MIN_GAIN && new_min > 0.0) {
            return None;
        }
        if !closed && !self.flat_new_boundary(a, b, &ring, &triangles) {
            return None;
        }
        let mut added = Vec::with_capacity(2 * triangles.len());
        for &[i, l, j] in &triangles {
            added.push(([ring[i], ring[l], ring[j], b], 0));
            added.push(([ring[i], ring[j], ring[l], a], 0));
        }
        let kind = match (closed, ring.len()) {
            (false, _) => FlipKind::Boundary,
            (true, 3) => FlipKind::ThreeTwo,
            (true, _) => FlipKind::EdgeRemoval,
        };
        Some(Candidate {
            kind,
            removed: around,
            added,
            new_min,
        })
    }

    /// Collapses the edge (p, q) onto q, removing the inner node p: the cells
    /// with both go, the other cells of p take q instead (same slot, so the
    /// same orientation). For a node squeezed between boundary sheets (a
    /// part of Ω thinner than the cells) whose every cell is flat, where
    /// neither relocation nor flips can help.
    /// A candidate only when its minimum beats `floor` too (the best one so
    /// far): most collapses fail on their first cells, so they stop there.
    fn collapse(&self, p: u32, q: u32, floor: f64) -> Option<Candidate> {
        if self.on_boundary[p as usize] && !(self.boundary_flips && self.on_boundary[q as usize]) {
            return None;
        }
        let star = &self.node_cells[p as usize];
        if star.len() > MAX_COLLAPSE_STAR
            || star
                .iter()
                .any(|&c| self.cells[c as usize].kind != CellKind::Tetrahedron)
        {
            return None;
        }
        let mut ring: Vec<u32> = Vec::new();
        let mut added = Vec::with_capacity(star.len());
        for (k, &c) in star.iter().enumerate() {
            let t = tet_nodes(&self.cells[c as usize]);
            if t.contains(&q) {
                ring.extend(t.iter().filter(|&&n| n != p && n != q));
            } else {
                added.push((t.map(|n| if n == p { q } else { n }), k));
            }
        }
        if ring.is_empty() || added.is_empty() {
            return None; // not an edge
        }
        // The quality first: it fails on the first new cells of most
        // candidates, and the topological checks after it cost more.
        let old_min = star
            .iter()
            .map(|&c| self.quality[c as usize])
            .fold(f64::INFINITY, f64::min);
        let must_beat = (old_min + MIN_GAIN).max(0.0).max(floor);
        let mut new_min = f64::INFINITY;
        for &(n, _) in &added {
            new_min = new_min.min(self.tet_quality(n));
            if new_min <= must_beat {
                return None;
            }
        }
        ring.sort_unstable();
        ring.dedup();
        let mut link: Vec<u32> = added
            .iter()
            .flat_map(|(t, _)| t.iter().copied())
            .filter(|&n| n != q)
            .collect();
        link.sort_unstable();
        link.dedup();
        // The link condition: q may gain no edge it already has elsewhere.
        if link
            .iter()
            .any(|&x| ring.binary_search(&x).is_err() && self.joined(q, x))
        {
            return None;
        }
        if self.on_boundary[p as usize] && !self.boundary_collapse_keeps_the_surface(p, q) {
            return None;
        }
        Some(Candidate {
            kind: FlipKind::Collapse,
            removed: star.clone(),
            added,
            new_min,
        })
    }

    /// For a boundary node `p` collapsing onto `q`: (p, q) is a boundary
    /// edge, and every boundary triangle of p that does not hold q keeps its
    /// orientation within [`MAX_BOUNDARY_FOLD_DEGREES`] once p becomes q, so
    /// the boundary, whose nodes stay on Ω_s, still lies along it. For the
    /// flat sliver along Ω_s with one boundary face, whose fourth node is a
    /// boundary node beside it: nothing else removes it (measured on the
    /// cortex at 50k nodes).
    fn boundary_collapse_keeps_the_surface(&self, p: u32, q: u32) -> bool {
        if !self.on_boundary[q as usize] {
            return false;
        }
        let mut along_edge = false;
        for &c in &self.node_cells[p as usize] {
            let cell = &self.cells[c as usize];
            if cell.kind != CellKind::Tetrahedron {
                return false;
            }
            let t = tet_nodes(cell);
            for face in FACE_AWAY_FROM {
                let f = face.map(|i| t[i]);
                if !f.contains(&p) || self.cells_with(&f).len() != 1 {
                    continue;
                }
                if f.contains(&q) {
                    along_edge = true;
                    continue;
                }
                let normal = |f: [u32; 3]| {
                    let [a, b, c] = f.map(|n| self.points[n as usize]);
                    (b - a).cross(&(c - a))
                };
                let old = normal(f);
                let new = normal(f.map(|n| if n == p { q } else { n }));
                let (lo, ln) = (old.norm(), new.norm());
                if lo <= 0.0 || ln <= 0.0 || old.dot(&new) < self.min_fold_cosine * lo * ln {
                    return false;
                }
            }
        }
        along_edge
    }

    /// No face of the new tetrahedra is used more than twice once they
    /// replace the removed cells: what the orientation argument promises,
    /// checked because it is cheap next to the quality evaluations.
    fn conforms(&self, candidate: &Candidate) -> bool {
        let faces: Vec<[u32; 3]> = candidate
            .added
            .iter()
            .flat_map(|(t, _)| {
                FACE_AWAY_FROM.map(|f| {
                    let mut face = f.map(|i| t[i]);
                    face.sort_unstable();
                    face
                })
            })
            .collect();
        faces.iter().all(|face| {
            let new_uses = faces.iter().filter(|g| *g == face).count();
            let old_uses = self
                .cells_with(face)
                .iter()
                .filter(|c| !candidate.removed.contains(c))
                .count();
            new_uses + old_uses <= 2
        })
    }

    /// The triangulation of the ring polygon (counter-clockwise seen from
    /// `b`) that maximises the minimum quality of its tetrahedra
    /// (triangle, b) and (reversed triangle, a), by dynamic programming over
    /// sub-polygons; `None` when every triangulation needs an edge the mesh
    /// already has. Triangles as ring positions (i, l, j), i < l < j.
    fn best_triangulation(
        &self,
        a: u32,
        b: u32,
        ring: &[u32],
        closed: bool,
    ) -> Option<(f64, Vec<[usize; 3]>)> {
        let m = ring.len();
        // A diagonal may not already be an edge of the mesh; for an open fan
        // the closing side (0, m − 1) is new as well.
        let usable = |i: usize, j: usize| -> bool {
            let side = j == i + 1 || (closed && i == 0 && j == m - 1);
            side || !self.joined(ring[i], ring[j])
        };
        if !usable(0, m - 1) {
            return None;
        }
        let mut best = [[f64::NEG_INFINITY; MAX_RING + 1]; MAX_RING + 1];
        let mut apex = [[usize::MAX; MAX_RING + 1]; MAX_RING + 1];
        for i in 0..m - 1 {
            best[i][i + 1] = f64::INFINITY;
        }
        for span in 2..m {
            for i in 0..m - span {
                let j = i + span;
                if !usable(i, j) {
                    continue;
                }
                for l in i + 1..j {
                    let sub = best[i][l].min(best[l][j]);
                    if sub <= best[i][j] {
                        continue;
                    }
                    let q = self
                        .tet_quality([ring[i], ring[l], ring[j], b])
                        .min(self.tet_quality([ring[i], ring[j], ring[l], a]));
                    let value = sub.min(q);
                    if value > best[i][j] {
                        best[i][j] = value;
                        apex[i][j] = l;
                    }
                }
            }
        }
        if !best[0][m - 1].is_finite() {
            return None;
        }
        let mut triangles = Vec::with_capacity(m - 2);
        let mut stack = vec![(0, m - 1)];
        while let Some((i, j)) = stack.pop() {
            if j <= i + 1 {
                continue;
            }
            let l = apex[i][j];
            triangles.push([i, l, j]);
            stack.push((i, l));
            stack.push((l, j));
        }
        Some((best[0][m - 1], triangles))
    }

    /// The outward unit normal of the triangle (u, v, w) of a tetrahedron
    /// whose fourth node is `inside`.
    fn outward_normal(
        &self,
        u: u32,
        v: u32,
        w: u32,
        inside: u32,
    ) -> Option<nalgebra::Vector3<f64>> {
        let p = |n: u32| self.points[n as usize];
        let mut normal = (p(v) - p(u)).cross(&(p(w) - p(u)));
        if normal.dot(&(p(inside) - p(u))) > 0.0 {
            normal = -normal;
        }
        let norm = normal.norm();
        (norm > 0.0).then(|| normal / norm)
    }

    /// The two boundary triangles of the fan of edge (a, b), (a, b, ring[0])
    /// and (a, b, ring[last]), are nearly coplanar.
    fn flat_boundary_pair(&self, a: u32, b: u32, ring: &[u32]) -> bool {
        let m = ring.len();
        let (Some(first), Some(last)) = (
            self.outward_normal(a, b, ring[0], ring[1]),
            self.outward_normal(a, b, ring[m - 1], ring[m - 2]),
        ) else {
            return false;
        };
        first.dot(&last) >= self.min_fold_cosine
    }

    /// The boundary triangles the flip makes, (ring[0], ring[last], a) and
    /// (ring[0], ring[last], b), face the way the old ones did.
    fn flat_new_boundary(&self, a: u32, b: u32, ring: &[u32], triangles: &[[usize; 3]]) -> bool {
        let m = ring.len();
        let Some(&[_, l, _]) = triangles.iter().find(|t| t[0] == 0 && t[2] == m - 1) else {
            return false;
        };
        let (Some(first), Some(last)) = (
            self.outward_normal(a, b, ring[0], ring[1]),
            self.outward_normal(a, b, ring[m - 1], ring[m - 2]),
        ) else {
            return false;
        };
        let old = (first + last).normalize();
        [a, b].iter().all(|&apex| {
            self.outward_normal(ring[0], ring[m - 1], apex, ring[l])
                .is_some_and(|n| n.dot(&old) >= self.min_fold_cosine)
        })
    }

    /// The best improving flip among those of the faces and edges of tetrahedron `c`.
    fn best_flip(&self, c: u32) -> Option<Candidate> {
        let t = tet_nodes(&self.cells[c as usize]);
        let mut best: Option<Candidate> = None;
        let mut consider = |candidate: Option<Candidate>| {
            if let Some(candidate) = candidate {
                if best.as_ref().is_none_or(|b| candidate.new_min > b.new_min) {
                    best = Some(candidate);
                }
            }
        };
        for k in 0..4 {
            consider(self.two_three(c, k));
        }
        for &[i, j] in CellKind::Tetrahedron.edges() {
            consider(self.edge_removal(t[i], t[j]));
        }
        // A collapse removes a node, and the nodes are the budget: when a
        // flip that keeps them all already lifts the cells to the target,
        // none is tried (cortex, nodes delivered at 3.7k / 17k / 60k:
        // 2,520 → 2,638, 13,955 → 14,300, 52,808 → 53,644; the same
        // minimum, 0.250, and Hausdorff distance, 2.44 → 2.42% at 3.7k).
        if best
            .as_ref()
            .is_some_and(|b| b.new_min >= self.options.min_scaled_jacobian && self.conforms(b))
        {
            return best;
        }
        for &v in &t {
            if self.on_boundary[v as usize] && !self.boundary_flips {
                continue;
            }
            let mut neighbours: Vec<u32> = self.node_cells[v as usize]
                .iter()
                .flat_map(|&c| self.cells[c as usize].nodes().iter().copied())
                .filter(|&n| n != v)
                .collect();
            neighbours.sort_unstable();
            neighbours.dedup();
            for q in neighbours {
                let floor = best.as_ref().map_or(f64::NEG_INFINITY, |b| b.new_min);
                if let Some(candidate) = self.collapse(v, q, floor) {
                    best = Some(candidate);
                }
            }
        }
        best.filter(|b| self.conforms(b))
    }

    /// One pass over the tetrahedra below the target, worst first, each
    /// flipped by its best flip on the mesh as the flips before it left it.
    /// The best flips are first found for all of them at once, in parallel,
    /// on the mesh as the pass found it; one found so is used only while no
    /// flip has touched what finding it read (the cells around the nodes of
    /// the tetrahedron's nodes: [`Workspace::reads_changed`]), else it is
    /// found again. So the pass does exactly what one flip after the other
    /// would, on any thread count, and most of the search runs in parallel.
    fn pass(&mut self, counts: &mut FlipCounts) -> usize {
        let target = self.options.min_scaled_jacobian;
        let mut poor: Vec<u32> = (0..self.cells.len() as u32)
            .filter(|&c| {
                self.alive[c as usize]
                    && self.cells[c as usize].kind == CellKind::Tetrahedron
                    && self.quality[c as usize] < target
            })
            .collect();
        poor.sort_by(|&x, &y| {
            self.quality[x as usize]
                .total_cmp(&self.quality[y as usize])
                .then(x.cmp(&y))
        });
        let found: Vec<Option<Candidate>> = {
            let work = &*self;
            poor.par_iter().map(|&c| work.best_flip(c)).collect()
        };
        let mut changed = vec![false; self.points.len()];
        let mut flips = 0;
        for (c, found) in poor.into_iter().zip(found) {
            if !self.alive[c as usize] {
                continue;
            }
            let candidate = if self.reads_changed(c, &changed) {
                self.best_flip(c)
            } else {
                found
            };
            let Some(candidate) = candidate else {
                continue;
            };
            for &r in &candidate.removed {
                for &n in self.cells[r as usize].nodes() {
                    changed[n as usize] = true;
                }
            }
            match candidate.kind {
                FlipKind::TwoThree => counts.two_three += 1,
                FlipKind::ThreeTwo => counts.three_two += 1,
                FlipKind::EdgeRemoval => counts.edge_removals += 1,
                FlipKind::Boundary => counts.boundary += 1,
                FlipKind::Collapse => counts.collapses += 1,
            }
            self.apply(&candidate);
            flips += 1;
        }
        flips
    }

    /// Whether a flip of this pass changed the cells of a node of
    /// tetrahedron `c` or of a neighbour of one: all that [`Self::best_flip`]
    /// reads besides the fixed node positions (a flip changes the cells of
    /// the nodes of the cells it replaces, and only those).
    fn reads_changed(&self, c: u32, changed: &[bool]) -> bool {
        self.cells[c as usize].nodes().iter().any(|&v| {
            changed[v as usize]
                || self.node_cells[v as usize].iter().any(|&k| {
                    self.cells[k as usize]
                        .nodes()
                        .iter()
                        .any(|&n| changed[n as usize])
                })
        })
    }

    fn into_cells(self) -> Vec<Cell> {
        self.cells
            .into_iter()
            .zip(self.alive)
            .filter_map(|(cell, alive)| alive.then_some(cell))
            .collect()
    }
}

/// Flips the tetrahedra below the target of `options` (module comment) until
/// a pass flips nothing or [`MAX_PASSES`] passed; boundary flips only when
/// `boundary_flips`. The surviving cells keep their order, the new ones
/// follow; the boundary marking is redone.
pub fn flip_tetrahedra(
    mesh: &mut VolumeMesh,
    options: &FitOptions,
    boundary_flips: bool,
    progress: &Progress,
) -> Result<FlipCounts, FitError> {
    let mut counts = FlipCounts::default();
    mesh.mark_boundary();
    let cells = {
        let mut work = Workspace::new(mesh, options, boundary_flips);
        for _ in 0..MAX_PASSES {
            progress.checkpoint()?;
            counts.passes += 1;
            if work.pass(&mut counts) == 0 {
                break;
            }
        }
        work.into_cells()
    };
    if counts.total() > 0 {
        mesh.cells = cells;
        if counts.collapses > 0 {
            mesh.remove_orphan_nodes();
        }
        mesh.mark_boundary();
    }
    Ok(counts)
}

/// After the node relocation of the quality stage (`first` is its outcome):
/// rounds of flips and relocation (without its Laplacian start, so no round
/// lowers the minimum) while the worst cell rises or the poor cells become
/// fewer. Runs only on a mesh without inverted cells: a flip needs valid
/// tetrahedra to compare, and the fallbacks for inverted ones rely on the
/// connectivity of the prepared mesh.
pub fn improve_with_flips(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    first: QualityOutcome,
) -> Result<QualityOutcome, FitError> {
    if !report::inverted_cells(mesh).is_empty() {
        return Ok(first);
    }
    flip_rounds(mesh, surface, query, options, progress, first)
}

/// The rounds of [`improve_with_flips`] on any mesh, inverted cells
/// included: a flip that replaces an inverted tetrahedron by positive ones
/// raises the minimum like any other, and the fitting stage tries this on a
/// copy of a tangled mesh before releasing nodes from Ω_s or holding them
/// back (it keeps the copy only if no cell is left inverted, since those
/// fallbacks need the prepared mesh's connectivity).
pub fn flip_rounds(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    first: QualityOutcome,
) -> Result<QualityOutcome, FitError> {
    let mut outcome = first;
    // A round's relocation mends the neighbourhoods of the flips; most of
    // its gain comes in the first sweeps (measured on the cortex), and the
    // stage's time is spent in them.
    let round_options = FitOptions {
        max_quality_sweeps: options.max_quality_sweeps.min(ROUND_SWEEPS),
        ..options.clone()
    };
    for _ in 0..MAX_ROUNDS {
        if outcome.poor_after == 0 {
            break;
        }
        let started = std::time::Instant::now();
        let flips = flip_tetrahedra(mesh, options, true, progress)?;
        let flip_seconds = started.elapsed().as_secs_f64();
        outcome.flips.add(flips);
        if flips.total() == 0 {
            break;
        }
        let again =
            untangle::improve_without_laplacian(mesh, surface, query, &round_options, progress)?;
        tracing::debug!(
            ?flips,
            flip_seconds,
            relocation_seconds = started.elapsed().as_secs_f64() - flip_seconds,
            ?again,
            "fit: a round of flips and relocation"
        );
        outcome.sweeps += again.sweeps;
        outcome.relocations += again.relocations;
        let rose = again.worst_after > outcome.worst_after + 1e-4
            || (again.poor_after as f64) < 0.98 * outcome.poor_after as f64;
        outcome.poor_after = again.poor_after;
        outcome.worst_after = again.worst_after;
        if !rose {
            break;
        }
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::measure::tet_volume;
    use crate::fit::split;
    use crate::shapes;
    use proptest::prelude::*;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    fn options() -> FitOptions {
        FitOptions::default()
    }

    fn quality_of(mesh: &VolumeMesh, options: &FitOptions) -> Vec<f64> {
        mesh.cells
            .iter()
            .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
            .collect()
    }

    fn min_quality(mesh: &VolumeMesh, options: &FitOptions) -> f64 {
        quality_of(mesh, options)
            .into_iter()
            .fold(f64::INFINITY, f64::min)
    }

    fn volume(mesh: &VolumeMesh) -> f64 {
        mesh.cells
            .iter()
            .map(|c| crate::fit::measure::cell_volume(c.kind, mesh.cell_points(c).points()))
            .sum()
    }

    /// Every tetrahedron positive, no face used thrice, the boundary closed.
    fn assert_valid(mesh: &VolumeMesh) {
        mesh.check_topology().unwrap();
        for (i, cell) in mesh.cells.iter().enumerate() {
            if cell.kind == CellKind::Tetrahedron {
                let v = tet_volume(mesh.cell_points(cell).points());
                assert!(v > 0.0, "tetrahedron {i} {:?} has volume {v}", cell.nodes());
            }
        }
        assert!(
            mesh.face_use().values().all(|&u| u <= 2),
            "a face is used three times"
        );
        assert_eq!(mesh.non_manifold_boundary_edges(), 0);
    }

    /// A triangular bipyramid: the triangle (0, 1, 2) of circumradius 1 in
    /// z = 0, apex 3 at z = −h and apex 4 at z = +h, as two tetrahedra
    /// sharing the triangle or three around the edge 3-4.
    fn bipyramid(h: f64, around_edge: bool) -> VolumeMesh {
        let angle = |k: f64| 2.0 * std::f64::consts::PI * k / 3.0;
        let mut points: Vec<Point> = (0..3)
            .map(|k| p(angle(k as f64).cos(), angle(k as f64).sin(), 0.0))
            .collect();
        points.push(p(0.0, 0.0, -h));
        points.push(p(0.0, 0.0, h));
        let cells = if around_edge {
            vec![
                Cell::tet([3, 4, 0, 1]),
                Cell::tet([3, 4, 1, 2]),
                Cell::tet([3, 4, 2, 0]),
            ]
        } else {
            vec![Cell::tet([0, 1, 2, 4]), Cell::tet([0, 2, 1, 3])]
        };
        let mut mesh = VolumeMesh::new(points, cells);
        mesh.mark_boundary();
        assert_valid(&mesh);
        mesh
    }

    fn flip(mesh: &mut VolumeMesh, options: &FitOptions) -> FlipCounts {
        flip_tetrahedra(mesh, options, true, &Progress::silent()).unwrap()
    }

    #[test]
    fn even_permutations_keep_the_orientation() {
        let t = [4, 7, 1, 9];
        assert!(is_even_permutation(t, [4, 7, 1, 9]));
        assert!(is_even_permutation(t, [7, 1, 4, 9]));
        assert!(!is_even_permutation(t, [7, 4, 1, 9]));
        assert!(!is_even_permutation(t, [9, 7, 1, 4]));
    }

    #[test]
    fn a_two_three_flip_mends_a_flat_pair() {
        // Two tetrahedra of height 0.1 over a unit triangle: 0.122; the three
        // around the edge joining the apices: 0.140 (measured by the test).
        let mut mesh = bipyramid(0.1, false);
        let before = min_quality(&mesh, &options());
        let boundary_before = mesh.boundary_faces().len();
        let volume_before = volume(&mesh);
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.two_three, 1, "{counts:?}");
        assert_eq!(counts.total(), 1, "{counts:?}");
        assert_eq!(mesh.cells.len(), 3);
        assert_valid(&mesh);
        assert!(mesh
            .cells
            .iter()
            .all(|c| c.nodes().contains(&3) && c.nodes().contains(&4)));
        assert_eq!(mesh.boundary_faces().len(), boundary_before);
        assert!((volume(&mesh) - volume_before).abs() < 1e-12);
        let after = min_quality(&mesh, &options());
        assert!(after > before + 0.01, "{before} → {after}");
        // The three flipped cells are exactly the other configuration.
        assert!((after - min_quality(&bipyramid(0.1, true), &options())).abs() < 1e-12);
    }

    #[test]
    fn a_three_two_flip_removes_a_degree_three_edge() {
        // Three tetrahedra around the axis of a tall bipyramid: 0.245; the
        // two sharing the triangle: 0.657.
        let mut mesh = bipyramid(2.0, true);
        let before = min_quality(&mesh, &options());
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.three_two, 1, "{counts:?}");
        assert_eq!(counts.total(), 1, "{counts:?}");
        assert_eq!(mesh.cells.len(), 2);
        assert_valid(&mesh);
        let after = min_quality(&mesh, &options());
        assert!(after > 0.65 && before < 0.25, "{before} → {after}");
        assert!(mesh.cells.iter().all(|c| {
            let n = c.nodes();
            !(n.contains(&3) && n.contains(&4))
        }));
    }

    #[test]
    fn a_flip_that_would_lower_the_quality_is_refused() {
        // Both configurations visited (target above them) where the other one is worse.
        let demanding = FitOptions {
            min_scaled_jacobian: 0.9,
            ..FitOptions::default()
        };
        for (h, around_edge) in [(3.0, false), (0.1, true), (1.414, false)] {
            let mut mesh = bipyramid(h, around_edge);
            let original = mesh.clone();
            let counts = flip(&mut mesh, &demanding);
            assert_eq!(counts.total(), 0, "h {h}: {counts:?}");
            assert_eq!(mesh, original);
        }
    }

    /// A pyramid (base in z = 0, apex 4 at z = 1) and a flat tetrahedron on
    /// its side face (1, 2, 4), or the same with the pyramid split in two tetrahedra.
    fn tet_on_pyramid(split_pyramid: bool) -> VolumeMesh {
        let mut points = vec![
            p(-1., -1., 0.),
            p(1., -1., 0.),
            p(1., 1., 0.),
            p(-1., 1., 0.),
            p(0., 0., 1.),
        ];
        let [a, b, c] = [points[1], points[2], points[4]];
        let normal = (b - a).cross(&(c - a)).normalize();
        points.push(Point::from((a.coords + b.coords + c.coords) / 3.0) + normal * 0.05);
        let mut cells = vec![Cell::tet([1, 2, 4, 5])];
        if split_pyramid {
            cells.push(Cell::tet([0, 1, 2, 4]));
            cells.push(Cell::tet([0, 2, 3, 4]));
        } else {
            cells.push(Cell::pyramid([0, 1, 2, 3, 4]));
        }
        let mut mesh = VolumeMesh::new(points, cells);
        mesh.mark_boundary();
        assert_valid(&mesh);
        mesh
    }

    #[test]
    fn a_face_shared_with_a_pyramid_is_never_flipped() {
        let mut mesh = tet_on_pyramid(false);
        let original = mesh.clone();
        assert!(
            quality_of(&mesh, &options())[0] < 0.25,
            "the tetrahedron is visited"
        );
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.total(), 0, "{counts:?}");
        assert_eq!(mesh, original);
        // The control: the same face shared with a tetrahedron is flipped.
        let mut control = tet_on_pyramid(true);
        let before = min_quality(&control, &options());
        let counts = flip(&mut control, &options());
        assert!(counts.total() > 0, "{counts:?}");
        assert_valid(&control);
        assert!(min_quality(&control, &options()) > before);
    }

    #[test]
    fn a_boundary_two_two_flip_rediagonalises_a_flat_pair_of_boundary_triangles() {
        // Two tetrahedra over the flat quadrilateral 0-1-2-3 (z = 0) with a
        // common apex 4 above; the diagonal 0-2 makes the thin triangle
        // (0, 1, 2) with node 1 nearly on the diagonal, the other diagonal does not.
        let points = vec![
            p(0., 0., 0.),
            p(1., 0.15, 0.),
            p(2., 0., 0.),
            p(1., -1., 0.),
            p(1., 0., -0.8),
        ];
        // VTK order: (0, 1, 2) counter-clockwise seen from the apex at z < 0.
        let cells = vec![Cell::tet([0, 1, 2, 4]), Cell::tet([0, 2, 3, 4])];
        let mut mesh = VolumeMesh::new(points.clone(), cells);
        assert_valid(&mesh);
        let before = min_quality(&mesh, &options());
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.boundary, 1, "{counts:?}");
        assert_valid(&mesh);
        assert!(min_quality(&mesh, &options()) > before);
        assert!(mesh
            .cells
            .iter()
            .all(|c| c.nodes().contains(&1) && c.nodes().contains(&3)));
        // Folded by more than the limit, the same pair is left alone.
        let mut folded_points = points;
        folded_points[1].z = 0.3;
        let folded = VolumeMesh::new(
            folded_points,
            vec![Cell::tet([0, 1, 2, 4]), Cell::tet([0, 2, 3, 4])],
        );
        assert_valid(&folded);
        let mut flipped = folded.clone();
        let counts = flip(&mut flipped, &options());
        assert_eq!(counts.boundary, 0, "{counts:?}");
        // And with boundary flips off, nothing either.
        let mut off = VolumeMesh::new(
            vec![
                p(0., 0., 0.),
                p(1., 0.15, 0.),
                p(2., 0., 0.),
                p(1., -1., 0.),
                p(1., 0., -0.8),
            ],
            vec![Cell::tet([0, 1, 2, 4]), Cell::tet([0, 2, 3, 4])],
        );
        let counts = flip_tetrahedra(&mut off, &options(), false, &Progress::silent()).unwrap();
        assert_eq!(counts.total(), 0);
    }

    #[test]
    fn edge_removal_replaces_a_poor_ring_of_four() {
        // Four tetrahedra around a long vertical edge through a square ring:
        // poor (an edge of 5 against ring sides of 1.4); removing the edge
        // gives four over two triangles of the square, clearly better.
        let mut points = vec![p(1., 0., 0.), p(0., 1., 0.), p(-1., 0., 0.), p(0., -1., 0.)];
        points.push(p(0., 0., -2.5));
        points.push(p(0., 0., 2.5));
        let (a, b) = (4u32, 5u32);
        let cells: Vec<Cell> = (0..4u32)
            .map(|i| Cell::tet([a, b, i, (i + 1) % 4]))
            .collect();
        let mut mesh = VolumeMesh::new(points, cells);
        assert_valid(&mesh);
        let before = min_quality(&mesh, &options());
        let volume_before = volume(&mesh);
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.edge_removals, 1, "{counts:?}");
        assert_eq!(mesh.cells.len(), 4);
        assert_valid(&mesh);
        assert!((volume(&mesh) - volume_before).abs() < 1e-12);
        let after = min_quality(&mesh, &options());
        assert!(before < 0.25 && after > before + 0.1, "{before} → {after}");
    }

    /// A block of hexahedra with some split into tetrahedra (and pyramids
    /// where a kept hexahedron meets a split one), inner nodes jittered.
    fn mixed_block(split_mask: &[bool], jitter: &[[f64; 3]]) -> VolumeMesh {
        let mut mesh = shapes::lattice_block(3, 3, 2);
        mesh.mark_boundary();
        split::split_cells(&mut mesh, split_mask);
        mesh.mark_boundary();
        let boundary = mesh.boundary_mask();
        for (v, point) in mesh.points.iter_mut().enumerate() {
            if !boundary[v] {
                let d = jitter[v % jitter.len()];
                *point += nalgebra::Vector3::new(d[0], d[1], d[2]);
            }
        }
        mesh
    }

    /// The cells that are not tetrahedra, by their corner positions (node
    /// ids change when a collapse removes a node), in a fixed order.
    fn other_cells(mesh: &VolumeMesh) -> Vec<(CellKind, Vec<[u64; 3]>)> {
        let mut out: Vec<(CellKind, Vec<[u64; 3]>)> = mesh
            .cells
            .iter()
            .filter(|c| c.kind != CellKind::Tetrahedron)
            .map(|c| {
                let corners = c.nodes().iter().map(|&n| {
                    let q = mesh.points[n as usize];
                    [q.x.to_bits(), q.y.to_bits(), q.z.to_bits()]
                });
                (c.kind, corners.collect())
            })
            .collect();
        out.sort();
        out
    }

    fn boundary_points(mesh: &VolumeMesh) -> Vec<[u64; 3]> {
        let mut out: Vec<[u64; 3]> = mesh
            .boundary_nodes
            .iter()
            .map(|&n| {
                let q = mesh.points[n as usize];
                [q.x.to_bits(), q.y.to_bits(), q.z.to_bits()]
            })
            .collect();
        out.sort();
        out
    }

    #[test]
    fn a_collapse_removes_an_inner_node_squeezed_against_the_boundary() {
        // A regular-ish tetrahedron (0, 1, 2, 3) coned from an inner node 4
        // lying almost on the face (0, 1, 2): the cell over that face is
        // flat, and no position of node 4 inside mends it together with the
        // other three; collapsing 4 onto node 3 leaves the one good cell.
        let points = vec![
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0.5, 0.9, 0.),
            p(0.5, 0.3, 0.8),
            p(0.5, 0.3, 0.02),
        ];
        let outer = [0u32, 1, 2, 3];
        let cells: Vec<Cell> = FACE_AWAY_FROM
            .iter()
            .map(|f| {
                let face = f.map(|i| outer[i]);
                Cell::tet([face[0], face[2], face[1], 4])
            })
            .collect();
        let mut mesh = VolumeMesh::new(points, cells);
        assert_valid(&mesh);
        let before = min_quality(&mesh, &options());
        let volume_before = volume(&mesh);
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.collapses, 1, "{counts:?}");
        assert_eq!(mesh.points.len(), 4, "the inner node is gone");
        assert_eq!(mesh.cells.len(), 1);
        assert_valid(&mesh);
        assert!((volume(&mesh) - volume_before).abs() < 1e-12);
        assert!(min_quality(&mesh, &options()) > before + 0.1);
        assert_eq!(mesh.boundary_nodes, vec![0, 1, 2, 3]);
    }

    #[test]
    fn a_boundary_node_next_to_another_on_a_flat_face_collapses_onto_it() {
        // The boundary triangle (a, b, c) split at a node p just beside a,
        // coned to an apex below: two flat cells at p that neither relocation
        // (p must stay on the face) nor a 2-2 flip (its triangles exist)
        // removes. Collapsing p onto a leaves the one good tetrahedron.
        let points = vec![
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0., 1., 0.),
            p(0.02, 0.03, 0.),
            p(0.3, 0.3, -0.8),
        ];
        let (a, b, c, q, e) = (0u32, 1, 2, 3, 4);
        let mut cells = Vec::new();
        for t in [[a, b, q, e], [b, c, q, e], [c, a, q, e]] {
            let pts = t.map(|n| points[n as usize]);
            let positive = crate::fit::measure::tet_volume(&pts) > 0.0;
            cells.push(Cell::tet(if positive {
                t
            } else {
                [t[1], t[0], t[2], t[3]]
            }));
        }
        let mut mesh = VolumeMesh::new(points, cells);
        mesh.mark_boundary();
        assert_valid(&mesh);
        let before = min_quality(&mesh, &options());
        let volume_before = volume(&mesh);
        let counts = flip(&mut mesh, &options());
        assert_eq!(counts.collapses, 1, "{counts:?}");
        assert_eq!(mesh.points.len(), 4, "the boundary node beside a is gone");
        assert_eq!(mesh.cells.len(), 1);
        assert_valid(&mesh);
        assert!((volume(&mesh) - volume_before).abs() < 1e-12);
        assert!(min_quality(&mesh, &options()) > before + 0.1);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Flips never lower the minimum quality, keep the mesh conforming and
        /// its volume, leave every cell that is not a tetrahedron alone and
        /// put no boundary node anywhere new.
        #[test]
        fn flips_never_lower_the_minimum_and_keep_the_mesh_conforming(
            split_mask in proptest::collection::vec(proptest::bool::weighted(0.7), 18),
            jitter in proptest::collection::vec([-0.3f64..0.3, -0.3f64..0.3, -0.3f64..0.3], 7..13),
            target in 0.3f64..0.8,
        ) {
            let mut mesh = mixed_block(&split_mask, &jitter);
            let options = FitOptions { min_scaled_jacobian: target, ..FitOptions::default() };
            let before = min_quality(&mesh, &options);
            prop_assume!(before > 0.0);
            let volume_before = volume(&mesh);
            let others_before = other_cells(&mesh);
            let boundary_before = boundary_points(&mesh);
            flip(&mut mesh, &options);
            assert_valid(&mesh);
            prop_assert!(min_quality(&mesh, &options) >= before);
            prop_assert!((volume(&mesh) - volume_before).abs() < 1e-9 * volume_before);
            prop_assert_eq!(others_before, other_cells(&mesh));
            // Boundary nodes stay where they were; a boundary collapse may
            // take one away (within a flat face of the block: the volume
            // above holds), never add one.
            let boundary_after = boundary_points(&mesh);
            prop_assert!(boundary_after.iter().all(|p| boundary_before.binary_search(p).is_ok()));
        }
    }

    #[test]
    fn no_collapse_is_chosen_where_a_flip_keeping_every_node_reaches_the_target() {
        // Jittered mixed blocks at the default target: for every poor
        // tetrahedron the best flip that keeps all nodes (2-3 over a face,
        // removal of an edge) is compared with the one chosen. Without the
        // rule a collapse with a higher minimum wins in some of them (at
        // targets 0.2 / 0.3: 103 / 150 times over these blocks).
        let (mut kept, mut collapsed) = (0, 0);
        for seed in 0..24u32 {
            let mask: Vec<bool> = (0..18).map(|i| (i * 7 + seed) % 5 != 0).collect();
            let jitter: Vec<[f64; 3]> = (0..11)
                .map(|i| {
                    let x = f64::from(i * 13 + seed * 7);
                    [
                        0.25 * x.sin(),
                        0.25 * (1.3 * x).cos(),
                        0.2 * (0.7 * x).sin(),
                    ]
                })
                .collect();
            let mesh = mixed_block(&mask, &jitter);
            let options = FitOptions::default();
            let target = options.min_scaled_jacobian;
            let work = Workspace::new(&mesh, &options, true);
            for c in 0..work.cells.len() as u32 {
                let cell = &work.cells[c as usize];
                if cell.kind != CellKind::Tetrahedron || work.quality[c as usize] >= target {
                    continue;
                }
                let t = tet_nodes(cell);
                let keeping = (0..4)
                    .filter_map(|k| work.two_three(c, k))
                    .chain(
                        CellKind::Tetrahedron
                            .edges()
                            .iter()
                            .filter_map(|&[i, j]| work.edge_removal(t[i], t[j])),
                    )
                    .filter(|b| work.conforms(b))
                    .map(|b| b.new_min)
                    .fold(f64::NEG_INFINITY, f64::max);
                let Some(chosen) = work.best_flip(c) else {
                    continue;
                };
                if keeping >= target {
                    kept += 1;
                    assert!(
                        chosen.kind != FlipKind::Collapse,
                        "cell {c}: a flip reaches {keeping}, a collapse was chosen"
                    );
                } else if chosen.kind == FlipKind::Collapse {
                    collapsed += 1;
                }
            }
        }
        // Both branches ran (counts measured: the assertion is not vacuous).
        eprintln!("flips reaching the target: {kept}; collapses where none did: {collapsed}");
        assert!(kept > 0 && collapsed > 0, "{kept} / {collapsed}");
    }

    #[test]
    fn flips_do_not_depend_on_the_thread_count() {
        let mask: Vec<bool> = (0..18).map(|i| i % 4 != 0).collect();
        let jitter: Vec<[f64; 3]> = (0..11)
            .map(|i| {
                let t = i as f64;
                [
                    0.25 * (1.7 * t).sin(),
                    0.25 * (2.3 * t).cos(),
                    0.25 * (0.9 * t).sin(),
                ]
            })
            .collect();
        let options = FitOptions {
            min_scaled_jacobian: 0.6,
            ..FitOptions::default()
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut mesh = mixed_block(&mask, &jitter);
                let counts = flip(&mut mesh, &options);
                (mesh, counts)
            })
        };
        let (one, counts) = run(1);
        assert!(
            counts.total() > 0,
            "the test must flip something: {counts:?}"
        );
        assert_eq!(run(2), (one, counts));
    }
}

#[cfg(test)]
mod report_tests {
    use super::*;

    #[test]
    fn a_quality_outcome_written_before_flips_existed_still_reads() {
        let json = r#"{"sweeps":3,"relocations":10,"poor_before":5,"poor_after":1,"worst_before":-0.1,"worst_after":0.2}"#;
        let outcome: QualityOutcome = serde_json::from_str(json).unwrap();
        assert_eq!(outcome.flips, FlipCounts::default());
        let counts = FlipCounts {
            two_three: 1,
            three_two: 2,
            edge_removals: 3,
            boundary: 4,
            collapses: 5,
            peeled: 7,
            edge_splits: 8,
            passes: 6,
        };
        assert_eq!(counts.total(), 30);
        let back: FlipCounts =
            serde_json::from_str(&serde_json::to_string(&counts).unwrap()).unwrap();
        assert_eq!(back, counts);
    }
}

//! A search for centre-free templates where the general rules of
//! [`super::build`] find none.
//!
//! The octant's boundary is fixed by the canonical face splits; the search
//! fills the inside with cells whose nodes are the octant's existing points
//! only (corners and hanging points, never the centre), advancing a front of
//! open faces from the boundary inwards and backtracking:
//! - the candidate cells are every tetrahedron, every pyramid on a planar
//!   convex quadrilateral, every prism swept by a translation and every
//!   lattice box on those points that is positively oriented, contains no
//!   other point, has no face on the octant's boundary other than a
//!   canonical facet, and whose Verdict scaled Jacobian is at least
//!   [`MIN_CELL_QUALITY`] (the quality floor also keeps the search small);
//! - each step takes the open face with the fewest cells that still fit
//!   (right side, no overlap, no face used a third time) and tries them in a
//!   fixed order, so the result is deterministic;
//! - overlaps are screened with a fixed set of sample points inside the
//!   octant, and the finished tiling is proved by [`verify()`] (exact), so a
//!   screening miss can only cost a rejected leaf, never a wrong template;
//! - the search gives up after [`STEP_LIMIT`] placements.
//!
//! The search takes seconds over all orbits, too slow for the first call of
//! a meshing run, so its results are generated once into `searched.rs`
//! (`cargo run --release --example transition_table > src/transition/searched.rs`)
//! and a test regenerates them and compares.

use super::face::{face_split, Face};
use super::verify::{reference_position, verify};
use super::{local_coords, HangingPattern, LocalCell, LocalPoint};
use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::corner_determinants;
use crate::quality::scaled_jacobian::scaled_jacobian;

/// Cells below this scaled Jacobian are never proposed. The same floor as
/// [`super::build::QUALITY_FLOOR`]; the centre star's worst cell over all
/// patterns is 0.365. (0.2 would add 6 orbits, 0.3 lose 62.)
pub const MIN_CELL_QUALITY: f64 = super::build::QUALITY_FLOOR;
/// The floors of the successive passes, down to [`MIN_CELL_QUALITY`].
const QUALITY_PASSES: [f64; 4] = [0.5, 0.4, 0.3, MIN_CELL_QUALITY];
/// Placements tried before the search gives up on a pattern.
pub const STEP_LIMIT: usize = 4000;

/// Sample points: an 8³ grid with generic offsets, so that none lies on a
/// plane through lattice points with small integer coefficients.
const GRID: usize = 8;
const WORDS: usize = GRID * GRID * GRID / 64;

type Samples = [u64; WORDS];

/// A face as (sorted-vertex key, vertices in outward order, vertex count).
#[derive(Clone, Copy, Debug, PartialEq)]
struct OrientedFace {
    key: u32,
    nodes: [LocalPoint; 4],
    len: usize,
}

fn face_key(nodes: &[LocalPoint]) -> u32 {
    let mut k = [0u8; 4];
    k[..nodes.len()].copy_from_slice(nodes);
    k[..nodes.len()].sort_unstable();
    let mut key = nodes.len() as u32;
    for &p in &k[..nodes.len()] {
        key = key * 32 + p as u32;
    }
    key
}

fn oriented(nodes: &[LocalPoint]) -> OrientedFace {
    let mut n = [0u8; 4];
    n[..nodes.len()].copy_from_slice(nodes);
    OrientedFace {
        key: face_key(nodes),
        nodes: n,
        len: nodes.len(),
    }
}

fn same_cycle(a: &OrientedFace, b: &OrientedFace) -> bool {
    a.len == b.len && (0..a.len).any(|s| (0..a.len).all(|i| a.nodes[(i + s) % a.len] == b.nodes[i]))
}

fn reversed_face(f: &OrientedFace) -> OrientedFace {
    let mut n = [0u8; 4];
    for (slot, &p) in n.iter_mut().zip(f.nodes[..f.len].iter().rev()) {
        *slot = p;
    }
    OrientedFace { nodes: n, ..*f }
}

struct Candidate {
    cell: LocalCell,
    quality: f64,
    faces: Vec<OrientedFace>,
    samples: Samples,
}

fn int_coords(p: LocalPoint) -> [i64; 3] {
    local_coords(p).map(|c| c as i64)
}

fn sub(a: [i64; 3], b: [i64; 3]) -> [i64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [i64; 3], b: [i64; 3]) -> [i64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [i64; 3], b: [i64; 3]) -> i64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Outward normal (Newell, exact on the lattice) and offset of a planar face.
fn face_plane(nodes: &[LocalPoint]) -> ([i64; 3], i64) {
    let pts: Vec<[i64; 3]> = nodes.iter().map(|&p| int_coords(p)).collect();
    let mut n = [0i64; 3];
    for i in 0..pts.len() {
        let c = cross(pts[i], pts[(i + 1) % pts.len()]);
        n = [n[0] + c[0], n[1] + c[1], n[2] + c[2]];
    }
    (n, dot(n, pts[0]))
}

fn sample_point(index: usize) -> [f64; 3] {
    let i = index % GRID;
    let j = (index / GRID) % GRID;
    let k = index / (GRID * GRID);
    let step = 2.0 / GRID as f64;
    [
        (i as f64 + 0.5 + 0.0131) * step,
        (j as f64 + 0.5 - 0.0177) * step,
        (k as f64 + 0.5 + 0.0093) * step,
    ]
}

/// Builds a candidate if the cell qualifies (see the module doc).
fn qualify(
    kind: CellKind,
    nodes: &[LocalPoint],
    points: &[LocalPoint],
    boundary: &[u32],
) -> Option<Candidate> {
    let mut stored = [0u8; 8];
    stored[..nodes.len()].copy_from_slice(nodes);
    let mut cell = LocalCell {
        kind,
        nodes: stored,
    };
    let pts = |c: &LocalCell| -> Vec<Point> {
        c.nodes().iter().map(|&p| reference_position(p)).collect()
    };
    if corner_determinants(kind, &pts(&cell)).min() < 0.0 {
        cell = super::symmetry::reversed(&cell);
    }
    let positions = pts(&cell);
    if corner_determinants(kind, &positions).min() <= 1e-12 {
        return None;
    }
    let quality = scaled_jacobian(kind, &positions);
    if quality < MIN_CELL_QUALITY {
        return None;
    }
    let mut faces = Vec::with_capacity(6);
    let mut planes = Vec::with_capacity(6);
    for f in kind.faces() {
        let fnodes: Vec<LocalPoint> = f.iter().map(|&i| cell.nodes()[i]).collect();
        let (n, d) = face_plane(&fnodes);
        // Planar quadrilaterals only.
        if fnodes.iter().any(|&p| dot(n, int_coords(p)) != d) {
            return None;
        }
        let of = oriented(&fnodes);
        let on_boundary = Face::ALL.iter().any(|face| {
            fnodes
                .iter()
                .all(|&p| local_coords(p)[face.axis] == face.side)
        });
        if on_boundary && !boundary.contains(&of.key) {
            return None;
        }
        faces.push(of);
        planes.push((n, d));
    }
    // No other point of the octant in the closed cell.
    for &p in points {
        if cell.nodes().contains(&p) {
            continue;
        }
        let c = int_coords(p);
        if planes.iter().all(|&(n, d)| dot(n, c) <= d) {
            return None;
        }
    }
    // Only the grid cells inside the cell's bounding box can hold its samples.
    let mut lo = [GRID; 3];
    let mut hi = [0usize; 3];
    for &p in cell.nodes() {
        let c = local_coords(p);
        for a in 0..3 {
            let g = c[a] as usize * GRID / 2;
            lo[a] = lo[a].min(g);
            hi[a] = hi[a].max(g);
        }
    }
    let mut samples = [0u64; WORDS];
    for k in lo[2]..hi[2] {
        for j in lo[1]..hi[1] {
            for i in lo[0]..hi[0] {
                let s = i + GRID * (j + GRID * k);
                let x = sample_point(s);
                let inside = planes.iter().all(|&(n, d)| {
                    n[0] as f64 * x[0] + n[1] as f64 * x[1] + n[2] as f64 * x[2] < d as f64
                });
                if inside {
                    samples[s / 64] |= 1 << (s % 64);
                }
            }
        }
    }
    Some(Candidate {
        cell,
        quality,
        faces,
        samples,
    })
}

fn candidates(pattern: HangingPattern, boundary: &[u32]) -> Vec<Candidate> {
    let points: Vec<LocalPoint> = (0..27u8)
        .filter(|&p| HangingPattern::CORNERS & (1 << p) != 0 || pattern.contains(p))
        .collect();
    let n = points.len();
    let mut out = Vec::new();
    let coplanar = |q: [LocalPoint; 4]| {
        let c = q.map(int_coords);
        dot(sub(c[1], c[0]), cross(sub(c[2], c[0]), sub(c[3], c[0]))) == 0
    };
    for a in 0..n {
        for b in a + 1..n {
            for c in b + 1..n {
                for d in c + 1..n {
                    let q = [points[a], points[b], points[c], points[d]];
                    if !coplanar(q) {
                        if let Some(t) = qualify(CellKind::Tetrahedron, &q, &points, boundary) {
                            out.push(t);
                        }
                        continue;
                    }
                    // A planar quadruple: the pyramid base is its convex cyclic order, if any.
                    let Some(base) = convex_order(q) else {
                        continue;
                    };
                    for &apex in &points {
                        if base.contains(&apex) {
                            continue;
                        }
                        let nodes = [base[0], base[1], base[2], base[3], apex];
                        if let Some(p) = qualify(CellKind::Pyramid, &nodes, &points, boundary) {
                            out.push(p);
                        }
                    }
                }
            }
        }
    }
    // Prisms swept by a translation; boxes on the lattice.
    let mask: u32 = points.iter().fold(0, |m, &p| m | (1 << p));
    let has = |c: [i64; 3]| -> Option<LocalPoint> {
        if c.iter().all(|&v| (0..=2).contains(&v)) {
            let p = (c[0] + 3 * c[1] + 9 * c[2]) as LocalPoint;
            (mask & (1 << p) != 0).then_some(p)
        } else {
            None
        }
    };
    let mut seen_prisms = std::collections::HashSet::new();
    for a in 0..n {
        for b in a + 1..n {
            for c in b + 1..n {
                let tri = [points[a], points[b], points[c]];
                for &top in &points {
                    if tri.contains(&top) {
                        continue;
                    }
                    let t = sub(int_coords(top), int_coords(tri[0]));
                    let lifted: Option<Vec<LocalPoint>> = tri
                        .iter()
                        .map(|&p| {
                            let c = int_coords(p);
                            has([c[0] + t[0], c[1] + t[1], c[2] + t[2]])
                        })
                        .collect();
                    let Some(lifted) = lifted else { continue };
                    let key: u32 = tri.iter().chain(&lifted).fold(0, |m, &p| m | (1 << p));
                    if !seen_prisms.insert(key) {
                        continue;
                    }
                    let nodes = [tri[0], tri[1], tri[2], lifted[0], lifted[1], lifted[2]];
                    if let Some(p) = qualify(CellKind::Prism, &nodes, &points, boundary) {
                        out.push(p);
                    }
                }
            }
        }
    }
    for lo in 0..27u8 {
        let l = int_coords(lo);
        for ext in 0..8 {
            let size = [1 + (ext & 1), 1 + ((ext >> 1) & 1), 1 + ((ext >> 2) & 1)];
            let corner = |dx: i64, dy: i64, dz: i64| {
                has([
                    l[0] + dx * size[0],
                    l[1] + dy * size[1],
                    l[2] + dz * size[2],
                ])
            };
            let nodes: Option<Vec<LocalPoint>> = [
                (0, 0, 0),
                (1, 0, 0),
                (1, 1, 0),
                (0, 1, 0),
                (0, 0, 1),
                (1, 0, 1),
                (1, 1, 1),
                (0, 1, 1),
            ]
            .iter()
            .map(|&(x, y, z)| corner(x, y, z))
            .collect();
            if let Some(nodes) = nodes {
                if let Some(h) = qualify(CellKind::Hexahedron, &nodes, &points, boundary) {
                    out.push(h);
                }
            }
        }
    }
    out
}

/// The cyclic order of four coplanar points that makes a strictly convex
/// quadrilateral, if there is one.
fn convex_order(q: [LocalPoint; 4]) -> Option<[LocalPoint; 4]> {
    let c = q.map(int_coords);
    for order in [[0usize, 1, 2, 3], [0, 1, 3, 2], [0, 2, 1, 3]] {
        let turns: Vec<[i64; 3]> = (0..4)
            .map(|i| {
                let (a, b, d) = (c[order[i]], c[order[(i + 1) % 4]], c[order[(i + 2) % 4]]);
                cross(sub(b, a), sub(d, b))
            })
            .collect();
        if turns.iter().all(|t| *t != [0, 0, 0]) && turns.iter().all(|t| dot(*t, turns[0]) > 0) {
            return Some(order.map(|i| q[i]));
        }
    }
    None
}

struct State<'a> {
    candidates: &'a [Candidate],
    /// Face key → candidates having that face.
    by_face: std::collections::HashMap<u32, Vec<usize>>,
    open: Vec<OrientedFace>,
    closed: Vec<u32>,
    filled: Samples,
    placed: Vec<usize>,
    steps: usize,
}

impl State<'_> {
    /// Whether candidate `c` can be placed now.
    fn fits(&self, c: usize) -> bool {
        let cand = &self.candidates[c];
        if cand
            .samples
            .iter()
            .zip(&self.filled)
            .any(|(a, b)| a & b != 0)
        {
            return false;
        }
        for f in &cand.faces {
            if self.closed.contains(&f.key) {
                return false;
            }
            if let Some(open) = self.open.iter().find(|o| o.key == f.key) {
                if !same_cycle(open, f) {
                    return false;
                }
            }
        }
        true
    }

    fn place(&mut self, c: usize) -> Vec<OrientedFace> {
        let cand = &self.candidates[c];
        let mut removed = Vec::new();
        for f in &cand.faces {
            if let Some(i) = self.open.iter().position(|o| o.key == f.key) {
                removed.push(self.open.swap_remove(i));
                self.closed.push(f.key);
            } else {
                self.open.push(reversed_face(f));
            }
        }
        for (w, s) in self.filled.iter_mut().zip(&cand.samples) {
            *w |= s;
        }
        self.placed.push(c);
        removed
    }

    fn unplace(&mut self, c: usize, removed: Vec<OrientedFace>) {
        let cand = &self.candidates[c];
        // The state is as `place` left it (deeper levels undo themselves):
        // drop the faces this cell opened, reopen the ones it closed.
        for f in &cand.faces {
            if removed.iter().any(|r| r.key == f.key) {
                continue;
            }
            if let Some(i) = self.open.iter().position(|o| o.key == f.key) {
                self.open.swap_remove(i);
            }
        }
        for r in removed {
            self.closed.retain(|&k| k != r.key);
            self.open.push(r);
        }
        for (w, s) in self.filled.iter_mut().zip(&cand.samples) {
            *w &= !s;
        }
        self.placed.pop();
    }

    fn solve(&mut self, pattern: HangingPattern) -> bool {
        if self.open.is_empty() {
            let cells: Vec<LocalCell> = self
                .placed
                .iter()
                .map(|&c| self.candidates[c].cell)
                .collect();
            return verify(pattern, &cells, false).is_ok();
        }
        if self.steps >= STEP_LIMIT {
            return false;
        }
        // The open face with the fewest fitting cells (ties: the first).
        let mut best: Option<Vec<usize>> = None;
        for o in &self.open {
            let fitting: Vec<usize> = self
                .by_face
                .get(&o.key)
                .map(|list| {
                    list.iter()
                        .copied()
                        .filter(|&c| {
                            let f = self.candidates[c].faces.iter().find(|f| f.key == o.key);
                            f.is_some_and(|f| same_cycle(o, f)) && self.fits(c)
                        })
                        .collect()
                })
                .unwrap_or_default();
            if best.as_ref().is_none_or(|b| fitting.len() < b.len()) {
                let empty = fitting.is_empty();
                best = Some(fitting);
                if empty {
                    break;
                }
            }
        }
        let options = best.unwrap_or_default();
        for c in options {
            self.steps += 1;
            if self.steps > STEP_LIMIT {
                return false;
            }
            let removed = self.place(c);
            if self.solve(pattern) {
                return true;
            }
            self.unplace(c, removed);
        }
        false
    }
}

/// A verified centre-free decomposition of `pattern`, if the search finds one.
pub fn search(pattern: HangingPattern) -> Option<Vec<LocalCell>> {
    search_with_stats(pattern).0
}

/// [`search`] with the number of placements tried and of candidate cells.
pub fn search_with_stats(pattern: HangingPattern) -> (Option<Vec<LocalCell>>, usize, usize) {
    let mut open = Vec::new();
    let mut boundary = Vec::new();
    for face in Face::ALL {
        let Some(split) = face_split(face, pattern.face_pattern(face)) else {
            return (None, 0, 0);
        };
        for poly in split {
            // The canonical polygons run counter-clockwise about +axis; the
            // cell inside needs them outward, i.e. reversed on the side at 0.
            let mut nodes = poly.clone();
            if face.side == 0 {
                nodes.reverse();
            }
            let f = oriented(&nodes);
            boundary.push(f.key);
            open.push(f);
        }
    }
    let all = candidates(pattern, &boundary);
    let mut steps = 0;
    // The highest floor first: the first tiling found is then the one whose
    // worst cell is best (to the floors' resolution).
    for floor in QUALITY_PASSES {
        let candidates: Vec<Candidate> = all
            .iter()
            .filter(|c| c.quality >= floor)
            .map(|c| Candidate {
                faces: c.faces.clone(),
                ..*c
            })
            .collect();
        let mut by_face: std::collections::HashMap<u32, Vec<usize>> =
            std::collections::HashMap::new();
        for (i, c) in candidates.iter().enumerate() {
            for f in &c.faces {
                by_face.entry(f.key).or_default().push(i);
            }
        }
        let mut state = State {
            candidates: &candidates,
            by_face,
            open: open.clone(),
            closed: Vec::new(),
            filled: [0; WORDS],
            placed: Vec::new(),
            steps: 0,
        };
        let found = state.solve(pattern);
        steps += state.steps;
        if found {
            let cells = state.placed.iter().map(|&c| candidates[c].cell).collect();
            return (Some(cells), steps, all.len());
        }
    }
    (None, steps, all.len())
}

/// The source of `searched.rs`: the search's template for every orbit
/// representative (smallest pattern of its orbit under the 48 symmetries)
/// for which the general rules need the cell centre.
pub fn table_source() -> String {
    use std::fmt::Write;
    let symmetries: Vec<super::symmetry::Symmetry> = super::symmetry::Symmetry::all().collect();
    let mut done = std::collections::HashSet::new();
    let mut out = String::new();
    out.push_str(
        "//! Generated by `cargo run --release --example transition_table`\n\
         //! (see `search.rs`): centre-free templates the search found for the\n\
         //! orbits where the general rules need the cell centre. Do not edit.\n\n\
         use crate::mesh::CellKind::{self, *};\n\n\
         /// One cell: its kind and nodes (the first `kind.node_count()` used).\n\
         pub(super) type SearchedCell = (CellKind, [u8; 8]);\n\n\
         /// (orbit representative's pattern bits, its cells), sorted by pattern.\n\
         #[rustfmt::skip]\n\
         pub(super) const SEARCHED: &[(u32, &[SearchedCell])] = &[\n",
    );
    for pattern in HangingPattern::all_valid() {
        if !done.insert(pattern.0) {
            continue;
        }
        for s in &symmetries {
            done.insert(s.pattern(pattern).0);
        }
        let (rules, _) = super::rules_template(pattern);
        if !rules.uses_centre {
            continue;
        }
        if let Some(cells) = search(pattern) {
            write!(out, "    ({:#09x}, &[", pattern.0).unwrap();
            super::write_cells(&mut out, &cells);
            out.push_str("]),\n");
        }
    }
    out.push_str("];\n");
    out
}

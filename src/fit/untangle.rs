//! The quality stage after fitting (issue 4, item 4; thesis 5.2.2 proposes
//! exactly this: repair the poor surface cells by node relocation).
//!
//! Optimisation-based smoothing: each node of a cell below the target is moved
//! to raise the minimum quality of the cells around it (Freitag's max-min
//! smoothing). Candidates are the centroid of its neighbours and a line search
//! along the finite-difference gradient of that minimum; the best one that
//! improves it is taken. The minimum is of the scaled Jacobian, so an inverted
//! cell (negative) is untangled first and then improved; for tetrahedra the
//! aspect ratio coefficient enters as well. Boundary nodes slide: every
//! candidate is put back onto Ω_s by its closest point, so the boundary stays
//! on the surface. Each sweep colours the nodes to move so that no two of one
//! colour share a cell (greedy, worst first, in a fixed order); the nodes of a
//! colour are independent, so they are relocated in parallel from the same
//! positions and the result does not depend on the thread count.

use super::measure::cell_quality;
use super::query::{triangle_normal, SurfaceQuery};
use super::report::QualityOutcome;
use super::topology::node_neighbours;
use super::FitOptions;
use crate::fit::FitError;
use crate::mesh::{CellPoints, FaceIndex, NodeCells, Point, VolumeMesh};
use crate::run::Progress;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use rayon::prelude::*;

/// Laplacian passes over the inner nodes near poor cells before optimising.
const LAPLACIAN_PASSES: usize = 4;

/// How sharply the soft minimum of the relocation follows the minimum: cells
/// more than about 1/SHARPNESS above the worst hardly count.
const SOFT_MIN_SHARPNESS: f64 = 30.0;

struct Context<'a> {
    node_cells: NodeCells,
    neighbours: Vec<Vec<u32>>,
    boundary_neighbours: Vec<Vec<u32>>,
    on_boundary: Vec<bool>,
    /// Boundary nodes allowed to leave Ω_s (see [`improve_releasing`]).
    released: &'a [bool],
    /// How far from Ω_s a released node may go, as a share of its mean edge length.
    leash: f64,
    /// Nodes that never move (an empty slice fixes none).
    fixed: &'a [bool],
    query: &'a dyn SurfaceQuery,
    surface: &'a TriangleSurface,
    options: &'a FitOptions,
}

/// Raises every cell to the target of `options` as far as node relocation can.
pub fn improve(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<QualityOutcome, FitError> {
    let mode = RelocationMode {
        released: &[],
        leash: 0.0,
        laplacian_first: true,
        fixed: &[],
    };
    relocate_nodes(mesh, surface, query, options, progress, mode)
}

/// [`improve`] without its Laplacian passes and with the nodes marked in
/// `fixed` kept where they are (nodes put on the input's vertices, say).
pub fn improve_around_fixed(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    fixed: &[bool],
) -> Result<QualityOutcome, FitError> {
    let mode = RelocationMode {
        released: &[],
        leash: 0.0,
        laplacian_first: false,
        fixed,
    };
    relocate_nodes(mesh, surface, query, options, progress, mode)
}

/// [`improve`], with the boundary nodes marked in `released` moving freely
/// instead of sliding on Ω_s (an empty slice releases none), though never
/// farther from it than `leash` times their mean edge length. The fitting
/// stage releases the nodes of a tangle that sliding could not undo: a
/// boundary node a little off Ω_s costs some surface distance, an inverted
/// cell costs the whole mesh.
pub fn improve_releasing(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    released: &[bool],
    leash: f64,
) -> Result<QualityOutcome, FitError> {
    let mode = RelocationMode {
        released,
        leash,
        laplacian_first: true,
        fixed: &[],
    };
    relocate_nodes(mesh, surface, query, options, progress, mode)
}

/// [`improve`] without its Laplacian passes, which do not check quality:
/// the minimum quality of the mesh never drops, as a round after flips needs.
pub fn improve_without_laplacian(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
) -> Result<QualityOutcome, FitError> {
    let mode = RelocationMode {
        released: &[],
        leash: 0.0,
        laplacian_first: false,
        fixed: &[],
    };
    relocate_nodes(mesh, surface, query, options, progress, mode)
}

/// Single-node moves made good by relocating the nodes around them, one
/// move at a time: the capture's tentative round (see
/// `crate::fit::passes::capture`), where a node put on a crease takes a
/// cell a little below the target and relocating that cell's other nodes
/// lifts it. Built once per round (the node-cell incidence and the
/// neighbours are the cost of a relocation's set-up), local afterwards:
/// a move costs a few relocations of a few nodes, not a sweep of the mesh.
pub struct LocalRelocation<'a> {
    ctx: Context<'a>,
    /// The nodes no relocation moves (captured ones), updated as moves are kept.
    fixed: Vec<bool>,
}

/// Rounds of relocation over a tentative move's poor cells.
const LOCAL_SWEEPS: usize = 3;

impl<'a> LocalRelocation<'a> {
    /// For `mesh` (its topology, which the moves keep), boundary nodes
    /// sliding on Ω_s, the nodes marked in `fixed` never moving.
    pub fn new(
        mesh: &mut VolumeMesh,
        surface: &'a TriangleSurface,
        query: &'a dyn SurfaceQuery,
        options: &'a FitOptions,
        fixed: &[bool],
    ) -> LocalRelocation<'a> {
        let faces = FaceIndex::new(mesh);
        mesh.mark_boundary_with(&faces);
        let boundary_neighbours = mesh.boundary_neighbours_with(&faces);
        let mut fixed = fixed.to_vec();
        fixed.resize(mesh.points.len(), false);
        LocalRelocation {
            ctx: Context {
                node_cells: mesh.node_cells(),
                neighbours: node_neighbours(mesh),
                boundary_neighbours,
                on_boundary: mesh.boundary_mask(),
                released: &[],
                leash: 0.0,
                // Checked here instead, since it changes as moves are kept.
                fixed: &[],
                query,
                surface,
                options,
            },
            fixed,
        }
    }

    /// Moves node `v` to `target` if its cells stay at or above `floor`,
    /// then relocates the other nodes of the cells left below the target
    /// (a few rounds); keeps it all, and fixes `v`, if every cell around
    /// `v` and those nodes is then at least the target or what it had
    /// before, whichever is lower. Otherwise every node goes back and the
    /// answer is `false`.
    pub fn settle(&mut self, mesh: &mut VolumeMesh, v: u32, target: Point, floor: f64) -> bool {
        let ctx = &self.ctx;
        let goal = ctx.options.min_scaled_jacobian;
        let quality = |mesh: &VolumeMesh, c: u32| {
            let cell = &mesh.cells[c as usize];
            cell_quality(cell.kind, mesh.cell_points(cell).points(), ctx.options)
        };
        let around = |mesh: &VolumeMesh, nodes: &[u32]| -> f64 {
            nodes
                .iter()
                .flat_map(|&n| ctx.node_cells.of(n).iter())
                .map(|&c| quality(mesh, c))
                .fold(f64::INFINITY, f64::min)
        };
        // The nodes that may move: v's neighbours, none of them fixed.
        let free: Vec<u32> = ctx.neighbours[v as usize]
            .iter()
            .copied()
            .filter(|&w| !self.fixed[w as usize])
            .collect();
        let mut region = free.clone();
        region.push(v);
        let before = around(mesh, &region);
        let saved: Vec<Point> = region.iter().map(|&n| mesh.points[n as usize]).collect();
        mesh.points[v as usize] = target;
        if around(mesh, &[v]) < floor.min(before) {
            mesh.points[v as usize] = saved[saved.len() - 1];
            return false;
        }
        for _ in 0..LOCAL_SWEEPS {
            let poor: Vec<u32> = free
                .iter()
                .copied()
                .filter(|&w| around(mesh, &[w]) < goal)
                .collect();
            if poor.is_empty() {
                break;
            }
            for w in poor {
                if let Some(p) = relocation(mesh, ctx, w) {
                    mesh.points[w as usize] = p;
                }
            }
        }
        if around(mesh, &region) >= goal.min(before) {
            self.fixed[v as usize] = true;
            return true;
        }
        for (&n, &p) in region.iter().zip(&saved) {
            mesh.points[n as usize] = p;
        }
        false
    }
}

/// Which boundary nodes move freely (and how far), and whether the
/// Laplacian passes come first.
struct RelocationMode<'a> {
    released: &'a [bool],
    leash: f64,
    laplacian_first: bool,
    fixed: &'a [bool],
}

fn relocate_nodes(
    mesh: &mut VolumeMesh,
    surface: &TriangleSurface,
    query: &dyn SurfaceQuery,
    options: &FitOptions,
    progress: &Progress,
    mode: RelocationMode,
) -> Result<QualityOutcome, FitError> {
    let RelocationMode {
        released,
        leash,
        laplacian_first,
        fixed,
    } = mode;
    let faces = FaceIndex::new(mesh);
    mesh.mark_boundary_with(&faces);
    let boundary_neighbours = mesh.boundary_neighbours_with(&faces);
    let ctx = Context {
        node_cells: mesh.node_cells(),
        neighbours: node_neighbours(mesh),
        boundary_neighbours,
        on_boundary: mesh.boundary_mask(),
        released,
        leash,
        fixed,
        query,
        surface,
        options,
    };
    let target = options.min_scaled_jacobian;
    let compute = |mesh: &VolumeMesh| -> Vec<f64> {
        mesh.cells
            .par_iter()
            .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
            .collect()
    };
    let mut quality = compute(mesh);
    let worst = |q: &[f64]| q.iter().copied().fold(f64::INFINITY, f64::min);
    let mut outcome = QualityOutcome {
        poor_before: quality.iter().filter(|&&q| q < target).count(),
        worst_before: worst(&quality),
        ..QualityOutcome::default()
    };
    // The boundary moved and the inner nodes behind it mostly did not: a few
    // plain Laplacian passes over the inner nodes of the poor cells and their
    // neighbours spread the move before the per-node optimisation, which is
    // local and slow to carry a displacement over several layers.
    let mut region = vec![false; mesh.points.len()];
    for (c, &q) in quality.iter().enumerate() {
        if q < target {
            for &v in mesh.cells[c].nodes() {
                region[v as usize] = true;
                for &w in &ctx.neighbours[v as usize] {
                    region[w as usize] = true;
                }
            }
        }
    }
    let inner: Vec<usize> = (0..mesh.points.len())
        .filter(|&v| region[v] && !ctx.on_boundary[v] && !ctx.neighbours[v].is_empty())
        .collect();
    let passes = if laplacian_first { LAPLACIAN_PASSES } else { 0 };
    // The passes move only `inner`, so only their cells change.
    let mut index = vec![usize::MAX; mesh.points.len()];
    for (k, &v) in inner.iter().enumerate() {
        index[v] = k;
    }
    let mut cells: Vec<u32> = inner
        .iter()
        .flat_map(|&v| ctx.node_cells.of(v as u32).iter().copied())
        .collect();
    cells.sort_unstable();
    cells.dedup();
    for _ in 0..passes {
        let moved: Vec<Point> = inner
            .par_iter()
            .map(|&v| {
                let nb = &ctx.neighbours[v];
                Point::from(
                    nb.iter()
                        .fold(Vector3::zeros(), |s, &w| s + mesh.points[w as usize].coords)
                        / nb.len() as f64,
                )
            })
            .collect();
        let old: Vec<Point> = inner.iter().map(|&v| mesh.points[v]).collect();
        for (&v, p) in inner.iter().zip(moved) {
            mesh.points[v] = p;
        }
        // A plain Laplacian move can invert a cell (at a concave boundary,
        // say): the nodes of every cell it made inverted, or more inverted,
        // go back, until none is left (each round only returns nodes, so
        // it ends).
        loop {
            let broken: Vec<u32> = cells
                .par_iter()
                .copied()
                .filter(|&c| {
                    let cell = &mesh.cells[c as usize];
                    let now = cell_quality(cell.kind, mesh.cell_points(cell).points(), options);
                    now <= 0.0 && now < quality[c as usize]
                })
                .collect();
            let mut returned = 0;
            for c in broken {
                for &v in mesh.cells[c as usize].nodes() {
                    let k = index[v as usize];
                    if k != usize::MAX && mesh.points[v as usize] != old[k] {
                        mesh.points[v as usize] = old[k];
                        returned += 1;
                    }
                }
            }
            if returned == 0 {
                break;
            }
        }
        let updated: Vec<f64> = cells
            .par_iter()
            .map(|&c| {
                let cell = &mesh.cells[c as usize];
                cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
            })
            .collect();
        for (&c, q) in cells.iter().zip(updated) {
            quality[c as usize] = q;
        }
    }
    let mut best_state = (outcome.poor_before, outcome.worst_before);
    let mut stalled = 0usize;
    // Steps count the classes relocated; 0 = never.
    let mut step = 0u32;
    let mut failed_at = vec![0u32; mesh.points.len()];
    let mut changed_at = vec![0u32; mesh.cells.len()];
    for sweep in 0..options.max_quality_sweeps {
        progress.checkpoint()?;
        let poor: Vec<usize> = (0..quality.len())
            .filter(|&c| quality[c] < target)
            .collect();
        if poor.is_empty() {
            break;
        }
        outcome.sweeps = sweep + 1;
        // The nodes of poor cells, and when that stalls their neighbours too,
        // to make room; worst first.
        let mut in_active = vec![false; mesh.points.len()];
        let mut active: Vec<u32> = Vec::new();
        for &c in &poor {
            for &v in mesh.cells[c].nodes() {
                if !in_active[v as usize] {
                    in_active[v as usize] = true;
                    active.push(v);
                }
            }
        }
        let mut ring_start = 0;
        for _ in 0..stalled.min(2) {
            let ring_end = active.len();
            for k in ring_start..ring_end {
                for &w in &ctx.neighbours[active[k] as usize] {
                    if !in_active[w as usize] {
                        in_active[w as usize] = true;
                        active.push(w);
                    }
                }
            }
            ring_start = ring_end;
        }
        active.sort_unstable();
        let local_worst = |v: u32, q: &[f64]| {
            ctx.node_cells
                .of(v)
                .iter()
                .map(|&c| q[c as usize])
                .fold(f64::INFINITY, f64::min)
        };
        let mut keyed: Vec<(f64, u32)> = active
            .iter()
            .map(|&v| (local_worst(v, &quality), v))
            .collect();
        keyed.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let ordered: Vec<u32> = keyed.into_iter().map(|(_, v)| v).collect();
        // A node that found no better position is tried again only once one
        // of its cells has changed since: its neighbourhood is the only
        // input of `relocation`, so the retry would fail the same way.
        let ordered: Vec<u32> = ordered
            .into_iter()
            .filter(|&v| {
                failed_at[v as usize] == 0
                    || ctx
                        .node_cells
                        .of(v)
                        .iter()
                        .any(|&c| changed_at[c as usize] > failed_at[v as usize])
            })
            .collect();
        for class in independent_classes(mesh, &ctx.node_cells, &ordered) {
            step += 1;
            let tried: Vec<Option<Point>> = class
                .par_iter()
                .map(|&v| relocation(mesh, &ctx, v))
                .collect();
            let mut moves: Vec<(u32, Point)> = Vec::new();
            for (&v, p) in class.iter().zip(tried) {
                match p {
                    Some(p) => moves.push((v, p)),
                    None => failed_at[v as usize] = step,
                }
            }
            for &(v, p) in &moves {
                mesh.points[v as usize] = p;
            }
            outcome.relocations += moves.len();
            let touched: Vec<u32> = {
                let mut t: Vec<u32> = moves
                    .iter()
                    .flat_map(|&(v, _)| ctx.node_cells.of(v).iter().copied())
                    .collect();
                t.sort_unstable();
                t.dedup();
                t
            };
            let updated: Vec<f64> = touched
                .par_iter()
                .map(|&c| {
                    let cell = &mesh.cells[c as usize];
                    cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
                })
                .collect();
            for (&c, q) in touched.iter().zip(updated) {
                quality[c as usize] = q;
                changed_at[c as usize] = step;
            }
        }
        let state = (
            quality.iter().filter(|&&q| q < target).count(),
            worst(&quality),
        );
        tracing::trace!(
            sweep,
            poor = state.0,
            worst = state.1,
            relocations = outcome.relocations,
            "fit: relocation sweep"
        );
        // Progress is fewer poor cells by 1% or a better worst cell by 1e-3.
        if (state.0 as f64) < best_state.0 as f64 * 0.99 || state.1 > best_state.1 + 1e-3 {
            best_state = (best_state.0.min(state.0), best_state.1.max(state.1));
            stalled = 0;
        } else {
            stalled += 1;
            if stalled > 5 {
                break;
            }
        }
    }
    outcome.poor_after = quality.iter().filter(|&&q| q < target).count();
    outcome.worst_after = worst(&quality);
    Ok(outcome)
}

/// Splits `ordered` into classes of nodes no two of which share a cell,
/// greedily in the given order (each node takes the first class none of its
/// cell-mates is in), so the classes are the same for any thread count.
fn independent_classes(
    mesh: &VolumeMesh,
    node_cells: &NodeCells,
    ordered: &[u32],
) -> Vec<Vec<u32>> {
    let mut colour = vec![u32::MAX; mesh.points.len()];
    let mut classes: Vec<Vec<u32>> = Vec::new();
    let mut taken: Vec<bool> = Vec::new();
    for &v in ordered {
        taken.clear();
        taken.resize(classes.len() + 1, false);
        for &c in node_cells.of(v) {
            for &w in mesh.cells[c as usize].nodes() {
                let k = colour[w as usize];
                if k != u32::MAX {
                    taken[k as usize] = true;
                }
            }
        }
        let k = taken
            .iter()
            .position(|&t| !t)
            .expect("one class more than exist is free");
        if k == classes.len() {
            classes.push(Vec::new());
        }
        colour[v as usize] = k as u32;
        classes[k].push(v);
    }
    classes
}

/// Cells more than this above the minimum add under e^-40 to the soft
/// minimum's sum: they are left out, which saves most of the exponentials.
const SOFT_MIN_REACH: f64 = 40.0 / SOFT_MIN_SHARPNESS;

/// The soft minimum sums at most this many cells of a star (a node has 10–30).
const SOFT_MIN_TERMS: usize = 64;

/// The cells around a node, each with the slot the node takes in it.
struct Star<'a> {
    cells: Vec<(CellPoints, usize)>,
    options: &'a FitOptions,
}

/// What relocation compares positions by: the minimum quality of a star's
/// cells, its soft minimum and how many of the cells are inverted.
#[derive(Clone, Copy, Debug)]
struct StarQuality {
    min: f64,
    soft: f64,
    inverted: usize,
}

impl<'a> Star<'a> {
    /// The cells `cells` around node `v`, gathered once with the slot `v`
    /// takes in each: each evaluation then touches no other memory.
    fn around(mesh: &VolumeMesh, cells: &[u32], v: u32, options: &'a FitOptions) -> Star<'a> {
        Star {
            cells: cells
                .iter()
                .filter_map(|&c| {
                    let cell = &mesh.cells[c as usize];
                    let slot = cell.nodes().iter().position(|&n| n == v)?;
                    Some((mesh.cell_points(cell), slot))
                })
                .collect(),
            options,
        }
    }

    /// The quality of cell `k` with the node at `pos`.
    #[inline]
    fn value(&self, k: usize, pos: Point) -> f64 {
        let (points, slot) = &self.cells[k];
        let mut moved = *points;
        moved.points_mut()[*slot] = pos;
        cell_quality(moved.kind, moved.points(), self.options)
    }

    /// Every cell's quality with the node at `pos`.
    fn values(&self, pos: Point) -> Vec<f64> {
        (0..self.cells.len()).map(|k| self.value(k, pos)).collect()
    }

    /// The star's quality with the node at `pos`, or `None` as soon as a
    /// cell falls below `floor` (the rest are not evaluated).
    fn at_least(&self, pos: Point, floor: f64) -> Option<StarQuality> {
        let mut values = [0.0f64; SOFT_MIN_TERMS];
        let (mut min, mut inverted) = (f64::INFINITY, 0);
        for k in 0..self.cells.len() {
            let value = self.value(k, pos);
            if value < floor {
                return None;
            }
            min = min.min(value);
            inverted += usize::from(value <= 0.0);
            if let Some(slot) = values.get_mut(k) {
                *slot = value;
            }
        }
        let terms = self.cells.len().min(SOFT_MIN_TERMS);
        Some(StarQuality {
            min,
            soft: min - soft_sum(&values[..terms], min).ln() / SOFT_MIN_SHARPNESS,
            inverted,
        })
    }
}

/// Σ e^(−SHARPNESS (x − min)) over the values within [`SOFT_MIN_REACH`] of `min`.
fn soft_sum(values: &[f64], min: f64) -> f64 {
    values
        .iter()
        .filter(|&&x| x - min < SOFT_MIN_REACH)
        .map(|&x| (-SOFT_MIN_SHARPNESS * (x - min)).exp())
        .sum()
}

/// The minimum, soft minimum (over the first [`SOFT_MIN_TERMS`]) and
/// inverted count of a star's cell qualities.
fn soft_min(values: &[f64]) -> StarQuality {
    let min = values.iter().copied().fold(f64::INFINITY, f64::min);
    let terms = &values[..values.len().min(SOFT_MIN_TERMS)];
    StarQuality {
        min,
        soft: min - soft_sum(terms, min).ln() / SOFT_MIN_SHARPNESS,
        inverted: values.iter().filter(|&&x| x <= 0.0).count(),
    }
}

/// The best candidate position for node `v`, if one raises the minimum
/// quality of its cells. Reads the mesh only, so independent nodes can be
/// relocated at the same time.
fn relocation(mesh: &VolumeMesh, ctx: &Context, v: u32) -> Option<Point> {
    let vi = v as usize;
    if ctx.fixed.get(vi) == Some(&true) {
        return None;
    }
    let options = ctx.options;
    let star = Star::around(mesh, ctx.node_cells.of(v), v, options);
    let start = mesh.points[vi];
    let neighbours = &ctx.neighbours[vi];
    if neighbours.is_empty() {
        return None;
    }
    let scale = neighbours
        .iter()
        .map(|&w| (mesh.points[w as usize] - start).norm())
        .sum::<f64>()
        / neighbours.len() as f64;
    if scale <= 0.0 {
        return None;
    }
    let sliding = ctx.on_boundary[vi] && !ctx.released.get(vi).copied().unwrap_or(false);
    // A boundary candidate goes back onto Ω_s; one that lands far away has
    // jumped across a thin part and is dropped.
    let released = ctx.on_boundary[vi] && !sliding;
    let place = |p: Point| -> Option<Point> {
        if released {
            // Free, but on a leash: its cells lie on one side only, so
            // without one it would drift outwards, growing them.
            let c = ctx.query.closest_point(&p)?;
            let leash = ctx.leash * scale;
            if c.distance <= leash {
                return Some(p);
            }
            return Some(c.point + (p - c.point) * (leash / c.distance));
        }
        if !sliding {
            return Some(p);
        }
        let c = ctx.query.closest_point_near(&p, &start)?;
        ((c.point - start).norm() <= 2.0 * scale).then_some(c.point)
    };
    let mut current = start;
    let mut current_q = soft_min(&star.values(current));
    let mut moved = false;
    for _ in 0..2 {
        let mut candidates: Vec<Point> = Vec::with_capacity(12);
        let ring = if sliding {
            &ctx.boundary_neighbours[vi]
        } else {
            neighbours
        };
        if !ring.is_empty() {
            let centroid = ring
                .iter()
                .fold(Vector3::zeros(), |s, &w| s + mesh.points[w as usize].coords)
                / ring.len() as f64;
            candidates.push(Point::from(centroid));
            candidates.push(Point::from((centroid + current.coords) * 0.5));
        }
        // Forward differences of the (smooth) soft minimum: only a direction
        // is needed, the line search finds the step, and the evaluations are
        // the stage's whole cost.
        let eps = 1e-5 * scale;
        let mut gradient = Vector3::zeros();
        for axis in 0..3 {
            let mut step = Vector3::zeros();
            step[axis] = eps;
            let stepped = star.at_least(current + step, f64::NEG_INFINITY);
            gradient[axis] = (stepped.map_or(f64::NAN, |q| q.soft) - current_q.soft) / eps;
        }
        if sliding {
            if let Some(c) = ctx.query.closest_point_near(&current, &current) {
                let n = triangle_normal(&ctx.surface.triangle(c.triangle));
                gradient -= n * n.dot(&gradient);
            }
        }
        // A move never lowers the minimum of the cells around the node (so
        // the mesh minimum never falls: `at_least` drops a position as soon
        // as one cell is below it), never inverts more of them (raising the
        // worst one by inverting a second is no progress) and must raise the
        // soft minimum.
        let floor = current_q.min;
        let acceptable =
            |q: &StarQuality| q.inverted <= current_q.inverted && q.soft > current_q.soft + 1e-9;
        let try_at = |p: Point| star.at_least(p, floor).filter(acceptable);
        let mut best: Option<(Point, StarQuality)> = None;
        for candidate in candidates {
            let Some(p) = place(candidate) else { continue };
            if let Some(q) = try_at(p) {
                if best.is_none_or(|(_, bq)| q.soft > bq.soft) {
                    best = Some((p, q));
                }
            }
        }
        // Backtracking along the gradient: halve the step from the mean edge
        // length down to 1/64 of it until a step is acceptable, then keep
        // halving only while that raises the soft minimum further.
        let norm = gradient.norm();
        if norm > 0.0 && norm.is_finite() {
            let direction = gradient / norm;
            let mut step = scale;
            let mut found: Option<(Point, StarQuality)> = None;
            for _ in 0..7 {
                if let Some(p) = place(current + direction * step) {
                    match (found, try_at(p)) {
                        (None, Some(q)) => found = Some((p, q)),
                        (Some((_, fq)), Some(q)) if q.soft > fq.soft => found = Some((p, q)),
                        (Some(_), _) => break,
                        (None, None) => {}
                    }
                }
                step *= 0.5;
            }
            if let Some((p, q)) = found {
                if best.is_none_or(|(_, bq)| q.soft > bq.soft) {
                    best = Some((p, q));
                }
            }
        }
        match best {
            Some((p, q)) => {
                current = p;
                current_q = q;
                moved = true;
            }
            None => break,
        }
    }
    moved.then_some(current)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::lattice_block;

    #[test]
    fn a_local_move_is_kept_when_its_cells_stay_good_and_otherwise_undone() {
        // A 3×3×3 block of unit cubes; its centre's inner nodes are free.
        let mut mesh = lattice_block(3, 3, 3);
        let surface = crate::shapes::box_surface(Point::origin(), Point::new(3.0, 3.0, 3.0));
        let bvh = crate::surface::bvh::Bvh::build(&surface);
        let options = FitOptions::default();
        let node = |mesh: &VolumeMesh, p: [f64; 3]| {
            mesh.points
                .iter()
                .position(|q| *q == Point::from(p))
                .unwrap() as u32
        };
        let v = node(&mesh, [1.0, 1.0, 1.0]);
        let mut local = LocalRelocation::new(&mut mesh, &surface, &bvh, &options, &[]);
        let before = mesh.points.clone();
        // A small move keeps every cube good: kept, and the node fixed.
        assert!(local.settle(&mut mesh, v, Point::new(1.1, 1.05, 1.0), 0.15));
        assert_eq!(mesh.points[v as usize], Point::new(1.1, 1.05, 1.0));
        assert!(local.fixed[v as usize]);
        // Onto the opposite corner of a cube: inverted, refused, nothing moved.
        let w = node(&mesh, [2.0, 2.0, 2.0]);
        let at = mesh.points.clone();
        assert!(!local.settle(&mut mesh, w, Point::new(1.05, 1.05, 1.05), 0.15));
        assert_eq!(mesh.points, at);
        assert!(!local.fixed[w as usize]);
        assert_ne!(mesh.points, before);
    }

    #[test]
    fn a_star_drops_a_position_below_its_floor_and_otherwise_gives_its_soft_minimum() {
        // The centre node of a 2×2×2 block of unit cubes pushed almost onto
        // the far corner of one: that cube is inverted, the other seven
        // stretched but valid.
        let mesh = lattice_block(2, 2, 2);
        let centre = Point::new(1.0, 1.0, 1.0);
        let v = mesh.points.iter().position(|p| *p == centre).unwrap() as u32;
        let cells: Vec<u32> = (0..mesh.cells.len() as u32)
            .filter(|&c| mesh.cells[c as usize].nodes().contains(&v))
            .collect();
        let options = FitOptions::default();
        let star = Star::around(&mesh, &cells, v, &options);
        assert_eq!(star.cells.len(), 8);
        let pos = Point::new(1.9, 1.9, 1.9);
        let values = star.values(pos);
        let all = soft_min(&values);
        assert!(all.min < -0.5, "the pushed cube is not tangled: {values:?}");
        assert_eq!(all.inverted, 1, "{values:?}");
        let at_floor = star
            .at_least(pos, all.min)
            .expect("no cell is below the minimum");
        assert_eq!((at_floor.min, at_floor.soft), (all.min, all.soft));
        assert!(star.at_least(pos, all.min + 1e-9).is_none());
        // At the centre every cube is a unit cube: the soft minimum is the
        // minimum less ln(8)/SHARPNESS.
        let rest = soft_min(&star.values(centre));
        assert!((rest.min - 1.0).abs() < 1e-12);
        assert!((rest.soft - (1.0 - 8f64.ln() / SOFT_MIN_SHARPNESS)).abs() < 1e-12);
    }
}

//! Algorithm 2 of the thesis (3.2.4) on one region: an iterative ascent of F over
//! the region's movable nodes, all other nodes held where they are.
//!
//! For node i, F_i sums a term over every cell around i (all of its corners, so
//! that good neighbours count) minus the warping factor of the quadrilateral faces
//! around i:
//! - validity stage: Σ_corners φ(det J / L³) − Σ WF, L the cell's mean edge
//!   length when the attempt started. Dividing by L³ makes det J dimensionless (1
//!   at every corner of a cube, whatever its size), so a small and a large cell
//!   weigh the same. φ(d) = min(d, τ) for d ≥ 0 and 10·d below: the cap τ = ½
//!   stops F rewarding the inflation of already healthy corners, and the weight on
//!   inverted corners makes them, not the merely compressed ones, drive the ascent;
//! - quality stage: −Σ_corners Jac_ratio − Σ WF (scale-free already).
//!
//! The direction for each node is the finite-difference gradient of F_i (central
//! differences per coordinate, thesis: "computed for each coordinate of node i at a
//! time"), its length 10% of the mean edge length at i. Unlike the thesis we move
//! one node at a time (Gauss–Seidel) rather than all at once: each move is then
//! checked against exactly the cells it changes. A move is accepted only if F_i
//! rises and no cell around i gets worse in category (good → poor, good → invalid,
//! poor → invalid); otherwise the step is halved, at most [`HALVINGS`] times. A sweep
//! in which no node moves ends the attempt as stalled; [`SolveLimits::max_sweeps`]
//! bounds it otherwise.

use super::boundary::Constraint;
use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::corner_determinants;
use crate::quality::warping::warping_factor;
use nalgebra::Vector3;

/// det J / L³ above which a corner adds nothing more to the validity objective.
const DET_CAP: f64 = 0.5;
/// How much more an inverted corner's det J counts than a positive one's, so the
/// ascent un-inverts corners before it improves the compressed healthy ones.
const INVERTED_WEIGHT: f64 = 10.0;
/// Sweeps without the failing cells getting closer to the goal before an attempt stalls.
const STALL_WINDOW: usize = 20;
/// A sweep whose accepted moves raise F by less than this fraction of |F| has stalled.
const STALL_FRACTION: f64 = 1e-9;
/// A corner with det J ≤ 0 in the quality stage: worse than any ratio.
const INVALID_CORNER_PENALTY: f64 = 1e12;
/// A warping factor above this counts as this much (degenerate faces give +∞).
const WARPING_CAP: f64 = 1e3;
/// How often a rejected step is halved before the node gives up for this sweep.
const HALVINGS: u32 = 12;
/// The thesis' step: 10% of the mean edge length around the node.
const STEP_FRACTION: f64 = 0.1;

/// The two stages of the repair (thesis 3.2.4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Stage {
    /// Until every det J > 0.
    Validity,
    /// Until every Jac_ratio < threshold.
    Quality,
}

/// How bad a cell is (thesis table 4.1), ordered from best to worst.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Category {
    Good,
    /// Valid with Jac_ratio ≥ threshold.
    Poor,
    /// det J ≤ 0 at some corner.
    Invalid,
}

/// `x > 0`, false for NaN: how every positivity test here must treat non-finite input.
#[inline]
pub(crate) fn is_positive(x: f64) -> bool {
    x > 0.0
}

/// The category of a cell from its corner determinants.
#[inline]
pub(crate) fn categorise(kind: CellKind, pts: &[Point], threshold: f64) -> Category {
    let dets = corner_determinants(kind, pts);
    let min = dets.min();
    // `!(min > 0)` also catches NaN from non-finite points.
    if !is_positive(min) {
        Category::Invalid
    } else if dets.max() / min >= threshold {
        Category::Poor
    } else {
        Category::Good
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct SolveLimits {
    pub max_sweeps: usize,
}

/// A cell of the region with local node ids.
#[derive(Clone, Debug)]
pub(crate) struct LocalCell {
    pub kind: CellKind,
    pub nodes: [u32; 8],
    /// 1 / L³, L the cell's mean edge length at the start.
    pub inv_volume_scale: f64,
    pub category: Category,
}

/// A node that the region may move.
#[derive(Clone, Debug)]
pub(crate) struct MovableNode {
    pub local: u32,
    /// Local indices of the cells around the node.
    pub cells: Vec<u32>,
    pub constraint: Constraint,
}

/// One region as a self-contained system: copies of the positions of every node
/// of its cells, so regions can be solved on different threads.
#[derive(Clone, Debug)]
pub(crate) struct LocalSystem {
    pub points: Vec<Point>,
    pub cells: Vec<LocalCell>,
    pub movable: Vec<MovableNode>,
}

/// Categories of a node's cells now and at a trial position, kept between moves.
#[derive(Default)]
pub(crate) struct Scratch {
    current: Vec<Category>,
    trial: Vec<Category>,
}

/// Why an attempt stopped without success.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Stop {
    Solved,
    /// A whole sweep without an acceptable move.
    Stalled,
    SweepLimit,
    /// No node of the region may move.
    NothingMovable,
}

pub(crate) struct SolveOutcome {
    pub stop: Stop,
    pub sweeps: usize,
}

impl LocalSystem {
    fn cell_points(&self, cell: &LocalCell) -> [Point; 8] {
        let mut pts = [Point::origin(); 8];
        for (slot, &n) in pts.iter_mut().zip(&cell.nodes[..cell.kind.node_count()]) {
            *slot = self.points[n as usize];
        }
        pts
    }

    /// The contribution of one cell to F_i for node `local`, and the cell's category.
    fn cell_term(
        &self,
        stage: Stage,
        cell: &LocalCell,
        local: u32,
        threshold: f64,
    ) -> (f64, Category) {
        let n = cell.kind.node_count();
        let pts = self.cell_points(cell);
        let pts = &pts[..n];
        let dets = corner_determinants(cell.kind, pts);
        let min = dets.min();
        let max = dets.max();
        let category = if !is_positive(min) {
            Category::Invalid
        } else if max / min >= threshold {
            Category::Poor
        } else {
            Category::Good
        };
        let mut term = 0.0;
        match stage {
            Stage::Validity => {
                for &d in dets.as_slice() {
                    let normalised = d * cell.inv_volume_scale;
                    term += if normalised < 0.0 {
                        INVERTED_WEIGHT * normalised
                    } else {
                        normalised.min(DET_CAP)
                    };
                }
            }
            Stage::Quality => {
                for &d in dets.as_slice() {
                    term -= if d > 0.0 && max > 0.0 {
                        max / d
                    } else {
                        INVALID_CORNER_PENALTY
                    };
                }
            }
        }
        for face in cell.kind.faces() {
            if face.len() == 4 && face.iter().any(|&l| cell.nodes[l] == local) {
                let wf = warping_factor([pts[face[0]], pts[face[1]], pts[face[2]], pts[face[3]]]);
                term -= if wf.is_nan() {
                    WARPING_CAP
                } else {
                    wf.min(WARPING_CAP)
                };
            }
        }
        if term.is_nan() {
            term = f64::NEG_INFINITY;
        }
        (term, category)
    }

    /// F_i at the node's current position; fills `categories` (one per cell of the node).
    fn node_objective(
        &self,
        stage: Stage,
        node: &MovableNode,
        threshold: f64,
        categories: &mut Vec<Category>,
    ) -> f64 {
        categories.clear();
        let mut total = 0.0;
        for &c in &node.cells {
            let (t, cat) = self.cell_term(stage, &self.cells[c as usize], node.local, threshold);
            total += t;
            categories.push(cat);
        }
        total
    }

    fn node_objective_at(
        &mut self,
        stage: Stage,
        index: usize,
        position: Point,
        threshold: f64,
        categories: &mut Vec<Category>,
    ) -> f64 {
        let node = &self.movable[index];
        let local = node.local as usize;
        let saved = self.points[local];
        self.points[local] = position;
        let value = self.node_objective(stage, &self.movable[index], threshold, categories);
        self.points[local] = saved;
        value
    }

    fn mean_edge_length(&self, node: &MovableNode) -> f64 {
        let mut sum = 0.0;
        let mut count = 0usize;
        for &c in &node.cells {
            let cell = &self.cells[c as usize];
            for e in cell.kind.edges() {
                let (a, b) = (cell.nodes[e[0]], cell.nodes[e[1]]);
                if a == node.local || b == node.local {
                    sum += (self.points[a as usize] - self.points[b as usize]).norm();
                    count += 1;
                }
            }
        }
        if count == 0 {
            0.0
        } else {
            sum / count as f64
        }
    }

    /// Does a cell of this category fail the stage's goal?
    fn fails(stage: Stage, category: Category) -> bool {
        match stage {
            Stage::Validity => category == Category::Invalid,
            // A cell the validity stage could not repair is reported there, not here.
            Stage::Quality => category == Category::Poor,
        }
    }

    /// How far the failing cells are from the goal: their number plus, per failing
    /// cell, the inverted det J / L³ (validity) or the excess ratio over the
    /// threshold (quality). Zero when the region is solved.
    fn deficit(&self, stage: Stage, threshold: f64) -> f64 {
        let mut total = 0.0;
        for cell in &self.cells {
            if !Self::fails(stage, cell.category) {
                continue;
            }
            let pts = self.cell_points(cell);
            let dets = corner_determinants(cell.kind, &pts[..cell.kind.node_count()]);
            total += 1.0;
            total += match stage {
                Stage::Validity => dets
                    .as_slice()
                    .iter()
                    .map(|&d| (-d * cell.inv_volume_scale).max(0.0))
                    .sum::<f64>(),
                Stage::Quality => (dets.max() / dets.min() / threshold - 1.0).max(0.0),
            };
        }
        total
    }

    fn failing_cells(&self, stage: Stage) -> usize {
        self.cells
            .iter()
            .filter(|c| Self::fails(stage, c.category))
            .count()
    }

    /// Runs the ascent until the stage's goal holds, the nodes stall, or the sweep limit.
    ///
    /// Two stall tests: a sweep that raises F by almost nothing, and
    /// [`STALL_WINDOW`] sweeps in which the failing cells got no closer to the
    /// goal (F can keep creeping up by improving healthy cells of a grown region
    /// without ever repairing the bad one).
    pub(crate) fn solve(
        &mut self,
        stage: Stage,
        threshold: f64,
        limits: SolveLimits,
    ) -> SolveOutcome {
        let mut failing = self.failing_cells(stage);
        if failing == 0 {
            return SolveOutcome {
                stop: Stop::Solved,
                sweeps: 0,
            };
        }
        if self.movable.iter().all(|m| m.constraint.is_fixed()) {
            return SolveOutcome {
                stop: Stop::NothingMovable,
                sweeps: 0,
            };
        }
        let mut step_scale = vec![1.0f64; self.movable.len()];
        let mut scratch = Scratch::default();
        let mut best_deficit = self.deficit(stage, threshold);
        let mut best_sweep = 0;
        for sweep in 1..=limits.max_sweeps {
            let mut gain = 0.0;
            let mut magnitude = 0.0;
            for (index, scale) in step_scale.iter_mut().enumerate() {
                if self.movable[index].constraint.is_fixed() {
                    continue;
                }
                if let Some((before, after)) =
                    self.try_move(stage, index, threshold, scale, &mut scratch, &mut failing)
                {
                    gain += after - before;
                    magnitude += before.abs();
                    if failing == 0 {
                        return SolveOutcome {
                            stop: Stop::Solved,
                            sweeps: sweep,
                        };
                    }
                }
            }
            if !is_positive(gain - STALL_FRACTION * (1.0 + magnitude)) {
                return SolveOutcome {
                    stop: Stop::Stalled,
                    sweeps: sweep,
                };
            }
            let deficit = self.deficit(stage, threshold);
            if deficit < best_deficit * (1.0 - 1e-3) {
                best_deficit = deficit;
                best_sweep = sweep;
            } else if sweep - best_sweep >= STALL_WINDOW {
                return SolveOutcome {
                    stop: Stop::Stalled,
                    sweeps: sweep,
                };
            }
        }
        SolveOutcome {
            stop: Stop::SweepLimit,
            sweeps: limits.max_sweeps,
        }
    }

    /// One gradient step with backtracking for movable node `index`; F_i before
    /// and after when it moved.
    fn try_move(
        &mut self,
        stage: Stage,
        index: usize,
        threshold: f64,
        step_scale: &mut f64,
        scratch: &mut Scratch,
        failing: &mut usize,
    ) -> Option<(f64, f64)> {
        let Scratch { current, trial } = scratch;
        let local = self.movable[index].local as usize;
        let origin = self.points[local];
        let f0 = self.node_objective(stage, &self.movable[index], threshold, current);
        let edge = self.mean_edge_length(&self.movable[index]);
        if !is_positive(edge) {
            return None;
        }
        let h = edge * 1e-5;
        let mut gradient = Vector3::zeros();
        for axis in 0..3 {
            let mut plus = origin;
            plus[axis] += h;
            let mut minus = origin;
            minus[axis] -= h;
            let fp = self.node_objective_at(stage, index, plus, threshold, trial);
            let fm = self.node_objective_at(stage, index, minus, threshold, trial);
            let g = (fp - fm) / (2.0 * h);
            gradient[axis] = if g.is_finite() { g } else { 0.0 };
        }
        let direction = self.movable[index].constraint.project_direction(gradient);
        let norm = direction.norm();
        if !is_positive(norm) {
            return None;
        }
        let direction = direction / norm;
        let base_step = STEP_FRACTION * edge;
        let mut scale = *step_scale;
        for _ in 0..=HALVINGS {
            let candidate = self.movable[index]
                .constraint
                .snap(origin + direction * (base_step * scale));
            if candidate != origin {
                let f1 = self.node_objective_at(stage, index, candidate, threshold, trial);
                let no_cell_worse = trial.iter().zip(current.iter()).all(|(t, c)| t <= c);
                if f1 > f0 && no_cell_worse {
                    self.points[local] = candidate;
                    let node = &self.movable[index];
                    for (&c, &cat) in node.cells.iter().zip(trial.iter()) {
                        let cell = &mut self.cells[c as usize];
                        if Self::fails(stage, cell.category) {
                            *failing -= 1;
                        }
                        if Self::fails(stage, cat) {
                            *failing += 1;
                        }
                        cell.category = cat;
                    }
                    *step_scale = (scale * 2.0).min(1.0);
                    return Some((f0, f1));
                }
            }
            scale *= 0.5;
        }
        *step_scale = 1.0;
        None
    }
}

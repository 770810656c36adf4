//! The quality stage as one driver running a schedule of passes.
//!
//! After the boundary is on Ω_s, the stage mends what the move broke. Each
//! thing it can do is a pass in its own file under [`super::passes`], named
//! as the report names it; a [`Step`] says when a pass runs (always, while a
//! cell is inverted, while cells are below the target, ...) and how often.
//! The two fitting methods differ only in their schedule ([`LAYER`] for the
//! buffer layer, [`SPLIT`] for the split-and-move strategies), so reordering
//! or dropping a pass is one line here, and the report lists every step with
//! what it did and its seconds ([`StepRecord`]).

use super::capture::CaptureCounts;
use super::layer::{LayerCounts, Source};
use super::passes;
use super::query::SurfaceQuery;
use super::report::inverted_cells;
use super::report::QualityOutcome;
use super::{FitOptions, HeldBack, Released};
use crate::fit::FitError;
use crate::mesh::{Point, VolumeMesh};
use crate::run::Progress;
use crate::surface::TriangleSurface;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// A pass of the quality stage (one file each under [`super::passes`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pass {
    /// Max-min node relocation ([`super::untangle`]), boundary nodes sliding on Ω_s.
    Relocate,
    /// The same, a few sweeps only (before the flips of the split method).
    RelocateFew,
    /// Boundary nodes onto the input vertices the boundary misses ([`super::capture`]).
    Capture,
    /// The layer built again without the core cells under a tangle.
    RebuildLayer,
    /// Flips and collapses on a copy, kept if nothing is left inverted ([`super::flip`]).
    Flips,
    /// The full relocation from the fitted positions, then the flips.
    FullRelocationFlips,
    /// The registration repair engine ([`crate::repair`]).
    RepairEngine,
    /// The flips, releasing the tangles' boundary nodes after them.
    FlipsWithRelease,
    /// The tangles' boundary nodes let off Ω_s on a leash.
    Release,
    /// A walk from the prepared mesh to the fitted one, each node stopping
    /// where it would invert a cell.
    HoldBack,
    /// Flips and relocation on the cells below the target.
    Polish,
    /// Boundary slivers removed ([`super::peel`]).
    Peel,
    /// Edge splits for the few cells left below the target ([`super::steiner`]).
    EdgeSplits,
}

impl Pass {
    /// The name the report and the README use.
    pub fn name(self) -> &'static str {
        match self {
            Pass::Relocate => "relocate",
            Pass::RelocateFew => "relocate_few",
            Pass::Capture => "capture",
            Pass::RebuildLayer => "rebuild_layer",
            Pass::Flips => "flips",
            Pass::FullRelocationFlips => "full_relocation_flips",
            Pass::RepairEngine => "repair_engine",
            Pass::FlipsWithRelease => "flips_with_release",
            Pass::Release => "release",
            Pass::HoldBack => "hold_back",
            Pass::Polish => "polish",
            Pass::Peel => "peel",
            Pass::EdgeSplits => "edge_splits",
        }
    }
}

/// When a step runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum When {
    Always,
    /// While some cell is inverted.
    Inverted,
    /// While no cell is inverted.
    NotInverted,
    /// While no cell is inverted and some are below the target.
    Poor,
    /// As `Poor`, when they are at most [`FEW_POOR`] or a thousandth of the cells.
    FewPoor,
}

/// The edge splits at the end of the split method run only when at most
/// this many cells, or a thousandth of them, are below the target (the
/// cortex ends with 5–40 at 8k–60k nodes; a plate thinner than its cells
/// with thousands, where splits would only feed the collapses that cut its
/// rims).
pub const FEW_POOR: usize = 64;

/// One line of a schedule: `pass` while `when` holds, at most `times` times
/// (a repeated pass stops early once a round does nothing).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Step {
    pub pass: Pass,
    pub when: When,
    pub times: usize,
}

const fn step(pass: Pass, when: When, times: usize) -> Step {
    Step { pass, when, times }
}

/// The buffer layer's schedule: relocation and vertex capture; where a cell
/// stays inverted, the layer is rebuilt without the core under it (which
/// relocates and captures again), and last the release.
pub const LAYER: &[Step] = &[
    step(Pass::Relocate, When::Always, 1),
    step(Pass::Capture, When::NotInverted, 1),
    step(Pass::RebuildLayer, When::Inverted, 3),
    step(Pass::Release, When::Inverted, 1),
];

/// The split-and-move strategies' schedule (issue 4's quality stage): a few
/// sweeps of relocation, flips and collapses (cheap, they untangle most
/// meshes), the full relocation then flips (a plate thinner than the cells),
/// the repair engine, the flips with a release, the release, the hold-back;
/// then polishing flips, peeling and edge splits on the poor cells.
pub const SPLIT: &[Step] = &[
    step(Pass::RelocateFew, When::Always, 1),
    step(Pass::Flips, When::Inverted, 1),
    step(Pass::FullRelocationFlips, When::Inverted, 1),
    step(Pass::RepairEngine, When::Inverted, 1),
    step(Pass::FlipsWithRelease, When::Inverted, 1),
    step(Pass::Release, When::Inverted, 1),
    step(Pass::HoldBack, When::Inverted, 1),
    step(Pass::Polish, When::Always, 1),
    step(Pass::Peel, When::Poor, 3),
    step(Pass::EdgeSplits, When::FewPoor, 1),
];

/// What one step of the schedule did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub pass: Pass,
    /// Rounds run (0: its condition did not hold).
    pub rounds: usize,
    /// Its work: nodes moved, flips and collapses, vertices captured, cells
    /// split or peeled, layers rebuilt (see the pass).
    pub count: usize,
    pub seconds: f64,
    /// After it: inverted cells, cells below the target, the lowest quality.
    pub inverted_after: usize,
    pub poor_after: usize,
    pub worst_after: f64,
}

/// The buffer layer's state while the schedule runs.
pub(crate) struct LayerRun {
    pub source: Source,
    pub excluded: Vec<bool>,
    /// Per cell of the mesh: its source cell.
    pub origin: Vec<u32>,
    pub counts: LayerCounts,
}

/// Everything the passes read and change.
pub(crate) struct Run<'a> {
    pub mesh: VolumeMesh,
    pub surface: &'a TriangleSurface,
    pub query: &'a dyn SurfaceQuery,
    pub options: &'a FitOptions,
    /// Inside a RoI (where capture is tighter).
    pub focus: Option<&'a (dyn Fn(&Point) -> bool + Sync)>,
    pub progress: &'a Progress,
    pub node_limit: usize,
    /// The relocation and flips so far, merged.
    pub quality: Option<QualityOutcome>,
    /// The split method: the prepared (valid) and the fitted positions.
    pub prepared_points: Vec<Point>,
    pub fitted_points: Vec<Point>,
    pub captured: Vec<bool>,
    pub capture: CaptureCounts,
    pub released: Released,
    pub held_back: HeldBack,
    pub repair: Option<crate::repair::RepairReport>,
    pub untangled_by_flips: bool,
    pub layer: Option<LayerRun>,
}

impl Run<'_> {
    /// Adds a relocation's or flips' outcome to the stage's so far.
    pub fn absorb(&mut self, outcome: QualityOutcome) {
        self.quality = Some(match self.quality.take() {
            None => outcome,
            Some(before) => super::merged(before, outcome),
        });
    }

    /// Relocation ([`super::untangle::improve`]) with the run's options.
    pub fn relocate(&mut self) -> Result<QualityOutcome, FitError> {
        super::untangle::improve(
            &mut self.mesh,
            self.surface,
            self.query,
            self.options,
            self.progress,
        )
    }

    /// Flips and relocation on the poor cells ([`super::flip::improve_with_flips`]) after `outcome`.
    pub fn polish_from(&mut self, outcome: QualityOutcome) -> Result<QualityOutcome, FitError> {
        super::flip::improve_with_flips(
            &mut self.mesh,
            self.surface,
            self.query,
            self.options,
            self.progress,
            outcome,
        )
    }

    /// The stage's outcome so far (the default before any relocation).
    pub fn quality(&self) -> QualityOutcome {
        self.quality.clone().unwrap_or_default()
    }
}

fn holds(when: When, run: &Run, inverted: usize) -> bool {
    let poor = run.quality.as_ref().map_or(0, |q| q.poor_after);
    match when {
        When::Always => true,
        When::Inverted => inverted > 0,
        When::NotInverted => inverted == 0,
        When::Poor => inverted == 0 && poor > 0,
        When::FewPoor => {
            inverted == 0 && poor > 0 && poor <= FEW_POOR.max(run.mesh.cells.len() / 1000)
        }
    }
}

fn execute(pass: Pass, run: &mut Run) -> Result<usize, FitError> {
    match pass {
        Pass::Relocate => passes::relocate::run(run),
        Pass::RelocateFew => passes::relocate::run_few(run),
        Pass::Capture => passes::capture::run(run),
        Pass::RebuildLayer => passes::rebuild_layer::run(run),
        Pass::Flips => passes::flips::run(run, false),
        Pass::FullRelocationFlips => passes::full_relocation::run(run),
        Pass::RepairEngine => passes::repair_engine::run(run),
        Pass::FlipsWithRelease => passes::flips::run(run, true),
        Pass::Release => passes::release::run(run),
        Pass::HoldBack => passes::hold_back::run(run),
        Pass::Polish => passes::polish::run(run),
        Pass::Peel => passes::peel::run(run),
        Pass::EdgeSplits => passes::edge_splits::run(run),
    }
}

/// Runs `schedule` on `run`, recording every step.
pub(crate) fn run(run: &mut Run, schedule: &[Step]) -> Result<Vec<StepRecord>, FitError> {
    let mut records = Vec::with_capacity(schedule.len());
    let mut inverted = inverted_cells(&run.mesh).len();
    for s in schedule {
        let started = Instant::now();
        let mut rounds = 0;
        let mut count = 0;
        while rounds < s.times && holds(s.when, run, inverted) {
            run.progress.checkpoint()?;
            let did = execute(s.pass, run)?;
            rounds += 1;
            count += did;
            inverted = inverted_cells(&run.mesh).len();
            if did == 0 {
                break;
            }
        }
        let quality = run.quality();
        records.push(StepRecord {
            pass: s.pass,
            rounds,
            count,
            seconds: started.elapsed().as_secs_f64(),
            inverted_after: inverted,
            poor_after: quality.poor_after,
            worst_after: quality.worst_after,
        });
        tracing::debug!(
            pass = s.pass.name(),
            rounds,
            count,
            inverted,
            poor = quality.poor_after,
            "fit: quality step"
        );
    }
    Ok(records)
}

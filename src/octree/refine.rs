//! Refinement under a node budget (thesis 3.3.4, first loop of algorithm 4).
//!
//! The thesis splits every RoI octant level by level until the node count
//! passes the user's estimate, so it overshoots (any estimate from 703 to
//! 2656 gave the same 2656-node mesh). Here the budget is a hard maximum on
//! the nodes of the *final* mesh (after balancing, manifold repair,
//! closure and template centre nodes) and is used up:
//! 1. a background level L_bg: every leaf meeting Ω is refined to it, so the
//!    shape survives outside the RoI. By default the deepest level whose
//!    mesh takes at most [`BACKGROUND_SHARE`] of the budget, and never
//!    coarser than [`DEFAULT_MIN_BACKGROUND_LEVEL`]; if even that level does
//!    not fit, the budget is refused with that minimum;
//! 2. optionally, the surface-feature stage ([`super::surface_refine`], our
//!    addition): leaves where Ω_s departs most from a plane are split first,
//!    within a share of the budget;
//! 3. the RoI octants (table 3.1: meeting a RoI and Ω) are split coarsest
//!    level first, and within a level nearest to a RoI's core first (for a
//!    fitted mesh, the surface leaves in a RoI ahead of the rest: see
//!    [`RoiOrder`]); a whole level is taken when it fits, otherwise the
//!    longest prefix of that level's list that fits, found by a safeguarded interpolation/bisection
//!    search where every trial balances and counts the final nodes exactly.

use super::balance::balance;
use super::finalize::{finalize, Finalized};
use super::lattice::{Lattice, Octant, MAX_LEVEL};
use super::surface_refine::{refine_surface, refine_thin_parts, RefinePlan, SurfaceFigures};
use super::tree::{Class, Domain, LeafInfo, Tree};
use crate::octree::OctreeError;
use crate::run::Progress;
use rayon::prelude::*;
use std::time::Instant;

/// The default share of the budget the background mesh may take.
pub const BACKGROUND_SHARE: f64 = 0.3;
/// The coarsest background level accepted as keeping the domain's shape
/// (8 octants along each side of the root).
pub const DEFAULT_MIN_BACKGROUND_LEVEL: u8 = 3;
/// Leaves are never refined below this level, so that half a leaf is still
/// a whole number of lattice units (the templates' local points).
pub const FINEST_LEAF_LEVEL: u8 = MAX_LEVEL - 1;

/// Fewest new nodes one split brings, in the RoI stage and the surface
/// stage (an octant's 19 new lattice points, each shared by at most four
/// split octants of the same level ⇒ ≥ 19/4).
pub(super) const MIN_NEW_NODES_PER_SPLIT: usize = 4;

/// The order of the RoI stage's splits beyond the thesis' (coarsest level
/// first, then nearest to a RoI's core).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RoiOrder {
    /// Levels by which the RoI leaves that straddle a RoI's boundary trail
    /// the leaves inside it (0: the thesis, every leaf meeting a RoI refined
    /// alike). With 1 the rim is one level coarser than the RoI's inside,
    /// so the 1-irregular grading down to the background starts on the rim
    /// and its shell of finest cells around the RoI, most of the nodes
    /// outside it, is not built: on the cortex at 17k nodes 85% of the nodes
    /// lie inside the RoI instead of 62% (the peer C++ implementation: 58%).
    pub rim_lag: u8,
    /// The surface leaves first. A fitted boundary follows Ω_s by facets
    /// between the nodes of the surface leaves, so in a RoI the distance to
    /// Ω_s is set by their size, not by the inside's: a rim leaf holding Ω_s
    /// is not lagged, and in a level taken in part the surface leaves whose
    /// centre lies in a RoI are split before the others. Cortex, fitted, at
    /// the peer's 3.6k / 17k / 103k nodes (2026-12-18, `cargo bench --bench
    /// versus_peer`, distances from Ω_s's vertices): the boundary's distance
    /// to Ω_s inside the RoI 0.73% / 0.16% / 0.06% of the diagonal → 0.28% /
    /// 0.13% / 0.07%, the RoI's share of the nodes 0.456 / 0.716 / 0.779 →
    /// 0.441 / 0.698 / 0.766 (docs/algorithms.md, "The RoI's rim").
    pub surface_first: bool,
}

impl RoiOrder {
    /// The round in which a RoI leaf is split: its level, later by the rim
    /// lag when it straddles the boundary of every RoI it meets.
    fn round(&self, o: &Octant, i: &LeafInfo) -> u8 {
        let rim = i.roi_contains & i.roi == 0;
        if rim && !(self.surface_first && i.class == Class::Surface) {
            o.level + self.rim_lag
        } else {
            o.level
        }
    }
}

/// Decides which transition patterns need a centre node (from the templates).
pub type CentreRule<'a> = &'a (dyn Fn(u32) -> bool + Sync);

/// Timing and size of one stage.
#[derive(Clone, Debug, PartialEq)]
pub struct StageFigures {
    pub name: &'static str,
    pub nodes: usize,
    pub elements: usize,
    pub seconds: f64,
}

/// The refined, balanced octree and what it took.
#[derive(Debug)]
pub struct Refined {
    pub tree: Tree,
    pub finalized: Finalized,
    pub node_count: usize,
    pub background_level: u8,
    pub finest_level: u8,
    /// The full RoI levels taken, and whether a last level was taken in part.
    pub partial_level: bool,
    pub trials: usize,
    pub stages: Vec<StageFigures>,
    /// The surface-feature stage, when it ran.
    pub surface: Option<SurfaceFigures>,
}

#[derive(Clone, Debug)]
pub(super) struct State {
    pub(super) tree: Tree,
    pub(super) finalized: Finalized,
    pub(super) count: usize,
}

pub(super) fn evaluate(
    tree: Tree,
    finalize_progress: &Progress,
    centre: CentreRule,
) -> Result<State, OctreeError> {
    let finalized = finalize(&tree, finalize_progress)?;
    let count = finalized.node_count(centre);
    Ok(State {
        tree,
        finalized,
        count,
    })
}

/// Inside leaves a uniform split may make without the budget check (64³: a
/// tree of this size costs tens of megabytes).
const UNGUARDED_LEAVES: usize = 1 << 18;

/// Refines every leaf meeting Ω to `level`, then balances.
///
/// With `budget`, a split that would leave more leaves inside Ω than the
/// budget has nodes (and more than [`UNGUARDED_LEAVES`]) is refused
/// (`LevelTooFine`, with that lower bound as the minimum) before it is made: every
/// leaf inside Ω stays in the mesh, and `n` disjoint boxes have at least `n`
/// distinct corners (a point is a corner of at most eight of them, each has
/// eight), so such a tree can never fit. The check costs a count per level
/// and keeps a background level a user asks for from allocating a uniform
/// tree of 8^level leaves before the budget is looked at.
fn uniform_to(
    tree: &mut Tree,
    domain: &Domain,
    level: u8,
    budget: Option<usize>,
    progress: &Progress,
) -> Result<(), OctreeError> {
    let mut created_all = Vec::new();
    loop {
        progress.checkpoint()?;
        let todo: Vec<(Octant, LeafInfo)> = tree
            .leaves()
            .into_iter()
            .filter(|(o, i)| i.meets_domain() && o.level < level)
            .collect();
        if todo.is_empty() {
            break;
        }
        // A tree this small is built and counted, so that a budget below it
        // is refused with its exact minimum (the budget searches retry at
        // it); a larger one is refused with the lower bound, before the split.
        if let Some(budget) = budget {
            let inside_after = todo
                .iter()
                .filter(|(_, i)| i.class == Class::Inside)
                .count()
                .saturating_mul(8);
            if inside_after > budget && inside_after > UNGUARDED_LEAVES {
                return Err(OctreeError::LevelTooFine {
                    level: u32::from(level),
                    budget,
                    minimum: inside_after,
                });
            }
        }
        let todo: Vec<Octant> = todo.into_iter().map(|(o, _)| o).collect();
        created_all.extend(tree.split_all(domain, &todo));
    }
    balance(tree, domain, created_all, progress)?;
    Ok(())
}

/// Runs the budgeted refinement. `background` overrides the default L_bg;
/// `surface` says what the surface stages ([`super::surface_refine`]) do
/// between the background and the RoI stage: the thin parts, which belong to
/// the coarsest faithful mesh (a budget below it is refused with that
/// minimum), and the flatness stage, within its share of the budget.
pub fn refine(
    domain: &Domain,
    budget: usize,
    background: Option<u8>,
    surface: &RefinePlan,
    centre: CentreRule,
    progress: &Progress,
) -> Result<Refined, OctreeError> {
    let staged = refine_before_rois(domain, budget, background, surface, centre, progress)?;
    refine_rois(domain, staged, budget, surface.roi_order, centre, progress)
}

/// The tree after the background and the surface stages: everything the
/// RoI stage starts from. It depends on the budget only through the
/// surface stage's share of it, so a budget search that keeps that share
/// fixed refines the RoIs of one `Staged` at several budgets.
#[derive(Clone, Debug)]
pub struct Staged {
    state: State,
    stages: Vec<StageFigures>,
    trials: usize,
    background_level: u8,
    surface: Option<SurfaceFigures>,
}

impl Staged {
    /// The final nodes of the tree so far: the least budget the RoI stage accepts.
    pub fn nodes(&self) -> usize {
        self.state.count
    }

    /// The longest side of the leaf holding `p`, on `lattice` (the root the
    /// tree was built on); `None` outside the root.
    pub fn leaf_side_at(&self, lattice: &Lattice, p: &crate::mesh::Point) -> Option<f64> {
        let q = lattice.cell_of(p)?;
        let (o, _) = self.state.tree.leaf_containing(q, 0)?;
        Some(lattice.octant_extent(o.level).max())
    }

    /// An estimate, from the leaves alone (no mesh), of the nodes a core
    /// of this tree keeps and of those on its boundary: the core is the
    /// leaves inside Ω whose corners are all at least `clearance` × the
    /// side of their smallest leaf from Ω_s, the rule of the buffer layer's
    /// core (`fit::layer::core_nodes`) on the lattice. Corners of leaves
    /// inside Ω only are taken as clear (Ω_s is at least a leaf away);
    /// those of a leaf meeting Ω_s get the distance and inside tests. The
    /// transitions' nodes are left out, so it is a count to aim a budget
    /// search by, not a mesh's.
    pub fn core_estimate(&self, domain: &Domain, clearance: f64) -> CoreEstimate {
        use super::lattice::{node_key, node_of_key, KeyMap, KeySet, LATTICE};
        let leaves = self.state.tree.leaves();
        // Per corner: the side of its smallest leaf (lattice units), and
        // whether a leaf meeting Ω_s has it.
        let mut corners: KeyMap<(u32, bool)> = KeyMap::default();
        for (o, info) in &leaves {
            let on_surface = match info.class {
                Class::Surface => true,
                Class::Inside => false,
                Class::Outside => continue,
            };
            for c in o.corners() {
                let e = corners.entry(node_key(c)).or_insert((u32::MAX, false));
                e.0 = e.0.min(o.size());
                e.1 |= on_surface;
            }
        }
        let unit = domain.lattice.extent.sum() / 3.0 / f64::from(LATTICE);
        let tested: Vec<(u64, u32)> = corners
            .iter()
            .filter(|(_, (_, on_surface))| *on_surface)
            .map(|(&k, &(size, _))| (k, size))
            .collect();
        let unclear: KeySet = tested
            .par_iter()
            .filter(|&&(k, size)| {
                let p = domain.lattice.point(node_of_key(k));
                let reach = clearance * f64::from(size) * unit;
                domain.surface.closest_point_within(&p, reach).is_some()
                    || !domain.surface.contains(&p)
            })
            .map(|&(k, _)| k)
            .collect();
        let mut core = KeySet::default();
        let mut rest = KeySet::default();
        for (o, info) in &leaves {
            if info.class == Class::Outside {
                continue;
            }
            let cs = o.corners().map(node_key);
            let kept = info.class == Class::Inside && cs.iter().all(|k| !unclear.contains(k));
            let into = if kept { &mut core } else { &mut rest };
            into.extend(cs);
        }
        CoreEstimate {
            core_nodes: core.len(),
            boundary_nodes: core.iter().filter(|k| rest.contains(k)).count(),
        }
    }
}

/// What [`Staged::core_estimate`] counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CoreEstimate {
    /// Corners of the core's leaves.
    pub core_nodes: usize,
    /// Of them, those that are also corners of a leaf outside the core.
    pub boundary_nodes: usize,
}

/// The stages before the RoI refinement (see [`refine`]): the background,
/// the thin parts and the surface's flatness, the last within
/// `surface.share` of `budget`.
pub fn refine_before_rois(
    domain: &Domain,
    budget: usize,
    background: Option<u8>,
    surface: &RefinePlan,
    centre: CentreRule,
    progress: &Progress,
) -> Result<Staged, OctreeError> {
    let start = Instant::now();
    let mut stages = Vec::new();
    let mut trials = 0;
    progress.report("background", 0.0)?;
    let mut tree = Tree::new(domain.classify_root());
    let first_level = background
        .unwrap_or(DEFAULT_MIN_BACKGROUND_LEVEL)
        .min(FINEST_LEAF_LEVEL);
    uniform_to(&mut tree, domain, first_level, Some(budget), progress)?;
    let mut state = evaluate(tree, progress, centre)?;
    trials += 1;
    let mut thin_splits = 0;
    if surface.thin_parts {
        let resolve = surface.resolve.as_deref().map_or(&[][..], |r| &r[..]);
        let (thin, splits) = refine_thin_parts(domain, state, resolve, centre, progress)?;
        state = thin;
        thin_splits = splits;
        trials += 1;
    }
    if state.count > budget {
        return Err(OctreeError::BudgetTooSmall {
            budget,
            minimum: state.count,
        });
    }
    let mut background_level = first_level;
    if background.is_none() {
        let mut growth: Option<f64> = None;
        while background_level < FINEST_LEAF_LEVEL {
            progress.report("background", 0.5)?;
            // Skip building a level that the growth of the last one says cannot fit
            // (with a 1.5x margin, so a misprediction only costs one build).
            let share = BACKGROUND_SHARE * budget as f64;
            if growth.is_some_and(|g| state.count as f64 * g > 1.5 * share) {
                break;
            }
            let mut next = state.tree.clone();
            uniform_to(&mut next, domain, background_level + 1, None, progress)?;
            let candidate = evaluate(next, progress, centre)?;
            trials += 1;
            if candidate.count as f64 > share {
                break;
            }
            growth = Some(candidate.count as f64 / state.count.max(1) as f64);
            state = candidate;
            background_level += 1;
        }
    }
    stages.push(StageFigures {
        name: "background",
        nodes: state.count,
        elements: state.finalized.leaves.len(),
        seconds: start.elapsed().as_secs_f64(),
    });

    let surface_plan = surface;
    let mut surface = None;
    if surface_plan.share > 0.0 {
        let start = Instant::now();
        let cap = budget.min(state.count + (surface_plan.share * budget as f64) as usize);
        let (refined, mut figures) =
            refine_surface(domain, state, cap, surface_plan.tolerance, centre, progress)?;
        figures.thin_splits = thin_splits;
        state = refined;
        trials += figures.trials;
        stages.push(StageFigures {
            name: "surface refinement",
            nodes: state.count,
            elements: state.finalized.leaves.len(),
            seconds: start.elapsed().as_secs_f64(),
        });
        surface = Some(figures);
    } else if thin_splits > 0 {
        surface = Some(SurfaceFigures {
            leaves_split: 0,
            nodes_added: 0,
            error_before: 0.0,
            error_after: 0.0,
            trials: 0,
            thin_splits,
        });
    }
    Ok(Staged {
        state,
        stages,
        trials,
        background_level,
        surface,
    })
}

/// The RoI stage (thesis 3.3.4, see the module doc) on a [`Staged`] tree,
/// up to `budget` final nodes, in `order`.
pub fn refine_rois(
    domain: &Domain,
    staged: Staged,
    budget: usize,
    order: RoiOrder,
    centre: CentreRule,
    progress: &Progress,
) -> Result<Refined, OctreeError> {
    let Staged {
        mut state,
        mut stages,
        mut trials,
        background_level,
        surface,
    } = staged;
    if state.count > budget {
        return Err(OctreeError::BudgetTooSmall {
            budget,
            minimum: state.count,
        });
    }
    let start = Instant::now();
    let mut finest_level = background_level;
    let mut partial_level = false;
    let round_of = |o: &Octant, i: &LeafInfo| order.round(o, i);
    let mut nodes_per_split = 7.0;
    loop {
        let leaves = state.tree.leaves();
        let Some(level) = leaves
            .iter()
            .filter(|(o, i)| i.is_roi_candidate() && o.level < FINEST_LEAF_LEVEL)
            .map(|(o, i)| round_of(o, i))
            .min()
        else {
            break;
        };
        progress.report(
            "refinement",
            (state.count as f64 / budget as f64).clamp(0.0, 1.0),
        )?;
        let mut candidates: Vec<(bool, f64, Octant, LeafInfo)> = leaves
            .par_iter()
            .filter(|(o, i)| {
                i.is_roi_candidate() && round_of(o, i) == level && o.level < FINEST_LEAF_LEVEL
            })
            .map(|(o, i)| {
                let c = domain.lattice.bounds(o).centre();
                let met = || {
                    domain
                        .rois
                        .iter()
                        .enumerate()
                        .filter(|(r, _)| i.roi & (1 << r) != 0)
                };
                let d = met()
                    .map(|(_, roi)| roi.core_distance(&c))
                    .fold(f64::INFINITY, f64::min);
                let ahead = order.surface_first
                    && i.class == Class::Surface
                    && met().any(|(_, roi)| roi.contains(&c));
                (!ahead, d, *o, *i)
            })
            .collect();
        candidates.par_sort_unstable_by(|a, b| {
            a.0.cmp(&b.0)
                .then(a.1.total_cmp(&b.1))
                .then(a.2.key().cmp(&b.2.key()))
        });
        let children: Vec<[LeafInfo; 8]> = candidates
            .par_iter()
            .map(|(_, _, o, i)| domain.classify_children(i, o))
            .collect();
        // The tree with the first `p` candidates split, grown from the accepted `base` (prefix `from`).
        let grow = |base: &Tree, from: usize, p: usize| -> Result<State, OctreeError> {
            let mut tree = base.clone();
            let mut created = Vec::new();
            for (k, (_, _, o, _)) in candidates.iter().enumerate().take(p).skip(from) {
                if tree.leaf(o).is_some() {
                    tree.split(o, children[k]);
                    created.extend(o.children());
                }
            }
            balance(&mut tree, domain, created, progress)?;
            evaluate(tree, progress, centre)
        };
        let n = candidates.len();
        // A split adds at least MIN_NEW_NODES_PER_SPLIT nodes (its face centres and
        // edge midpoints are shared with at most a few neighbours), so a level that
        // cannot fit is not built: the whole level is the most expensive trial.
        let lower_bound = state.count + MIN_NEW_NODES_PER_SPLIT * n;
        // The estimate the search interpolates with until it knows better:
        // what a split brought at the last level built whole, at first the 7
        // of an interior split (1 centre + 6 face centres / 2 + 12 edge
        // midpoints / 4).
        let mut hi_count = (state.count + (nodes_per_split * n as f64) as usize).max(budget + 1);
        if lower_bound <= budget {
            let full = grow(&state.tree, 0, n)?;
            trials += 1;
            if n > 0 && full.count > state.count {
                nodes_per_split = (full.count - state.count) as f64 / n as f64;
            }
            if full.count <= budget {
                state = full;
                finest_level = level + 1;
                continue;
            }
            hi_count = full.count;
        }
        // Largest prefix that fits: lo fits, hi does not (or was not built).
        let (mut lo, mut hi) = (0usize, n);
        let tolerance = (budget / 100).max(8);
        // The interpolation aims a quarter into the window a prefix is
        // accepted in (at most `tolerance` under the budget), not at the
        // budget, its edge, where it overshot about every other time; an
        // interpolation that overshoots is followed by a bisection, so the
        // bracket always shrinks (it alternated with one before). Cortex,
        // 2026-12-18, the last level's prefix trials: 5 → 4 at 3.6k nodes,
        // 3 → 3 at 17k, 5 → 3 at 103k (where each costs about 0.07 s).
        // Aiming at the window's middle took 17k to 4: it landed 18 under.
        let aim = budget.saturating_sub(tolerance / 4);
        let mut bisect = false;
        while hi - lo > 1 && budget - state.count > tolerance {
            progress.checkpoint()?;
            let p = if bisect {
                lo + (hi - lo) / 2
            } else {
                let frac =
                    (aim - state.count.min(aim)) as f64 / (hi_count - state.count).max(1) as f64;
                lo + ((hi - lo) as f64 * frac).round() as usize
            }
            .clamp(lo + 1, hi - 1);
            let trial = grow(&state.tree, lo, p)?;
            trials += 1;
            let interpolated = !bisect;
            if trial.count <= budget {
                lo = p;
                state = trial;
                bisect = false;
            } else {
                hi = p;
                hi_count = trial.count;
                bisect = interpolated;
            }
        }
        if lo > 0 {
            finest_level = level + 1;
            partial_level = true;
        }
        break;
    }
    stages.push(StageFigures {
        name: "refinement",
        nodes: state.count,
        elements: state.finalized.leaves.len(),
        seconds: start.elapsed().as_secs_f64(),
    });
    Ok(Refined {
        node_count: state.count,
        tree: state.tree,
        finalized: state.finalized.into_sorted(),
        background_level,
        finest_level,
        partial_level,
        trials,
        stages,
        surface,
    })
}

#[cfg(test)]
mod order_tests {
    use super::*;

    fn leaf(class: Class, roi_contains: u32) -> LeafInfo {
        LeafInfo {
            class,
            roi: 1,
            roi_contains,
        }
    }

    #[test]
    fn a_rim_leaf_holding_the_surface_is_not_lagged_when_the_surface_goes_first() {
        let o = Octant {
            origin: [0, 0, 0],
            level: 4,
        };
        let thesis = RoiOrder::default();
        let lagged = RoiOrder {
            rim_lag: 1,
            surface_first: false,
        };
        let fitted = RoiOrder {
            rim_lag: 1,
            surface_first: true,
        };
        // The thesis: every leaf meeting a RoI in the round of its level.
        assert_eq!(thesis.round(&o, &leaf(Class::Inside, 0)), 4);
        assert_eq!(thesis.round(&o, &leaf(Class::Surface, 0)), 4);
        // The rim one round later, inside leaves in theirs.
        assert_eq!(lagged.round(&o, &leaf(Class::Inside, 0)), 5);
        assert_eq!(lagged.round(&o, &leaf(Class::Surface, 0)), 5);
        assert_eq!(lagged.round(&o, &leaf(Class::Inside, 1)), 4);
        // Surface first: a rim leaf holding Ω_s keeps its level's round.
        assert_eq!(fitted.round(&o, &leaf(Class::Surface, 0)), 4);
        assert_eq!(fitted.round(&o, &leaf(Class::Inside, 0)), 5);
        assert_eq!(fitted.round(&o, &leaf(Class::Surface, 1)), 4);
    }
}

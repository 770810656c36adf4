//! Repair of a mesh after registration (thesis 3.2.3–3.2.5, 5.2.1): first every
//! cell valid (det J > 0 at every corner), then every cell good (Jac_ratio below a
//! threshold, 30 for ANSYS), moving as few nodes as possible as little as possible.
//!
//! The run, per stage:
//! 1. **Detection** (3.2.1): a corner with det J ≤ 0 (validity) or with
//!    Jac_ratio ≥ threshold (quality) marks its node bad.
//! 2. **Regions** (algorithm 1): bad nodes that share a cell are joined (union-find);
//!    a region is its bad nodes and all cells around them. Two regions never share a
//!    cell, and a region moves only its own nodes, so every region reads and writes
//!    positions no other region touches: they are solved in parallel, each on a copy
//!    of its own nodes, and the result does not depend on the number of threads.
//! 3. **Ascent** (algorithm 2, see [`solve`]): a gradient ascent of F with
//!    backtracking that never lets a cell around a moved node get worse.
//! 4. **Growth** (5.2.1): a region that cannot be solved with its bad nodes alone is
//!    grown by one ring of neighbour nodes and solved again, at most
//!    [`RepairSettings::max_growth_rings`] times; grown regions that now share cells
//!    are merged first so that the parallel solve stays conflict-free. A grown
//!    attempt that fails is discarded, so neighbours move only where it helped. Every growth is
//!    reported with its place, and what still fails is reported, never looped on.
//!
//! Boundary nodes stay fixed or slide on the input surface ([`boundary`]).

mod boundary;
mod solve;
pub mod synthetic;

#[cfg(test)]
mod tests;

use crate::mesh::{Cell, NodeCells, Point, VolumeMesh};
use crate::quality::jacobian::{cell_jacobian_ratio, corner_determinants};
use crate::quality::warping::warping_factor;
use crate::run::{Cancelled, Progress};
use boundary::{constraint_for, Constraint};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use solve::{
    categorise, is_positive, Category, LocalCell, LocalSystem, MovableNode, SolveLimits, Stage,
    Stop,
};
use std::collections::HashMap;

/// What boundary nodes may do during repair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoundaryNodes {
    /// Never move.
    Fixed,
    /// Move only on the input boundary surface.
    Slide,
}

/// Parameters of a repair run.
#[derive(Clone, Debug, PartialEq)]
pub struct RepairSettings {
    /// Jac_ratio at or above which a cell is poor (ANSYS: 30; the thesis goes down to 1.5).
    pub threshold: f64,
    pub boundary: BoundaryNodes,
    /// How many rings of neighbours a region that cannot be solved may grow by (5.2.1).
    pub max_growth_rings: usize,
    /// Sweeps over a region's nodes per attempt.
    pub max_sweeps: usize,
    /// Nodes that never move, whatever the boundary mode (e.g. nodes a caller pinned).
    pub locked_nodes: Vec<u32>,
}

impl Default for RepairSettings {
    fn default() -> Self {
        RepairSettings {
            threshold: 30.0,
            boundary: BoundaryNodes::Slide,
            max_growth_rings: 3,
            max_sweeps: 200,
            locked_nodes: Vec::new(),
        }
    }
}

/// Why a repair could not start.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RepairError {
    #[error("the Jacobian-ratio threshold must be a finite number above 1, got {0}")]
    InvalidThreshold(f64),
    #[error("locked node {node} does not exist (the mesh has {nodes} nodes)")]
    LockedNodeOutOfRange { node: u32, nodes: usize },
    #[error(transparent)]
    Topology(#[from] crate::mesh::TopologyError),
    #[error("the job was cancelled")]
    Cancelled,
}

impl From<Cancelled> for RepairError {
    fn from(_: Cancelled) -> Self {
        RepairError::Cancelled
    }
}

/// The rows of the thesis' tables 4.2–4.7 for one state of the mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JacobianTable {
    pub cells: usize,
    /// Cells with Jac_ratio < 0 (det J ≤ 0 at some corner).
    pub invalid_cells: usize,
    /// Valid cells with Jac_ratio ≥ threshold.
    pub poor_cells: usize,
    /// The smallest cell Jac_ratio (negative when a cell is invalid; −∞ for a zero corner, JSON null).
    pub min_jacobian_ratio: f64,
    /// The largest Jac_ratio of a valid cell.
    pub max_jacobian_ratio: f64,
    /// The largest warping factor of a quadrilateral face.
    pub worst_warping_factor: f64,
}

impl JacobianTable {
    /// The table of `mesh` for `threshold`, computed with the core's det J, Jac_ratio and WF.
    pub fn of(mesh: &VolumeMesh, threshold: f64) -> JacobianTable {
        JacobianTable::from_parts(&mesh.cells, &mesh.points, threshold)
    }

    /// The table of the cells `cells` over the positions `points`.
    pub fn from_parts(cells: &[Cell], points: &[Point], threshold: f64) -> JacobianTable {
        let rows: Vec<(Category, f64, f64)> = cells
            .par_iter()
            .map(|cell| {
                let mut corner = [Point::origin(); 8];
                for (slot, &n) in corner.iter_mut().zip(cell.nodes()) {
                    *slot = points[n as usize];
                }
                let pts = &corner[..cell.kind.node_count()];
                let ratio = cell_jacobian_ratio(cell.kind, pts);
                let mut wf: f64 = 0.0;
                for face in cell.kind.faces() {
                    if face.len() == 4 {
                        wf = wf.max(warping_factor([
                            pts[face[0]],
                            pts[face[1]],
                            pts[face[2]],
                            pts[face[3]],
                        ]));
                    }
                }
                (categorise(cell.kind, pts, threshold), ratio, wf)
            })
            .collect();
        let mut table = JacobianTable {
            cells: rows.len(),
            invalid_cells: 0,
            poor_cells: 0,
            min_jacobian_ratio: f64::INFINITY,
            max_jacobian_ratio: f64::NEG_INFINITY,
            worst_warping_factor: 0.0,
        };
        for (category, ratio, wf) in rows {
            match category {
                Category::Invalid => table.invalid_cells += 1,
                Category::Poor => table.poor_cells += 1,
                Category::Good => {}
            }
            table.min_jacobian_ratio = table.min_jacobian_ratio.min(ratio);
            if category != Category::Invalid {
                table.max_jacobian_ratio = table.max_jacobian_ratio.max(ratio);
            }
            table.worst_warping_factor = table.worst_warping_factor.max(wf);
        }
        table
    }
}

/// A region that was grown by a ring of neighbours (5.2.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GrowthEvent {
    /// The regions (numbered in the order they were found) this grown region contains.
    pub regions: Vec<usize>,
    /// 1 for the first ring of neighbours, 2 for the second, ...
    pub ring: usize,
    /// The region's bad nodes.
    pub bad_nodes: Vec<u32>,
    /// The nodes this ring added.
    pub added_nodes: Vec<u32>,
    /// The centroid of the bad nodes: where it happened.
    pub centre: [f64; 3],
    /// Whether the grown region was then solved.
    pub repaired: bool,
}

/// A region left unrepaired, with why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UnrepairedRegion {
    pub regions: Vec<usize>,
    pub bad_nodes: Vec<u32>,
    /// The cells that still fail the stage's goal.
    pub cells: Vec<u32>,
    /// The worst cell Jac_ratio among them.
    pub worst_jacobian_ratio: f64,
    pub rings_grown: usize,
    pub reason: String,
}

/// What one stage (validity or quality) did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    pub bad_nodes: usize,
    pub regions_found: usize,
    pub regions_repaired: usize,
    pub unrepaired: Vec<UnrepairedRegion>,
    pub growth: Vec<GrowthEvent>,
    /// Sweeps over region nodes, summed over all regions and attempts.
    pub iterations: usize,
}

/// Node displacement between the input and the repaired mesh (thesis 4.1.2).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Displacement {
    pub nodes_moved: usize,
    pub max: f64,
    /// Over the moved nodes.
    pub mean: f64,
    /// Displacement divided by the mean length of the input edges at the node.
    pub max_relative: f64,
    pub mean_relative: f64,
    /// The node that moved the most (absolute).
    pub max_node: Option<u32>,
}

/// The report of a repair: tables as thesis 4.2–4.7 and what each stage did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RepairReport {
    pub threshold: f64,
    pub boundary: BoundaryNodes,
    pub before: JacobianTable,
    pub after_validity: JacobianTable,
    pub after: JacobianTable,
    pub validity: StageReport,
    pub quality: StageReport,
    pub displacement: Displacement,
    /// Ids of the nodes that moved, ascending.
    #[serde(skip)]
    pub moved_nodes: Vec<u32>,
}

/// A group of bad nodes being solved together.
#[derive(Clone, Debug)]
struct Region {
    origins: Vec<usize>,
    bad_nodes: Vec<u32>,
    /// Bad nodes plus grown rings, sorted.
    nodes: Vec<u32>,
    /// The nodes the last ring added, sorted.
    added: Vec<u32>,
    rings: usize,
}

/// What solving one region gave: new positions of its nodes, how it stopped,
/// its sweeps, and the global ids of its cells that still fail.
struct RegionResult {
    moved: Vec<(u32, Point)>,
    stop: Stop,
    sweeps: usize,
    failing: Vec<u32>,
}

struct Engine<'a> {
    mesh: &'a VolumeMesh,
    input_points: &'a [Point],
    node_cells: NodeCells,
    settings: &'a RepairSettings,
    locked: Vec<bool>,
}

/// Repairs `mesh` in place (thesis 3.2.4 with 5.2.1's growth); see the module documentation.
pub fn repair(
    mesh: &mut VolumeMesh,
    settings: &RepairSettings,
    progress: &Progress,
) -> Result<RepairReport, RepairError> {
    if !(settings.threshold.is_finite() && settings.threshold > 1.0) {
        return Err(RepairError::InvalidThreshold(settings.threshold));
    }
    mesh.check_topology()?;
    let mut locked = vec![false; mesh.points.len()];
    for &n in &settings.locked_nodes {
        *locked
            .get_mut(n as usize)
            .ok_or(RepairError::LockedNodeOutOfRange {
                node: n,
                nodes: mesh.points.len(),
            })? = true;
    }
    let input_points = mesh.points.clone();
    let before = JacobianTable::of(mesh, settings.threshold);
    let mut points = mesh.points.clone();
    let (validity, after_validity, quality) = {
        let engine = Engine {
            mesh,
            input_points: &input_points,
            node_cells: mesh.node_cells(),
            settings,
            locked,
        };
        let validity = engine.run_stage(Stage::Validity, &mut points, progress)?;
        let after_validity = JacobianTable::from_parts(&mesh.cells, &points, settings.threshold);
        let quality = engine.run_stage(Stage::Quality, &mut points, progress)?;
        (validity, after_validity, quality)
    };
    mesh.points = points;
    let after = JacobianTable::of(mesh, settings.threshold);
    let (displacement, moved_nodes) = displacement(mesh, &input_points);
    Ok(RepairReport {
        threshold: settings.threshold,
        boundary: settings.boundary,
        before,
        after_validity,
        after,
        validity,
        quality,
        displacement,
        moved_nodes,
    })
}

fn displacement(mesh: &VolumeMesh, input: &[Point]) -> (Displacement, Vec<u32>) {
    let moved: Vec<u32> = (0..mesh.points.len() as u32)
        .filter(|&n| mesh.points[n as usize] != input[n as usize])
        .collect();
    if moved.is_empty() {
        return (Displacement::default(), moved);
    }
    let node_cells = mesh.node_cells();
    let mut d = Displacement {
        nodes_moved: moved.len(),
        ..Displacement::default()
    };
    let mut sum = 0.0;
    let mut sum_rel = 0.0;
    for &n in &moved {
        let dist = (mesh.points[n as usize] - input[n as usize]).norm();
        let edge = mean_input_edge(mesh, &node_cells, input, n);
        let rel = if edge > 0.0 {
            dist / edge
        } else {
            f64::INFINITY
        };
        if dist > d.max {
            d.max = dist;
            d.max_node = Some(n);
        }
        d.max_relative = d.max_relative.max(rel);
        sum += dist;
        sum_rel += rel;
    }
    d.mean = sum / moved.len() as f64;
    d.mean_relative = sum_rel / moved.len() as f64;
    (d, moved)
}

/// The mean length of the input edges at `node` (each edge counted once per cell using it).
fn mean_input_edge(mesh: &VolumeMesh, node_cells: &NodeCells, input: &[Point], node: u32) -> f64 {
    let mut sum = 0.0;
    let mut count = 0usize;
    for &c in node_cells.of(node) {
        let cell = &mesh.cells[c as usize];
        for e in cell.kind.edges() {
            let (a, b) = (cell.nodes()[e[0]], cell.nodes()[e[1]]);
            if a == node || b == node {
                sum += (input[a as usize] - input[b as usize]).norm();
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

impl Engine<'_> {
    fn stage_name(stage: Stage) -> &'static str {
        match stage {
            Stage::Validity => "repair: validity",
            Stage::Quality => "repair: quality",
        }
    }

    /// One stage: detect, group, solve in parallel, grow what failed, report.
    fn run_stage(
        &self,
        stage: Stage,
        points: &mut [Point],
        progress: &Progress,
    ) -> Result<StageReport, Cancelled> {
        progress.report(Self::stage_name(stage), 0.0)?;
        let threshold = self.settings.threshold;
        let bad = self.detect(stage, points);
        let mut report = StageReport {
            bad_nodes: bad.len(),
            ..StageReport::default()
        };
        let mut pending = self.group(&bad);
        report.regions_found = pending.len();
        let limits = SolveLimits {
            max_sweeps: self.settings.max_sweeps,
        };
        let mut ring = 0;
        loop {
            progress.checkpoint()?;
            let snapshot: &[Point] = points;
            let started = std::time::Instant::now();
            let results: Vec<RegionResult> = pending
                .par_iter()
                .map(|region| {
                    let (mut system, movable_global, cell_ids) =
                        self.build_system(region, snapshot);
                    let outcome = system.solve(stage, threshold, limits);
                    let moved = movable_global
                        .iter()
                        .zip(&system.movable)
                        .map(|(&g, m)| (g, system.points[m.local as usize]))
                        .collect();
                    let failing: Vec<u32> = cell_ids
                        .iter()
                        .zip(&system.cells)
                        .filter(|(_, c)| match stage {
                            Stage::Validity => c.category == Category::Invalid,
                            Stage::Quality => c.category == Category::Poor,
                        })
                        .map(|(&g, _)| g)
                        .collect();
                    RegionResult {
                        moved,
                        stop: outcome.stop,
                        sweeps: outcome.sweeps,
                        failing,
                    }
                })
                .collect();
            tracing::debug!(
                stage = Self::stage_name(stage),
                ring,
                regions = pending.len(),
                nodes = pending.iter().map(|r| r.nodes.len()).sum::<usize>(),
                sweeps = results.iter().map(|r| r.sweeps).sum::<usize>(),
                failed = results.iter().filter(|r| r.stop != Stop::Solved).count(),
                seconds = started.elapsed().as_secs_f64(),
                "repair round"
            );
            let mut failed = Vec::new();
            let growth_events_this_ring: Vec<usize> = report
                .growth
                .iter()
                .enumerate()
                .filter(|(_, g)| g.ring == ring && ring > 0)
                .map(|(i, _)| i)
                .collect();
            for (k, (region, result)) in pending.into_iter().zip(results).enumerate() {
                let RegionResult {
                    moved,
                    stop,
                    sweeps,
                    failing,
                } = result;
                let solved = stop == Stop::Solved;
                // Accepted moves never make a cell worse, so a first attempt's partial
                // progress is kept; a grown attempt that fails is dropped, so that
                // neighbours move only when their moving repaired something.
                if solved || ring == 0 {
                    for (g, p) in moved {
                        points[g as usize] = p;
                    }
                }
                report.iterations += sweeps;
                if let Some(&event) = growth_events_this_ring.get(k) {
                    report.growth[event].repaired = solved;
                }
                if solved {
                    report.regions_repaired += region.origins.len();
                } else {
                    failed.push((region, stop, failing));
                }
            }
            if failed.is_empty() {
                break;
            }
            if ring == self.settings.max_growth_rings {
                for (region, stop, failing) in failed {
                    report
                        .unrepaired
                        .push(self.unrepaired(region, stop, failing, points));
                }
                break;
            }
            ring += 1;
            progress.report(
                Self::stage_name(stage),
                ring as f64 / (self.settings.max_growth_rings + 1) as f64,
            )?;
            pending = self.grow_and_merge(failed.into_iter().map(|f| f.0).collect());
            for region in &pending {
                let centre = region
                    .bad_nodes
                    .iter()
                    .fold(nalgebra::Vector3::zeros(), |a, &n| {
                        a + points[n as usize].coords
                    })
                    / region.bad_nodes.len().max(1) as f64;
                report.growth.push(GrowthEvent {
                    regions: region.origins.clone(),
                    ring,
                    bad_nodes: region.bad_nodes.clone(),
                    added_nodes: region.added.clone(),
                    centre: [centre.x, centre.y, centre.z],
                    repaired: false,
                });
            }
        }
        progress.report(Self::stage_name(stage), 1.0)?;
        Ok(report)
    }

    /// Bad nodes of the stage, ascending (thesis 3.2.1).
    fn detect(&self, stage: Stage, points: &[Point]) -> Vec<u32> {
        let threshold = self.settings.threshold;
        let mut bad: Vec<u32> = self
            .mesh
            .cells
            .par_iter()
            .flat_map_iter(|cell| {
                let mut pts = [Point::origin(); 8];
                for (slot, &n) in pts.iter_mut().zip(cell.nodes()) {
                    *slot = points[n as usize];
                }
                let dets = corner_determinants(cell.kind, &pts[..cell.kind.node_count()]);
                let min = dets.min();
                let max = dets.max();
                let mut out = Vec::new();
                for (k, &d) in dets.as_slice().iter().enumerate() {
                    let is_bad = match stage {
                        Stage::Validity => !is_positive(d),
                        // Only valid cells: an invalid one left over was the validity stage's to report.
                        Stage::Quality => min > 0.0 && max / d >= threshold,
                    };
                    if is_bad {
                        out.push(cell.nodes()[k]);
                    }
                }
                out
            })
            .collect();
        bad.sort_unstable();
        bad.dedup();
        bad
    }

    /// Algorithm 1: bad nodes sharing a cell form one region. Regions come out
    /// ordered by their smallest node.
    fn group(&self, bad: &[u32]) -> Vec<Region> {
        let index: HashMap<u32, usize> = bad.iter().enumerate().map(|(i, &n)| (n, i)).collect();
        let mut parent: Vec<usize> = (0..bad.len()).collect();
        fn find(parent: &mut [usize], mut x: usize) -> usize {
            while parent[x] != x {
                parent[x] = parent[parent[x]];
                x = parent[x];
            }
            x
        }
        for (i, &n) in bad.iter().enumerate() {
            for &c in self.node_cells.of(n) {
                for m in self.mesh.cells[c as usize].nodes() {
                    if let Some(&j) = index.get(m) {
                        let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                        if a != b {
                            parent[a.max(b)] = a.min(b);
                        }
                    }
                }
            }
        }
        let mut groups: Vec<Vec<u32>> = Vec::new();
        let mut slot: HashMap<usize, usize> = HashMap::new();
        for (i, &n) in bad.iter().enumerate() {
            let root = find(&mut parent, i);
            let g = *slot.entry(root).or_insert_with(|| {
                groups.push(Vec::new());
                groups.len() - 1
            });
            groups[g].push(n);
        }
        groups
            .into_iter()
            .enumerate()
            .map(|(id, nodes)| Region {
                origins: vec![id],
                bad_nodes: nodes.clone(),
                nodes,
                added: Vec::new(),
                rings: 0,
            })
            .collect()
    }

    /// The cells around the region's nodes, ascending.
    fn region_cells(&self, nodes: &[u32]) -> Vec<u32> {
        let mut cells: Vec<u32> = nodes
            .iter()
            .flat_map(|&n| self.node_cells.of(n).iter().copied())
            .collect();
        cells.sort_unstable();
        cells.dedup();
        cells
    }

    fn one_ring(&self, nodes: &[u32]) -> Vec<u32> {
        let mut out: Vec<u32> = self
            .region_cells(nodes)
            .iter()
            .flat_map(|&c| self.mesh.cells[c as usize].nodes().iter().copied())
            .collect();
        out.extend_from_slice(nodes);
        out.sort_unstable();
        out.dedup();
        out
    }

    /// 5.2.1: each failed region takes one more ring of neighbours; grown regions
    /// that now share a cell become one, so the next parallel solve is still conflict-free.
    fn grow_and_merge(&self, failed: Vec<Region>) -> Vec<Region> {
        let grown: Vec<Region> = failed
            .into_iter()
            .map(|r| {
                let nodes = self.one_ring(&r.nodes);
                let added = nodes
                    .iter()
                    .copied()
                    .filter(|n| r.nodes.binary_search(n).is_err())
                    .collect();
                Region {
                    nodes,
                    added,
                    rings: r.rings + 1,
                    ..r
                }
            })
            .collect();
        let mut parent: Vec<usize> = (0..grown.len()).collect();
        fn find(parent: &mut [usize], mut x: usize) -> usize {
            while parent[x] != x {
                parent[x] = parent[parent[x]];
                x = parent[x];
            }
            x
        }
        let mut owner: HashMap<u32, usize> = HashMap::new();
        for (i, r) in grown.iter().enumerate() {
            for c in self.region_cells(&r.nodes) {
                if let Some(&j) = owner.get(&c) {
                    let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                    if a != b {
                        parent[a.max(b)] = a.min(b);
                    }
                } else {
                    owner.insert(c, i);
                }
            }
        }
        let mut merged: Vec<Option<Region>> = vec![None; grown.len()];
        for (i, r) in grown.into_iter().enumerate() {
            let root = find(&mut parent, i);
            match &mut merged[root] {
                None => merged[root] = Some(r),
                Some(m) => {
                    m.origins.extend(r.origins);
                    m.bad_nodes.extend(r.bad_nodes);
                    m.nodes.extend(r.nodes);
                    m.added.extend(r.added);
                    m.rings = m.rings.max(r.rings);
                }
            }
        }
        merged
            .into_iter()
            .flatten()
            .map(|mut r| {
                r.origins.sort_unstable();
                r.bad_nodes.sort_unstable();
                r.bad_nodes.dedup();
                r.nodes.sort_unstable();
                r.nodes.dedup();
                // A node one region added may be another's own node: not new for the merged one.
                let own: Vec<u32> = r
                    .added
                    .iter()
                    .copied()
                    .filter(|n| r.bad_nodes.binary_search(n).is_ok())
                    .collect();
                r.added.retain(|n| !own.contains(n));
                r.added.sort_unstable();
                r.added.dedup();
                r
            })
            .collect()
    }

    /// The region as a self-contained system over copies of its nodes' positions.
    /// Also returns the global ids of its movable nodes and of its cells.
    fn build_system(&self, region: &Region, points: &[Point]) -> (LocalSystem, Vec<u32>, Vec<u32>) {
        let cell_ids = self.region_cells(&region.nodes);
        let mut local_nodes: Vec<u32> = cell_ids
            .iter()
            .flat_map(|&c| self.mesh.cells[c as usize].nodes().iter().copied())
            .collect();
        local_nodes.sort_unstable();
        local_nodes.dedup();
        let local_of = |g: u32| {
            local_nodes
                .binary_search(&g)
                .expect("node of a region cell") as u32
        };
        let threshold = self.settings.threshold;
        let cells: Vec<LocalCell> = cell_ids
            .iter()
            .map(|&c| {
                let cell = &self.mesh.cells[c as usize];
                let mut nodes = [u32::MAX; 8];
                for (slot, &g) in nodes.iter_mut().zip(cell.nodes()) {
                    *slot = local_of(g);
                }
                let mut pts = [Point::origin(); 8];
                for (slot, &g) in pts.iter_mut().zip(cell.nodes()) {
                    *slot = points[g as usize];
                }
                let pts = &pts[..cell.kind.node_count()];
                let edges = cell.kind.edges();
                let mean_edge = edges
                    .iter()
                    .map(|e| (pts[e[0]] - pts[e[1]]).norm())
                    .sum::<f64>()
                    / edges.len() as f64;
                let volume = mean_edge.powi(3);
                LocalCell {
                    kind: cell.kind,
                    nodes,
                    inv_volume_scale: if volume > f64::MIN_POSITIVE {
                        1.0 / volume
                    } else {
                        0.0
                    },
                    category: categorise(cell.kind, pts, threshold),
                }
            })
            .collect();
        let slide = self.settings.boundary == BoundaryNodes::Slide;
        let movable: Vec<MovableNode> = region
            .nodes
            .iter()
            .map(|&g| {
                let constraint = if self.locked[g as usize] {
                    Constraint::Fixed
                } else {
                    constraint_for(self.mesh, self.input_points, &self.node_cells, g, slide)
                };
                let cells_of_node = self
                    .node_cells
                    .of(g)
                    .iter()
                    .map(|c| cell_ids.binary_search(c).expect("cell of a region node") as u32)
                    .collect();
                MovableNode {
                    local: local_of(g),
                    cells: cells_of_node,
                    constraint,
                }
            })
            .collect();
        let system = LocalSystem {
            points: local_nodes.iter().map(|&g| points[g as usize]).collect(),
            cells,
            movable,
        };
        (system, region.nodes.clone(), cell_ids)
    }

    fn unrepaired(
        &self,
        region: Region,
        stop: Stop,
        failing: Vec<u32>,
        points: &[Point],
    ) -> UnrepairedRegion {
        let worst = failing
            .iter()
            .map(|&c| {
                let cell = &self.mesh.cells[c as usize];
                let pts: Vec<Point> = cell.nodes().iter().map(|&n| points[n as usize]).collect();
                cell_jacobian_ratio(cell.kind, &pts)
            })
            .fold(None, |acc: Option<f64>, r| {
                Some(match acc {
                    None => r,
                    // Any negative ratio is worse than any positive one (thesis 4.1.3).
                    Some(a) if a < 0.0 || r < 0.0 => a.min(r),
                    Some(a) => a.max(r),
                })
            })
            .unwrap_or(f64::NAN);
        let why = match stop {
            Stop::Stalled => {
                "no move of its nodes raises F without making a cell around them worse"
            }
            Stop::SweepLimit => "the sweep limit was reached before every cell was acceptable",
            Stop::NothingMovable => {
                "none of its nodes may move (fixed boundary, surface corner or locked)"
            }
            Stop::Solved => "solved",
        };
        UnrepairedRegion {
            regions: region.origins,
            bad_nodes: region.bad_nodes,
            cells: failing,
            worst_jacobian_ratio: worst,
            rings_grown: region.rings,
            reason: format!(
                "{why}, after growing {} ring(s) of neighbours",
                region.rings
            ),
        }
    }
}

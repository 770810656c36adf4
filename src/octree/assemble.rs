//! From the finalized octree to a conforming mixed-element [`VolumeMesh`]
//! (thesis 3.3.5, last loop of algorithm 4).
//!
//! Each kept leaf hands its hanging pattern to the transition templates and
//! gets back cells over its 3×3×3 local lattice; local point (i, j, k) of a
//! leaf with origin o and side s is the lattice point o + (i, j, k)·s/2, found
//! in O(1) in the node map (appendix A). Templates decide a face's split from
//! that face's pattern alone, so neighbours agree on every shared face. A
//! template that needs a centre node gets its own new node.

use super::finalize::Finalized;
use super::lattice::{node_key, node_of_key, KeyMap, Lattice, LatticePoint};
use super::tree::Class;
use crate::mesh::{Cell, CellTags, Point, VolumeMesh};
use crate::octree::OctreeError;
use crate::run::Progress;
use crate::transition::{decompose, HangingPattern, CENTRE};
use rayon::prelude::*;

/// The mesh with, for each node, where it sits on the lattice (`None` for a
/// template's centre node) — what the conformity checks need.
#[derive(Clone, Debug)]
pub struct Assembled {
    pub mesh: VolumeMesh,
    /// Lattice coordinates of node i, in units of the finest level.
    pub lattice_points: Vec<Option<LatticePoint>>,
    /// Per cell: the index of the kept leaf (in `Finalized::leaves`) it came from.
    pub cell_leaf: Vec<u32>,
}

/// Does the template of this pattern need a centre node?
pub fn uses_centre(pattern: u32) -> bool {
    decompose(HangingPattern(pattern)).is_ok_and(|d| d.uses_centre)
}

const CENTRE_PLACEHOLDER: u32 = u32::MAX;
const MISSING_NODE: u32 = u32::MAX - 1;

/// Builds the mesh. Node ids follow the sorted node keys, then one centre
/// node per template that uses it, in leaf order: deterministic.
pub fn assemble(
    lattice: &Lattice,
    finalized: &Finalized,
    progress: &Progress,
) -> Result<Assembled, OctreeError> {
    progress.report("transitions", 0.0)?;
    let mut keys: Vec<u64> = finalized.nodes.iter().copied().collect();
    keys.par_sort_unstable();
    let mut ids: KeyMap<u32> = KeyMap::default();
    ids.reserve(keys.len());
    for (i, k) in keys.iter().enumerate() {
        ids.insert(*k, i as u32);
    }
    progress.checkpoint()?;
    // Refuse a pattern the templates do not know before building anything.
    if let Some(((o, _), e)) = finalized
        .leaves
        .par_iter()
        .zip(finalized.patterns.par_iter())
        .find_map_first(|(leaf, &p)| decompose(HangingPattern(p)).err().map(|e| (leaf, e)))
    {
        return Err(OctreeError::TransitionRefused {
            origin: o.origin,
            level: o.level,
            reason: e,
        });
    }
    // One flat, ordered collection of (cell, leaf): no per-leaf vectors.
    let cells_and_leaves: Vec<(Cell, u32)> = finalized
        .leaves
        .par_iter()
        .zip(finalized.patterns.par_iter())
        .enumerate()
        .flat_map_iter(|(leaf, ((o, info), &pattern))| {
            let decomposition = decompose(HangingPattern(pattern)).expect("checked above");
            // The lowest RoI bit the leaf meets names its RoI (bit i is RoI i + 1).
            let tags = CellTags::in_roi(if info.roi == 0 {
                0
            } else {
                info.roi.trailing_zeros() as u8 + 1
            });
            let ids = &ids;
            decomposition.cells.iter().map(move |local| {
                let mut nodes = [0u32; 8];
                for (slot, &p) in nodes.iter_mut().zip(local.nodes()) {
                    *slot = if p == CENTRE {
                        CENTRE_PLACEHOLDER
                    } else {
                        let (i, j, k) =
                            (u32::from(p % 3), u32::from((p / 3) % 3), u32::from(p / 9));
                        // A missing node is reported after the collection.
                        ids.get(&node_key(o.local_point(i, j, k)))
                            .copied()
                            .unwrap_or(MISSING_NODE)
                    };
                }
                let cell = Cell::new(local.kind, &nodes[..local.kind.node_count()])
                    .expect("node count matches the kind")
                    .with_tags(tags);
                (cell, leaf as u32)
            })
        })
        .collect();
    progress.checkpoint()?;
    if let Some((_, leaf)) = cells_and_leaves
        .iter()
        .find(|(c, _)| c.nodes().contains(&MISSING_NODE))
    {
        let (o, _) = &finalized.leaves[*leaf as usize];
        return Err(OctreeError::TemplatePointMissing {
            origin: o.origin,
            level: o.level,
        });
    }
    let mut points: Vec<Point> = keys
        .par_iter()
        .map(|k| lattice.point(node_of_key(*k)))
        .collect();
    let mut lattice_points: Vec<Option<LatticePoint>> =
        keys.iter().map(|k| Some(node_of_key(*k))).collect();
    drop(ids);
    drop(keys);
    let mut cells = Vec::with_capacity(cells_and_leaves.len());
    let mut cell_leaf = Vec::with_capacity(cells_and_leaves.len());
    let mut centre_of: Option<(u32, u32)> = None;
    for (mut cell, leaf) in cells_and_leaves {
        if cell.nodes().contains(&CENTRE_PLACEHOLDER) {
            let id = match centre_of {
                Some((l, id)) if l == leaf => id,
                _ => {
                    let (o, _) = &finalized.leaves[leaf as usize];
                    points.push(lattice.point(o.local_point(1, 1, 1)));
                    lattice_points.push(None);
                    let id = (points.len() - 1) as u32;
                    centre_of = Some((leaf, id));
                    id
                }
            };
            for n in cell.nodes_mut() {
                if *n == CENTRE_PLACEHOLDER {
                    *n = id;
                }
            }
        }
        cells.push(cell);
        cell_leaf.push(leaf);
    }
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.mark_boundary();
    progress.report("transitions", 1.0)?;
    Ok(Assembled {
        mesh,
        lattice_points,
        cell_leaf,
    })
}

/// Leaves of `finalized` that touch Ω_s (the fitting stage moves their nodes).
pub fn surface_leaf_count(finalized: &Finalized) -> usize {
    finalized
        .leaves
        .iter()
        .filter(|(_, i)| i.class == Class::Surface)
        .count()
}

//! The linear octree: every octant ever created, keyed by its location code,
//! and the classification of leaves against Ω and the RoIs (table 3.1).

use super::lattice::{KeyMap, Lattice, Octant, LATTICE};
use crate::mesh::Point;
use crate::roi::Roi;
use crate::surface::bvh::Bvh;
use rayon::prelude::*;

/// Where a leaf lies with respect to the domain Ω (thesis 3.3.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Class {
    /// Entirely inside Ω, not touching Ω_s.
    Inside,
    /// Meets the surface Ω_s.
    Surface,
    /// Entirely outside Ω: removed from the mesh (table 3.1), kept in the tree
    /// only so that balancing sees a complete octree.
    Outside,
}

/// What the octree knows about a leaf.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct LeafInfo {
    pub class: Class,
    /// Bit i: the leaf meets RoI i.
    pub roi: u32,
    /// Bit i: RoI i contains the whole leaf (children inherit without a test).
    pub roi_contains: u32,
}

impl LeafInfo {
    /// Table 3.1: the leaf meets Ω (inside or intersecting Ω_s).
    #[inline]
    pub fn meets_domain(&self) -> bool {
        self.class != Class::Outside
    }
    /// Table 3.1's "split" cells: meeting a RoI and Ω.
    #[inline]
    pub fn is_roi_candidate(&self) -> bool {
        self.meets_domain() && self.roi != 0
    }
}

/// An octree entry: an inner octant (its 8 children exist) or a leaf.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Entry {
    Inner,
    Leaf(LeafInfo),
}

/// The geometry the octree is built against.
pub struct Domain<'a> {
    pub lattice: Lattice,
    pub surface: &'a Bvh,
    pub rois: &'a [Roi],
}

impl Domain<'_> {
    /// Classifies the root octant.
    pub fn classify_root(&self) -> LeafInfo {
        let bx = self.lattice.bounds(&Octant::ROOT);
        let class = if self.surface.any_overlaps_box(&bx) {
            Class::Surface
        } else if self.surface.contains(&Point::from(bx.centre())) {
            Class::Inside
        } else {
            Class::Outside
        };
        let (roi, roi_contains) = self.roi_masks(&bx, u32::MAX, 0);
        LeafInfo {
            class,
            roi,
            roi_contains,
        }
    }

    fn roi_masks(&self, bx: &crate::surface::bvh::Aabb, parent: u32, contains: u32) -> (u32, u32) {
        let mut roi = contains;
        let mut inside = contains;
        for (i, r) in self.rois.iter().enumerate().take(32) {
            let bit = 1u32 << i;
            if parent & bit == 0 || contains & bit != 0 {
                continue;
            }
            if r.meets_box(bx) {
                roi |= bit;
                if r.contains_box(bx) {
                    inside |= bit;
                }
            }
        }
        (roi, inside)
    }

    /// Classifies a child from its parent: only children of leaves that meet
    /// Ω_s or a RoI's boundary need geometric tests (the thesis' per-element
    /// face subsets, 3.3.3, done here by the BVH).
    pub fn classify_child(&self, parent: &LeafInfo, child: &Octant) -> LeafInfo {
        match parent.class {
            Class::Outside => LeafInfo {
                class: Class::Outside,
                roi: 0,
                roi_contains: 0,
            },
            Class::Inside | Class::Surface => {
                let bx = self.lattice.bounds(child);
                let class = if parent.class == Class::Inside {
                    Class::Inside
                } else if self.surface.any_overlaps_box(&bx) {
                    Class::Surface
                } else if self.surface.contains(&Point::from(bx.centre())) {
                    Class::Inside
                } else {
                    Class::Outside
                };
                // Outside leaves keep their RoI bits too: one put back for the
                // manifold repair is tagged like any other cell.
                let (roi, roi_contains) = self.roi_masks(&bx, parent.roi, parent.roi_contains);
                LeafInfo {
                    class,
                    roi,
                    roi_contains,
                }
            }
        }
    }

    /// The classified children of a leaf.
    pub fn classify_children(&self, parent: &LeafInfo, octant: &Octant) -> [LeafInfo; 8] {
        let children = octant.children();
        std::array::from_fn(|c| self.classify_child(parent, &children[c]))
    }
}

/// A complete linear octree: each inner octant has all eight children.
#[derive(Clone, Debug)]
pub struct Tree {
    map: KeyMap<Entry>,
    leaf_count: usize,
}

impl Tree {
    pub fn new(root: LeafInfo) -> Tree {
        let mut map = KeyMap::default();
        map.insert(Octant::ROOT.key(), Entry::Leaf(root));
        Tree { map, leaf_count: 1 }
    }

    #[inline]
    pub fn get(&self, o: &Octant) -> Option<Entry> {
        self.map.get(&o.key()).copied()
    }

    #[inline]
    pub fn leaf(&self, o: &Octant) -> Option<LeafInfo> {
        match self.map.get(&o.key()) {
            Some(Entry::Leaf(info)) => Some(*info),
            _ => None,
        }
    }

    pub fn leaf_count(&self) -> usize {
        self.leaf_count
    }

    /// Replaces a leaf by its eight classified children.
    pub fn split(&mut self, o: &Octant, children: [LeafInfo; 8]) {
        debug_assert!(matches!(self.get(o), Some(Entry::Leaf(_))));
        self.map.insert(o.key(), Entry::Inner);
        for (c, info) in children.into_iter().enumerate() {
            self.map.insert(o.child(c).key(), Entry::Leaf(info));
        }
        self.leaf_count += 7;
    }

    /// Splits the given leaves, classifying their children in parallel.
    /// Octants that are no longer leaves are skipped.
    pub fn split_all(&mut self, domain: &Domain, octants: &[Octant]) -> Vec<Octant> {
        let work: Vec<(Octant, [LeafInfo; 8])> = octants
            .par_iter()
            .filter_map(|o| {
                self.leaf(o)
                    .map(|info| (*o, domain.classify_children(&info, o)))
            })
            .collect();
        let mut created = Vec::with_capacity(work.len() * 8);
        for (o, children) in work {
            if self.leaf(&o).is_some() {
                self.split(&o, children);
                created.extend(o.children());
            }
        }
        created
    }

    /// The leaf containing the lattice point `q` (each coordinate < LATTICE),
    /// searched from level `guess` up or down: usually one or two lookups.
    pub fn leaf_containing(&self, q: [u32; 3], guess: u8) -> Option<(Octant, LeafInfo)> {
        if q.iter().any(|&c| c >= LATTICE) {
            return None;
        }
        let mut level = guess;
        let mut ascended = false;
        loop {
            let o = Octant::containing(q, level);
            match self.map.get(&o.key()) {
                Some(Entry::Leaf(info)) => return Some((o, *info)),
                Some(Entry::Inner) => {
                    if ascended {
                        // An inner octant has all its children: only reached if the
                        // map is inconsistent.
                        return None;
                    }
                    level += 1;
                }
                None => {
                    if level == 0 {
                        return None;
                    }
                    ascended = true;
                    level -= 1;
                }
            }
        }
    }

    /// The leaves meeting Ω, in the map's order (callers that need a
    /// deterministic order sort by key).
    pub fn kept_leaves_unordered(&self) -> Vec<(Octant, LeafInfo)> {
        self.map
            .iter()
            .filter_map(|(k, e)| match e {
                Entry::Leaf(info) if info.meets_domain() => Some((Octant::from_key(*k), *info)),
                _ => None,
            })
            .collect()
    }

    /// All leaves with their information, sorted by key (deterministic order).
    pub fn leaves(&self) -> Vec<(Octant, LeafInfo)> {
        let mut out: Vec<(u64, LeafInfo)> = self
            .map
            .iter()
            .filter_map(|(k, e)| match e {
                Entry::Leaf(info) => Some((*k, *info)),
                Entry::Inner => None,
            })
            .collect();
        out.par_sort_unstable_by_key(|(k, _)| *k);
        out.into_iter()
            .map(|(k, info)| (Octant::from_key(k), info))
            .collect()
    }
}

//! From a balanced octree to the node set of the final mesh: which leaves are
//! kept, which lattice points become nodes, and each kept leaf's hanging
//! pattern (the input of the transition templates, 3.3.5).
//!
//! Two repairs the thesis does not need to spell out, because they only show
//! on thin or folded domains:
//! - **Closed 2-manifold boundary.** Removing the leaves outside Ω (table 3.1)
//!   can leave two kept leaves touching only along an edge or at a corner; the
//!   boundary is then not a manifold. At every node we look at the eight
//!   octants around it: the configuration is manifold iff the occupied
//!   octants and the empty ones are each face-connected (a "well-composed"
//!   set); otherwise the removed leaves around the node are put back.
//! - **Face-centre closure.** A node at a face centre of a kept leaf implies
//!   the four edge midpoints of that face (the templates' contract). Those
//!   are corners of finer octants; when those octants are all removed, the
//!   midpoints are added as nodes of the leaf (balancing over the complete
//!   tree guarantees they are valid local points of every leaf touching them).

use super::lattice::{node_key, node_of_key, KeyMap, KeySet, Octant, LATTICE};
use super::tree::{Class, LeafInfo, Tree};
use crate::run::{Cancelled, Progress};
use rayon::prelude::*;
use std::sync::OnceLock;

/// The balanced tree reduced to what the mesh needs.
#[derive(Clone, Debug)]
pub struct Finalized {
    /// Kept leaves with their information (in key order after [`Finalized::into_sorted`]).
    pub leaves: Vec<(Octant, LeafInfo)>,
    /// Per kept leaf: put back outside Ω to keep the boundary manifold.
    pub restored: Vec<bool>,
    /// Per kept leaf: bit p set when local point p (i + 3j + 9k) is a node,
    /// for edge midpoints and face centres only.
    pub patterns: Vec<u32>,
    /// Every node of the final mesh except template centre nodes.
    pub nodes: KeySet,
}

impl Finalized {
    /// The same, with the leaves (and their flags and patterns) in key order:
    /// the deterministic order the mesh is built in.
    pub fn into_sorted(self) -> Finalized {
        let mut order: Vec<u32> = (0..self.leaves.len() as u32).collect();
        order.par_sort_unstable_by_key(|&i| self.leaves[i as usize].0.key());
        Finalized {
            leaves: order.iter().map(|&i| self.leaves[i as usize]).collect(),
            restored: order.iter().map(|&i| self.restored[i as usize]).collect(),
            patterns: order.iter().map(|&i| self.patterns[i as usize]).collect(),
            nodes: self.nodes,
        }
    }

    /// Nodes of the final mesh when the templates of patterns for which
    /// `uses_centre` holds add one centre node each.
    pub fn node_count(&self, uses_centre: &(dyn Fn(u32) -> bool + Sync)) -> usize {
        self.nodes.len()
            + self
                .patterns
                .par_iter()
                .filter(|&&p| p != 0 && uses_centre(p))
                .count()
    }
}

/// Local point index of (i, j, k).
#[inline]
pub const fn local_index(i: u32, j: u32, k: u32) -> u32 {
    i + 3 * j + 9 * k
}

/// Edge midpoints and face centres as (i, j, k), with their local index.
fn hanging_points() -> &'static [([u32; 3], u32)] {
    static POINTS: OnceLock<Vec<([u32; 3], u32)>> = OnceLock::new();
    POINTS.get_or_init(|| {
        let mut v = Vec::new();
        for k in 0..3 {
            for j in 0..3 {
                for i in 0..3 {
                    let ones = [i, j, k].iter().filter(|&&c| c == 1).count();
                    if ones == 1 || ones == 2 {
                        v.push(([i, j, k], local_index(i, j, k)));
                    }
                }
            }
        }
        v
    })
}

/// For each face centre (local index): its four edge midpoints.
fn face_closure() -> &'static [(u32, [u32; 4])] {
    static FACES: OnceLock<Vec<(u32, [u32; 4])>> = OnceLock::new();
    FACES.get_or_init(|| {
        let mut v = Vec::new();
        for (p, idx) in hanging_points() {
            let free: Vec<usize> = (0..3).filter(|&a| p[a] == 1).collect();
            if free.len() != 2 {
                continue;
            }
            let mut mids = [0u32; 4];
            let mut n = 0;
            for &a in &free {
                for end in [0, 2] {
                    let mut q = *p;
                    q[a] = end;
                    mids[n] = local_index(q[0], q[1], q[2]);
                    n += 1;
                }
            }
            v.push((*idx, mids));
        }
        v
    })
}

/// Is the 2×2×2 occupancy `mask` around a vertex (bit sx + 2sy + 4sz) not a
/// manifold configuration? True unless occupied and empty octants are each
/// face-connected (or one of them is empty).
pub fn critical(mask: u8) -> bool {
    static TABLE: OnceLock<[bool; 256]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let connected = |set: u8| -> bool {
            if set == 0 {
                return true;
            }
            let start = set.trailing_zeros() as u8;
            let mut seen = 1u8 << start;
            let mut stack = vec![start];
            while let Some(s) = stack.pop() {
                for bit in [1u8, 2, 4] {
                    let n = s ^ bit;
                    if set & (1 << n) != 0 && seen & (1 << n) == 0 {
                        seen |= 1 << n;
                        stack.push(n);
                    }
                }
            }
            seen == set
        };
        std::array::from_fn(|m| {
            let m = m as u8;
            !(connected(m) && connected(!m))
        })
    })[mask as usize]
}

fn occupied(tree: &Tree, restored: &KeySet, q: [u32; 3], guess: u8) -> Option<(Octant, bool)> {
    let (o, info) = tree.leaf_containing(q, guess)?;
    Some((o, info.meets_domain() || restored.contains(&o.key())))
}

/// The removed leaves to put back around vertex `v` if it is critical.
fn repairs_at(tree: &Tree, restored: &KeySet, v: [u32; 3], guess: u8, out: &mut Vec<Octant>) {
    let mut mask = 0u8;
    let mut empty: [Option<Octant>; 8] = [None; 8];
    for s in 0..8u32 {
        let mut q = [0u32; 3];
        let mut inside_root = true;
        for a in 0..3 {
            let up = (s >> a) & 1 == 1;
            if up {
                q[a] = v[a];
                inside_root &= v[a] < LATTICE;
            } else if v[a] == 0 {
                inside_root = false;
            } else {
                q[a] = v[a] - 1;
            }
        }
        if !inside_root {
            continue;
        }
        match occupied(tree, restored, q, guess) {
            Some((_, true)) => mask |= 1 << s,
            Some((o, false)) => empty[s as usize] = Some(o),
            None => {}
        }
    }
    if critical(mask) {
        out.extend(empty.iter().flatten());
    }
}

/// Kept leaves, manifold repair, closure and patterns of a balanced tree.
pub fn finalize(tree: &Tree, progress: &Progress) -> Result<Finalized, Cancelled> {
    // Counting needs no order; [`Finalized::into_sorted`] fixes one for the mesh.
    let mut kept = tree.kept_leaves_unordered();
    progress.checkpoint()?;
    let mut restored = KeySet::default();
    // Node → (the finest level of a kept leaf cornered there, a search hint;
    // whether a leaf inside Ω is cornered there). A corner of a leaf inside Ω
    // never touches a removed leaf (that closed box would meet the open
    // interior), so only the other nodes can be critical.
    let mut nodes: KeyMap<(u8, bool)> = KeyMap::default();
    nodes.reserve(kept.len() * 2);
    let add_corners = |nodes: &mut KeyMap<(u8, bool)>, o: &Octant, info: &LeafInfo| {
        for c in o.corners() {
            let e = nodes.entry(node_key(c)).or_insert((0, false));
            e.0 = e.0.max(o.level);
            e.1 |= info.class == Class::Inside;
        }
    };
    for (o, info) in &kept {
        add_corners(&mut nodes, o, info);
    }
    let mut check: Vec<(u64, u8)> = nodes
        .iter()
        .filter(|(_, (_, inside))| !inside)
        .map(|(k, (l, _))| (*k, *l))
        .collect();
    while !check.is_empty() {
        progress.checkpoint()?;
        let mut put_back: Vec<Octant> = check
            .par_iter()
            .flat_map_iter(|&(k, guess)| {
                let mut v = Vec::new();
                repairs_at(tree, &restored, node_of_key(k), guess, &mut v);
                v
            })
            .collect();
        put_back.par_sort_unstable();
        put_back.dedup();
        put_back.retain(|o| !restored.contains(&o.key()));
        check.clear();
        for o in &put_back {
            restored.insert(o.key());
            let info = tree.leaf(o).expect("a leaf");
            kept.push((*o, info));
            add_corners(&mut nodes, o, &info);
        }
        // Occupancy changed on the closure of the restored leaves: recheck the nodes there.
        for o in &put_back {
            for k in 0..3 {
                for j in 0..3 {
                    for i in 0..3 {
                        let key = node_key(o.local_point(i, j, k));
                        if let Some(&(l, _)) = nodes.get(&key) {
                            check.push((key, l));
                        }
                    }
                }
            }
        }
        check.par_sort_unstable();
        check.dedup();
    }
    let mut node_set: KeySet = nodes.keys().copied().collect();
    // Face-centre closure, to a fixpoint (one pass in practice).
    loop {
        progress.checkpoint()?;
        let mut add: Vec<u64> = kept
            .par_iter()
            .flat_map_iter(|(o, _)| {
                let mut v = Vec::new();
                for (centre, mids) in face_closure() {
                    let c = *centre;
                    let (i, j, k) = (c % 3, (c / 3) % 3, c / 9);
                    if node_set.contains(&node_key(o.local_point(i, j, k))) {
                        for &m in mids {
                            let key = node_key(o.local_point(m % 3, (m / 3) % 3, m / 9));
                            if !node_set.contains(&key) {
                                v.push(key);
                            }
                        }
                    }
                }
                v
            })
            .collect();
        if add.is_empty() {
            break;
        }
        add.par_sort_unstable();
        add.dedup();
        node_set.extend(add);
    }
    let patterns: Vec<u32> = kept
        .par_iter()
        .map(|(o, _)| {
            let mut bits = 0u32;
            for (p, idx) in hanging_points() {
                if node_set.contains(&node_key(o.local_point(p[0], p[1], p[2]))) {
                    bits |= 1 << idx;
                }
            }
            bits
        })
        .collect();
    let restored_flags = kept
        .iter()
        .map(|(o, _)| restored.contains(&o.key()))
        .collect();
    Ok(Finalized {
        leaves: kept,
        restored: restored_flags,
        patterns,
        nodes: node_set,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn critical_configurations_are_the_non_manifold_ones() {
        assert!(!critical(0));
        assert!(!critical(0xff));
        assert!(!critical(0b0000_0001)); // one octant: a corner of a cube
        assert!(!critical(0b0000_0011)); // two face neighbours
        assert!(critical(0b0000_1001)); // two octants sharing an edge only
        assert!(critical(0b1000_0001)); // two octants sharing the vertex only
        assert!(critical(!0b1000_0001)); // the complement: a pinched cavity
        assert!(!critical(0b0000_1111)); // a half space
        assert!(critical(0b0000_1111 ^ 0b0110)); // lower layer diagonal only
        assert!(critical(0b1111_0000 | 0b1001)); // lower diagonal over a full upper layer
    }

    #[test]
    fn every_face_centre_has_four_edge_midpoints() {
        let faces = face_closure();
        assert_eq!(faces.len(), 6);
        assert_eq!(hanging_points().len(), 18);
        let (centre, mids) = faces
            .iter()
            .find(|(c, _)| *c == local_index(1, 1, 0))
            .unwrap();
        assert_eq!(*centre, 4);
        let mut m = *mids;
        m.sort_unstable();
        assert_eq!(m, [1, 3, 5, 7]);
    }
}

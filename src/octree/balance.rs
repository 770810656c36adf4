//! 1-irregular balancing (thesis 3.3.5 and the second loop of algorithm 4):
//! no leaf may touch — across a face, an edge or a corner — a leaf more than
//! one level finer, so every edge is bisected at most once.
//!
//! The thesis sweeps the whole mesh until nothing changes. We keep a worklist
//! of leaves whose neighbourhood may be violated (the leaves just created)
//! and process it in rounds: each round checks its leaves in parallel
//! (read-only), splits the offending coarse leaves (children classified in
//! parallel), and puts the new children and the leaves that complained back
//! on the list. The minimal balanced refinement of a tree is unique, so the
//! result does not depend on the order or the thread count.

use super::lattice::{Octant, LATTICE};
use super::tree::{Domain, Tree};
use crate::run::{Cancelled, Progress};
use rayon::prelude::*;

/// The 26 neighbour sample points of a leaf: one lattice point inside each
/// same-size neighbour (a coarser aligned leaf touching the leaf contains
/// the whole same-size neighbour region on that side).
#[inline]
pub fn neighbour_samples(o: &Octant) -> impl Iterator<Item = [u32; 3]> + '_ {
    let s = o.size();
    (0..27).filter(|&d| d != 13).filter_map(move |d| {
        let step = [d % 3, (d / 3) % 3, d / 9];
        let mut q = [0u32; 3];
        for a in 0..3 {
            q[a] = match step[a] {
                0 => o.origin[a].checked_sub(1)?,
                1 => o.origin[a],
                _ => {
                    let v = o.origin[a] + s;
                    if v >= LATTICE {
                        return None;
                    }
                    v
                }
            };
        }
        Some(q)
    })
}

/// The coarse leaves that violate 1-irregularity next to `o`.
///
/// Every neighbour sample of `o` outside its parent P lies in one of the (at
/// most) seven level-(l−1) neighbours of P on the side of `o`'s corner, so
/// seven lookups replace twenty-six: a missing neighbour means a leaf of
/// level ≤ l−2 covers it.
fn violations(tree: &Tree, o: &Octant, out: &mut Vec<Octant>) {
    if o.level < 2 {
        return;
    }
    let parent = Octant::containing(o.origin, o.level - 1);
    let ps = parent.size();
    // Per axis: −1 when `o` is in the lower half of P, +1 in the upper half.
    let side: [i64; 3] = std::array::from_fn(|a| {
        if o.origin[a] == parent.origin[a] {
            -1
        } else {
            1
        }
    });
    for mask in 1..8u32 {
        let mut q = [0u32; 3];
        let mut inside = true;
        for a in 0..3 {
            let step = if mask & (1 << a) != 0 { side[a] } else { 0 };
            let v = i64::from(parent.origin[a]) + step * i64::from(ps);
            if v < 0 || v >= i64::from(LATTICE) {
                inside = false;
                break;
            }
            q[a] = v as u32;
        }
        if !inside {
            continue;
        }
        let neighbour = Octant {
            origin: q,
            level: o.level - 1,
        };
        if tree.get(&neighbour).is_none() {
            if let Some((coarse, _)) = tree.leaf_containing(q, o.level - 2) {
                out.push(coarse);
            }
        }
    }
}

/// Balances the tree after `created` leaves appeared (the rest of the tree
/// being balanced already). Returns the number of leaves split.
pub fn balance(
    tree: &mut Tree,
    domain: &Domain,
    created: Vec<Octant>,
    progress: &Progress,
) -> Result<usize, Cancelled> {
    let mut work = created;
    let mut splits = 0;
    while !work.is_empty() {
        progress.checkpoint()?;
        work.par_sort_unstable();
        work.dedup();
        let found: Vec<(Octant, Vec<Octant>)> = work
            .par_iter()
            .filter(|o| tree.leaf(o).is_some())
            .filter_map(|o| {
                let mut v = Vec::new();
                violations(tree, o, &mut v);
                (!v.is_empty()).then_some((*o, v))
            })
            .collect();
        if found.is_empty() {
            break;
        }
        let mut coarse: Vec<Octant> = found.iter().flat_map(|(_, v)| v.iter().copied()).collect();
        coarse.par_sort_unstable();
        coarse.dedup();
        splits += coarse.len();
        let created = tree.split_all(domain, &coarse);
        work = created;
        work.extend(found.into_iter().map(|(o, _)| o));
    }
    Ok(splits)
}

/// Checks 1-irregularity of the whole tree (for tests and debug checks).
pub fn is_balanced(tree: &Tree) -> bool {
    tree.leaves().par_iter().all(|(o, _)| {
        let mut v = Vec::new();
        violations(tree, o, &mut v);
        v.is_empty()
    })
}

//! The 48 symmetries of the cube acting on the 3×3×3 local lattice, on
//! hanging patterns and on template cells.

use super::{local_coords, local_point, HangingPattern, LocalCell, LocalPoint};
use crate::mesh::CellKind;

/// An axis permutation followed by reflections: image coordinate `d` is
/// source coordinate `perm[d]`, mirrored (c ↦ 2 − c) where `flip[d]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Symmetry {
    perm: [usize; 3],
    flip: [bool; 3],
}

const PERMUTATIONS: [[usize; 3]; 6] = [
    [0, 1, 2],
    [1, 2, 0],
    [2, 0, 1],
    [0, 2, 1],
    [2, 1, 0],
    [1, 0, 2],
];

impl Symmetry {
    /// All 48, the identity first.
    pub fn all() -> impl Iterator<Item = Symmetry> {
        PERMUTATIONS.into_iter().flat_map(|perm| {
            (0..8u8).map(move |f| Symmetry {
                perm,
                flip: [f & 1 != 0, f & 2 != 0, f & 4 != 0],
            })
        })
    }

    /// Whether the map reverses orientation (odd permutation xor odd number of mirrors).
    pub fn reverses_orientation(&self) -> bool {
        // The three cyclic permutations (including the identity) are the even ones.
        let even_perm = matches!(self.perm, [0, 1, 2] | [1, 2, 0] | [2, 0, 1]);
        let flips = self.flip.iter().filter(|f| **f).count();
        (!even_perm) ^ (flips % 2 == 1)
    }

    #[inline]
    pub fn point(&self, p: LocalPoint) -> LocalPoint {
        let c = local_coords(p);
        let mut out = [0u8; 3];
        for d in 0..3 {
            let v = c[self.perm[d]];
            out[d] = if self.flip[d] { 2 - v } else { v };
        }
        local_point(out)
    }

    pub fn pattern(&self, pattern: HangingPattern) -> HangingPattern {
        let mut bits = 0u32;
        for p in 0..27u8 {
            if pattern.0 & (1 << p) != 0 {
                bits |= 1 << self.point(p);
            }
        }
        HangingPattern(bits)
    }

    /// The image of a cell, renumbered so that it stays positively oriented.
    pub fn cell(&self, cell: &LocalCell) -> LocalCell {
        let mut nodes = cell.nodes;
        for n in nodes.iter_mut().take(cell.kind.node_count()) {
            *n = self.point(*n);
        }
        let cell = LocalCell {
            kind: cell.kind,
            nodes,
        };
        if self.reverses_orientation() {
            reversed(&cell)
        } else {
            cell
        }
    }
}

/// The same cell with the opposite orientation (a mirror image of its numbering).
pub fn reversed(cell: &LocalCell) -> LocalCell {
    let n = cell.nodes;
    let order: &[usize] = match cell.kind {
        CellKind::Tetrahedron => &[0, 2, 1, 3],
        CellKind::Pyramid => &[0, 3, 2, 1, 4],
        CellKind::Prism => &[0, 2, 1, 3, 5, 4],
        CellKind::Hexahedron => &[0, 3, 2, 1, 4, 7, 6, 5],
    };
    let mut nodes = [0u8; 8];
    for (slot, &from) in order.iter().enumerate() {
        nodes[slot] = n[from];
    }
    LocalCell {
        kind: cell.kind,
        nodes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forty_eight_distinct_maps_of_the_lattice_with_the_right_orientation_split() {
        let all: Vec<Symmetry> = Symmetry::all().collect();
        assert_eq!(all.len(), 48);
        let images: std::collections::HashSet<Vec<u8>> = all
            .iter()
            .map(|s| (0..27u8).map(|p| s.point(p)).collect())
            .collect();
        assert_eq!(images.len(), 48);
        assert_eq!(all.iter().filter(|s| s.reverses_orientation()).count(), 24);
        for s in &all {
            assert_eq!(s.point(13), 13);
            // The sign of the linear part's determinant agrees with `reverses_orientation`.
            let e = |d: usize| {
                let mut c = [1u8; 3];
                c[d] = 2;
                let q = local_coords(s.point(local_point(c)));
                [q[0] as i32 - 1, q[1] as i32 - 1, q[2] as i32 - 1]
            };
            let (a, b, c) = (e(0), e(1), e(2));
            let det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]);
            assert_eq!(det < 0, s.reverses_orientation());
        }
    }
}

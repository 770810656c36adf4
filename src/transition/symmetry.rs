//! The 48 symmetries of the cube acting on the 3×3×3 local lattice, on
//! hanging patterns and on template cells.

use super::{local_coords, local_point, HangingPattern, LocalCell, LocalPoint};
use crate::mesh::CellKind;

/// An axis permutation followed by reflections: image coordinate `d` is
/// source coordinate `perm[d]`, mirrored (c ↦ 2 − c) where `flip[d]`.
///
/// Held as its image of each of the 27 lattice points: a run builds the
/// transition table once as it starts, mapping the template cells of all
/// 6,210 valid patterns through these, and the coordinate arithmetic per
/// point was two fifths of that table's 7 ms (`perf`, 2026-12-18).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Symmetry {
    map: [LocalPoint; 27],
    reverses: bool,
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
    fn new(perm: [usize; 3], flip: [bool; 3]) -> Symmetry {
        let mut map = [0; 27];
        for (p, image) in map.iter_mut().enumerate() {
            let c = local_coords(p as LocalPoint);
            let mut out = [0u8; 3];
            for d in 0..3 {
                let v = c[perm[d]];
                out[d] = if flip[d] { 2 - v } else { v };
            }
            *image = local_point(out);
        }
        // Orientation reverses with an odd permutation xor an odd number
        // of mirrors; the three cyclic permutations (with the identity)
        // are the even ones.
        let even_perm = matches!(perm, [0, 1, 2] | [1, 2, 0] | [2, 0, 1]);
        let flips = flip.iter().filter(|f| **f).count();
        Symmetry {
            map,
            reverses: (!even_perm) ^ (flips % 2 == 1),
        }
    }

    /// All 48, the identity first.
    pub fn all() -> impl Iterator<Item = Symmetry> {
        PERMUTATIONS.into_iter().flat_map(|perm| {
            (0..8u8).map(move |f| Symmetry::new(perm, [f & 1 != 0, f & 2 != 0, f & 4 != 0]))
        })
    }

    /// Whether the map reverses orientation.
    pub fn reverses_orientation(&self) -> bool {
        self.reverses
    }

    #[inline]
    pub fn point(&self, p: LocalPoint) -> LocalPoint {
        self.map[p as usize]
    }

    pub fn pattern(&self, pattern: HangingPattern) -> HangingPattern {
        let mut bits = 0u32;
        let mut rest = pattern.0 & ((1 << 27) - 1);
        while rest != 0 {
            let p = rest.trailing_zeros();
            rest &= rest - 1;
            bits |= 1 << self.map[p as usize];
        }
        HangingPattern(bits)
    }

    /// The image of a cell, renumbered so that it stays positively oriented.
    pub fn cell(&self, cell: &LocalCell) -> LocalCell {
        let mut nodes = cell.nodes;
        for n in nodes.iter_mut().take(cell.kind.node_count()) {
            *n = self.map[*n as usize];
        }
        let cell = LocalCell {
            kind: cell.kind,
            nodes,
        };
        if self.reverses {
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

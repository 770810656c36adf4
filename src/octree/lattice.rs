//! The integer lattice of the octree (thesis appendix A).
//!
//! Every octant corner lies on a lattice of 2^MAX_LEVEL + 1 points per axis
//! over the root box; an octant of level `l` has side 2^(MAX_LEVEL − l)
//! lattice units. The thesis gives each node a "virtual index" (its lattice
//! coordinates) and looks it up in an AVL tree; we pack the coordinates into
//! a `u64` and use a hash map, so creating or finding a node is O(1).

use crate::mesh::Point;
use nalgebra::Vector3;
use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

/// The finest octree level; the lattice has 2^MAX_LEVEL units per axis.
pub const MAX_LEVEL: u8 = 20;
/// Lattice units per axis of the root.
pub const LATTICE: u32 = 1 << MAX_LEVEL;

/// A hasher for the packed `u64` keys of this module: one multiply-xorshift
/// finaliser (splitmix64's). Keys are already unique integers, so we need
/// dispersion, not DoS resistance; std's SipHash costs several times more
/// per lookup and the octree does millions of them. (Fx-style hashes keep
/// the low key bits in the low hash bits, which our structured keys would
/// turn into bucket collisions.)
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    #[inline]
    fn finish(&self) -> u64 {
        let mut z = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 << 8) ^ u64::from(b) ^ (self.0 >> 56);
        }
    }
    #[inline]
    fn write_u64(&mut self, i: u64) {
        self.0 ^= i;
    }
    #[inline]
    fn write_u32(&mut self, i: u32) {
        self.0 ^= u64::from(i);
    }
}

pub type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;
pub type KeySet = HashSet<u64, BuildHasherDefault<KeyHasher>>;

/// Lattice coordinates of a node (each in 0..=LATTICE).
pub type LatticePoint = [u32; 3];

/// Packs a lattice point (21 bits per axis) into a node key.
#[inline]
pub fn node_key(p: LatticePoint) -> u64 {
    u64::from(p[0]) | (u64::from(p[1]) << 21) | (u64::from(p[2]) << 42)
}

/// The inverse of [`node_key`].
#[inline]
pub fn node_of_key(key: u64) -> LatticePoint {
    let mask = (1u64 << 21) - 1;
    [
        (key & mask) as u32,
        ((key >> 21) & mask) as u32,
        ((key >> 42) & mask) as u32,
    ]
}

/// An octant: its lowest corner in lattice units and its level (root = 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Octant {
    pub origin: [u32; 3],
    pub level: u8,
}

impl Octant {
    pub const ROOT: Octant = Octant {
        origin: [0, 0, 0],
        level: 0,
    };

    /// Side length in lattice units.
    #[inline]
    pub fn size(&self) -> u32 {
        LATTICE >> self.level
    }

    /// A unique key: the location code `1 · z-bits · y-bits · x-bits` of the
    /// octant's grid position at its own level (3·level + 1 ≤ 61 bits).
    #[inline]
    pub fn key(&self) -> u64 {
        let shift = MAX_LEVEL - self.level;
        let l = u32::from(self.level);
        let x = u64::from(self.origin[0] >> shift);
        let y = u64::from(self.origin[1] >> shift);
        let z = u64::from(self.origin[2] >> shift);
        (1u64 << (3 * l)) | (z << (2 * l)) | (y << l) | x
    }

    /// The inverse of [`Octant::key`].
    pub fn from_key(key: u64) -> Octant {
        let bits = 63 - key.leading_zeros();
        let l = bits / 3;
        let mask = (1u64 << l) - 1;
        let shift = u32::from(MAX_LEVEL) - l;
        Octant {
            origin: [
                ((key & mask) as u32) << shift,
                (((key >> l) & mask) as u32) << shift,
                (((key >> (2 * l)) & mask) as u32) << shift,
            ],
            level: l as u8,
        }
    }

    /// Child `c` (bit 0: +x half, bit 1: +y half, bit 2: +z half).
    #[inline]
    pub fn child(&self, c: usize) -> Octant {
        let h = self.size() / 2;
        Octant {
            origin: [
                self.origin[0] + if c & 1 != 0 { h } else { 0 },
                self.origin[1] + if c & 2 != 0 { h } else { 0 },
                self.origin[2] + if c & 4 != 0 { h } else { 0 },
            ],
            level: self.level + 1,
        }
    }

    #[inline]
    pub fn children(&self) -> [Octant; 8] {
        std::array::from_fn(|c| self.child(c))
    }

    /// The ancestor of level `level` (≤ self.level) or of a lattice point at that level.
    #[inline]
    pub fn containing(p: [u32; 3], level: u8) -> Octant {
        let mask = !((LATTICE >> level) - 1);
        Octant {
            origin: [p[0] & mask, p[1] & mask, p[2] & mask],
            level,
        }
    }

    /// Local point (i, j, k) ∈ {0,1,2}³ of the octant's 3×3×3 sub-lattice.
    #[inline]
    pub fn local_point(&self, i: u32, j: u32, k: u32) -> LatticePoint {
        let h = self.size() / 2;
        [
            self.origin[0] + i * h,
            self.origin[1] + j * h,
            self.origin[2] + k * h,
        ]
    }

    /// The eight corners in VTK hexahedron order.
    #[inline]
    pub fn corners(&self) -> [LatticePoint; 8] {
        const VTK: [(u32, u32, u32); 8] = [
            (0, 0, 0),
            (2, 0, 0),
            (2, 2, 0),
            (0, 2, 0),
            (0, 0, 2),
            (2, 0, 2),
            (2, 2, 2),
            (0, 2, 2),
        ];
        VTK.map(|(i, j, k)| self.local_point(i, j, k))
    }
}

/// Maps lattice coordinates to model space: the root box and the size of one unit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lattice {
    pub origin: Vector3<f64>,
    /// Root box extent per axis.
    pub extent: Vector3<f64>,
}

impl Lattice {
    /// The root over `min..max`; with `cube` the smallest enclosing cube
    /// (centred on the box), the thesis' suggestion for aspect ratio 1 (4.3.2).
    /// A small margin keeps surface vertices off the root's faces.
    pub fn new(min: Vector3<f64>, max: Vector3<f64>, cube: bool) -> Lattice {
        let mut extent = max - min;
        let mut origin = min;
        if cube {
            let side = extent.max();
            let centre = (min + max) * 0.5;
            extent = Vector3::repeat(side);
            origin = centre - extent * 0.5;
        }
        let margin = extent.max() * 1e-3;
        let extent = extent.map(|e| e.max(margin) + 2.0 * margin);
        Lattice {
            origin: origin - Vector3::repeat(margin),
            extent,
        }
    }

    /// The same root grown `factor` times about its centre: its leaves at
    /// a level are `factor` times as large, so that a part `w` thick can be
    /// given leaves of a side just under `w / 3` (see
    /// [`super::surface_refine::THICKNESS_PER_CELL`]) rather than one up to
    /// half of that, the next power of two down from the root's side.
    pub fn scaled(&self, factor: f64) -> Lattice {
        let extent = self.extent * factor;
        let centre = self.origin + self.extent * 0.5;
        Lattice {
            origin: centre - extent * 0.5,
            extent,
        }
    }

    /// The lattice cell (finest level) holding `p`; `None` outside the root.
    pub fn cell_of(&self, p: &Point) -> Option<[u32; 3]> {
        let mut q = [0u32; 3];
        for a in 0..3 {
            let t = (p[a] - self.origin[a]) / self.extent[a];
            if !(0.0..1.0).contains(&t) {
                return None;
            }
            q[a] = ((t * f64::from(LATTICE)) as u32).min(LATTICE - 1);
        }
        Some(q)
    }

    #[inline]
    pub fn point(&self, p: LatticePoint) -> Point {
        let s = 1.0 / f64::from(LATTICE);
        Point::new(
            self.origin.x + self.extent.x * f64::from(p[0]) * s,
            self.origin.y + self.extent.y * f64::from(p[1]) * s,
            self.origin.z + self.extent.z * f64::from(p[2]) * s,
        )
    }

    /// The model-space box of an octant.
    #[inline]
    pub fn bounds(&self, o: &Octant) -> crate::surface::bvh::Aabb {
        let s = o.size();
        let lo = self.point(o.origin);
        let hi = self.point([o.origin[0] + s, o.origin[1] + s, o.origin[2] + s]);
        crate::surface::bvh::Aabb::new(lo.coords, hi.coords)
    }

    /// Side lengths of an octant of `level`.
    pub fn octant_extent(&self, level: u8) -> Vector3<f64> {
        self.extent / f64::from(1u32 << level)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn octant_keys_are_unique_and_invertible() {
        let mut seen = KeySet::default();
        let root = Octant::ROOT;
        let mut frontier = vec![root];
        for _ in 0..3 {
            let mut next = Vec::new();
            for o in &frontier {
                assert!(seen.insert(o.key()), "{o:?}");
                assert_eq!(Octant::from_key(o.key()), *o);
                next.extend(o.children());
            }
            frontier = next;
        }
        let deep = Octant::containing([LATTICE - 1, 12345, 999_999], MAX_LEVEL);
        assert_eq!(Octant::from_key(deep.key()), deep);
        assert!(deep.key() < (1u64 << 61));
    }

    #[test]
    fn node_keys_round_trip_at_the_far_corner() {
        let p = [LATTICE, LATTICE, LATTICE];
        assert_eq!(node_of_key(node_key(p)), p);
        assert_ne!(node_key([1, 0, 0]), node_key([0, 1, 0]));
    }

    #[test]
    fn children_tile_the_parent_and_corners_follow_vtk_order() {
        let o = Octant {
            origin: [0, 0, 0],
            level: 1,
        };
        let h = LATTICE / 4;
        assert_eq!(o.child(7).origin, [h, h, h]);
        assert_eq!(o.child(7).level, 2);
        let c = o.corners();
        assert_eq!(c[1], [2 * h, 0, 0]);
        assert_eq!(c[6], [2 * h, 2 * h, 2 * h]);
        assert_eq!(Octant::containing([h / 2, h, 3], 1), o);
        assert_eq!(Octant::containing([3 * h, h, 0], 1).origin, [2 * h, 0, 0]);
    }

    #[test]
    fn a_scaled_root_keeps_its_centre_and_grows_its_leaves() {
        let root = Lattice::new(
            Vector3::new(-1.0, -1.0, -0.08),
            Vector3::new(1.0, 1.0, 0.08),
            true,
        );
        let grown = root.scaled(1.5);
        let centre = |l: &Lattice| l.origin + l.extent * 0.5;
        assert!((centre(&grown) - centre(&root)).norm() < 1e-12);
        assert!((grown.extent - root.extent * 1.5).norm() < 1e-12);
        let leaf = |l: &Lattice| l.octant_extent(6).max();
        assert!((leaf(&grown) / leaf(&root) - 1.5).abs() < 1e-12);
        // The surface's box stays inside it.
        let b = grown.bounds(&Octant::ROOT);
        assert!(b.min.x < -1.0 && b.max.z > 0.08);
        // Its finest cells hold the points they should.
        let corner = grown.point([0, 0, 0]);
        assert_eq!(grown.cell_of(&corner), Some([0, 0, 0]));
        let inside = grown.point([LATTICE / 2, 7, LATTICE - 1]) + Vector3::repeat(1e-9);
        assert_eq!(grown.cell_of(&inside), Some([LATTICE / 2, 7, LATTICE - 1]));
        assert_eq!(grown.cell_of(&Point::new(0.0, 0.0, 5.0)), None);
    }
}

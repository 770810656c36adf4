//! The canonical split of one octant face (the conformity contract).
//!
//! Two octants that share a face see it with the same global axes, so the
//! split of a face may depend only on the face's axis and on which of its
//! five non-corner points (four edge midpoints, the centre) exist. We go
//! further: the split depends only on the in-plane pattern up to the eight
//! symmetries of the square, and each rule is itself symmetric under every
//! symmetry that fixes its pattern. The split is therefore equivariant under
//! all 48 symmetries of the cube, which is what lets a template derived for
//! one configuration be mapped to every configuration of its orbit without
//! breaking the contract (no rule ever picks "one of two diagonals").
//!
//! The rules, on the boundary ring of the face (corners at even positions,
//! midpoints at odd ones, counter-clockwise):
//! - nothing hanging: the quadrilateral;
//! - centre (hence all four midpoints, 1-irregularity): the four quarter quadrilaterals;
//! - one midpoint: the fan of three triangles from it;
//! - two opposite midpoints: the two half quadrilaterals;
//! - two adjacent midpoints: the corner triangle they cut off, and three
//!   triangles fanned from the opposite corner;
//! - three midpoints: the half quadrilateral on the side of the missing one
//!   and three triangles (two corner ones and the middle one);
//! - four midpoints (no centre): the four corner triangles and the central diamond.

use super::{local_point, LocalPoint};

/// Ring position → in-plane (u, v) coordinates; entry 8 is the face centre.
const RING: [(u8, u8); 9] = [
    (0, 0),
    (1, 0),
    (2, 0),
    (2, 1),
    (2, 2),
    (1, 2),
    (0, 2),
    (0, 1),
    (1, 1),
];
/// Stands for the face centre in ring-position polygons (never a ring position mod 8).
const FACE_CENTRE: usize = usize::MAX;

/// One octant face: the axis it is normal to and its side (local coordinate 0 or 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Face {
    pub axis: usize,
    pub side: u8,
}

impl Face {
    /// The six faces in a fixed order: x = 0, x = 2, y = 0, y = 2, z = 0, z = 2.
    pub const ALL: [Face; 6] = [
        Face { axis: 0, side: 0 },
        Face { axis: 0, side: 2 },
        Face { axis: 1, side: 0 },
        Face { axis: 1, side: 2 },
        Face { axis: 2, side: 0 },
        Face { axis: 2, side: 2 },
    ];

    /// The in-plane axes (u, v), cyclic after the normal so that u × v = +normal axis.
    #[inline]
    pub const fn in_plane_axes(self) -> (usize, usize) {
        ((self.axis + 1) % 3, (self.axis + 2) % 3)
    }

    /// The local point at in-plane coordinates (u, v) of this face.
    #[inline]
    pub fn point(self, u: u8, v: u8) -> LocalPoint {
        let (ua, va) = self.in_plane_axes();
        let mut c = [0u8; 3];
        c[self.axis] = self.side;
        c[ua] = u;
        c[va] = v;
        local_point(c)
    }

    /// The face's centre point.
    #[inline]
    pub fn centre(self) -> LocalPoint {
        self.point(1, 1)
    }

    /// The four edge midpoints of this face, in ring order (v = 0, u = 2, v = 2, u = 0).
    pub fn midpoints(self) -> [LocalPoint; 4] {
        [1, 3, 5, 7].map(|r| {
            let (u, v) = RING[r];
            self.point(u, v)
        })
    }
}

/// Which of a face's non-corner points exist: the midpoints in ring order
/// (v = 0, u = 2, v = 2, u = 0) and the centre.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FacePattern {
    pub midpoints: [bool; 4],
    pub centre: bool,
}

impl FacePattern {
    pub fn is_empty(&self) -> bool {
        !self.centre && self.midpoints.iter().all(|m| !m)
    }
}

/// The canonical split of a face in in-plane coordinates: each polygon as
/// (u, v) pairs, counter-clockwise in (u, v). `None` for a face centre
/// without all four midpoints (not 1-irregular).
pub fn split_in_plane(pattern: FacePattern) -> Option<Vec<Vec<(u8, u8)>>> {
    let present = |r: usize| pattern.midpoints[((r % 8) - 1) / 2];
    let at = |r: usize| RING[r % 8];
    let count = pattern.midpoints.iter().filter(|m| **m).count();
    let ring_polys: Vec<Vec<usize>> = if pattern.centre {
        if count != 4 {
            return None;
        }
        [0usize, 2, 4, 6]
            .iter()
            .map(|&c| vec![c, c + 1, FACE_CENTRE, c + 7])
            .collect()
    } else {
        // The odd ring positions holding a midpoint.
        let mids: Vec<usize> = [1usize, 3, 5, 7]
            .into_iter()
            .filter(|&r| present(r))
            .collect();
        match count {
            0 => vec![vec![0, 2, 4, 6]],
            1 => {
                let r = mids[0];
                vec![
                    vec![r, r + 1, r + 3],
                    vec![r, r + 3, r + 5],
                    vec![r, r + 5, r + 7],
                ]
            }
            2 if (mids[1] - mids[0]) == 4 => {
                let r = mids[0];
                vec![vec![r, r + 1, r + 3, r + 4], vec![r + 4, r + 5, r + 7, r]]
            }
            2 => {
                // Adjacent: r and r + 2 cut off the corner r + 1.
                let r = if present(mids[0] + 2) {
                    mids[0]
                } else {
                    mids[1]
                };
                vec![
                    vec![r, r + 1, r + 2],
                    vec![r, r + 2, r + 5],
                    vec![r + 2, r + 3, r + 5],
                    vec![r + 5, r + 7, r],
                ]
            }
            3 => {
                let r = [1usize, 3, 5, 7]
                    .into_iter()
                    .find(|&r| !present(r))
                    .expect("one midpoint missing");
                vec![
                    vec![r + 6, r + 7, r + 1, r + 2],
                    vec![r + 2, r + 3, r + 4],
                    vec![r + 4, r + 5, r + 6],
                    vec![r + 2, r + 4, r + 6],
                ]
            }
            _ => {
                let mut polys: Vec<Vec<usize>> = [0usize, 2, 4, 6]
                    .iter()
                    .map(|&c| vec![c + 7, c, c + 1])
                    .collect();
                polys.push(vec![1, 3, 5, 7]);
                polys
            }
        }
    };
    Some(
        ring_polys
            .into_iter()
            .map(|poly| {
                poly.into_iter()
                    .map(|r| if r == FACE_CENTRE { RING[8] } else { at(r) })
                    .collect()
            })
            .collect(),
    )
}

/// The canonical split of `face` of an octant whose face has the in-plane
/// `pattern`: polygons of local points, counter-clockwise about the +axis
/// direction. The same in-plane polygons for the face at 0 and at 2.
pub fn face_split(face: Face, pattern: FacePattern) -> Option<Vec<Vec<LocalPoint>>> {
    Some(
        split_in_plane(pattern)?
            .into_iter()
            .map(|poly| poly.into_iter().map(|(u, v)| face.point(u, v)).collect())
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area2(poly: &[(u8, u8)]) -> i32 {
        // Twice the signed area (shoelace).
        let n = poly.len();
        (0..n)
            .map(|i| {
                let (x0, y0) = (poly[i].0 as i32, poly[i].1 as i32);
                let (x1, y1) = (poly[(i + 1) % n].0 as i32, poly[(i + 1) % n].1 as i32);
                x0 * y1 - x1 * y0
            })
            .sum()
    }

    #[test]
    fn every_face_pattern_is_tiled_by_convex_ccw_polygons_using_exactly_its_points() {
        let mut valid = 0;
        for bits in 0u32..32 {
            let pattern = FacePattern {
                midpoints: [bits & 1 != 0, bits & 2 != 0, bits & 4 != 0, bits & 8 != 0],
                centre: bits & 16 != 0,
            };
            let Some(polys) = split_in_plane(pattern) else {
                assert!(pattern.centre && pattern.midpoints.iter().any(|m| !m));
                continue;
            };
            valid += 1;
            // The square has twice-area 8; every polygon is counter-clockwise.
            let total: i32 = polys.iter().map(|p| area2(p)).sum();
            assert_eq!(total, 8, "{pattern:?}");
            for p in &polys {
                assert!(area2(p) > 0, "{pattern:?} {p:?}");
                // Convex: every turn is left (no collinear triples either).
                for i in 0..p.len() {
                    let a = p[i];
                    let b = p[(i + 1) % p.len()];
                    let c = p[(i + 2) % p.len()];
                    let cross = (b.0 as i32 - a.0 as i32) * (c.1 as i32 - b.1 as i32)
                        - (b.1 as i32 - a.1 as i32) * (c.0 as i32 - b.0 as i32);
                    assert!(cross > 0, "{pattern:?} {p:?}");
                }
            }
            // Each existing point is a vertex; no missing point is.
            let mut used: Vec<(u8, u8)> = polys.iter().flatten().copied().collect();
            used.sort();
            used.dedup();
            let mut expected = vec![(0, 0), (2, 0), (2, 2), (0, 2)];
            for (slot, r) in [1usize, 3, 5, 7].into_iter().enumerate() {
                if pattern.midpoints[slot] {
                    expected.push(RING[r]);
                }
            }
            if pattern.centre {
                expected.push((1, 1));
            }
            expected.sort();
            assert_eq!(used, expected, "{pattern:?}");
        }
        assert_eq!(valid, 17);
    }

    #[test]
    fn split_is_equivariant_under_the_square_symmetries() {
        // The eight maps of the square onto itself; the split of the mapped
        // pattern must be the mapped split (as a set of vertex sets).
        type SquareMap = fn((u8, u8)) -> (u8, u8);
        let maps: [SquareMap; 8] = [
            |(u, v)| (u, v),
            |(u, v)| (2 - v, u),
            |(u, v)| (2 - u, 2 - v),
            |(u, v)| (v, 2 - u),
            |(u, v)| (2 - u, v),
            |(u, v)| (u, 2 - v),
            |(u, v)| (v, u),
            |(u, v)| (2 - v, 2 - u),
        ];
        let key = |polys: Vec<Vec<(u8, u8)>>| {
            let mut k: Vec<Vec<(u8, u8)>> = polys
                .into_iter()
                .map(|mut p| {
                    p.sort();
                    p
                })
                .collect();
            k.sort();
            k
        };
        for bits in 0u32..16 {
            let pattern = FacePattern {
                midpoints: [bits & 1 != 0, bits & 2 != 0, bits & 4 != 0, bits & 8 != 0],
                centre: false,
            };
            let polys = split_in_plane(pattern).unwrap();
            for map in maps {
                let mut mapped = FacePattern {
                    midpoints: [false; 4],
                    centre: false,
                };
                for (slot, r) in [1usize, 3, 5, 7].into_iter().enumerate() {
                    if pattern.midpoints[slot] {
                        let image = map(RING[r]);
                        let target = (0..4).find(|&s| RING[2 * s + 1] == image).unwrap();
                        mapped.midpoints[target] = true;
                    }
                }
                let image: Vec<Vec<(u8, u8)>> = polys
                    .iter()
                    .map(|p| p.iter().map(|&q| map(q)).collect())
                    .collect();
                assert_eq!(key(image), key(split_in_plane(mapped).unwrap()));
            }
        }
    }
}

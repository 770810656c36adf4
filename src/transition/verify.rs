//! The checks every template must pass.
//!
//! A template passes when, on the side-2 reference cube:
//! 1. its nodes are the corners, the pattern's hanging points and (only if it
//!    says so) the cell centre, each used;
//! 2. every cell is positively oriented (corner det J > 0, thesis 3.2.1) with
//!    planar quadrilateral faces, and the volumes sum to 8;
//! 3. every face is either used by two cells with opposite orientations
//!    (internal) or by one cell, outward, on the cube's boundary;
//! 4. the boundary facets on each cube face are exactly the canonical split
//!    of that face ([`face_split`]), the conformity contract with neighbours;
//! 5. no node lies inside an edge of a cell.
//!
//! With positive cells and (3), the sum of the cells' indicator functions is
//! the winding number of the boundary chain, which (4) makes the cube's
//! boundary: the cells tile the cube exactly, without overlaps or gaps.

use super::face::{face_split, Face};
use super::{local_coords, HangingPattern, LocalCell, LocalPoint, CENTRE};
use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::corner_determinants;
use crate::quality::scaled_jacobian::scaled_jacobian;
use nalgebra::Vector3;
use std::collections::{BTreeMap, BTreeSet};

/// Why a candidate template is not a conforming decomposition.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TemplateDefect {
    #[error("cell {cell} uses point {point}, which is not a node of this pattern")]
    ForeignPoint { cell: usize, point: LocalPoint },
    #[error("cell {cell} repeats point {point}")]
    RepeatedPoint { cell: usize, point: LocalPoint },
    #[error("point {point} of the pattern is used by no cell (it would hang)")]
    UnusedPoint { point: LocalPoint },
    #[error("cell {cell} has det J = {value} at corner {corner}")]
    NotPositive {
        cell: usize,
        corner: usize,
        value: f64,
    },
    #[error("cell {cell} has a non-planar quadrilateral face")]
    WarpedFace { cell: usize },
    #[error("the cells' volumes sum to {total}, not 8")]
    Volume { total: f64 },
    #[error("face {face:?} is used {uses} times or twice with the same orientation")]
    FaceUse { face: Vec<LocalPoint>, uses: usize },
    #[error("face {face:?} is used once but is not on the octant's boundary, or points inward")]
    LooseFace { face: Vec<LocalPoint> },
    #[error("the boundary facets on face {face:?} are not its canonical split")]
    Contract { face: Face },
    #[error("point {point} lies inside an edge of cell {cell}")]
    PointOnEdge { cell: usize, point: LocalPoint },
}

/// What a passing template looks like.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemplateQuality {
    /// The smallest Verdict scaled Jacobian over its cells.
    pub min_scaled_jacobian: f64,
    /// Cells per kind, in [`CellKind`] order (tetrahedron, pyramid, prism, hexahedron).
    pub kind_counts: [usize; 4],
}

/// The local point's position on the side-2 reference cube.
pub fn reference_position(p: LocalPoint) -> Point {
    let c = local_coords(p);
    Point::new(c[0] as f64, c[1] as f64, c[2] as f64)
}

fn sorted_key(face: &[LocalPoint]) -> Vec<LocalPoint> {
    let mut k = face.to_vec();
    k.sort_unstable();
    k
}

/// Whether `b` is `a` reversed, up to the starting vertex.
fn is_reverse_cycle(a: &[LocalPoint], b: &[LocalPoint]) -> bool {
    let n = a.len();
    if n != b.len() {
        return false;
    }
    let rev: Vec<LocalPoint> = a.iter().rev().copied().collect();
    (0..n).any(|shift| (0..n).all(|i| rev[(i + shift) % n] == b[i]))
}

fn polygon_normal(pts: &[Point]) -> Vector3<f64> {
    // Newell's normal: exact direction for planar polygons.
    let mut n = Vector3::zeros();
    for i in 0..pts.len() {
        let a = pts[i].coords;
        let b = pts[(i + 1) % pts.len()].coords;
        n += a.cross(&b);
    }
    n
}

/// The volume of a cell with planar faces, by the divergence theorem.
fn cell_volume(kind: CellKind, pts: &[Point]) -> f64 {
    kind.faces()
        .iter()
        .map(|face| {
            let p0 = pts[face[0]].coords;
            (1..face.len() - 1)
                .map(|i| p0.dot(&pts[face[i]].coords.cross(&pts[face[i + 1]].coords)))
                .sum::<f64>()
        })
        .sum::<f64>()
        / 6.0
}

/// Checks a candidate decomposition of an octant with `pattern`; see the module doc.
pub fn verify(
    pattern: HangingPattern,
    cells: &[LocalCell],
    uses_centre: bool,
) -> Result<TemplateQuality, TemplateDefect> {
    let mut allowed: u32 = pattern.0 | HangingPattern::CORNERS;
    if uses_centre {
        allowed |= 1 << CENTRE;
    }
    let mut used: u32 = 0;
    let mut total_volume = 0.0;
    let mut min_sj = f64::INFINITY;
    let mut kind_counts = [0usize; 4];
    // Sorted vertex key → the oriented faces carrying it.
    let mut faces: BTreeMap<Vec<LocalPoint>, Vec<Vec<LocalPoint>>> = BTreeMap::new();
    for (index, cell) in cells.iter().enumerate() {
        let nodes = cell.nodes();
        for (i, &p) in nodes.iter().enumerate() {
            if p >= 27 || allowed & (1 << p) == 0 {
                return Err(TemplateDefect::ForeignPoint {
                    cell: index,
                    point: p,
                });
            }
            if nodes[..i].contains(&p) {
                return Err(TemplateDefect::RepeatedPoint {
                    cell: index,
                    point: p,
                });
            }
            used |= 1 << p;
        }
        let pts: Vec<Point> = nodes.iter().map(|&p| reference_position(p)).collect();
        let dets = corner_determinants(cell.kind, &pts);
        for (corner, &value) in dets.as_slice().iter().enumerate() {
            if value <= 1e-12 {
                return Err(TemplateDefect::NotPositive {
                    cell: index,
                    corner,
                    value,
                });
            }
        }
        for face in cell.kind.faces() {
            if face.len() == 4 {
                let [a, b, c, d] = [face[0], face[1], face[2], face[3]].map(|i| pts[i]);
                let warp = (b - a).dot(&(c - a).cross(&(d - a)));
                if warp.abs() > 1e-12 {
                    return Err(TemplateDefect::WarpedFace { cell: index });
                }
            }
            let oriented: Vec<LocalPoint> = face.iter().map(|&i| nodes[i]).collect();
            faces
                .entry(sorted_key(&oriented))
                .or_default()
                .push(oriented);
        }
        for &[a, b] in cell.kind.edges() {
            let (ca, cb) = (local_coords(nodes[a]), local_coords(nodes[b]));
            // Between two lattice points only their midpoint can be a lattice
            // point, and only when every coordinate difference is even.
            if (0..3).all(|d| (ca[d] as i32 - cb[d] as i32) % 2 == 0) {
                let mid = super::local_point([0, 1, 2].map(|d| (ca[d] + cb[d]) / 2));
                if allowed & (1 << mid) != 0 {
                    return Err(TemplateDefect::PointOnEdge {
                        cell: index,
                        point: mid,
                    });
                }
            }
        }
        total_volume += cell_volume(cell.kind, &pts);
        min_sj = min_sj.min(scaled_jacobian(cell.kind, &pts));
        kind_counts[kind_index(cell.kind)] += 1;
    }
    for p in 0..27u8 {
        if allowed & (1 << p) != 0 && used & (1 << p) == 0 {
            return Err(TemplateDefect::UnusedPoint { point: p });
        }
    }
    if (total_volume - 8.0).abs() > 1e-9 {
        return Err(TemplateDefect::Volume {
            total: total_volume,
        });
    }
    let mut boundary: BTreeMap<Face, BTreeSet<Vec<LocalPoint>>> = BTreeMap::new();
    for (key, uses) in &faces {
        match uses.as_slice() {
            [a, b] if is_reverse_cycle(a, b) => {}
            [single] => {
                let face = Face::ALL
                    .into_iter()
                    .find(|f| single.iter().all(|&p| local_coords(p)[f.axis] == f.side));
                let Some(face) = face else {
                    return Err(TemplateDefect::LooseFace {
                        face: single.clone(),
                    });
                };
                let pts: Vec<Point> = single.iter().map(|&p| reference_position(p)).collect();
                let outward = polygon_normal(&pts)[face.axis] * (face.side as f64 - 1.0);
                if outward <= 0.0 {
                    return Err(TemplateDefect::LooseFace {
                        face: single.clone(),
                    });
                }
                boundary.entry(face).or_default().insert(key.clone());
            }
            _ => {
                return Err(TemplateDefect::FaceUse {
                    face: key.clone(),
                    uses: uses.len(),
                })
            }
        }
    }
    for face in Face::ALL {
        let expected: BTreeSet<Vec<LocalPoint>> = face_split(face, pattern.face_pattern(face))
            .ok_or(TemplateDefect::Contract { face })?
            .iter()
            .map(|poly| sorted_key(poly))
            .collect();
        if boundary.get(&face) != Some(&expected) {
            return Err(TemplateDefect::Contract { face });
        }
    }
    Ok(TemplateQuality {
        min_scaled_jacobian: min_sj,
        kind_counts,
    })
}

/// Index of a kind in [`TemplateQuality::kind_counts`].
pub fn kind_index(kind: CellKind) -> usize {
    match kind {
        CellKind::Tetrahedron => 0,
        CellKind::Pyramid => 1,
        CellKind::Prism => 2,
        CellKind::Hexahedron => 3,
    }
}

//! Candidate decompositions of one pattern, from general rules; the table
//! builder keeps the best one that passes [`super::verify()`].
//!
//! The rules, all built on the canonical face splits so that conformity is
//! by construction (and checked anyway):
//! - **extrusion** along an axis when the pattern does not vary along it: the
//!   canonical split of the two end faces swept across the octant (triangles
//!   become prisms, quadrilaterals hexahedra);
//! - **star from an edge midpoint** p (figure 3.17: one bisected edge gives
//!   four pyramids; figure 3.18: two opposite bisected edges give six
//!   tetrahedra and two pyramids): every boundary facet not on a face through
//!   p is coned to p;
//! - **refined-face transition**: the four quarters of a face with a centre q
//!   become pyramids whose apexes are the opposite face's corners above them,
//!   and what remains is the star from q;
//! - **centre star**, the fallback (a cell-centre node): every boundary facet
//!   coned to the centre. It always conforms, because its boundary is the
//!   canonical split itself.

use super::face::{face_split, Face};
use super::verify::{reference_position, TemplateQuality};
use super::{local_coords, local_point, HangingPattern, LocalCell, LocalPoint, CENTRE};
use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::corner_determinant;

/// A candidate: its cells and whether it uses the cell centre.
#[derive(Clone, Debug)]
pub struct Candidate {
    pub rule: Rule,
    pub cells: Vec<LocalCell>,
    pub uses_centre: bool,
}

/// Which rule produced a decomposition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rule {
    Hexahedron,
    Extrusion,
    EdgeStar,
    RefinedFace,
    /// Found by [`super::search`] (precomputed in `searched.rs`).
    Search,
    CentreStar,
}

fn cell(kind: CellKind, nodes: &[LocalPoint]) -> LocalCell {
    let mut stored = [0u8; 8];
    stored[..nodes.len()].copy_from_slice(nodes);
    let cell = LocalCell {
        kind,
        nodes: stored,
    };
    // Constructions below know their cells' shapes but not their
    // handedness; orient by the first corner (a flat cell stays as it is and
    // fails verification).
    let pts: Vec<Point> = nodes.iter().map(|&p| reference_position(p)).collect();
    if corner_determinant(kind, &pts, 0) < 0.0 {
        super::symmetry::reversed(&cell)
    } else {
        cell
    }
}

/// Cone a boundary polygon to an apex: a pyramid for a quadrilateral, a
/// tetrahedron for a triangle.
fn cone(polygon: &[LocalPoint], apex: LocalPoint) -> LocalCell {
    let mut nodes = polygon.to_vec();
    nodes.push(apex);
    match polygon.len() {
        3 => cell(CellKind::Tetrahedron, &nodes),
        _ => cell(CellKind::Pyramid, &nodes),
    }
}

fn sorted(poly: &[LocalPoint]) -> Vec<LocalPoint> {
    let mut k = poly.to_vec();
    k.sort_unstable();
    k
}

/// The canonical boundary facets with their cube face.
fn boundary_facets(pattern: HangingPattern) -> Vec<(Face, Vec<LocalPoint>)> {
    Face::ALL
        .into_iter()
        .flat_map(|face| {
            face_split(face, pattern.face_pattern(face))
                .expect("validated pattern")
                .into_iter()
                .map(move |poly| (face, poly))
        })
        .collect()
}

fn on_face(p: LocalPoint, face: Face) -> bool {
    local_coords(p)[face.axis] == face.side
}

fn star(pattern: HangingPattern, apex: LocalPoint, skip: &[Vec<LocalPoint>]) -> Vec<LocalCell> {
    boundary_facets(pattern)
        .into_iter()
        .filter(|(face, poly)| !on_face(apex, *face) && !skip.contains(&sorted(poly)))
        .map(|(_, poly)| cone(&poly, apex))
        .collect()
}

fn extrusion(pattern: HangingPattern, axis: usize) -> Option<Vec<LocalCell>> {
    let bottom = Face { axis, side: 0 };
    let top = Face { axis, side: 2 };
    if pattern.face_pattern(bottom) != pattern.face_pattern(top) {
        return None;
    }
    // Nothing may hang in the middle layer except what the end faces imply:
    // no midpoints on edges along the axis, no centres on the side faces.
    for p in 0..27u8 {
        if pattern.contains(p) && local_coords(p)[axis] == 1 {
            return None;
        }
    }
    let lift = |p: LocalPoint| {
        let mut c = local_coords(p);
        c[axis] = 2;
        local_point(c)
    };
    Some(
        face_split(bottom, pattern.face_pattern(bottom))?
            .into_iter()
            .map(|poly| {
                let mut nodes = poly.clone();
                nodes.extend(poly.iter().map(|&p| lift(p)));
                let kind = if poly.len() == 3 {
                    CellKind::Prism
                } else {
                    CellKind::Hexahedron
                };
                cell(kind, &nodes)
            })
            .collect(),
    )
}

fn refined_face(pattern: HangingPattern, face: Face) -> Option<Vec<LocalCell>> {
    let q = face.centre();
    if !pattern.contains(q) {
        return None;
    }
    let mut cells = Vec::new();
    let mut consumed: Vec<Vec<LocalPoint>> = Vec::new();
    let facets: Vec<Vec<LocalPoint>> = boundary_facets(pattern)
        .into_iter()
        .map(|(_, p)| sorted(&p))
        .collect();
    for (u, v) in [(0u8, 0u8), (2, 0), (2, 2), (0, 2)] {
        let corner = face.point(u, v);
        let mu = face.point(1, v);
        let mv = face.point(u, 1);
        let mut apex = local_coords(corner);
        apex[face.axis] = 2 - face.side;
        let apex = local_point(apex);
        for side_triangle in [[corner, mu, apex], [corner, mv, apex]] {
            let key = sorted(&side_triangle);
            if !facets.contains(&key) {
                return None;
            }
            consumed.push(key);
        }
        cells.push(cell(CellKind::Pyramid, &[corner, mu, q, mv, apex]));
    }
    cells.extend(star(pattern, q, &consumed));
    Some(cells)
}

/// Every candidate the rules give for `pattern` (already validated), the
/// centre star last.
pub fn candidates(pattern: HangingPattern) -> Vec<Candidate> {
    let mut out = Vec::new();
    if pattern.0 == 0 {
        out.push(Candidate {
            rule: Rule::Hexahedron,
            cells: vec![cell(CellKind::Hexahedron, &[0, 2, 8, 6, 18, 20, 26, 24])],
            uses_centre: false,
        });
        return out;
    }
    for axis in 0..3 {
        if let Some(cells) = extrusion(pattern, axis) {
            out.push(Candidate {
                rule: Rule::Extrusion,
                cells,
                uses_centre: false,
            });
        }
    }
    for p in 0..27u8 {
        let c = local_coords(p);
        let ones = c.iter().filter(|&&x| x == 1).count();
        if ones == 1 && pattern.contains(p) {
            out.push(Candidate {
                rule: Rule::EdgeStar,
                cells: star(pattern, p, &[]),
                uses_centre: false,
            });
        }
    }
    for face in Face::ALL {
        if let Some(cells) = refined_face(pattern, face) {
            out.push(Candidate {
                rule: Rule::RefinedFace,
                cells,
                uses_centre: false,
            });
        }
    }
    out.push(Candidate {
        rule: Rule::CentreStar,
        cells: star(pattern, CENTRE, &[]),
        uses_centre: true,
    });
    out
}

/// A centre-free template whose worst cell is below this scaled Jacobian
/// ranks with the centre star instead of before it: the star's worst cell
/// over all patterns is 0.365, and a valid but poor cell costs more than a
/// node.
pub const QUALITY_FLOOR: f64 = 0.25;

/// The order of preference among verified candidates: centre-free ones
/// above [`QUALITY_FLOOR`] first, then the best worst cell (scaled Jacobian,
/// to 1e-6), then fewer tetrahedra, then fewer cells, then the rule order
/// (for determinism).
pub fn preference(
    candidate: &Candidate,
    quality: &TemplateQuality,
) -> (bool, i64, usize, usize, Rule) {
    (
        candidate.uses_centre || quality.min_scaled_jacobian < QUALITY_FLOOR,
        -(quality.min_scaled_jacobian * 1e6).round() as i64,
        quality.kind_counts[0],
        candidate.cells.len(),
        candidate.rule,
    )
}

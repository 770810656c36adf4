//! Transition templates (thesis 3.3.5, figures 3.17 and 3.18): the conforming
//! decomposition of an octant whose edges or faces carry hanging nodes into
//! hexahedra, prisms, pyramids and tetrahedra.
//!
//! The octree hands over each octant as a [`HangingPattern`] on the 3×3×3
//! sub-lattice of its corners, edge midpoints, face centres and centre, and
//! [`decompose`] returns the cells as [`LocalCell`]s over that lattice.
//!
//! **Conformity.** Every octant has the global axes, so a face of one octant
//! is a face of its neighbour with the same in-plane coordinates. The split
//! of each face is a function of its axis and its in-plane pattern only
//! ([`face_split`]; the rules are in [`face`]'s doc): one quadrilateral when
//! nothing hangs on it, its four quarters when it has a centre (the finer
//! neighbour's four faces), triangles and half quadrilaterals otherwise. Two
//! octants sharing a face therefore split it identically, whatever the rest
//! of their patterns, and a finer octant facing a coarser one sees a plain
//! quadrilateral, one of the coarse face's quarters.
//!
//! **Templates.** The thesis has 26 hand-made templates without new nodes
//! and splits any other configuration into eight hexahedra. Here every one
//! of the 6210 valid patterns (218 orbits under the 48 cube symmetries) gets
//! a template, derived per orbit and mapped onto it; mapping keeps the
//! contract because the face rules are themselves symmetric (see [`face`]):
//! - the general rules of [`build`] (extrusion, star from an edge midpoint —
//!   figures 3.17 and 3.18 —, the refined-face transition, the centre star);
//! - where those need the cell centre, the exhaustive search of [`search`]
//!   for a centre-free tiling with cells of scaled Jacobian ≥ 0.25
//!   (precomputed into `searched.rs`);
//! - the centre star (a cell-centre node) only where neither finds one:
//!   1382 of the 6210 patterns (44 orbits), typically several refined faces.
//!
//! Every template is proved by [`verify()`] (exact tiling, positive corner
//! Jacobians, the face contract) in the tests, which also keep `chosen.rs`
//! (each orbit's template, from which a run builds the table without
//! verifying) equal to what the rules and the search choose; the worst
//! cell over all templates has a scaled Jacobian of 0.258.
//!
//! **Octree's side of the contract.** Nodes may exist only on the 27-point
//! lattice: a coarse octant's face may carry its centre but nothing finer,
//! i.e. the octree must keep faces as well as edges 2:1 balanced.

pub mod build;
mod chosen;
pub mod face;
pub mod search;
mod searched;
pub mod symmetry;
pub mod verify;

#[cfg(test)]
mod tests;

pub use face::{face_split, Face, FacePattern};
pub use verify::{verify, TemplateDefect, TemplateQuality};

use crate::mesh::CellKind;
use std::sync::OnceLock;
use symmetry::Symmetry;

/// The 27 points of the 3×3×3 sub-lattice of an octant, local coordinates (i,j,k) ∈ {0,1,2}³,
/// index = i + 3j + 9k. Corners: all coordinates in {0,2}; edge midpoints: exactly one coordinate = 1;
/// face centres: exactly two = 1; the cell centre (1,1,1) = index 13. Axes are the global axes
/// (every octant has the same orientation), x = i, y = j, z = k.
pub type LocalPoint = u8;

/// The cell centre (1, 1, 1).
pub const CENTRE: LocalPoint = 13;

/// The local point at lattice coordinates `c` (each in 0..=2).
#[inline]
pub const fn local_point(c: [u8; 3]) -> LocalPoint {
    c[0] + 3 * c[1] + 9 * c[2]
}

/// The lattice coordinates of a local point.
#[inline]
pub const fn local_coords(p: LocalPoint) -> [u8; 3] {
    [p % 3, (p / 3) % 3, p / 9]
}

/// How many coordinates of `p` equal 1: 0 corner, 1 edge midpoint, 2 face centre, 3 cell centre.
#[inline]
pub const fn middle_coordinates(p: LocalPoint) -> usize {
    let c = local_coords(p);
    (c[0] == 1) as usize + (c[1] == 1) as usize + (c[2] == 1) as usize
}

/// Per face, in [`Face::ALL`] order: (its centre's bit, its four midpoints' bits).
const FACE_MASKS: [(u32, u32); 6] = {
    let mut out = [(0u32, 0u32); 6];
    let mut f = 0;
    while f < 6 {
        let (axis, side) = (f / 2, (f % 2) as u8 * 2);
        let (ua, va) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut c = [1u8; 3];
        c[axis] = side;
        out[f].0 = 1 << local_point(c);
        let mut m = 0;
        while m < 4 {
            let mut c = [1u8; 3];
            c[axis] = side;
            // (u, v) = (1, 0), (2, 1), (1, 2), (0, 1).
            let (u, v) = [(1u8, 0u8), (2, 1), (1, 2), (0, 1)][m];
            c[ua] = u;
            c[va] = v;
            out[f].1 |= 1 << local_point(c);
            m += 1;
        }
        f += 1;
    }
    out
};

/// Which non-corner points exist as mesh nodes on this octant (bit p set = point p exists).
/// Valid (1-irregular) patterns: any set of edge midpoints and face centres where a face
/// centre implies its face's four edge midpoints; never the cell centre.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct HangingPattern(pub u32);

impl HangingPattern {
    /// The eight corner bits (never part of a pattern; always nodes).
    pub const CORNERS: u32 =
        (1 << 0) | (1 << 2) | (1 << 6) | (1 << 8) | (1 << 18) | (1 << 20) | (1 << 24) | (1 << 26);

    /// The number of valid patterns: Σ over sets S of face centres of 2^(12 − |edges of S|).
    pub const VALID_COUNT: usize = 6210;

    #[inline]
    pub fn contains(self, p: LocalPoint) -> bool {
        p < 27 && self.0 & (1 << p) != 0
    }

    /// The in-plane pattern of one face.
    pub fn face_pattern(self, face: Face) -> FacePattern {
        FacePattern {
            midpoints: face.midpoints().map(|m| self.contains(m)),
            centre: self.contains(face.centre()),
        }
    }

    /// Checks that the pattern is 1-irregular; see [`TransitionError`].
    #[inline]
    pub fn validate(self) -> Result<(), TransitionError> {
        if self.0 >> 27 != 0 {
            return Err(TransitionError::OutOfRange { bits: self.0 });
        }
        if self.contains(CENTRE) {
            return Err(TransitionError::CellCentre);
        }
        if self.0 & Self::CORNERS != 0 {
            let point = (0..27u8)
                .find(|&p| self.contains(p) && middle_coordinates(p) == 0)
                .expect("a corner bit is set");
            return Err(TransitionError::Corner { point });
        }
        for (centre, midpoints) in FACE_MASKS {
            if self.0 & centre != 0 && self.0 & midpoints != midpoints {
                let missing = (0..27u8)
                    .find(|&m| midpoints & (1 << m) != 0 && !self.contains(m))
                    .expect("a midpoint is missing");
                return Err(TransitionError::FaceCentreWithoutMidpoint {
                    face_centre: centre.trailing_zeros() as LocalPoint,
                    midpoint: missing,
                });
            }
        }
        Ok(())
    }

    /// Every valid pattern, in increasing bit order.
    pub fn all_valid() -> Vec<HangingPattern> {
        let midpoints: Vec<LocalPoint> =
            (0..27u8).filter(|&p| middle_coordinates(p) == 1).collect();
        let mut out = Vec::with_capacity(Self::VALID_COUNT);
        for edge_set in 0u32..(1 << 12) {
            let mut edges = 0u32;
            for (i, &m) in midpoints.iter().enumerate() {
                if edge_set & (1 << i) != 0 {
                    edges |= 1 << m;
                }
            }
            // The faces whose four midpoints all exist may or may not have their centre.
            let eligible: Vec<Face> = Face::ALL
                .into_iter()
                .filter(|f| f.midpoints().iter().all(|&m| edges & (1 << m) != 0))
                .collect();
            for centre_set in 0u32..(1 << eligible.len()) {
                let mut bits = edges;
                for (i, f) in eligible.iter().enumerate() {
                    if centre_set & (1 << i) != 0 {
                        bits |= 1 << f.centre();
                    }
                }
                out.push(HangingPattern(bits));
            }
        }
        out.sort_unstable();
        out
    }
}

/// A pattern [`decompose`] refuses.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TransitionError {
    #[error("hanging pattern {bits:#x} has bits beyond the 27 lattice points")]
    OutOfRange { bits: u32 },
    #[error("hanging pattern contains the cell centre (13): the octant should have been split")]
    CellCentre,
    #[error(
        "hanging pattern contains corner point {point}; corners are always nodes, not hanging"
    )]
    Corner { point: LocalPoint },
    #[error(
        "face centre {face_centre} exists but edge midpoint {midpoint} of its face does not: not 1-irregular"
    )]
    FaceCentreWithoutMidpoint {
        face_centre: LocalPoint,
        midpoint: LocalPoint,
    },
}

/// One sub-cell of a template, nodes as local points in VTK order, positively oriented.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LocalCell {
    pub kind: CellKind,
    /// The first `kind.node_count()` are used.
    pub nodes: [LocalPoint; 8],
}

impl LocalCell {
    #[inline]
    pub fn nodes(&self) -> &[LocalPoint] {
        &self.nodes[..self.kind.node_count()]
    }
}

/// The conforming decomposition of an octant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decomposition {
    pub cells: &'static [LocalCell],
    /// The template needs a node at the cell centre (13).
    pub uses_centre: bool,
}

/// The conforming decomposition of an octant with this pattern. An empty pattern gives the one hexahedron.
/// May use the cell centre (13) as an extra node where no template without it exists.
///
/// O(1) (about 20 ns) after the first call, which builds the table of all
/// 6210 valid patterns from the orbits' templates in `chosen.rs` (7 ms on
/// 2 cores, 2026-12-18); thread-safe and deterministic.
pub fn decompose(pattern: HangingPattern) -> Result<Decomposition, TransitionError> {
    pattern.validate()?;
    let table = table();
    let entry = table.entries[dense_index(pattern)];
    debug_assert_ne!(entry, NO_ENTRY, "the table holds every valid pattern");
    let (start, len) = ((entry >> 8) as usize, ((entry >> 1) & 0x7f) as usize);
    Ok(Decomposition {
        cells: &table.cells[start..start + len],
        uses_centre: entry & 1 != 0,
    })
}

/// Per pattern: which rule gave its template and the template's quality.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemplateInfo {
    pub rule: build::Rule,
    pub quality: TemplateQuality,
}

/// The 18 points a valid pattern can hold (edge midpoints and face centres), in index order.
const HANGABLE: [LocalPoint; 18] = {
    let mut out = [0u8; 18];
    let (mut p, mut n) = (0u8, 0usize);
    while p < 27 {
        if matches!(middle_coordinates(p), 1 | 2) {
            out[n] = p;
            n += 1;
        }
        p += 1;
    }
    out
};

/// A valid pattern's bits compressed to 18 (a dense table index).
#[inline]
fn dense_index(pattern: HangingPattern) -> usize {
    let mut index = 0usize;
    for (i, &p) in HANGABLE.iter().enumerate() {
        index |= (((pattern.0 >> p) & 1) as usize) << i;
    }
    index
}

const NO_ENTRY: u32 = u32::MAX;

struct Table {
    /// Dense pattern index → first cell << 8 | cell count << 1 | uses the centre.
    entries: Vec<u32>,
    cells: Vec<LocalCell>,
    /// The orbit representatives in increasing order, and each one's
    /// template's rule and quality (shared by its orbit).
    representatives: Vec<HangingPattern>,
    orbit_info: Vec<TemplateInfo>,
}

fn table() -> &'static Table {
    static TABLE: OnceLock<Table> = OnceLock::new();
    TABLE.get_or_init(build_table)
}

/// Which rule produced the template for `pattern` and how good it is.
pub fn template_info(pattern: HangingPattern) -> Result<TemplateInfo, TransitionError> {
    pattern.validate()?;
    // The orbit's representative is its smallest pattern (see [`representatives`]).
    let representative = Symmetry::all()
        .map(|s| s.pattern(pattern))
        .min()
        .expect("48 symmetries");
    let table = table();
    let orbit = table
        .representatives
        .binary_search(&representative)
        .expect("every valid pattern's orbit has a representative");
    Ok(table.orbit_info[orbit])
}

/// The best verified template of the general rules alone (no search).
pub fn rules_template(pattern: HangingPattern) -> (build::Candidate, TemplateQuality) {
    build::candidates(pattern)
        .into_iter()
        .filter_map(|c| {
            let q = verify(pattern, &c.cells, c.uses_centre).ok()?;
            Some((c, q))
        })
        .min_by_key(|(c, q)| build::preference(c, q))
        .expect("the centre star always verifies")
}

/// The template for an orbit representative: the search's where
/// `searched.rs` has one (it holds exactly the orbits whose rules need the
/// centre, which a test keeps true; re-verified here, so a stale entry
/// costs quality, never conformity), else the rules' best.
fn best_template(pattern: HangingPattern) -> (build::Candidate, TemplateQuality) {
    if let Ok(i) = searched::SEARCHED.binary_search_by_key(&pattern.0, |e| e.0) {
        let cells: Vec<LocalCell> = searched::SEARCHED[i]
            .1
            .iter()
            .map(|&(kind, nodes)| LocalCell { kind, nodes })
            .collect();
        if let Ok(q) = verify(pattern, &cells, false) {
            let candidate = build::Candidate {
                rule: build::Rule::Search,
                cells,
                uses_centre: false,
            };
            return (candidate, q);
        }
    }
    rules_template(pattern)
}

/// The orbit representatives: the smallest pattern of each orbit, met
/// first in increasing order.
fn representatives(symmetries: &[Symmetry]) -> Vec<HangingPattern> {
    let mut covered = vec![false; 1 << HANGABLE.len()];
    let mut representatives = Vec::new();
    for pattern in HangingPattern::all_valid() {
        if covered[dense_index(pattern)] {
            continue;
        }
        representatives.push(pattern);
        for s in symmetries {
            covered[dense_index(s.pattern(pattern))] = true;
        }
    }
    representatives
}

/// Every representative's template as [`best_template`] chooses it now.
fn computed_templates(
    representatives: &[HangingPattern],
) -> Vec<(build::Candidate, TemplateQuality)> {
    // Not on rayon: this runs inside `OnceLock::get_or_init`, often on a
    // rayon worker (the octree decomposes leaves in parallel), and a
    // parallel iterator here would wait for workers that are themselves
    // blocked on this initialisation (a deadlock a test once hit). Plain
    // scoped threads share the work instead.
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, 8);
    // Interleaved, since the orbits' costs grow along the list.
    let mut slots: Vec<Option<(build::Candidate, TemplateQuality)>> =
        vec![None; representatives.len()];
    std::thread::scope(|scope| {
        let parts: Vec<_> = (0..threads)
            .map(|t| {
                scope.spawn(move || {
                    (t..representatives.len())
                        .step_by(threads)
                        .map(|i| (i, best_template(representatives[i])))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for part in parts {
            for (i, template) in part.join().expect("a template thread panicked") {
                slots[i] = Some(template);
            }
        }
    });
    slots
        .into_iter()
        .map(|t| t.expect("every orbit built"))
        .collect()
}

/// `chosen.rs`'s templates, if it holds exactly these representatives
/// (a test keeps it equal to [`computed_templates`]; were it stale in its
/// orbits, the table is computed instead).
fn precomputed_templates(
    representatives: &[HangingPattern],
) -> Option<Vec<(build::Candidate, TemplateQuality)>> {
    let table = chosen::CHOSEN;
    if table.len() != representatives.len()
        || table.iter().zip(representatives).any(|(c, r)| c.0 != r.0)
    {
        return None;
    }
    Some(
        table
            .iter()
            .map(
                |&(_, rule, uses_centre, min_scaled_jacobian, kind_counts, cells)| {
                    let candidate = build::Candidate {
                        rule,
                        cells: cells
                            .iter()
                            .map(|&(kind, nodes)| LocalCell { kind, nodes })
                            .collect(),
                        uses_centre,
                    };
                    let quality = TemplateQuality {
                        min_scaled_jacobian,
                        kind_counts,
                    };
                    (candidate, quality)
                },
            )
            .collect(),
    )
}

/// The source of `chosen.rs`: every orbit's template as the code chooses
/// it (`cargo run --release --example transition_table -- chosen`).
pub fn chosen_source() -> String {
    use std::fmt::Write;
    let symmetries: Vec<Symmetry> = Symmetry::all().collect();
    let representatives = representatives(&symmetries);
    let mut out = String::from(
        "//! Generated by `cargo run --release --example transition_table -- chosen`:\n\
         //! every orbit's template as `best_template` chooses it (the searched one\n\
         //! where `searched.rs` has one, else the best verified candidate of the\n\
         //! rules), with its rule and quality, so that a run need not verify the\n\
         //! candidates of every orbit as it starts (20-27 ms on 2 cores, 2026-12-18).\n\
         //! Do not edit: a test keeps it equal to what the code chooses.\n\n\
         use super::build::Rule;\n\
         use crate::mesh::CellKind::{self, *};\n\n\
         /// One cell: its kind and nodes (the first `kind.node_count()` used).\n\
         pub(super) type ChosenCell = (CellKind, [u8; 8]);\n\n\
         /// (orbit representative's pattern bits, rule, whether it uses the\n\
         /// centre, smallest scaled Jacobian, cells per kind, cells), in the\n\
         /// order of `super::representatives`.\n\
         #[rustfmt::skip]\n\
         #[allow(clippy::type_complexity)]\n\
         pub(super) const CHOSEN: &[(u32, Rule, bool, f64, [usize; 4], &[ChosenCell])] = &[\n",
    );
    for (pattern, (candidate, quality)) in representatives
        .iter()
        .zip(computed_templates(&representatives))
    {
        write!(
            out,
            "    ({:#09x}, Rule::{:?}, {}, {:?}, {:?}, &[",
            pattern.0,
            candidate.rule,
            candidate.uses_centre,
            quality.min_scaled_jacobian,
            quality.kind_counts
        )
        .unwrap();
        write_cells(&mut out, &candidate.cells);
        out.push_str("]),\n");
    }
    out.push_str("];\n");
    out
}

/// A template's cells as the generated tables write them: `(Kind, [nodes])`, comma-separated.
fn write_cells(out: &mut String, cells: &[LocalCell]) {
    use std::fmt::Write;
    for (i, c) in cells.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        write!(out, "({:?}, {:?})", c.kind, c.nodes).unwrap();
    }
}

fn build_table() -> Table {
    let symmetries: Vec<Symmetry> = Symmetry::all().collect();
    let representatives = representatives(&symmetries);
    let templates = precomputed_templates(&representatives)
        .unwrap_or_else(|| computed_templates(&representatives));
    let mut entries = vec![NO_ENTRY; 1 << HANGABLE.len()];
    let mut cells = Vec::new();
    for (&pattern, (candidate, _)) in representatives.iter().zip(&templates) {
        for s in &symmetries {
            let image = s.pattern(pattern);
            let slot = &mut entries[dense_index(image)];
            if *slot != NO_ENTRY {
                continue;
            }
            let start = cells.len() as u32;
            cells.extend(candidate.cells.iter().map(|c| s.cell(c)));
            *slot = start << 8 | (candidate.cells.len() as u32) << 1 | candidate.uses_centre as u32;
        }
    }
    let orbit_info = templates
        .iter()
        .map(|(candidate, quality)| TemplateInfo {
            rule: candidate.rule,
            quality: *quality,
        })
        .collect();
    Table {
        entries,
        cells,
        representatives,
        orbit_info,
    }
}

use super::face::split_in_plane;
use super::*;
use crate::mesh::{Cell, Point, VolumeMesh};
use crate::quality::jacobian::corner_determinants;
use std::collections::{BTreeMap, BTreeSet, HashMap};

fn bits(points: &[LocalPoint]) -> HangingPattern {
    HangingPattern(points.iter().fold(0, |acc, &p| acc | (1 << p)))
}

fn kind_mix(d: &Decomposition) -> [usize; 4] {
    let mut counts = [0; 4];
    for c in d.cells {
        counts[verify::kind_index(c.kind)] += 1;
    }
    counts
}

#[test]
fn there_are_6210_valid_patterns_and_the_enumeration_finds_each_once() {
    // Independent count: every subset of the 12 midpoints and 6 face centres, filtered by validate.
    let candidates: Vec<LocalPoint> = (0..27u8)
        .filter(|&p| matches!(middle_coordinates(p), 1 | 2))
        .collect();
    assert_eq!(candidates.len(), 18);
    let brute = (0u32..(1 << 18))
        .filter(|subset| {
            let pattern = HangingPattern(
                candidates
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| subset & (1 << i) != 0)
                    .fold(0, |acc, (_, &p)| acc | (1 << p)),
            );
            pattern.validate().is_ok()
        })
        .count();
    assert_eq!(brute, 6210);
    let all = HangingPattern::all_valid();
    assert_eq!(all.len(), HangingPattern::VALID_COUNT);
    let distinct: BTreeSet<u32> = all.iter().map(|p| p.0).collect();
    assert_eq!(distinct.len(), 6210);
    assert!(all.iter().all(|p| p.validate().is_ok()));
}

#[test]
fn invalid_patterns_get_typed_errors() {
    assert_eq!(
        decompose(HangingPattern(1 << CENTRE)),
        Err(TransitionError::CellCentre)
    );
    assert_eq!(
        decompose(HangingPattern(1 << 26)),
        Err(TransitionError::Corner { point: 26 })
    );
    assert_eq!(
        decompose(HangingPattern(1 << 27)),
        Err(TransitionError::OutOfRange { bits: 1 << 27 })
    );
    // Centre of the face z = 0 (point 4) with only three of its midpoints (1, 3, 5; 7 missing).
    assert_eq!(
        decompose(bits(&[4, 1, 3, 5])),
        Err(TransitionError::FaceCentreWithoutMidpoint {
            face_centre: 4,
            midpoint: 7
        })
    );
}

/// A face's facets as sorted in-plane (u, v) vertex lists.
type InPlaneFacets = BTreeSet<Vec<(u8, u8)>>;

/// The per-pattern findings the report quotes.
#[derive(Default, Debug)]
struct Census {
    without_centre: usize,
    kinds: [usize; 4],
    min_scaled_jacobian: f64,
    worst_pattern: u32,
    by_rule: BTreeMap<String, usize>,
    /// Templates whose worst cell is below 0.3, 0.4, 0.5.
    worst_below: [usize; 3],
    /// Mean scaled Jacobian over all cells of all templates.
    mean_cell_scaled_jacobian: f64,
}

#[test]
fn every_valid_pattern_tiles_the_octant_conformingly() {
    let mut census = Census {
        min_scaled_jacobian: f64::INFINITY,
        ..Default::default()
    };
    // (axis, in-plane pattern) → the in-plane facets seen on any face with that
    // axis, whichever side and whatever the rest of the octant: the contract.
    let mut seen: HashMap<(usize, FacePattern), InPlaneFacets> = HashMap::new();
    for pattern in HangingPattern::all_valid() {
        let d = decompose(pattern).unwrap();
        // (a), (b), (c), (d) through the full checker ...
        let quality = verify(pattern, d.cells, d.uses_centre)
            .unwrap_or_else(|e| panic!("pattern {:#x}: {e}", pattern.0));
        // ... and again here without it: (b) corner det J > 0 ...
        let mut volume = 0.0;
        let mut nodes = 0u32;
        for c in d.cells {
            let pts: Vec<Point> = c
                .nodes()
                .iter()
                .map(|&p| verify::reference_position(p))
                .collect();
            assert!(
                corner_determinants(c.kind, &pts).min() > 0.0,
                "{:#x}",
                pattern.0
            );
            // Positive cells of a tiling: volumes by decomposition into tetrahedra from node 0.
            volume += crate::transition::tests::volume(c.kind, &pts);
            for &n in c.nodes() {
                nodes |= 1 << n;
            }
        }
        assert!(
            (volume - 8.0).abs() < 1e-9,
            "{:#x}: volume {volume}",
            pattern.0
        );
        // ... (c) the nodes are exactly corners + pattern (+ centre when declared) ...
        let expected =
            pattern.0 | HangingPattern::CORNERS | if d.uses_centre { 1 << CENTRE } else { 0 };
        assert_eq!(nodes, expected, "{:#x}", pattern.0);
        // ... (d) faces at 0 and 2 split by one function of (axis, in-plane pattern).
        let mut uses: HashMap<Vec<LocalPoint>, usize> = HashMap::new();
        for c in d.cells {
            for f in c.kind.faces() {
                let mut key: Vec<LocalPoint> = f.iter().map(|&i| c.nodes()[i]).collect();
                key.sort_unstable();
                *uses.entry(key).or_default() += 1;
            }
        }
        for face in Face::ALL {
            let (ua, va) = face.in_plane_axes();
            let facets: BTreeSet<Vec<(u8, u8)>> = uses
                .iter()
                .filter(|(k, &n)| {
                    n == 1 && k.iter().all(|&p| local_coords(p)[face.axis] == face.side)
                })
                .map(|(k, _)| {
                    let mut uv: Vec<(u8, u8)> = k
                        .iter()
                        .map(|&p| (local_coords(p)[ua], local_coords(p)[va]))
                        .collect();
                    uv.sort();
                    uv
                })
                .collect();
            let fp = pattern.face_pattern(face);
            let prior = seen
                .entry((face.axis, fp))
                .or_insert_with(|| facets.clone());
            assert_eq!(*prior, facets, "{:#x} face {face:?}", pattern.0);
            if fp.is_empty() {
                assert_eq!(facets.len(), 1, "an unrefined face stays one quadrilateral");
                assert_eq!(facets.iter().next().unwrap().len(), 4);
            }
            if fp.centre {
                assert_eq!(facets.len(), 4);
                assert!(
                    facets.iter().all(|f| f.len() == 4),
                    "four quarter quadrilaterals"
                );
            }
            let canonical: BTreeSet<Vec<(u8, u8)>> = split_in_plane(fp)
                .unwrap()
                .into_iter()
                .map(|mut p| {
                    p.sort();
                    p
                })
                .collect();
            assert_eq!(canonical, facets);
        }
        if !d.uses_centre {
            census.without_centre += 1;
        }
        for (k, n) in kind_mix(&d).into_iter().enumerate() {
            census.kinds[k] += n;
        }
        if quality.min_scaled_jacobian < census.min_scaled_jacobian {
            census.min_scaled_jacobian = quality.min_scaled_jacobian;
            census.worst_pattern = pattern.0;
        }
        for (slot, limit) in [0.3, 0.4, 0.5].into_iter().enumerate() {
            if quality.min_scaled_jacobian < limit {
                census.worst_below[slot] += 1;
            }
        }
        for c in d.cells {
            let pts: Vec<Point> = c
                .nodes()
                .iter()
                .map(|&p| verify::reference_position(p))
                .collect();
            census.mean_cell_scaled_jacobian +=
                crate::quality::scaled_jacobian::scaled_jacobian(c.kind, &pts);
        }
        let info = template_info(pattern).unwrap();
        *census
            .by_rule
            .entry(format!("{:?}", info.rule))
            .or_default() += 1;
    }
    census.mean_cell_scaled_jacobian /= census.kinds.iter().sum::<usize>() as f64;
    // Every (axis, in-plane pattern) of the 17 valid face patterns occurs.
    assert_eq!(seen.len(), 3 * 17);
    eprintln!("transition census: {census:?}");
    // The quality floor holds everywhere (the centre star's worst is 0.365),
    // and the search leaves the centre node to under a quarter of the patterns.
    assert!(
        census.min_scaled_jacobian >= build::QUALITY_FLOOR,
        "{census:?}"
    );
    assert!(census.without_centre >= 4800, "{census:?}");
}

/// The volume of a cell with planar faces, split into tetrahedra from node 0
/// through its face triangles (independent of the checker's divergence sum).
fn volume(kind: CellKind, pts: &[Point]) -> f64 {
    let o = pts[0];
    kind.faces()
        .iter()
        .filter(|f| !f.contains(&0))
        .map(|f| {
            (1..f.len() - 1)
                .map(|i| (pts[f[0]] - o).dot(&(pts[f[i]] - o).cross(&(pts[f[i + 1]] - o))) / 6.0)
                .sum::<f64>()
        })
        .sum()
}

#[test]
fn the_thesis_figures_one_and_two_bisected_edges_need_no_new_node() {
    // Figure 3.17: one bisected edge (point 1, the midpoint of the x edge at y = z = 0).
    let one = decompose(bits(&[1])).unwrap();
    assert!(!one.uses_centre);
    assert_eq!(kind_mix(&one), [0, 4, 0, 0], "four pyramids");
    // Figure 3.18: two bisected edges, the x edges at (y, z) = (0, 0) and (2, 2): six
    // tetrahedra and two pyramids.
    let two = decompose(bits(&[1, 25])).unwrap();
    assert!(!two.uses_centre);
    assert_eq!(kind_mix(&two), [6, 2, 0, 0]);
    // Two parallel edges of one face sweep into three prisms.
    let parallel = decompose(bits(&[1, 7])).unwrap();
    assert!(!parallel.uses_centre);
    assert_eq!(kind_mix(&parallel), [0, 0, 3, 0]);
}

#[test]
fn a_refined_face_needs_no_new_node() {
    // The face z = 0 with its centre (4) and midpoints (1, 3, 5, 7).
    let face = decompose(bits(&[1, 3, 4, 5, 7])).unwrap();
    assert!(!face.uses_centre);
    assert_eq!(
        kind_mix(&face),
        [4, 5, 0, 0],
        "five pyramids and four tetrahedra"
    );
    // Opposite faces refined: four hexahedra swept between them.
    let both = decompose(bits(&[1, 3, 4, 5, 7, 19, 21, 22, 23, 25])).unwrap();
    assert!(!both.uses_centre);
    assert_eq!(kind_mix(&both), [0, 0, 0, 4]);
}

#[test]
fn decomposition_is_the_same_from_every_thread() {
    use rayon::prelude::*;
    let all = HangingPattern::all_valid();
    let parallel: Vec<Vec<LocalCell>> = all
        .par_iter()
        .map(|&p| decompose(p).unwrap().cells.to_vec())
        .collect();
    for (p, cells) in all.iter().zip(&parallel) {
        assert_eq!(decompose(*p).unwrap().cells, cells.as_slice());
    }
}

/// An octant placed in a global lattice: its local point (i, j, k) sits at
/// `origin + scale·(i, j, k)`.
struct Placed {
    origin: [i64; 3],
    scale: i64,
    pattern: HangingPattern,
}

/// Glues the octants' templates into one mesh over shared integer positions
/// and checks it is conforming: no face used more than twice, every face used
/// once on the outer box, volumes summing to the box.
fn glue_and_check(octants: &[Placed], box_min: [i64; 3], box_max: [i64; 3]) {
    let mut ids: HashMap<[i64; 3], u32> = HashMap::new();
    let mut points = Vec::new();
    let mut cells = Vec::new();
    let mut id = |g: [i64; 3], points: &mut Vec<Point>| {
        *ids.entry(g).or_insert_with(|| {
            points.push(Point::new(g[0] as f64, g[1] as f64, g[2] as f64));
            (points.len() - 1) as u32
        })
    };
    for o in octants {
        let d = decompose(o.pattern).unwrap();
        for c in d.cells {
            let nodes: Vec<u32> = c
                .nodes()
                .iter()
                .map(|&p| {
                    let l = local_coords(p);
                    let g = [0, 1, 2].map(|a| o.origin[a] + o.scale * l[a] as i64);
                    id(g, &mut points)
                })
                .collect();
            cells.push(Cell::new(c.kind, &nodes).unwrap());
        }
    }
    let mesh = VolumeMesh::new(points, cells);
    mesh.check_topology().unwrap();
    let on_box = |node: u32| {
        let p = mesh.points[node as usize];
        (0..3).any(|a| p[a] == box_min[a] as f64 || p[a] == box_max[a] as f64)
    };
    for (key, uses) in mesh.face_use() {
        let nodes = &key.0[..key.1 as usize];
        assert!(uses <= 2, "face {nodes:?} used {uses} times");
        if uses == 1 {
            // Once-used faces must lie in one plane of the box, not inside it.
            let inside_plane = (0..3).any(|a| {
                [box_min[a], box_max[a]].iter().any(|&v| {
                    nodes
                        .iter()
                        .all(|&n| mesh.points[n as usize][a] == v as f64)
                })
            });
            assert!(
                inside_plane && nodes.iter().all(|&n| on_box(n)),
                "face {nodes:?} used once inside the glued box: not conforming"
            );
        }
    }
    let total: f64 = mesh
        .cells
        .iter()
        .map(|c| {
            let cp = mesh.cell_points(c);
            volume(c.kind, cp.points())
        })
        .sum();
    let expected: i64 = (0..3).map(|a| box_max[a] - box_min[a]).product();
    assert!(
        (total - expected as f64).abs() < 1e-9,
        "{total} vs {expected}"
    );
}

/// A small deterministic generator (splitmix64) for the random pairs.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn pattern(&mut self, all: &[HangingPattern]) -> HangingPattern {
        all[(self.next() % all.len() as u64) as usize]
    }
}

/// The points of `pattern` on `face` as in-plane bits (u + 3v).
fn face_points(pattern: HangingPattern, face: Face) -> u32 {
    let mut out = 0;
    for u in 0..3u8 {
        for v in 0..3u8 {
            if pattern.contains(face.point(u, v)) {
                out |= 1 << (u + 3 * v);
            }
        }
    }
    out
}

/// `pattern` with the in-plane points `in_plane` (u + 3v) added on `face`.
fn with_face_points(pattern: HangingPattern, face: Face, in_plane: u32) -> HangingPattern {
    let mut bits = pattern.0;
    for u in 0..3u8 {
        for v in 0..3u8 {
            if in_plane & (1 << (u + 3 * v)) != 0 {
                bits |= 1 << face.point(u, v);
            }
        }
    }
    HangingPattern(bits)
}

#[test]
fn random_same_level_neighbours_glue_conformingly() {
    let all = HangingPattern::all_valid();
    let mut rng = Rng(0x5EED);
    for trial in 0..3000 {
        let axis = trial % 3;
        let (a, b) = (rng.pattern(&all), rng.pattern(&all));
        // A's face at 2 is B's face at 0: give both the union of what either
        // carries there (adding a face's points keeps a pattern valid).
        let a_face = Face { axis, side: 2 };
        let b_face = Face { axis, side: 0 };
        let shared = face_points(a, a_face) | face_points(b, b_face);
        let a = with_face_points(a, a_face, shared);
        let b = with_face_points(b, b_face, shared);
        assert!(a.validate().is_ok() && b.validate().is_ok());
        let mut origin_b = [0i64; 3];
        origin_b[axis] = 2;
        let mut box_max = [2i64; 3];
        box_max[axis] = 4;
        glue_and_check(
            &[
                Placed {
                    origin: [0; 3],
                    scale: 1,
                    pattern: a,
                },
                Placed {
                    origin: origin_b,
                    scale: 1,
                    pattern: b,
                },
            ],
            [0; 3],
            box_max,
        );
    }
}

#[test]
fn random_coarse_fine_neighbours_glue_conformingly() {
    // A coarse octant (side 4) whose face at 2 along `axis` is refined, next to
    // the four finer octants (side 2) covering that face; the fine octants'
    // faces on the coarse face carry nothing (quarter points cannot exist).
    let all = HangingPattern::all_valid();
    let mut rng = Rng(0xC0A25E);
    for trial in 0..1500 {
        let axis = trial % 3;
        let coarse_face = Face { axis, side: 2 };
        let mut coarse = rng.pattern(&all).0 | (1 << coarse_face.centre());
        for m in coarse_face.midpoints() {
            coarse |= 1 << m;
        }
        let coarse = HangingPattern(coarse);
        assert!(coarse.validate().is_ok());
        let mut octants = vec![Placed {
            origin: [0; 3],
            scale: 2,
            pattern: coarse,
        }];
        let (ua, va) = coarse_face.in_plane_axes();
        for (du, dv) in [(0, 0), (2, 0), (0, 2), (2, 2)] {
            let fine_face = Face { axis, side: 0 };
            // Draw until the fine pattern leaves its face on the coarse side bare.
            let fine = loop {
                let p = rng.pattern(&all);
                let on_face =
                    (0..27u8).any(|q| p.contains(q) && local_coords(q)[fine_face.axis] == 0);
                if !on_face {
                    break p;
                }
            };
            let mut origin = [0i64; 3];
            origin[axis] = 4;
            origin[ua] = du;
            origin[va] = dv;
            octants.push(Placed {
                origin,
                scale: 1,
                pattern: fine,
            });
        }
        // The fine octants' mutual faces must agree too: give each pair of
        // neighbours the union of what they carry on their shared face.
        harmonise_fine_neighbours(&mut octants[1..], axis);
        let mut box_max = [4i64; 3];
        box_max[axis] = 6;
        glue_and_check(&octants, [0; 3], box_max);
    }
}

/// Makes the shared faces of the fine octants (a 2×2 layer) carry the same
/// points on both sides, by adding to each side what the other has.
fn harmonise_fine_neighbours(fine: &mut [Placed], axis: usize) {
    // An edge along `axis` is shared by four octants through two faces each:
    // two passes carry a midpoint around the 2×2 layer.
    let n = fine.len();
    for i in (0..2).flat_map(|_| 0..n) {
        for j in 0..fine.len() {
            let differ: Vec<usize> = (0..3)
                .filter(|&a| fine[i].origin[a] != fine[j].origin[a])
                .collect();
            if differ.len() != 1 || differ[0] == axis {
                continue;
            }
            let a = differ[0];
            if fine[j].origin[a] != fine[i].origin[a] + 2 {
                continue;
            }
            let (fi, fj) = (Face { axis: a, side: 2 }, Face { axis: a, side: 0 });
            let shared = face_points(fine[i].pattern, fi) | face_points(fine[j].pattern, fj);
            fine[i].pattern = with_face_points(fine[i].pattern, fi, shared);
            fine[j].pattern = with_face_points(fine[j].pattern, fj, shared);
        }
    }
    for f in fine.iter() {
        assert!(f.pattern.validate().is_ok());
        // Nothing on the face against the coarse octant: the draws left it bare
        // and the unions only copy points with the same coordinate along `axis`.
        assert_eq!(face_points(f.pattern, Face { axis, side: 0 }), 0);
    }
}

#[test]
fn the_precomputed_search_table_is_what_the_search_gives() {
    // Reproducibility of `searched.rs` (and the search's determinism).
    assert_eq!(search::table_source(), include_str!("searched.rs"));
}

#[test]
fn the_precomputed_templates_are_what_the_code_chooses() {
    // `chosen.rs` is the table a run uses; it must be what the rules and
    // `searched.rs` give today (regenerate it when either changes).
    assert_eq!(super::chosen_source(), include_str!("chosen.rs"));
}

#[test]
fn the_validation_masks_are_the_faces_points() {
    for (face, (centre, midpoints)) in Face::ALL.into_iter().zip(FACE_MASKS) {
        assert_eq!(centre, 1 << face.centre());
        assert_eq!(
            midpoints,
            face.midpoints().iter().fold(0, |m, &p| m | (1 << p))
        );
    }
}

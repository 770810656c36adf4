//! Surface-feature refinement: leaves meeting Ω_s are split where a leaf of
//! their size cannot represent the surface, before the RoI refinement.
//!
//! This stage is our addition to the thesis' algorithm 4. The thesis refines
//! only the RoI (3.3.4) over a uniform background, and its surface
//! representation is its admitted weak point (4.3.2): once boundary nodes are
//! moved onto Ω_s, a boundary cell can only follow the surface as a facet
//! between its nodes, so wherever the surface folds within one cell (the
//! cortex's sulci are much finer than the background cells) the fitted
//! boundary bridges the fold. The distance it misses by is bounded by how far
//! the surface inside the cell departs from a plane; that is the geometric
//! error measured here, per leaf and in model units (mm):
//!
//!   error(leaf) = max over the surface clipped to the leaf of the distance
//!                 to its area-weighted least-squares plane.
//!
//! A fold whose two banks both cross the leaf (a sulcus narrower than the
//! leaf) counts too: the plane lies between the banks, at half the gap from
//! each. Leaves are split largest error first: every leaf whose error exceeds
//! a threshold τ is split, recursively, with the surface leaves around it
//! (see [`with_surface_neighbours`] for why), and τ is the smallest value whose
//! balanced tree keeps the stage's share of the budget, found by a search
//! where every trial balances and counts the final nodes exactly (as the RoI
//! stage's prefix search does), so the budget stays a hard maximum. The
//! search interpolates between its bracket's counts rather than bisecting,
//! never cuts through a group of equal errors, and does not build the
//! every-leaf-due tree when its first splits alone would pass the cap (see
//! [`refine_surface`]). A leaf is
//! never split below [`FINEST_LEAF_LEVEL`], nor once its error is below
//! [`RELATIVE_TOLERANCE`] of its side or [`ABSOLUTE_TOLERANCE`] of the
//! domain's diagonal, so a smooth surface (a sphere over a fine enough
//! background) spends nothing.

use super::balance::balance;
use super::lattice::{KeyMap, Octant};
use super::refine::{evaluate, CentreRule, State, FINEST_LEAF_LEVEL, MIN_NEW_NODES_PER_SPLIT};
use super::tree::{Class, Domain, LeafInfo, Tree};
use crate::octree::OctreeError;
use crate::run::Progress;
use crate::surface::bvh::{Aabb, Bvh};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

type V3 = Vector3<f64>;

/// A leaf whose surface departs from a plane by less than this share of its
/// longest side is flat enough: its fitted facets follow the surface within
/// a twentieth of the cell size.
pub const RELATIVE_TOLERANCE: f64 = 0.05;
/// The error of a leaf crossed by two facing sheets of equal area, as a share
/// of its side (see [`surface_error`]).
pub const FOLD_WEIGHT: f64 = 0.5;
/// An absolute floor on the error worth a split, as a share of the diagonal
/// of the octree's root box (well below the 1% Hausdorff target of issue 4).
pub const ABSOLUTE_TOLERANCE: f64 = 1e-3;

/// The most trials the threshold search makes (each one balances and counts).
const MAX_TRIALS: usize = 8;

/// A split base leaf's nodes, with its recursion and balance, before a trial
/// measures them (cortex at 3.6k nodes: 12–16).
const NODES_PER_SURFACE_SPLIT: f64 = 12.0;

/// Two thresholds within this ratio are one for the search: it stops when
/// its bracket is that narrow, and tries nothing nearer either end.
const BRACKET_RATIO: f64 = 1.02;

/// What the surface stage did.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceFigures {
    /// Leaves the stage split (balancing's splits not counted).
    pub leaves_split: usize,
    /// Final nodes the stage added to the background mesh.
    pub nodes_added: usize,
    /// The largest surface error of a leaf before the stage (model units).
    pub error_before: f64,
    /// The largest surface error of a leaf after it (model units).
    pub error_after: f64,
    /// Balanced trees counted by the search.
    pub trials: usize,
    /// Leaves the thin-part stage split before it.
    pub thin_splits: usize,
}

/// The surface error of the part of Ω_s inside `bx` (see the module doc).
/// 0 when the surface meets the box in no area.
pub fn surface_error(surface: &Bvh, bx: &Aabb) -> f64 {
    surface_error_around(surface, bx, bx)
}

/// [`surface_error`] with the deviation from the plane measured over
/// `around` (a box containing `bx`) and the fold over `bx` alone: the
/// facing sheets of a sulcus beside a leaf are not a fold in it.
pub fn surface_error_around(surface: &Bvh, bx: &Aabb, around: &Aabb) -> f64 {
    let (deviation, fold) = plane_deviation(surface, bx);
    if around == bx {
        return deviation.max(fold);
    }
    plane_deviation(surface, around).0.max(fold)
}

/// Over the part of Ω_s inside `bx`: the largest distance from its
/// area-weighted least-squares plane, and the fold term (facing sheets).
fn plane_deviation(surface: &Bvh, bx: &Aabb) -> (f64, f64) {
    let centre = bx.centre();
    let side = (bx.max - bx.min).max();
    let mut area = 0.0;
    let mut first = V3::zeros();
    let mut second = Matrix3::zeros();
    SCRATCH.with(|scratch| {
        let (vertices, facets) = &mut *scratch.borrow_mut();
        vertices.clear();
        facets.clear();
        surface.sample_in_box(bx, side / ERROR_DETAIL, |tri| {
            // Coordinates relative to the box centre keep the moments well conditioned.
            let whole;
            let mut clipped;
            let p: &[V3] = if inside_box(tri, bx) {
                // Its own clip (most of a leaf's sampled triangles).
                whole = tri.map(|v| v - centre);
                &whole
            } else {
                clipped = clip_to_box(tri, bx);
                if clipped.len < 3 {
                    return;
                }
                for v in &mut clipped.vertices[..clipped.len] {
                    *v -= centre;
                }
                clipped.as_slice()
            };
            let mut polygon_area = 0.0;
            for k in 1..p.len() - 1 {
                let (a, b, c) = (p[0], p[k], p[k + 1]);
                let t = 0.5 * (b - a).cross(&(c - a)).norm();
                let s = a + b + c;
                polygon_area += t;
                first += s * (t / 3.0);
                // ∫ x xᵀ dA over a triangle = A/12 · (Σ vᵢvᵢᵀ + s sᵀ).
                second +=
                    (a * a.transpose() + b * b.transpose() + c * c.transpose() + s * s.transpose())
                        * (t / 12.0);
            }
            area += polygon_area;
            let normal = (tri[1] - tri[0]).cross(&(tri[2] - tri[0]));
            facets.push((polygon_area, normal.normalize()));
            vertices.extend_from_slice(p);
        });
        deviation_and_fold(area, first, second, vertices, facets, side)
    })
}

/// Clipped polygon vertices, and facets as (area, unit normal).
type Scratch = (Vec<V3>, Vec<(f64, V3)>);

thread_local! {
    /// [`plane_deviation`]'s clipped vertices and facets, kept between calls:
    /// it runs for every surface leaf, and a fresh buffer each time cost
    /// more than the geometry at high face counts.
    static SCRATCH: std::cell::RefCell<Scratch> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// The deviation and fold of [`plane_deviation`] from the clipped surface's
/// moments (area, ∫x, ∫xxᵀ about the box centre), its polygons' vertices
/// (relative to the centre) and its facets (area, unit normal).
fn deviation_and_fold(
    area: f64,
    first: V3,
    second: Matrix3<f64>,
    vertices: &[V3],
    facets: &[(f64, V3)],
    side: f64,
) -> (f64, f64) {
    if area <= 1e-24 * side * side {
        return (0.0, 0.0);
    }
    let mean = first / area;
    let covariance = second / area - mean * mean.transpose();
    let eigen = covariance.symmetric_eigen();
    let (smallest, _) = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .expect("three eigenvalues");
    let normal = eigen.eigenvectors.column(smallest).into_owned();
    // A convex polygon's farthest point from a plane is one of its vertices.
    let deviation = vertices
        .iter()
        .map(|v| (v - mean).dot(&normal).abs())
        .fold(0.0, f64::max);
    // Facing sheets: the surface crosses the leaf twice with opposite
    // orientations (both banks of a sulcus narrower than the leaf, or both
    // sides of a thin part). Projected nodes cannot open the gap between the
    // banks, so the fitted boundary misses the surface there by up to the
    // leaf's size, however close to parallel the banks are.
    let facing: f64 = facets
        .iter()
        .filter(|(_, n)| n.dot(&normal) < 0.0)
        .map(|(a, _)| a)
        .sum();
    let fold = FOLD_WEIGHT * side * (2.0 * facing.min(area - facing) / area);
    (deviation, fold)
}

/// A convex polygon of at most 9 vertices: a triangle clipped by six planes
/// gains at most one vertex per plane. Fixed storage: the error of a leaf
/// clips tens of triangles, and it is computed for every surface leaf.
#[derive(Clone, Copy)]
struct Polygon {
    vertices: [V3; 9],
    len: usize,
}

impl Polygon {
    fn as_slice(&self) -> &[V3] {
        &self.vertices[..self.len]
    }
}

/// The triangle clipped to the closed box (Sutherland–Hodgman against the six
/// face planes): a convex polygon of at most 9 vertices, empty when it misses.
fn clip_to_box(tri: &[V3; 3], bx: &Aabb) -> Polygon {
    let mut polygon = Polygon {
        vertices: [V3::zeros(); 9],
        len: 3,
    };
    polygon.vertices[..3].copy_from_slice(tri);
    let mut spare = Polygon {
        vertices: [V3::zeros(); 9],
        len: 0,
    };
    // Each plane reads one polygon and writes the other; swapping the
    // references, not the 9-vertex arrays, between planes.
    let (mut from, mut to) = (&mut polygon, &mut spare);
    for axis in 0..3 {
        for (bound, keep_below) in [(bx.min[axis], false), (bx.max[axis], true)] {
            if from.len == 0 {
                return *from;
            }
            to.len = 0;
            let inside = |v: &V3| {
                if keep_below {
                    v[axis] <= bound
                } else {
                    v[axis] >= bound
                }
            };
            let n = from.len;
            for i in 0..n {
                let a = from.vertices[i];
                let b = from.vertices[(i + 1) % n];
                let (ia, ib) = (inside(&a), inside(&b));
                if ia {
                    to.vertices[to.len] = a;
                    to.len += 1;
                }
                if ia != ib {
                    let t = (bound - a[axis]) / (b[axis] - a[axis]);
                    let mut x = a + (b - a) * t;
                    x[axis] = bound;
                    to.vertices[to.len] = x;
                    to.len += 1;
                }
            }
            std::mem::swap(&mut from, &mut to);
        }
    }
    *from
}

/// Whether the triangle lies in the closed box.
#[inline]
fn inside_box(tri: &[V3; 3], bx: &Aabb) -> bool {
    tri.iter()
        .all(|v| (0..3).all(|k| v[k] >= bx.min[k] && v[k] <= bx.max[k]))
}

/// What the refinement aims at besides the budget: the surface stages (see
/// the module doc) and the order of the RoI stage ([`RefinePlan::roi_order`]).
#[derive(Clone, Debug, PartialEq)]
pub struct RefinePlan {
    /// Split surface leaves until each is at most [`THICKNESS_PER_CELL`] of
    /// the wall of Ω behind its triangles (a plate, a tube, a protrusion):
    /// part of the coarsest faithful mesh, so not capped by a share.
    pub thin_parts: bool,
    /// The share of the budget (in [0, 1]) the flatness stage may add (0: off).
    pub share: f64,
    /// The surface error allowed far from every RoI, in model units: the
    /// flatness stage stops where every leaf is within it (tighter near a RoI,
    /// see [`leaf_tolerance`]) and uses less than its share when it can.
    /// `None`: no tolerance, the stage uses its whole share.
    pub tolerance: Option<f64>,
    /// The RoI stage's order: the rim's lag and the surface leaves first
    /// (the thesis' order by default).
    pub roi_order: super::refine::RoiOrder,
    /// Points of Ω_s a mesh of an earlier plan missed, each with the leaf
    /// side it needs there: the thin-part stage splits the surface leaves
    /// holding them until they are that small (the pipeline's layered
    /// budget search fills it).
    pub resolve: Option<std::sync::Arc<Vec<(crate::mesh::Point, f64)>>>,
}

impl RefinePlan {
    /// No surface stage at all (the thesis' octree).
    pub const OFF: RefinePlan = RefinePlan {
        thin_parts: false,
        share: 0.0,
        tolerance: None,
        roi_order: super::refine::RoiOrder {
            rim_lag: 0,
            surface_first: false,
        },
        resolve: None,
    };

    /// The flatness stage with a share of the budget and no tolerance.
    pub fn share(share: f64) -> RefinePlan {
        RefinePlan {
            share,
            ..RefinePlan::OFF
        }
    }
}

/// A surface leaf is split until its longest side is at most this share of
/// the thickness of Ω behind it, so that the part holds a layer of cells
/// whose nodes all keep their distance from Ω_s (the core the fitting
/// stage's buffer layer keeps): a plate three cells thick has one such layer whatever
/// its position against the lattice.
pub const THICKNESS_PER_CELL: f64 = 1.0 / 3.0;

/// With a tolerance, a leaf's error is measured over its box grown by this
/// share of its size on every side (see [`Errors::fill`]). Measured on a
/// sphere at 20k nodes: the fitted boundary missed it by 2.2% of the
/// diagonal with the leaf's own box, 0.21% with the doubled one.
const NEIGHBOURHOOD_PAD: f64 = 0.5;

/// Near a RoI the tolerance is this share of the far one ...
pub const NEAR_ROI_TOLERANCE: f64 = 0.25;
/// ... rising linearly to the far one over this share of the domain's diagonal.
pub const ROI_TOLERANCE_FALLOFF: f64 = 0.15;

/// The surface error allowed in leaf `o` when `far` is allowed away from
/// every RoI: [`NEAR_ROI_TOLERANCE`] of it in a leaf meeting a RoI or its
/// box, rising linearly with the distance to the nearest RoI's box to `far`
/// at [`ROI_TOLERANCE_FALLOFF`] of the diagonal.
pub fn leaf_tolerance(domain: &Domain, o: &Octant, far: f64) -> f64 {
    if domain.rois.is_empty() {
        return far;
    }
    let bx = domain.lattice.bounds(o);
    let centre = bx.centre();
    let distance = domain
        .rois
        .iter()
        .map(|r| r.bounds().distance_squared(&centre).sqrt())
        .fold(f64::INFINITY, f64::min);
    let falloff = ROI_TOLERANCE_FALLOFF * domain.lattice.extent.norm();
    let t = (distance / falloff).clamp(0.0, 1.0);
    far * (NEAR_ROI_TOLERANCE + (1.0 - NEAR_ROI_TOLERANCE) * t)
}

/// Per-octant surface errors, computed once and kept across the trials.
struct Errors<'d, 'a> {
    domain: &'d Domain<'a>,
    known: KeyMap<f64>,
    absolute: f64,
    tolerance: Option<f64>,
}

impl<'d, 'a> Errors<'d, 'a> {
    fn new(domain: &'d Domain<'a>, tolerance: Option<f64>) -> Self {
        Errors {
            domain,
            known: KeyMap::default(),
            absolute: ABSOLUTE_TOLERANCE * domain.lattice.extent.norm(),
            tolerance,
        }
    }

    /// Computes (in parallel) the errors of the surface leaves not yet known.
    fn fill(&mut self, leaves: &[(Octant, LeafInfo)]) {
        let missing: Vec<Octant> = leaves
            .iter()
            .filter(|(o, i)| i.class == Class::Surface && !self.known.contains_key(&o.key()))
            .map(|(o, _)| *o)
            .collect();
        let computed: Vec<(u64, f64)> = missing
            .par_iter()
            .map(|o| {
                let bx = self.domain.lattice.bounds(o);
                let mut around = bx;
                if self.tolerance.is_some() {
                    // A layered mesh's boundary faces span about two
                    // leaves (the core's boundary lies a leaf inside, and
                    // projection spreads it): the deviation that matters
                    // is over the leaf with half a leaf around it.
                    let pad = (bx.max - bx.min) * NEIGHBOURHOOD_PAD;
                    around.min -= pad;
                    around.max += pad;
                }
                (
                    o.key(),
                    surface_error_around(self.domain.surface, &bx, &around),
                )
            })
            .collect();
        self.known.extend(computed);
    }

    fn get(&self, o: &Octant) -> f64 {
        self.known.get(&o.key()).copied().unwrap_or(0.0)
    }

    /// What a split of this leaf would address, 0 when nothing: without a
    /// tolerance its error when above both floors; with one, the error over
    /// the leaf's tolerance (a split is due above 1).
    fn excess(&self, o: &Octant, info: &LeafInfo) -> f64 {
        if info.class != Class::Surface || o.level >= FINEST_LEAF_LEVEL {
            return 0.0;
        }
        let error = self.get(o);
        let side = self.domain.lattice.octant_extent(o.level).max();
        if error <= self.absolute || error <= RELATIVE_TOLERANCE * side {
            return 0.0;
        }
        match self.tolerance {
            None => error,
            Some(far) => error / leaf_tolerance(self.domain, o, far),
        }
    }

    /// The threshold that splits every leaf due for it, and the lowest the
    /// search goes towards.
    fn floor(&self) -> (f64, f64) {
        match self.tolerance {
            None => (0.0, 0.5 * self.absolute),
            Some(_) => (1.0, 1.0),
        }
    }

    fn largest(&mut self, tree: &Tree) -> f64 {
        let leaves = tree.leaves();
        self.fill(&leaves);
        leaves
            .iter()
            .filter(|(_, i)| i.class == Class::Surface)
            .map(|(o, _)| self.get(o))
            .fold(0.0, f64::max)
    }
}

/// The triangles of a leaf whose wall thickness is sampled (see
/// [`Bvh::thinnest_wall_in_box`]).
const WALL_SAMPLES: usize = 16;

/// The surface error takes every triangle of a leaf down to patches of a
/// this-many-th of its side, one per patch below that (see
/// [`Bvh::sample_in_box`]): the error costs the same for 6k triangles as for
/// 400k, and midpoint subdivision leaves it as it was.
const ERROR_DETAIL: f64 = 4.0;

/// Per-octant thickness of Ω behind its triangles (the least
/// [`Bvh::thinnest_wall_in_box`] of the triangles meeting it), cached.
struct Thickness<'d, 'a> {
    domain: &'d Domain<'a>,
    known: KeyMap<f64>,
    /// The points to resolve, sorted by x: a leaf looks only at those in
    /// its slab of x (thousands of points against tens of thousands of leaves).
    resolve: Vec<(crate::mesh::Point, f64)>,
}

impl<'d, 'a> Thickness<'d, 'a> {
    fn new(domain: &'d Domain<'a>, resolve: &[(crate::mesh::Point, f64)]) -> Self {
        let mut resolve = resolve.to_vec();
        resolve.sort_by(|a, b| a.0.x.total_cmp(&b.0.x));
        Thickness {
            domain,
            known: KeyMap::default(),
            resolve,
        }
    }

    /// Does a point to resolve lie in the (closed) box of `o` and need it smaller?
    fn must_resolve(&self, o: &Octant, side: f64) -> bool {
        if self.resolve.is_empty() {
            return false;
        }
        let bx = self.domain.lattice.bounds(o);
        let first = self.resolve.partition_point(|(p, _)| p.x < bx.min.x);
        self.resolve[first..]
            .iter()
            .take_while(|(p, _)| p.x <= bx.max.x)
            .any(|(p, needed)| {
                side > *needed && (1..3).all(|a| bx.min[a] <= p[a] && p[a] <= bx.max[a])
            })
    }

    /// The surface leaves among `leaves` thicker than [`THICKNESS_PER_CELL`]
    /// of their wall, that can still be split.
    fn too_coarse(&mut self, leaves: &[(Octant, LeafInfo)]) -> Vec<Octant> {
        let candidates: Vec<Octant> = leaves
            .iter()
            .filter(|(o, i)| i.class == Class::Surface && o.level < FINEST_LEAF_LEVEL)
            .map(|(o, _)| *o)
            .collect();
        let missing: Vec<(u64, f64)> = candidates
            .par_iter()
            .filter(|o| !self.known.contains_key(&o.key()))
            .map(|o| {
                let bx = self.domain.lattice.bounds(o);
                let wall = self.domain.surface.thinnest_wall_in_box(&bx, WALL_SAMPLES);
                (o.key(), wall)
            })
            .collect();
        self.known.extend(missing);
        candidates
            .into_par_iter()
            .filter(|o| {
                let side = self.domain.lattice.octant_extent(o.level).max();
                side > THICKNESS_PER_CELL * self.known[&o.key()] || self.must_resolve(o, side)
            })
            .collect()
    }
}

/// The thin-part stage (see [`RefinePlan::thin_parts`]): splits, recursively,
/// every surface leaf too coarse for the wall behind it, then balances and
/// counts. Returns the tree and how many leaves it split.
pub(super) fn refine_thin_parts(
    domain: &Domain,
    base: State,
    resolve: &[(crate::mesh::Point, f64)],
    centre: CentreRule,
    progress: &Progress,
) -> Result<(State, usize), OctreeError> {
    let mut thickness = Thickness::new(domain, resolve);
    let mut tree = base.tree;
    let frontier = thickness.too_coarse(&tree.leaves());
    if frontier.is_empty() {
        return Ok((
            State {
                tree,
                finalized: base.finalized,
                count: base.count,
            },
            0,
        ));
    }
    // The stage never gives up (its `next` always answers), so `None` does not occur.
    let (created_all, splits) =
        split_recursively(&mut tree, domain, frontier, progress, |_, _, children| {
            Some(thickness.too_coarse(children))
        })?
        .unwrap_or_default();
    balance(&mut tree, domain, created_all, progress)?;
    Ok((evaluate(tree, progress, centre)?, splits))
}

/// `splits` and the surface leaves touching one of them (face, edge or
/// corner) that are not finer, sorted by key without repeats.
///
/// Why a ring: a boundary node moves onto Ω_s by up to the size of its
/// cells, and where the features are (large error) the moves are largest. A
/// change of level right there puts a coarse cell's long move next to cells
/// half its size, which the fitting cannot untangle (measured on the folded
/// sphere: at 8k and 12k nodes the fitted mesh was held back almost whole
/// without the ring, not at all with it). The ring moves the level change one
/// leaf out, to flatter surface.
fn with_surface_neighbours(tree: &Tree, splits: Vec<Octant>) -> Vec<Octant> {
    let mut out: Vec<Octant> = splits
        .par_iter()
        .flat_map_iter(|o| {
            let size = o.size() as i64;
            let mut found = vec![*o];
            for dz in -1i64..=1 {
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        if (dx, dy, dz) == (0, 0, 0) {
                            continue;
                        }
                        // A lattice point just inside the neighbouring cell.
                        let q = [dx, dy, dz].map(|d| d * size);
                        let point: Option<Vec<u32>> = (0..3)
                            .map(|a| {
                                let c = o.origin[a] as i64 + q[a] + size / 2;
                                u32::try_from(c).ok().filter(|&c| c < super::LATTICE)
                            })
                            .collect();
                        let Some(point) = point else { continue };
                        if let Some((n, info)) =
                            tree.leaf_containing([point[0], point[1], point[2]], o.level)
                        {
                            if info.class == Class::Surface
                                && n.level <= o.level
                                && n.level < FINEST_LEAF_LEVEL
                            {
                                found.push(n);
                            }
                        }
                    }
                }
            }
            found
        })
        .collect();
    out.sort_unstable_by_key(|o| o.key());
    out.dedup();
    out
}

/// Splits every leaf whose excess error is above `threshold`, recursively,
/// then balances and counts. `None` when the tree grows past `leaf_limit`
/// kept leaves before balancing (each node of the mesh is a corner of at most
/// eight kept leaves and each leaf has eight, so it has at least as many nodes
/// as kept leaves: such a tree cannot keep a budget below that limit).
fn split_above(
    base: &State,
    errors: &mut Errors,
    threshold: f64,
    leaf_limit: usize,
    centre: CentreRule,
    progress: &Progress,
) -> Result<Option<(State, usize)>, OctreeError> {
    let domain = errors.domain;
    let mut tree = base.tree.clone();
    let leaves = tree.leaves();
    let mut kept = leaves.iter().filter(|(_, i)| i.meets_domain()).count();
    let mut frontier: Vec<Octant> = leaves
        .iter()
        .filter(|(o, i)| errors.excess(o, i) > threshold)
        .map(|(o, _)| *o)
        .collect();
    // The ring is for the split-and-move fitting (see
    // [`with_surface_neighbours`]); a buffer layer (the plans with a
    // tolerance) has no large moves next to a level change, and without the
    // ring the same budget reaches a smaller error (cortex at 103k nodes:
    // Hausdorff 1.33% with it, 0.89% without, at a quarter of the budget).
    let ring = errors.tolerance.is_none();
    if ring {
        frontier = with_surface_neighbours(&tree, frontier);
    }
    let next = |tree: &Tree, split: &[Octant], children: &[(Octant, LeafInfo)]| {
        kept += children.iter().filter(|(_, i)| i.meets_domain()).count();
        kept -= split.len().min(kept);
        if kept > leaf_limit {
            return None;
        }
        errors.fill(children);
        let frontier: Vec<Octant> = children
            .iter()
            .filter(|(o, i)| errors.excess(o, i) > threshold)
            .map(|(o, _)| *o)
            .collect();
        Some(if ring {
            with_surface_neighbours(tree, frontier)
        } else {
            frontier
        })
    };
    let Some((created_all, splits)) =
        split_recursively(&mut tree, domain, frontier, progress, next)?
    else {
        return Ok(None);
    };
    balance(&mut tree, domain, created_all, progress)?;
    Ok(Some((evaluate(tree, progress, centre)?, splits)))
}

/// Splits `frontier`, then whatever `next` picks among the children (given
/// the tree, the leaves just split and their children), until it picks
/// none: the octants created and how many were split, or `None` when `next`
/// gives up.
fn split_recursively(
    tree: &mut Tree,
    domain: &Domain,
    mut frontier: Vec<Octant>,
    progress: &Progress,
    mut next: impl FnMut(&Tree, &[Octant], &[(Octant, LeafInfo)]) -> Option<Vec<Octant>>,
) -> Result<Option<(Vec<Octant>, usize)>, OctreeError> {
    let mut created_all = Vec::new();
    let mut splits = 0;
    while !frontier.is_empty() {
        progress.checkpoint()?;
        splits += frontier.len();
        let created = tree.split_all(domain, &frontier);
        let children: Vec<(Octant, LeafInfo)> = created
            .iter()
            .filter_map(|o| tree.leaf(o).map(|i| (*o, i)))
            .collect();
        let Some(more) = next(tree, &frontier, &children) else {
            return Ok(None);
        };
        frontier = more;
        created_all.extend(created);
    }
    Ok(Some((created_all, splits)))
}

/// Runs the stage from the balanced background `base`: the smallest
/// threshold whose tree has at most `cap` final nodes (see the module doc),
/// to within a twentieth of the stage's share.
///
/// Every trial clones, splits, balances and counts a whole tree, so the
/// search is made of few: regula falsi on the bracket's node counts
/// ([`interpolated_threshold`]) instead of a bisection, the threshold kept
/// off groups of equal errors ([`untied`]), and the every-leaf-due trial
/// (the largest tree) skipped when its base splits alone would pass the
/// cap. Cortex, 2026-12-18: 3.6k nodes 7 trials → 4 (0.047 → 0.016 s),
/// 17k 7 → 6 (0.10 → 0.056 s), 103k 8 → 5 (0.32 → 0.17 s).
pub(super) fn refine_surface(
    domain: &Domain,
    base: State,
    cap: usize,
    tolerance: Option<f64>,
    centre: CentreRule,
    progress: &Progress,
) -> Result<(State, SurfaceFigures), OctreeError> {
    let mut errors = Errors::new(domain, tolerance);
    let (all_due, lowest) = errors.floor();
    let error_before = errors.largest(&base.tree);
    let mut figures = SurfaceFigures {
        leaves_split: 0,
        nodes_added: 0,
        error_before,
        error_after: error_before,
        trials: 0,
        thin_splits: 0,
    };
    let base_leaves = base.tree.leaves();
    // The base leaves' excesses, largest first: a threshold t splits the
    // `above(t)` first ones (and whatever their children need).
    let mut excesses: Vec<f64> = base_leaves
        .iter()
        .map(|(o, i)| errors.excess(o, i))
        .filter(|&e| e > 0.0)
        .collect();
    excesses.sort_unstable_by(|a, b| b.total_cmp(a));
    let above = |t: f64| excesses.partition_point(|&e| e > t);
    let largest_excess = excesses.first().copied().unwrap_or(0.0);
    if largest_excess <= all_due || cap <= base.count {
        return Ok((base, figures));
    }
    let base_count = base.count;
    // Kept leaves before balancing at most the cap: a node is a corner of at
    // most eight kept leaves and a leaf has eight, so a tree with more kept
    // leaves than the cap has more nodes than it (the largest trial, every
    // leaf down to its tolerance, stops there instead of growing on).
    let leaf_limit = cap;
    // Within a twentieth of the stage's own share of the cap is close
    // enough: every trial balances and counts a whole tree.
    let close_enough = ((cap - base_count) / 20).max(8);
    let wanted = (cap - base_count).saturating_sub(close_enough / 2);
    // The accepted tree and its threshold (`fit`; at first the largest
    // excess, which splits nothing: the base), and a threshold known to
    // overshoot (`over`), each with the nodes its tree adds to the base
    // (unknown for a trial stopped at the leaf limit, or never built).
    // Every trial grows from the base, so a threshold always gives the
    // same tree.
    let mut fit = (largest_excess, 0usize);
    let mut over: Option<(f64, Option<usize>)> = None;
    let mut accepted: Option<(State, usize)> = None;
    // First the whole stage, every leaf down to its tolerance, unless its
    // base splits alone would pass the cap (each adds at least
    // MIN_NEW_NODES_PER_SPLIT nodes): that trial grows the largest tree,
    // and is then known to overshoot without building it.
    if base_count + MIN_NEW_NODES_PER_SPLIT * above(all_due) > cap {
        over = Some((all_due, None));
    }
    while figures.trials < MAX_TRIALS {
        let threshold = match over {
            None => all_due,
            Some((low, low_added)) => {
                let low = low.max(lowest);
                let t = interpolated_threshold((low, low_added), fit, wanted, || {
                    let per_split = match above(fit.0) {
                        0 => NODES_PER_SURFACE_SPLIT,
                        k => (fit.1 as f64 / k as f64).max(NODES_PER_SURFACE_SPLIT),
                    };
                    excesses.get((wanted as f64 / per_split) as usize).copied()
                });
                let inside = |t: f64| t > low * BRACKET_RATIO && t < fit.0 / BRACKET_RATIO;
                match untied(&excesses, t, inside) {
                    Some(t) => t,
                    // The bracket holds no threshold but through one group
                    // of equal excesses: converged.
                    None => break,
                }
            }
        };
        progress.report(
            "surface refinement",
            figures.trials as f64 / MAX_TRIALS as f64,
        )?;
        let trial = split_above(&base, &mut errors, threshold, leaf_limit, centre, progress)?;
        figures.trials += 1;
        match trial {
            Some((state, splits)) if state.count <= cap => {
                fit = (threshold, state.count.saturating_sub(base_count));
                let done = threshold == all_due || cap - state.count <= close_enough;
                accepted = Some((state, splits));
                if done {
                    break;
                }
            }
            trial => {
                over = Some((
                    threshold,
                    trial.map(|(state, _)| state.count.saturating_sub(base_count)),
                ))
            }
        }
        if let Some((low, _)) = over {
            if fit.0 <= low.max(lowest) * BRACKET_RATIO {
                break;
            }
        }
    }
    let Some((state, splits)) = accepted else {
        return Ok((base, figures));
    };
    figures.leaves_split = splits;
    figures.nodes_added = state.count.saturating_sub(base_count);
    figures.error_after = errors.largest(&state.tree);
    Ok((state, figures))
}

/// A threshold strictly inside the bracket of [`refine_surface`]'s search
/// (`over` overshoots, `fit` fits; each with the nodes its tree adds to
/// the base where known), aiming at `wanted` added nodes. With both known
/// and `fit`'s above 0: regula falsi on log(nodes added) against
/// log(threshold) (the count falls about as a power of the threshold),
/// kept a tenth of the bracket from either end so that it shrinks. Else the
/// `guess` (from the nodes added per base leaf split), if inside; else the
/// log-scale midpoint (errors span orders of magnitude).
fn interpolated_threshold(
    over: (f64, Option<usize>),
    fit: (f64, usize),
    wanted: usize,
    guess: impl FnOnce() -> Option<f64>,
) -> f64 {
    let (log_low, log_high) = (over.0.ln(), fit.0.ln());
    if let Some(over_added) = over.1.filter(|&a| fit.1 > 0 && a > fit.1 && wanted > 0) {
        let ln = |n: usize| (n as f64).ln();
        let along = ((ln(over_added) - ln(wanted)) / (ln(over_added) - ln(fit.1))).clamp(0.1, 0.9);
        return (log_low + along * (log_high - log_low)).exp();
    }
    match guess() {
        Some(t) if t > over.0 * BRACKET_RATIO && t < fit.0 / BRACKET_RATIO => t,
        _ => (0.5 * (log_low + log_high)).exp(),
    }
}

/// Excesses within this ratio of each other are one group: a threshold
/// splits all of it or none.
const TIED_EXCESS: f64 = 1.005;

/// `t` moved off a group of equal excesses (`excesses` sorted largest
/// first): the leaves of a symmetric feature (a cube's edge, a torus's
/// ring) have one excess up to rounding and lattice offsets, and a
/// threshold through the group splits an arbitrary part of them (cube at
/// 5k nodes: 29 of its 80 edge leaves split gave a Hausdorff distance of
/// 3.63%, none of them 2.57%). The group stays whole: first with fewer
/// splits (`t` raised to its largest member), else with more (lowered to
/// the largest excess below it); `None` when neither lies `inside` the
/// bracket.
fn untied(excesses: &[f64], t: f64, inside: impl Fn(f64) -> bool) -> Option<f64> {
    // A threshold excesses[k] splits the first k; the cut is inside a group
    // when the last split and the first kept are within TIED_EXCESS.
    let tied =
        |k: usize| k > 0 && k < excesses.len() && excesses[k - 1] <= excesses[k] * TIED_EXCESS;
    let split = excesses.partition_point(|&e| e > t);
    if !tied(split) {
        return Some(t);
    }
    let fewer = (0..split).rev().find(|&k| !tied(k)).map(|k| excesses[k]);
    let more = (split + 1..=excesses.len())
        .find(|&k| !tied(k))
        .map(|k| excesses.get(k).copied().unwrap_or(0.0));
    fewer.filter(|&t| inside(t)).or(more.filter(|&t| inside(t)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn a_flat_face_has_no_error_and_facing_sheets_count_as_a_fold() {
        // A slab 0.1 thick: a box through both of its large faces sees two
        // parallel sheets of opposite orientation and equal area, each 0.05
        // from their least-squares plane; the fold term (half the box's
        // longest side, 0.9) dominates.
        let slab = shapes::box_surface(
            crate::mesh::Point::from([-1.0, -1.0, 0.0]),
            crate::mesh::Point::from([1.0, 1.0, 0.1]),
        );
        let bvh = Bvh::build(&slab);
        let across = Aabb::new(V3::new(-0.5, -0.3, -0.2), V3::new(0.4, 0.5, 0.3));
        let e = surface_error(&bvh, &across);
        assert!((e - FOLD_WEIGHT * 0.9).abs() < 1e-9, "{e}");
        let one_face = Aabb::new(V3::new(-0.5, -0.3, 0.05), V3::new(0.4, 0.5, 0.3));
        assert!(surface_error(&bvh, &one_face) < 1e-12);
        let empty = Aabb::new(V3::new(-0.5, -0.3, 0.02), V3::new(0.4, 0.5, 0.08));
        assert_eq!(surface_error(&bvh, &empty), 0.0);
        // Across a 90° edge of a cube, only the part inside the box counts: an
        // L of two legs of 1/2 (cross-section), symmetric about the diagonal,
        // so the best plane is at 45° through the mean (7/8, 7/8) and the
        // farthest points (corner and leg ends) are 1/(4√2) from it.
        let cube = shapes::box_surface(
            crate::mesh::Point::from([-1.0; 3]),
            crate::mesh::Point::from([1.0; 3]),
        );
        let bvh = Bvh::build(&cube);
        let edge = Aabb::new(V3::new(0.5, -0.5, 0.5), V3::new(1.5, 0.5, 1.5));
        let e = surface_error(&bvh, &edge);
        assert!((e - 0.25 / 2f64.sqrt()).abs() < 1e-9, "{e}");
    }

    #[test]
    fn clipping_keeps_the_part_of_a_triangle_inside_the_box() {
        let tri = [
            V3::new(-1.0, 0.0, 0.0),
            V3::new(2.0, 0.0, 0.0),
            V3::new(0.0, 3.0, 0.0),
        ];
        let bx = Aabb::new(V3::new(0.0, 0.0, -1.0), V3::new(1.0, 1.0, 1.0));
        let clipped = clip_to_box(&tri, &bx);
        let polygon = clipped.as_slice();
        let area: f64 = (1..polygon.len() - 1)
            .map(|k| {
                0.5 * (polygon[k] - polygon[0])
                    .cross(&(polygon[k + 1] - polygon[0]))
                    .norm()
            })
            .sum();
        // The unit square minus the corner the edge (2,0)–(0,3) cuts off: none,
        // (1,1) is inside the triangle (1/2 + 1/3 < 1).
        assert!((area - 1.0).abs() < 1e-12, "{area}");
        let far = Aabb::new(V3::new(5.0, 5.0, -1.0), V3::new(6.0, 6.0, 1.0));
        assert_eq!(clip_to_box(&tri, &far).len, 0);
    }
}

#[cfg(test)]
mod stage_tests {
    use super::tests_support::*;
    use super::{interpolated_threshold, untied};
    use crate::octree::balance::is_balanced;
    use crate::shapes;

    #[test]
    fn the_stage_refines_the_folded_cap_and_not_the_smooth_ball() {
        let ball = ball_with_folded_cap();
        let plain = run(&ball, 20_000, 0.0);
        let refined = run(&ball, 20_000, 0.3);
        let figures = refined.surface.as_ref().expect("the stage ran");
        assert!(is_balanced(&refined.tree));
        assert!(refined.node_count <= 20_000);
        assert_eq!(refined.background_level, plain.background_level);
        let bg = refined.background_level;
        let leaves = surface_leaves(&ball, &refined);
        let mut finer_in_cap = 0;
        for (o, centre) in &leaves {
            if o.level > bg + 1 {
                // Split by the stage itself (balancing grades by one level per leaf).
                assert!(
                    centre.z > 0.45,
                    "{o:?} at {centre:?} is finer than the smooth ball needs"
                );
                finer_in_cap += 1;
            }
            if centre.z < 0.0 {
                assert_eq!(
                    o.level, bg,
                    "{o:?} at {centre:?}: the smooth half is left alone"
                );
            }
        }
        eprintln!(
            "folded cap: background level {bg}, {} leaves split, {} nodes added, {finer_in_cap} cap leaves below level {}, error {:.4} -> {:.4}",
            figures.leaves_split, figures.nodes_added, bg + 1, figures.error_before, figures.error_after
        );
        assert!(finer_in_cap > 50, "{finer_in_cap}");
        assert!(figures.error_after < 0.5 * figures.error_before);
    }

    #[test]
    fn a_smooth_sphere_spends_almost_nothing() {
        let sphere = shapes::star_sphere([0.0; 3], 1.0);
        let r = run(&sphere, 12_000, 0.3);
        let figures = r.surface.as_ref().unwrap();
        eprintln!("sphere: {figures:?}");
        assert!(figures.nodes_added <= 12_000 / 50, "{figures:?}");
    }

    #[test]
    fn a_threshold_never_cuts_through_a_group_of_equal_excesses() {
        // Sorted largest first: 9, a group of three at 7 (within 0.5%), 4, 2.
        let excesses = [9.0, 7.02, 7.01, 7.0, 4.0, 2.0];
        let anywhere = |_: f64| true;
        // Between groups: unchanged.
        assert_eq!(untied(&excesses, 8.0, anywhere), Some(8.0));
        assert_eq!(untied(&excesses, 5.0, anywhere), Some(5.0));
        // Through the group (one or two of the three split): raised to
        // its largest member, so none of it splits.
        assert_eq!(untied(&excesses, 7.015, anywhere), Some(7.02));
        assert_eq!(untied(&excesses, 7.005, anywhere), Some(7.02));
        // Where that leaves the bracket, lowered below the group (all split).
        assert_eq!(untied(&excesses, 7.005, |t| t < 7.02), Some(4.0));
        // Neither inside: the search has converged.
        assert_eq!(untied(&excesses, 7.005, |t| t > 4.0 && t < 7.02), None);
    }

    #[test]
    fn the_threshold_search_interpolates_the_counts_in_log_scale() {
        let no_guess = || None;
        // Counts added 1000 at t = 1 and 100 at t = 10: the power law
        // through them gives 316 at √10, which is where 316 is aimed.
        let t = interpolated_threshold((1.0, Some(1000)), (10.0, 100), 316, no_guess);
        assert!((t - 10f64.sqrt()).abs() < 1e-2, "{t}");
        // Aimed near an end: kept a tenth of the bracket (log scale) inside it.
        let t = interpolated_threshold((1.0, Some(1000)), (10.0, 100), 990, no_guess);
        assert!((t - 10f64.powf(0.1)).abs() < 1e-9, "{t}");
        // Without the overshooting count: the guess if inside, else the
        // log midpoint.
        let t = interpolated_threshold((1.0, None), (10.0, 100), 316, || Some(2.0));
        assert_eq!(t, 2.0);
        let t = interpolated_threshold((1.0, None), (10.0, 100), 316, || Some(50.0));
        assert!((t - 10f64.sqrt()).abs() < 1e-12, "{t}");
    }

    #[test]
    fn the_budget_is_never_exceeded_and_the_share_is_kept() {
        let phantom = shapes::folded_star_phantom();
        for budget in [1_500, 6_000, 20_000] {
            let base = run(&phantom, budget, 0.0);
            for share in [0.1, 0.5, 1.0] {
                let r = run(&phantom, budget, share);
                let f = r.surface.as_ref().unwrap();
                assert!(
                    r.node_count <= budget,
                    "{} > {budget} (share {share})",
                    r.node_count
                );
                assert!(is_balanced(&r.tree));
                assert!(
                    f.nodes_added as f64 <= share * budget as f64,
                    "{} added with share {share} of {budget}",
                    f.nodes_added
                );
                // The background is the same as without the stage.
                assert_eq!(r.background_level, base.background_level);
                if share >= 0.5 && budget >= 6_000 {
                    assert!(f.nodes_added > 0, "budget {budget} share {share}: {f:?}");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests_support {
    use crate::mesh::Point;
    use crate::octree::lattice::Octant;
    use crate::octree::refine::{refine, Refined};
    use crate::octree::tree::{Class, Domain};
    use crate::octree::Lattice;
    use crate::shapes;
    use crate::surface::bvh::Bvh;
    use crate::surface::TriangleSurface;

    fn no_centres(_: u32) -> bool {
        false
    }

    /// A unit ball whose northern cap (θ < π/4, z > 0.71) has 12 radial
    /// folds of 8% of the radius; the rest is smooth.
    pub fn ball_with_folded_cap() -> TriangleSurface {
        shapes::star_shaped([0.0; 3], 64, 128, |theta: f64, phi: f64| {
            let cap = std::f64::consts::FRAC_PI_4;
            let w = if theta < cap {
                (std::f64::consts::PI * theta / cap).sin()
            } else {
                0.0
            };
            1.0 + 0.08 * w * (12.0 * phi).sin()
        })
    }

    fn lattice_of(bvh: &Bvh) -> Lattice {
        let b = bvh.bounds();
        Lattice::new(b.min, b.max, false)
    }

    /// The budgeted refinement without RoI, the surface stage given `share`.
    pub fn run(surface: &TriangleSurface, budget: usize, share: f64) -> Refined {
        let bvh = Bvh::build(surface);
        let domain = Domain {
            lattice: lattice_of(&bvh),
            surface: &bvh,
            rois: &[],
        };
        refine(
            &domain,
            budget,
            None,
            &super::RefinePlan::share(share),
            &no_centres,
            &crate::run::Progress::silent(),
        )
        .unwrap()
    }

    /// The leaves meeting the surface with their centres.
    pub fn surface_leaves(surface: &TriangleSurface, r: &Refined) -> Vec<(Octant, Point)> {
        let lattice = lattice_of(&Bvh::build(surface));
        r.tree
            .leaves()
            .into_iter()
            .filter(|(_, i)| i.class == Class::Surface)
            .map(|(o, _)| (o, Point::from(lattice.bounds(&o).centre())))
            .collect()
    }
}

//! Tests of the octree stages before the templates: balance, budget, determinism.

use super::balance::is_balanced;
use super::refine::{refine, Refined, DEFAULT_MIN_BACKGROUND_LEVEL};
use super::tree::Domain;
use super::Lattice;
use crate::octree::OctreeError;
use crate::roi::Roi;
use crate::roi::RoiSpec;
use crate::run::Progress;
use crate::shapes;
use crate::surface::bvh::Bvh;
use crate::surface::TriangleSurface;

fn no_centres(_: u32) -> bool {
    false
}

pub(crate) fn run(
    surface: &TriangleSurface,
    rois: &[RoiSpec],
    budget: usize,
    background: Option<u8>,
) -> Result<Refined, OctreeError> {
    let bvh = Bvh::build(surface);
    let rois: Vec<Roi> = rois
        .iter()
        .enumerate()
        .map(|(i, r)| Roi::from_spec(r, i).unwrap())
        .collect();
    let b = bvh.bounds();
    let domain = Domain {
        lattice: Lattice::new(b.min, b.max, false),
        surface: &bvh,
        rois: &rois,
    };
    refine(
        &domain,
        budget,
        background,
        &crate::octree::surface_refine::RefinePlan::OFF,
        &no_centres,
        &Progress::silent(),
    )
}

fn small_ball() -> RoiSpec {
    RoiSpec::Sphere {
        centre: [0.3, 0.2, 0.1],
        radius: 0.35,
    }
}

#[test]
fn refined_tree_is_one_irregular_and_within_budget() {
    let s = shapes::star_sphere([0.0; 3], 1.0);
    for budget in [3_000, 12_000, 40_000] {
        let r = run(&s, &[small_ball()], budget, None).unwrap();
        assert!(is_balanced(&r.tree), "budget {budget}");
        assert!(r.node_count <= budget, "{} > {budget}", r.node_count);
        assert!(
            r.node_count as f64 >= 0.85 * budget as f64,
            "only {} of {budget}",
            r.node_count
        );
        assert_eq!(r.node_count, r.finalized.nodes.len());
    }
}

#[test]
fn roi_leaves_are_the_finest() {
    let s = shapes::torus_48x24(1.0, 0.35);
    let roi = RoiSpec::Box {
        min: [0.6, -0.3, -0.4],
        max: [1.4, 0.3, 0.4],
    };
    let r = run(&s, &[roi], 20_000, None).unwrap();
    let roi_min = r
        .finalized
        .leaves
        .iter()
        .filter(|(_, i)| i.roi != 0)
        .map(|(o, _)| o.level)
        .min()
        .unwrap();
    let rest_max = r
        .finalized
        .leaves
        .iter()
        .filter(|(_, i)| i.roi == 0)
        .map(|(o, _)| o.level)
        .max()
        .unwrap();
    assert!(roi_min >= rest_max, "RoI {roi_min} < rest {rest_max}");
    assert!(r.finest_level > r.background_level + 1);
}

#[test]
fn too_small_a_budget_is_refused_with_the_background_minimum() {
    let s = shapes::star_sphere([0.0; 3], 1.0);
    // The minimum is the node count of the coarsest faithful mesh: the
    // default minimum background level alone, which a large budget reports.
    let minimum = run(&s, &[], 1_000_000, Some(DEFAULT_MIN_BACKGROUND_LEVEL))
        .unwrap()
        .node_count;
    assert!(minimum > 100, "{minimum}");
    match run(&s, &[small_ball()], minimum - 1, None) {
        Err(OctreeError::BudgetTooSmall { budget, minimum: m }) => {
            assert_eq!(budget, minimum - 1);
            assert_eq!(m, minimum);
        }
        other => panic!("expected BudgetTooSmall, got {other:?}"),
    }
    assert!(run(&s, &[small_ball()], minimum, None).is_ok());
}

#[test]
fn same_tree_whatever_the_thread_count() {
    let s = shapes::folded_star_phantom();
    let go = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(&s, &[small_ball()], 15_000, None).unwrap())
    };
    let a = go(1);
    let b = go(2);
    assert_eq!(a.finalized.leaves, b.finalized.leaves);
    assert_eq!(a.finalized.patterns, b.finalized.patterns);
    assert_eq!(a.node_count, b.node_count);
}

/// The layer core's estimate on a staged tree: the core inside the tree,
/// its boundary inside the core, and a finer tree's core larger, about as
/// much as its volume over the leaf volume says.
#[test]
fn the_core_estimate_counts_the_clear_inside_corners() {
    use super::refine::refine_before_rois;
    let s = shapes::icosphere(crate::mesh::Point::origin(), 1.0, 4);
    let bvh = Bvh::build(&s);
    let b = bvh.bounds();
    let domain = Domain {
        lattice: Lattice::new(b.min, b.max, true),
        surface: &bvh,
        rois: &[],
    };
    let at = |level: u8| {
        let staged = refine_before_rois(
            &domain,
            1 << 20,
            Some(level),
            &crate::octree::surface_refine::RefinePlan::OFF,
            &no_centres,
            &Progress::silent(),
        )
        .unwrap();
        (staged.nodes(), staged.core_estimate(&domain, 0.3))
    };
    for level in [3u8, 4] {
        let (nodes, e) = at(level);
        assert!(
            e.boundary_nodes > 0 && e.boundary_nodes < e.core_nodes,
            "{e:?}"
        );
        assert!(e.core_nodes < nodes, "{e:?} of {nodes}");
        // Every core node lies within the unit ball, so at most the lattice
        // points in it (side h = 2.002 / 2^level: the root is the ball's cube
        // with a margin of 1e-3 each way).
        let h = 2.0 * 1.002 / f64::from(1u32 << level);
        let in_ball = 4.0 / 3.0 * std::f64::consts::PI / h.powi(3);
        assert!((e.core_nodes as f64) < 1.2 * in_ball, "{e:?}, {in_ball}");
    }
    let (_, coarse) = at(3);
    let (_, fine) = at(4);
    // Eight times the leaves per volume; the clearance band is thinner.
    let ratio = fine.core_nodes as f64 / coarse.core_nodes as f64;
    assert!((6.0..16.0).contains(&ratio), "{ratio}: {coarse:?} {fine:?}");
}

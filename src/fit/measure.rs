//! The cell measures the fitting stage steers by and reports. The reported
//! ones are `crate::quality`'s (Verdict's scaled Jacobian, the thesis' ARC of
//! 3.3.6, cell volume); the two here are what the quality stage evaluates
//! thousands of times per node, so they are computed from one set of edge
//! vectors, and the pyramid's keeps its sign where Verdict reports 0.

pub use crate::quality::aspect_ratio::aspect_ratio;
pub use crate::quality::scaled_jacobian::scaled_jacobian;
pub use crate::quality::volume::cell_volume;

use super::FitOptions;
use crate::mesh::{CellKind, NodeCells, Point, VolumeMesh};
use crate::quality::aspect_ratio::TET_ARC_NORMALISER;

const SQRT_2: f64 = std::f64::consts::SQRT_2;

/// The signed volume of a tetrahedron in VTK order.
#[inline]
pub fn tet_volume(p: &[Point]) -> f64 {
    (p[1] - p[0]).dot(&(p[2] - p[0]).cross(&(p[3] - p[0]))) / 6.0
}

/// Verdict's pyramid scaled Jacobian (the worst of its four corner
/// tetrahedra, times √2) without the clamp to 0 of inverted pyramids, so that
/// untangling sees how inverted a pyramid is.
pub fn pyramid_signed_scaled_jacobian(pts: &[Point]) -> f64 {
    [[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 3, 4], [1, 2, 3, 4]]
        .iter()
        .map(|t| unclamped_tet_scaled_jacobian(&t.map(|i| pts[i])) * SQRT_2)
        .fold(f64::INFINITY, f64::min)
        .min(1.0)
}

/// Verdict's tetrahedron scaled Jacobian without its rescaling by the
/// bounding box, which only guards against overflow at extreme coordinates
/// (the ratio is scale-free): the pyramid's measure takes four per call and
/// was a third of the quality stage's time.
#[inline]
fn unclamped_tet_scaled_jacobian(p: &[Point; 4]) -> f64 {
    let e01 = p[1] - p[0];
    let e12 = p[2] - p[1];
    let e20 = p[0] - p[2];
    let e03 = p[3] - p[0];
    let e13 = p[3] - p[1];
    let e23 = p[3] - p[2];
    let det = e03.dot(&e20.cross(&e01));
    let [l0, l1, l2, l3, l4, l5] = [e01, e12, e20, e03, e13, e23].map(|e| e.norm_squared());
    let largest = (l0 * l2 * l3)
        .max(l0 * l1 * l4)
        .max(l1 * l2 * l5)
        .max(l3 * l4 * l5);
    let product = largest.sqrt().max(det.abs());
    if product <= f64::MIN_POSITIVE {
        return f64::MAX;
    }
    SQRT_2 * det / product
}

/// The scaled Jacobian and ARC of a tetrahedron from one set of edge
/// vectors: what the quality stage evaluates thousands of times per node.
#[inline]
pub fn tet_scaled_jacobian_and_aspect_ratio(p: &[Point]) -> (f64, f64) {
    let e01 = p[1] - p[0];
    let e02 = p[2] - p[0];
    let e03 = p[3] - p[0];
    let e12 = p[2] - p[1];
    let e13 = p[3] - p[1];
    let e23 = p[3] - p[2];
    let det = e01.dot(&e02.cross(&e03));
    let sq = [
        e01.norm_squared(),
        e02.norm_squared(),
        e03.norm_squared(),
        e12.norm_squared(),
        e13.norm_squared(),
        e23.norm_squared(),
    ];
    // Products of the squared lengths of the three edges at each corner.
    let corner = [
        sq[0] * sq[1] * sq[2],
        sq[0] * sq[3] * sq[4],
        sq[1] * sq[3] * sq[5],
        sq[2] * sq[4] * sq[5],
    ];
    // Verdict divides by the largest corner product whatever the sign of det.
    let product = corner.iter().copied().fold(0.0, f64::max).sqrt();
    let sj = if product <= f64::MIN_POSITIVE {
        -1.0
    } else {
        (det * SQRT_2 / product).min(1.0)
    };
    let arc = if det <= 0.0 {
        f64::INFINITY
    } else {
        let mean = sq.iter().sum::<f64>() / 6.0;
        mean * mean.sqrt() / (TET_ARC_NORMALISER * det / 6.0)
    };
    (sj, arc)
}

/// The quality the stage maximises: the scaled Jacobian, and for a
/// tetrahedron also `target · max_aspect_ratio / ARC`, so that a cell meets
/// the target exactly when it has both the scaled Jacobian and the ARC asked for.
pub fn cell_quality(kind: CellKind, pts: &[Point], options: &FitOptions) -> f64 {
    if kind == CellKind::Tetrahedron {
        let (sj, arc) = tet_scaled_jacobian_and_aspect_ratio(pts);
        if arc.is_finite() {
            return sj.min(options.min_scaled_jacobian * options.max_aspect_ratio / arc);
        }
        return sj.min(0.0);
    }
    if kind == CellKind::Pyramid {
        return pyramid_signed_scaled_jacobian(pts);
    }
    scaled_jacobian(kind, pts)
}

/// The lowest [`cell_quality`] of the cells around node `v`.
pub fn local_min_quality(
    mesh: &VolumeMesh,
    node_cells: &NodeCells,
    v: u32,
    options: &FitOptions,
) -> f64 {
    node_cells
        .of(v)
        .iter()
        .map(|&c| {
            let cell = &mesh.cells[c as usize];
            cell_quality(cell.kind, mesh.cell_points(cell).points(), options)
        })
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::CellKind;
    use crate::quality::scaled_jacobian::tet_scaled_jacobian;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    #[test]
    fn the_fast_tetrahedron_path_agrees_with_crate_quality() {
        let tets = [
            [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(0., 0., 1.)],
            [
                p(0.1, 0., 0.),
                p(1., 0.2, 0.),
                p(0.3, 1., 0.),
                p(0.2, 0.1, 0.05),
            ],
            [p(0., 0., 0.), p(0., 1., 0.), p(1., 0., 0.), p(0., 0., 1.)],
        ];
        for t in tets {
            let (sj, arc) = tet_scaled_jacobian_and_aspect_ratio(&t);
            let reference = scaled_jacobian(CellKind::Tetrahedron, &t);
            assert!((sj - reference).abs() < 1e-12, "{sj} vs {reference}");
            let general = aspect_ratio(CellKind::Tetrahedron, &t);
            assert!(arc == general || (arc - general).abs() < 1e-9 * general);
        }
    }

    #[test]
    fn the_unscaled_tetrahedron_measure_is_verdicts() {
        use proptest::prelude::*;
        let coordinate = -10.0f64..10.0;
        proptest!(|(c in proptest::collection::vec(coordinate, 12))| {
            let t = [0, 1, 2, 3].map(|i| p(c[3 * i], c[3 * i + 1], c[3 * i + 2]));
            let fast = unclamped_tet_scaled_jacobian(&t);
            let verdict = tet_scaled_jacobian(t);
            prop_assert!((fast - verdict).abs() < 1e-9 * verdict.abs().max(1.0), "{fast} vs {verdict}");
        });
    }

    #[test]
    fn pyramid_measure_matches_verdict_when_valid_and_keeps_its_sign_when_not() {
        let pyramid = |h: f64| {
            [
                p(0., 0., 0.),
                p(1., 0., 0.),
                p(1., 1., 0.),
                p(0., 1., 0.),
                p(0.5, 0.5, h),
            ]
        };
        for h in [0.3, 0.5, 0.7] {
            let v = pyramid_signed_scaled_jacobian(&pyramid(h));
            assert!((v - scaled_jacobian(CellKind::Pyramid, &pyramid(h))).abs() < 1e-12);
        }
        assert_eq!(scaled_jacobian(CellKind::Pyramid, &pyramid(-0.5)), 0.0);
        assert!(pyramid_signed_scaled_jacobian(&pyramid(-0.5)) < 0.0);
    }
}

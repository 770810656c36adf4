//! The cell measures the fitting stage steers by and reports: Verdict's scaled
//! Jacobian, the thesis' aspect ratio coefficient (3.3.6) and cell volume.

use crate::mesh::{CellKind, Point};
use crate::quality::jacobian::{corner_determinant, corner_neighbours};
use nalgebra::Vector3;

const SQRT_2: f64 = std::f64::consts::SQRT_2;

/// Verdict's scaled Jacobian: the minimum over the corners of det J divided
/// by the lengths of the three edges it is built from, normalised so that the
/// regular tetrahedron, the cube, the right equilateral prism and the pyramid
/// of apex height √2/2 over a unit base give 1 (√2 for tetrahedra and
/// pyramids, 2/√3 for prisms). Hexahedra also take the centre (principal
/// axes), and pyramids the apex value of `quality::jacobian` so that an apex
/// pushed through its base counts as inverted (negative) instead of 0.
pub fn scaled_jacobian(kind: CellKind, pts: &[Point]) -> f64 {
    let scale = match kind {
        CellKind::Tetrahedron | CellKind::Pyramid => SQRT_2,
        CellKind::Prism => 2.0 / 3f64.sqrt(),
        CellKind::Hexahedron => 1.0,
    };
    let mut worst = f64::INFINITY;
    for (corner, nb) in corner_neighbours(kind).iter().enumerate() {
        let det = corner_determinant(kind, pts, corner);
        let lengths: f64 = nb.iter().map(|&b| (pts[b] - pts[corner]).norm()).product();
        worst = worst.min(normalised(det, lengths) * scale);
    }
    match kind {
        CellKind::Hexahedron => {
            let c = |i: [usize; 4]| i.iter().fold(Vector3::zeros(), |s, &k| s + pts[k].coords);
            let x1 = c([1, 2, 6, 5]) - c([0, 3, 7, 4]);
            let x2 = c([2, 3, 7, 6]) - c([1, 0, 4, 5]);
            let x3 = c([4, 5, 6, 7]) - c([0, 1, 2, 3]);
            let det = x1.dot(&x2.cross(&x3));
            worst = worst.min(normalised(det, x1.norm() * x2.norm() * x3.norm()));
        }
        CellKind::Pyramid => {
            // The apex against the base's principal axes (as `quality::jacobian`
            // evaluates it): 1 for any right pyramid, negative once the apex
            // crosses the base's mean plane.
            let u = (pts[1] - pts[0] + (pts[2] - pts[3])) * 0.5;
            let v = (pts[3] - pts[0] + (pts[2] - pts[1])) * 0.5;
            let centroid = (pts[0].coords + pts[1].coords + pts[2].coords + pts[3].coords) * 0.25;
            let h = pts[4].coords - centroid;
            let det = corner_determinant(kind, pts, 4);
            worst = worst.min(normalised(det, u.norm() * v.norm() * h.norm()));
        }
        _ => {}
    }
    worst.min(1.0)
}

fn normalised(det: f64, lengths: f64) -> f64 {
    if lengths <= f64::MIN_POSITIVE {
        // Coincident nodes: as degenerate as a cell gets.
        -1.0
    } else {
        det / lengths
    }
}

/// The signed volume of a tetrahedron in VTK order.
#[inline]
pub fn tet_volume(p: &[Point]) -> f64 {
    (p[1] - p[0]).dot(&(p[2] - p[0]).cross(&(p[3] - p[0]))) / 6.0
}

/// The aspect ratio coefficient of thesis 3.3.6: for a tetrahedron
/// (Σ l²/6)^{3/2} / (8.47867 V), 1 for the regular one and +∞ when flat or
/// inverted; for the other kinds the longest over the shortest of the segments
/// of figure 3.21.
pub fn aspect_ratio(kind: CellKind, pts: &[Point]) -> f64 {
    let mid = |a: usize, b: usize| Point::from((pts[a].coords + pts[b].coords) * 0.5);
    let ratio = |lengths: &[f64]| {
        let max = lengths.iter().copied().fold(0.0, f64::max);
        let min = lengths.iter().copied().fold(f64::INFINITY, f64::min);
        if min <= f64::MIN_POSITIVE {
            f64::INFINITY
        } else {
            max / min
        }
    };
    match kind {
        CellKind::Tetrahedron => {
            let v = tet_volume(pts);
            if v <= 0.0 {
                return f64::INFINITY;
            }
            let sum: f64 = kind
                .edges()
                .iter()
                .map(|&[a, b]| (pts[a] - pts[b]).norm_squared())
                .sum();
            let mean = sum / 6.0;
            mean * mean.sqrt() / (8.47867 * v)
        }
        CellKind::Hexahedron => {
            let centre = |f: [usize; 4]| {
                Point::from(f.iter().fold(Vector3::zeros(), |s, &k| s + pts[k].coords) / 4.0)
            };
            ratio(&[
                (centre([0, 3, 7, 4]) - centre([1, 2, 6, 5])).norm(),
                (centre([0, 1, 5, 4]) - centre([3, 2, 6, 7])).norm(),
                (centre([0, 1, 2, 3]) - centre([4, 5, 6, 7])).norm(),
            ])
        }
        CellKind::Pyramid => {
            let base =
                Point::from((pts[0].coords + pts[1].coords + pts[2].coords + pts[3].coords) / 4.0);
            ratio(&[
                (mid(0, 1) - mid(2, 3)).norm(),
                (mid(1, 2) - mid(3, 0)).norm(),
                (pts[4] - base).norm(),
            ])
        }
        CellKind::Prism => {
            // The rectangular face 0-1-4-3, and the height of the mean triangle over its edge.
            let (a, b, c) = (mid(0, 3), mid(1, 4), mid(2, 5));
            let ab = b - a;
            let height = if ab.norm() > 0.0 {
                ab.cross(&(c - a)).norm() / ab.norm()
            } else {
                0.0
            };
            ratio(&[
                (mid(0, 1) - mid(3, 4)).norm(),
                (mid(0, 3) - mid(1, 4)).norm(),
                height,
            ])
        }
    }
}

/// The signed volume of any cell: each face fanned from its centroid and coned
/// to the cell centroid, so warped faces count as the bilinear surface would.
pub fn cell_volume(kind: CellKind, pts: &[Point]) -> f64 {
    if kind == CellKind::Tetrahedron {
        return tet_volume(pts);
    }
    let n = kind.node_count() as f64;
    let centre = Point::from(pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n);
    let mut volume = 0.0;
    for face in kind.faces() {
        if face.len() == 3 {
            volume += tet_volume(&[pts[face[0]], pts[face[2]], pts[face[1]], centre]);
        } else {
            let fc = Point::from(
                face.iter()
                    .fold(Vector3::zeros(), |s, &k| s + pts[k].coords)
                    / 4.0,
            );
            for i in 0..4 {
                let a = pts[face[i]];
                let b = pts[face[(i + 1) % 4]];
                volume += tet_volume(&[a, fc, b, centre]);
            }
        }
    }
    volume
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
    // The minimum over corners of det / product: the largest product for a
    // positive det, the smallest for a negative one (as the general path).
    let product = if det >= 0.0 {
        corner.iter().copied().fold(0.0, f64::max).sqrt()
    } else {
        corner.iter().copied().fold(f64::INFINITY, f64::min).sqrt()
    };
    let sj = if product <= f64::MIN_POSITIVE {
        -1.0
    } else {
        (det * SQRT_2 / product).min(1.0)
    };
    let arc = if det <= 0.0 {
        f64::INFINITY
    } else {
        let mean = sq.iter().sum::<f64>() / 6.0;
        mean * mean.sqrt() / (8.47867 * det / 6.0)
    };
    (sj, arc)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64, z: f64) -> Point {
        Point::new(x, y, z)
    }

    #[test]
    fn reference_cells_score_one_and_have_their_volume() {
        let s3 = 3f64.sqrt();
        let regular_tet = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0.5, s3 / 2., 0.),
            p(0.5, s3 / 6., (2f64 / 3.).sqrt()),
        ];
        assert!((scaled_jacobian(CellKind::Tetrahedron, &regular_tet) - 1.0).abs() < 1e-12);
        // The thesis rounds 6√2 to 8.47867, so the regular tetrahedron scores 1.0008.
        assert!((aspect_ratio(CellKind::Tetrahedron, &regular_tet) - 1.0).abs() < 1e-3);
        let cube = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(1., 1., 0.),
            p(0., 1., 0.),
            p(0., 0., 1.),
            p(1., 0., 1.),
            p(1., 1., 1.),
            p(0., 1., 1.),
        ];
        assert!((scaled_jacobian(CellKind::Hexahedron, &cube) - 1.0).abs() < 1e-12);
        assert!((cell_volume(CellKind::Hexahedron, &cube) - 1.0).abs() < 1e-12);
        assert!((aspect_ratio(CellKind::Hexahedron, &cube) - 1.0).abs() < 1e-12);
        let prism = [
            p(0., 0., 0.),
            p(1., 0., 0.),
            p(0.5, s3 / 2., 0.),
            p(0., 0., 1.),
            p(1., 0., 1.),
            p(0.5, s3 / 2., 1.),
        ];
        assert!((scaled_jacobian(CellKind::Prism, &prism) - 1.0).abs() < 1e-12);
        assert!((cell_volume(CellKind::Prism, &prism) - s3 / 4.).abs() < 1e-12);
        // Field notes: VTK gives 0.816 at apex height 0.5 and 1.0 at √2/2.
        let pyramid = |h: f64| {
            [
                p(0., 0., 0.),
                p(1., 0., 0.),
                p(1., 1., 0.),
                p(0., 1., 0.),
                p(0.5, 0.5, h),
            ]
        };
        assert!((scaled_jacobian(CellKind::Pyramid, &pyramid(0.5)) - 0.8165).abs() < 1e-4);
        assert!((scaled_jacobian(CellKind::Pyramid, &pyramid(0.5f64.sqrt())) - 1.0).abs() < 1e-12);
        assert!((cell_volume(CellKind::Pyramid, &pyramid(0.6)) - 0.2).abs() < 1e-12);
        // The thesis' pyramid of a hexahedron centre: ratio 1 / 0.5.
        assert!((aspect_ratio(CellKind::Pyramid, &pyramid(0.5)) - 2.0).abs() < 1e-12);
        assert!(scaled_jacobian(CellKind::Pyramid, &pyramid(-0.5)) < 0.0);
    }

    #[test]
    fn the_fast_tetrahedron_path_agrees_with_the_general_one() {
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
            assert!((sj - scaled_jacobian(CellKind::Tetrahedron, &t)).abs() < 1e-12);
            let general = aspect_ratio(CellKind::Tetrahedron, &t);
            assert!(arc == general || (arc - general).abs() < 1e-9 * general);
        }
    }

    #[test]
    fn flat_and_inverted_tetrahedra() {
        let flat = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.), p(1., 1., 0.)];
        assert_eq!(aspect_ratio(CellKind::Tetrahedron, &flat), f64::INFINITY);
        let inverted = [p(0., 0., 0.), p(0., 1., 0.), p(1., 0., 0.), p(0., 0., 1.)];
        assert!(scaled_jacobian(CellKind::Tetrahedron, &inverted) < 0.0);
        assert!(tet_volume(&inverted) < 0.0);
    }
}

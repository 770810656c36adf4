//! Closest-point queries on Ω_s (thesis 3.3.7, figure 3.22).
//!
//! The fitting stage only needs "where is the closest point of the surface to
//! this point"; it takes that as a trait so the pipeline can hand in the
//! surface BVH, while [`TriangleScan`] is a self-contained index good enough
//! for small inputs and tests.

use crate::mesh::Point;
use crate::surface::TriangleSurface;
use nalgebra::Vector3;

/// The closest point of Ω_s to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosestPoint {
    pub point: Point,
    /// The index of the triangle it lies on.
    pub triangle: usize,
    pub distance: f64,
}

/// A spatial index over a triangle surface answering closest-point queries.
pub trait SurfaceQuery: Sync {
    /// The closest point of the surface to `p`; `None` only for an empty surface.
    fn closest_point(&self, p: &Point) -> Option<ClosestPoint>;
}

/// The closest point of triangle (a, b, c) to p (figure 3.22): the projection
/// onto the triangle's plane when it falls inside the triangle, otherwise the
/// closest point of its edges or corners. Voronoi-region walk after Ericson,
/// *Real-Time Collision Detection* 5.1.5; degenerate triangles fall back to
/// their edges through the same branches.
pub fn closest_point_on_triangle(p: &Point, a: &Point, b: &Point, c: &Point) -> Point {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = va + vb + vc;
    if denom.abs() <= f64::MIN_POSITIVE {
        // A degenerate triangle not caught above: its closest corner.
        return [*a, *b, *c]
            .into_iter()
            .min_by(|x, y| (p - x).norm_squared().total_cmp(&(p - y).norm_squared()))
            .expect("three corners");
    }
    let v = vb / denom;
    let w = vc / denom;
    a + ab * v + ac * w
}

/// A closest-point index that scans triangles sorted along x with
/// bounding-sphere pruning. Linear in the worst case, but each rejection is a
/// few flops; the pipeline passes the surface BVH instead for large inputs.
#[derive(Clone, Debug)]
pub struct TriangleScan {
    corners: Vec<[Point; 3]>,
    centres: Vec<Point>,
    radii: Vec<f64>,
    max_radius: f64,
    ids: Vec<usize>,
}

impl TriangleScan {
    pub fn new(surface: &TriangleSurface) -> TriangleScan {
        let mut items: Vec<(usize, [Point; 3], Point, f64)> = (0..surface.triangles.len())
            .map(|t| {
                let tri = surface.triangle(t);
                let centre = Point::from((tri[0].coords + tri[1].coords + tri[2].coords) / 3.0);
                let radius = tri.iter().map(|q| (q - centre).norm()).fold(0.0, f64::max);
                (t, tri, centre, radius)
            })
            .collect();
        items.sort_by(|a, b| a.2.x.total_cmp(&b.2.x).then(a.0.cmp(&b.0)));
        TriangleScan {
            corners: items.iter().map(|i| i.1).collect(),
            centres: items.iter().map(|i| i.2).collect(),
            radii: items.iter().map(|i| i.3).collect(),
            max_radius: items.iter().map(|i| i.3).fold(0.0, f64::max),
            ids: items.iter().map(|i| i.0).collect(),
        }
    }
}

impl SurfaceQuery for TriangleScan {
    fn closest_point(&self, p: &Point) -> Option<ClosestPoint> {
        if self.ids.is_empty() {
            return None;
        }
        let max_radius = self.max_radius;
        // Start at the triangle nearest in x and walk outwards both ways until
        // the x gap alone rules out anything closer.
        let start = self.centres.partition_point(|c| c.x < p.x);
        let mut best = ClosestPoint {
            point: Point::origin(),
            triangle: usize::MAX,
            distance: f64::INFINITY,
        };
        let visit = |i: usize, best: &mut ClosestPoint| {
            let centre_gap = (self.centres[i] - p).norm() - self.radii[i];
            if centre_gap >= best.distance {
                return;
            }
            let [a, b, c] = &self.corners[i];
            let q = closest_point_on_triangle(p, a, b, c);
            let d = (q - p).norm();
            if d < best.distance || (d == best.distance && self.ids[i] < best.triangle) {
                *best = ClosestPoint {
                    point: q,
                    triangle: self.ids[i],
                    distance: d,
                };
            }
        };
        let mut up = start;
        let mut down = start;
        loop {
            let mut progressed = false;
            if up < self.ids.len() {
                if self.centres[up].x - p.x - max_radius <= best.distance {
                    visit(up, &mut best);
                    up += 1;
                    progressed = true;
                } else {
                    up = self.ids.len();
                }
            }
            if down > 0 {
                if p.x - self.centres[down - 1].x - max_radius <= best.distance {
                    visit(down - 1, &mut best);
                    down -= 1;
                    progressed = true;
                } else {
                    down = 0;
                }
            }
            if !progressed {
                break;
            }
        }
        Some(best)
    }
}

/// The unit normal of triangle `t` (zero for a degenerate one).
pub fn triangle_normal(tri: &[Point; 3]) -> Vector3<f64> {
    let n = (tri[1] - tri[0]).cross(&(tri[2] - tri[0]));
    let len = n.norm();
    if len > 0.0 {
        n / len
    } else {
        Vector3::zeros()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute(p: &Point, a: &Point, b: &Point, c: &Point) -> f64 {
        // Dense barycentric sampling: an upper bound that converges to the true distance.
        let mut best = f64::INFINITY;
        let n = 60;
        for i in 0..=n {
            for j in 0..=(n - i) {
                let u = i as f64 / n as f64;
                let v = j as f64 / n as f64;
                let q = a + (b - a) * u + (c - a) * v;
                best = best.min((q - p).norm());
            }
        }
        best
    }

    #[test]
    fn projection_inside_the_face_and_outside_it() {
        let a = Point::new(0.0, 0.0, 0.0);
        let b = Point::new(1.0, 0.0, 0.0);
        let c = Point::new(0.0, 1.0, 0.0);
        // Figure 3.22 left: the plane projection is inside the face.
        let q = closest_point_on_triangle(&Point::new(0.2, 0.3, 2.0), &a, &b, &c);
        assert!((q - Point::new(0.2, 0.3, 0.0)).norm() < 1e-12);
        // Figure 3.22 right: outside the face, the closest point lies on an edge.
        let q = closest_point_on_triangle(&Point::new(1.0, 1.0, 1.0), &a, &b, &c);
        assert!((q - Point::new(0.5, 0.5, 0.0)).norm() < 1e-12);
        let q = closest_point_on_triangle(&Point::new(-1.0, -2.0, 0.5), &a, &b, &c);
        assert!((q - a).norm() < 1e-12);
    }

    proptest! {
        #[test]
        fn closest_point_is_no_farther_than_any_sample(
            coords in proptest::collection::vec(-2.0f64..2.0, 12)
        ) {
            let pt = |i: usize| Point::new(coords[i], coords[i + 1], coords[i + 2]);
            let (p, a, b, c) = (pt(0), pt(3), pt(6), pt(9));
            let q = closest_point_on_triangle(&p, &a, &b, &c);
            let d = (q - p).norm();
            prop_assert!(d <= brute(&p, &a, &b, &c) + 1e-9);
            // q lies on the triangle: its barycentric area sum matches.
            let area = |x: &Point, y: &Point, z: &Point| (y - x).cross(&(z - x)).norm();
            let total = area(&a, &b, &c);
            let split = area(&q, &b, &c) + area(&a, &q, &c) + area(&a, &b, &q);
            prop_assert!((split - total).abs() <= 1e-7 * (1.0 + total));
        }
    }
}

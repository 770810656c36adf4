//! Closest-point queries on Ω_s (thesis 3.3.7, figure 3.22).
//!
//! The fitting stage only needs "where is the closest point of the surface to
//! this point"; it takes that as a trait, implemented by the surface BVH, so a
//! caller that already has an index over Ω_s hands it in.

use crate::mesh::{CellKind, Point};
use crate::octree::removal::convex_cell_meets_triangle;
use crate::surface::bvh::{Aabb, Bvh};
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
    /// The closest point if it is within `radius` of `p` (the same one
    /// [`SurfaceQuery::closest_point`] gives), else `None`: an index prunes
    /// everything beyond `radius` from the start, which makes the query
    /// cheap for points far from the surface.
    fn closest_point_within(&self, p: &Point, radius: f64) -> Option<ClosestPoint> {
        self.closest_point(p).filter(|c| c.distance <= radius)
    }
    /// [`SurfaceQuery::closest_point`] of `p` given a point `near` on the
    /// surface: the closest point is at most `|p − near|` away, so the
    /// search starts pruned to that radius (a node sliding on Ω_s asks for
    /// the closest point of a candidate a step from where it is; unpruned,
    /// such a query from a node off a fine surface visits boxes in
    /// proportion to its distance over the triangles' size). The answer is
    /// exactly the unpruned one: were `near` a rounding off the surface and
    /// nothing within the radius, the unpruned query runs.
    fn closest_point_near(&self, p: &Point, near: &Point) -> Option<ClosestPoint> {
        // Margins for the rounding of `near` onto the surface and of the norm.
        let radius = (p - near).norm() * (1.0 + 1e-9) + 16.0 * f64::EPSILON * near.coords.norm();
        self.closest_point_within(p, radius)
            .or_else(|| self.closest_point(p))
    }
    /// Whether `p` lies inside the closed surface.
    fn contains(&self, p: &Point) -> bool;
    /// Whether the surface meets the convex cell with corners `pts`.
    fn meets_cell(&self, kind: CellKind, pts: &[Point]) -> bool;
    /// The first point of the surface on the ray `origin + t·dir`, t > 0.
    fn ray_hit(&self, origin: &Point, dir: &Vector3<f64>) -> Option<Point>;
}

impl SurfaceQuery for Bvh {
    /// Figure 3.22: the projection onto the nearest triangle's plane when it
    /// falls inside the triangle, else the nearest point of its edges.
    fn closest_point(&self, p: &Point) -> Option<ClosestPoint> {
        Bvh::closest_point(self, p).map(|(point, triangle, distance)| ClosestPoint {
            point,
            triangle: triangle as usize,
            distance,
        })
    }

    fn closest_point_within(&self, p: &Point, radius: f64) -> Option<ClosestPoint> {
        Bvh::closest_point_within(self, p, radius).map(|(point, triangle, distance)| ClosestPoint {
            point,
            triangle: triangle as usize,
            distance,
        })
    }

    fn contains(&self, p: &Point) -> bool {
        Bvh::contains(self, p)
    }

    fn ray_hit(&self, origin: &Point, dir: &Vector3<f64>) -> Option<Point> {
        self.first_hit(origin, dir).map(|(t, _)| origin + dir * t)
    }

    fn meets_cell(&self, kind: CellKind, pts: &[Point]) -> bool {
        let mut bx = Aabb::empty();
        for q in pts {
            bx.grow(&q.coords);
        }
        self.any_in_box(&bx, |tri| convex_cell_meets_triangle(kind, pts, tri))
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

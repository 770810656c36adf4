//! Regions of interest (thesis 3.3.1–3.3.3): where the octree refines.
//!
//! The thesis' RoI is a convex polyhedron tested with half-spaces (3.3.3).
//! We also take a box, a ball (a tumour), a capsule (a surgical trajectory)
//! and any closed triangle surface. Every shape answers one exact question
//! for the octree: does the closed box meet the region?

use crate::mesh::Point;
use crate::surface::bvh::{Aabb, Bvh};
use crate::surface::TriangleSurface;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

type V3 = Vector3<f64>;

/// The most RoIs one request may have: a leaf of the octree keeps the RoIs
/// it meets as one bit each of a `u32`.
pub const MAX_ROIS: usize = 32;

/// A region of interest as a user gives it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum RoiSpec {
    /// An axis-aligned box from `min` to `max`.
    Box { min: [f64; 3], max: [f64; 3] },
    /// A ball (a tumour).
    Sphere { centre: [f64; 3], radius: f64 },
    /// All points within `radius` of the segment `a`–`b` (a surgical trajectory).
    Capsule {
        a: [f64; 3],
        b: [f64; 3],
        radius: f64,
    },
    /// A closed triangle surface (the thesis' convex polyhedron, or any closed surface).
    #[serde(skip)]
    Surface(TriangleSurface),
}

/// A RoI refused, naming it by its place in the request.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid region of interest {index}: {message}")]
pub struct RoiError {
    pub index: usize,
    pub message: String,
}

/// A region of interest ready for queries.
#[derive(Clone, Debug)]
pub enum Roi {
    Box { min: V3, max: V3 },
    Sphere { centre: V3, radius: f64 },
    Capsule { a: V3, b: V3, radius: f64 },
    Surface(SurfaceRoi),
}

/// A closed triangle surface as a region: its BVH, and its outward
/// half-spaces when it is convex (the thesis' test, 3.3.3).
#[derive(Clone, Debug)]
pub struct SurfaceRoi {
    bvh: Bvh,
    /// Outward unit normal and offset of each face plane, when convex.
    half_spaces: Option<Vec<(V3, f64)>>,
    vertices: Vec<V3>,
    centroid: V3,
}

impl SurfaceRoi {
    pub fn is_convex(&self) -> bool {
        self.half_spaces.is_some()
    }
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Roi {
    /// Checks a user's RoI; `index` names it in errors.
    pub fn from_spec(spec: &RoiSpec, index: usize) -> Result<Roi, RoiError> {
        let bad = |message: String| RoiError { index, message };
        match spec {
            RoiSpec::Box { min, max } => {
                if !finite(min) || !finite(max) {
                    return Err(bad("a box corner is not finite".into()));
                }
                if (0..3).any(|a| min[a] >= max[a]) {
                    return Err(bad(format!(
                        "box min {min:?} is not below max {max:?} on every axis"
                    )));
                }
                Ok(Roi::Box {
                    min: V3::from(*min),
                    max: V3::from(*max),
                })
            }
            RoiSpec::Sphere { centre, radius } => {
                if !finite(centre) || !radius.is_finite() || *radius <= 0.0 {
                    return Err(bad(format!(
                        "sphere needs a finite centre and a positive radius (got {radius})"
                    )));
                }
                Ok(Roi::Sphere {
                    centre: V3::from(*centre),
                    radius: *radius,
                })
            }
            RoiSpec::Capsule { a, b, radius } => {
                if !finite(a) || !finite(b) || !radius.is_finite() || *radius <= 0.0 {
                    return Err(bad(format!(
                        "capsule needs finite end points and a positive radius (got {radius})"
                    )));
                }
                Ok(Roi::Capsule {
                    a: V3::from(*a),
                    b: V3::from(*b),
                    radius: *radius,
                })
            }
            RoiSpec::Surface(surface) => Ok(Roi::Surface(surface_roi(surface).map_err(bad)?)),
        }
    }

    /// The region's bounding box.
    pub fn bounds(&self) -> Aabb {
        match self {
            Roi::Box { min, max } => Aabb::new(*min, *max),
            Roi::Sphere { centre, radius } => {
                Aabb::new(centre - V3::repeat(*radius), centre + V3::repeat(*radius))
            }
            Roi::Capsule { a, b, radius } => Aabb::new(
                a.inf(b) - V3::repeat(*radius),
                a.sup(b) + V3::repeat(*radius),
            ),
            Roi::Surface(s) => s.bvh.bounds(),
        }
    }

    /// Does the box meet the region in more than a point/face (table 3.1's
    /// "inside or intersects")? Box, ball and capsule use exact distance
    /// tests with a strict inequality, so a box that only touches is not refined.
    pub fn meets_box(&self, bx: &Aabb) -> bool {
        match self {
            Roi::Box { min, max } => (0..3).all(|a| bx.min[a] < max[a] && min[a] < bx.max[a]),
            Roi::Sphere { centre, radius } => bx.distance_squared(centre) < radius * radius,
            Roi::Capsule { a, b, radius } => {
                segment_box_distance_squared(a, b, bx) < radius * radius
            }
            Roi::Surface(s) => {
                // The box meets the closed region iff it meets the boundary, or lies
                // inside it (test its centre), or contains it (test one vertex).
                s.bvh.any_overlaps_box(bx)
                    || s.contains(&bx.centre())
                    || s.vertices
                        .first()
                        .is_some_and(|v| (0..3).all(|k| bx.min[k] < v[k] && v[k] < bx.max[k]))
            }
        }
    }

    /// Does the region contain the whole box? (Lets children skip the test.)
    pub fn contains_box(&self, bx: &Aabb) -> bool {
        let corners = (0..8).map(|c| {
            V3::new(
                if c & 1 == 0 { bx.min.x } else { bx.max.x },
                if c & 2 == 0 { bx.min.y } else { bx.max.y },
                if c & 4 == 0 { bx.min.z } else { bx.max.z },
            )
        });
        match self {
            Roi::Box { min, max } => (0..3).all(|a| min[a] <= bx.min[a] && bx.max[a] <= max[a]),
            Roi::Sphere { centre, radius } => {
                corners.into_iter().all(|p| (p - centre).norm() <= *radius)
            }
            // A capsule is convex: containing the corners means containing the box.
            Roi::Capsule { a, b, radius } => corners
                .into_iter()
                .all(|p| segment_point_distance_squared(a, b, &p) <= radius * radius),
            Roi::Surface(s) => match &s.half_spaces {
                Some(_) => corners.into_iter().all(|p| s.contains(&p)),
                None => !s.bvh.any_overlaps_box(bx) && s.contains(&bx.centre()),
            },
        }
    }

    /// Is `p` inside the region or on its boundary? (What the RoI node share
    /// of the report counts.)
    pub fn contains(&self, p: &V3) -> bool {
        match self {
            Roi::Box { min, max } => (0..3).all(|a| min[a] <= p[a] && p[a] <= max[a]),
            Roi::Sphere { centre, radius } => (p - centre).norm_squared() <= radius * radius,
            Roi::Capsule { a, b, radius } => {
                segment_point_distance_squared(a, b, p) <= radius * radius
            }
            Roi::Surface(s) => s.contains(p),
        }
    }

    /// Distance from `p` to the region's core (centre, axis segment or
    /// centroid): the order in which RoI octants are refined (3.3.4).
    pub fn core_distance(&self, p: &V3) -> f64 {
        match self {
            Roi::Box { min, max } => (p - (min + max) * 0.5).norm(),
            Roi::Sphere { centre, .. } => (p - centre).norm(),
            Roi::Capsule { a, b, .. } => segment_point_distance_squared(a, b, p).sqrt(),
            Roi::Surface(s) => (p - s.centroid).norm(),
        }
    }
}

impl SurfaceRoi {
    /// Point inside the region: half-spaces when convex (3.3.3), ray parity otherwise.
    pub fn contains(&self, p: &V3) -> bool {
        match &self.half_spaces {
            Some(planes) => planes.iter().all(|(n, d)| n.dot(p) <= *d),
            None => self.bvh.contains(&Point::from(*p)),
        }
    }
}

fn surface_roi(surface: &TriangleSurface) -> Result<SurfaceRoi, String> {
    if surface.triangles.len() < 4 {
        return Err(format!(
            "a closed surface needs at least 4 triangles, this one has {}",
            surface.triangles.len()
        ));
    }
    if let Some(v) = surface
        .vertices
        .iter()
        .position(|p| !finite(p.coords.as_slice()))
    {
        return Err(format!("vertex {v} has a non-finite coordinate"));
    }
    for (t, tri) in surface.triangles.iter().enumerate() {
        if let Some(&v) = tri.iter().find(|&&v| v as usize >= surface.vertices.len()) {
            return Err(format!(
                "triangle {t} refers to vertex {v}, but there are only {}",
                surface.vertices.len()
            ));
        }
    }
    let vertices: Vec<V3> = surface.vertices.iter().map(|p| p.coords).collect();
    let bvh = Bvh::build(surface);
    let b = bvh.bounds();
    let tolerance = (b.max - b.min).norm() * 1e-9;
    // Orientation from the enclosed volume, so an inward-oriented file still works.
    let volume: f64 = (0..surface.triangles.len())
        .map(|t| {
            let [a, b, c] = surface.triangle(t);
            a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
        })
        .sum();
    if volume.abs() <= tolerance * tolerance * tolerance {
        return Err("the surface encloses no volume".into());
    }
    let sign = volume.signum();
    let mut planes = Vec::with_capacity(surface.triangles.len());
    let mut convex = true;
    for t in 0..surface.triangles.len() {
        let [a, bb, c] = surface.triangle(t);
        let n = (bb - a).cross(&(c - a)) * sign;
        let len = n.norm();
        if len == 0.0 {
            return Err(format!("triangle {t} is degenerate"));
        }
        let n = n / len;
        let d = n.dot(&a.coords);
        if vertices.iter().any(|v| n.dot(v) > d + tolerance) {
            convex = false;
            break;
        }
        planes.push((n, d + tolerance));
    }
    let centroid = vertices.iter().sum::<V3>() / vertices.len() as f64;
    Ok(SurfaceRoi {
        bvh,
        half_spaces: convex.then_some(planes),
        vertices,
        centroid,
    })
}

/// Parses a command-line shape: `box:x0,y0,z0,x1,y1,z1`, `sphere:x,y,z,r` or
/// `capsule:x0,y0,z0,x1,y1,z1,r`. `None` when `text` has none of these
/// prefixes (it is then a surface file path).
pub fn parse_shape(text: &str) -> Option<Result<RoiSpec, String>> {
    let (kind, rest) = text.split_once(':')?;
    let expected = match kind {
        "box" => 6,
        "sphere" => 4,
        "capsule" => 7,
        _ => return None,
    };
    let parse = || -> Result<RoiSpec, String> {
        let values: Vec<f64> = rest
            .split(',')
            .enumerate()
            .map(|(i, v)| {
                v.trim()
                    .parse::<f64>()
                    .map_err(|_| format!("{kind} value {} ({v:?}) is not a number", i + 1))
            })
            .collect::<Result<_, _>>()?;
        if values.len() != expected {
            return Err(format!(
                "{kind} takes {expected} comma-separated numbers, got {}",
                values.len()
            ));
        }
        let v3 = |i: usize| [values[i], values[i + 1], values[i + 2]];
        Ok(match kind {
            "box" => RoiSpec::Box {
                min: v3(0),
                max: v3(3),
            },
            "sphere" => RoiSpec::Sphere {
                centre: v3(0),
                radius: values[3],
            },
            _ => RoiSpec::Capsule {
                a: v3(0),
                b: v3(3),
                radius: values[6],
            },
        })
    };
    Some(parse())
}

/// Squared distance from `p` to the segment `a`–`b`.
pub fn segment_point_distance_squared(a: &V3, b: &V3, p: &V3) -> f64 {
    let d = b - a;
    let len2 = d.norm_squared();
    let t = if len2 == 0.0 {
        0.0
    } else {
        ((p - a).dot(&d) / len2).clamp(0.0, 1.0)
    };
    (a + d * t - p).norm_squared()
}

/// Exact squared distance between the segment `a`–`b` and a box.
///
/// Along the segment the squared distance to the box is a convex piecewise
/// quadratic whose pieces change where the segment crosses a slab plane; we
/// minimise each piece in closed form.
pub fn segment_box_distance_squared(a: &V3, b: &V3, bx: &Aabb) -> f64 {
    let d = b - a;
    let mut breaks = [0.0f64; 8];
    let mut n = 0;
    breaks[n] = 0.0;
    n += 1;
    breaks[n] = 1.0;
    n += 1;
    for axis in 0..3 {
        if d[axis] != 0.0 {
            for bound in [bx.min[axis], bx.max[axis]] {
                let t = (bound - a[axis]) / d[axis];
                if t > 0.0 && t < 1.0 {
                    breaks[n] = t;
                    n += 1;
                }
            }
        }
    }
    let breaks = &mut breaks[..n];
    breaks.sort_by(f64::total_cmp);
    let mut best = f64::INFINITY;
    for w in breaks.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        let mid = a + d * (0.5 * (t0 + t1));
        // On this piece each axis is either clamped to a fixed bound or free.
        let mut num = 0.0;
        let mut den = 0.0;
        let mut clamps = [None; 3];
        for axis in 0..3 {
            let bound = if mid[axis] < bx.min[axis] {
                Some(bx.min[axis])
            } else if mid[axis] > bx.max[axis] {
                Some(bx.max[axis])
            } else {
                None
            };
            if let Some(bound) = bound {
                num += d[axis] * (a[axis] - bound);
                den += d[axis] * d[axis];
            }
            clamps[axis] = bound;
        }
        let t = if den > 0.0 {
            (-num / den).clamp(t0, t1)
        } else {
            t0
        };
        let p = a + d * t;
        let dist: f64 = (0..3)
            .filter_map(|axis| clamps[axis].map(|bound| (p[axis] - bound).powi(2)))
            .sum();
        best = best.min(dist);
    }
    // A degenerate segment has a single break pair (0, 1) handled above; guard anyway.
    best.min(bx.distance_squared(a)).min(bx.distance_squared(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_on_a_region_count_as_inside_it() {
        let roi = |spec: RoiSpec| Roi::from_spec(&spec, 0).unwrap();
        let cube = roi(RoiSpec::Box {
            min: [0.0; 3],
            max: [1.0; 3],
        });
        assert!(cube.contains(&V3::new(0.5, 0.5, 0.5)));
        assert!(cube.contains(&V3::new(1.0, 0.0, 0.5)));
        assert!(!cube.contains(&V3::new(1.0 + 1e-9, 0.5, 0.5)));
        let ball = roi(RoiSpec::Sphere {
            centre: [0.0; 3],
            radius: 2.0,
        });
        assert!(ball.contains(&V3::new(0.0, 2.0, 0.0)));
        assert!(!ball.contains(&V3::new(1.5, 1.5, 0.0)));
        let path = roi(RoiSpec::Capsule {
            a: [0.0; 3],
            b: [0.0, 0.0, 4.0],
            radius: 1.0,
        });
        assert!(path.contains(&V3::new(1.0, 0.0, 2.0)));
        assert!(path.contains(&V3::new(0.0, 0.0, 4.9)));
        assert!(!path.contains(&V3::new(0.8, 0.8, 2.0)));
    }

    fn unit_box() -> Aabb {
        Aabb::new(V3::zeros(), V3::repeat(1.0))
    }

    #[test]
    fn segment_box_distance_matches_dense_sampling() {
        let bx = unit_box();
        let cases = [
            (V3::new(-1.0, 2.0, 0.5), V3::new(2.0, 2.0, 0.5), 1.0),
            (V3::new(2.0, 2.0, 2.0), V3::new(3.0, 3.0, 3.0), 3.0),
            (V3::new(-1.0, -1.0, 0.5), V3::new(2.0, 2.0, 0.5), 0.0),
            (V3::new(-2.0, 1.5, 0.0), V3::new(1.5, -2.0, 0.0), 0.125),
        ];
        for (a, b, expected) in cases {
            let got = segment_box_distance_squared(&a, &b, &bx);
            assert!((got - expected).abs() < 1e-12, "{a:?}-{b:?}: {got}");
            let sampled = (0..=10000)
                .map(|i| bx.distance_squared(&(a + (b - a) * (i as f64 / 10000.0))))
                .fold(f64::INFINITY, f64::min);
            assert!(got <= sampled + 1e-12 && sampled - got < 1e-6);
        }
    }

    #[test]
    fn shapes_meet_boxes_exactly() {
        let bx = unit_box();
        let sphere = Roi::Sphere {
            centre: V3::new(2.0, 2.0, 0.5),
            radius: 2f64.sqrt() + 1e-9,
        };
        assert!(sphere.meets_box(&bx));
        let sphere = Roi::Sphere {
            centre: V3::new(2.0, 2.0, 0.5),
            radius: 2f64.sqrt() - 1e-9,
        };
        assert!(!sphere.meets_box(&bx));
        // Touching a face only is not a volume.
        let touching = Roi::Box {
            min: V3::new(1.0, 0.0, 0.0),
            max: V3::new(2.0, 1.0, 1.0),
        };
        assert!(!touching.meets_box(&bx));
        let capsule = Roi::Capsule {
            a: V3::new(-1.0, 2.0, 0.5),
            b: V3::new(2.0, 2.0, 0.5),
            radius: 1.01,
        };
        assert!(capsule.meets_box(&bx));
        assert!(!Roi::Capsule {
            a: V3::new(-1.0, 2.0, 0.5),
            b: V3::new(2.0, 2.0, 0.5),
            radius: 0.99,
        }
        .meets_box(&bx));
    }

    fn octahedron(scale: f64, centre: V3, inward: bool) -> TriangleSurface {
        let mut s = crate::shapes::octahedron(Point::from(centre), scale);
        if inward {
            for tri in &mut s.triangles {
                tri.swap(1, 2);
            }
        }
        s
    }

    #[test]
    fn convex_surface_uses_half_spaces_whatever_its_orientation() {
        for inward in [false, true] {
            let roi =
                Roi::from_spec(&RoiSpec::Surface(octahedron(1.0, V3::zeros(), inward)), 0).unwrap();
            let Roi::Surface(s) = &roi else { panic!() };
            assert!(s.is_convex());
            assert!(s.contains(&V3::new(0.3, 0.3, 0.3)));
            assert!(!s.contains(&V3::new(0.4, 0.4, 0.4)));
            // A box inside, a box containing it, a box beside it.
            assert!(roi.meets_box(&Aabb::new(V3::repeat(-0.1), V3::repeat(0.1))));
            assert!(roi.meets_box(&Aabb::new(V3::repeat(-5.0), V3::repeat(5.0))));
            assert!(!roi.meets_box(&Aabb::new(V3::repeat(0.4), V3::repeat(0.5))));
        }
    }

    #[test]
    fn non_convex_surface_falls_back_to_ray_parity() {
        // Two octahedra glued into one surface is not convex.
        let mut s = octahedron(1.0, V3::zeros(), false);
        let other = octahedron(1.0, V3::new(3.0, 0.0, 0.0), false);
        let offset = s.vertices.len() as u32;
        s.vertices.extend(other.vertices);
        s.triangles
            .extend(other.triangles.iter().map(|t| t.map(|v| v + offset)));
        let roi = Roi::from_spec(&RoiSpec::Surface(s), 2).unwrap();
        let Roi::Surface(sr) = &roi else { panic!() };
        assert!(!sr.is_convex());
        assert!(sr.contains(&V3::new(3.1, 0.1, 0.1)));
        assert!(!sr.contains(&V3::new(1.5, 0.0, 0.0)));
        assert!(!roi.meets_box(&Aabb::new(V3::new(1.4, -0.1, -0.1), V3::new(1.6, 0.1, 0.1))));
    }

    #[test]
    fn command_line_shapes_parse_and_paths_are_left_alone() {
        assert_eq!(
            parse_shape("sphere:1,2,3,0.5"),
            Some(Ok(RoiSpec::Sphere {
                centre: [1.0, 2.0, 3.0],
                radius: 0.5
            }))
        );
        assert_eq!(
            parse_shape("capsule:0,0,0,1,1,1,0.25"),
            Some(Ok(RoiSpec::Capsule {
                a: [0.0; 3],
                b: [1.0; 3],
                radius: 0.25
            }))
        );
        assert!(matches!(parse_shape("box:0,0,0,1,1"), Some(Err(e)) if e.contains("6")));
        assert!(matches!(parse_shape("box:0,0,x,1,1,1"), Some(Err(e)) if e.contains("value 3")));
        assert_eq!(parse_shape("data/roi.off"), None);
        assert_eq!(parse_shape("C:/data/roi.off"), None);
    }

    #[test]
    fn bad_specs_name_the_roi() {
        let err = Roi::from_spec(
            &RoiSpec::Sphere {
                centre: [0.0; 3],
                radius: -1.0,
            },
            3,
        )
        .unwrap_err();
        assert!(matches!(err, RoiError { index: 3, .. }));
        let err = Roi::from_spec(
            &RoiSpec::Box {
                min: [0.0; 3],
                max: [1.0, 0.0, 1.0],
            },
            1,
        )
        .unwrap_err();
        assert!(matches!(err, RoiError { index: 1, .. }));
    }
}

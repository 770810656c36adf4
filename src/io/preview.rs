//! A compact preview of a volume mesh for a browser to draw (issue 20): its
//! boundary faces, the faces of its worst cells and, on request, the cells a
//! plane cuts (a "crinkle" clip, as ParaView's: whole cells, so the inside
//! shows its real elements), as triangles carrying their cell's scaled
//! Jacobian and region. A 1M-cell mesh sends its surface, not its volume.
//!
//! Layout, little-endian (docs/formats.md "Preview"): `RMPV`, u32 version
//! (1), u32 header length, the JSON header padded with zeros to a multiple
//! of 4 bytes, then `positions` f32 × 3P, `triangles` u32 × 3T (the boundary
//! triangles, then the worst cells', then the clip's), `quality` f32 × T,
//! `region` u8 × T padded to a multiple of 4.

use crate::mesh::{face_key, Cell, FaceKey, Region, VolumeMesh};
use crate::quality::scaled_jacobian::scaled_jacobian;
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use serde_json::json;

pub const PREVIEW_MAGIC: &[u8; 4] = b"RMPV";
pub const PREVIEW_VERSION: u32 = 1;
/// How many of the worst cells the preview highlights.
pub const WORST_CELLS: usize = 100;

/// A plane normal to `axis` (0, 1, 2: x, y, z) at `fraction` of the mesh's
/// bounding box along it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Clip {
    pub axis: usize,
    pub fraction: f64,
}

impl Clip {
    /// Parses `x:0.5` (axis x, y or z; a fraction in [0, 1]).
    pub fn parse(text: &str) -> Result<Clip, String> {
        let (axis, fraction) = text
            .split_once(':')
            .ok_or_else(|| format!("`clip` is `axis:fraction` (x:0.5), not `{text}`"))?;
        let axis = match axis {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            other => return Err(format!("the clip axis is x, y or z, not `{other}`")),
        };
        let fraction: f64 = fraction
            .parse()
            .ok()
            .filter(|f: &f64| (0.0..=1.0).contains(f))
            .ok_or_else(|| format!("the clip fraction is a number in [0, 1], not `{fraction}`"))?;
        Ok(Clip { axis, fraction })
    }
}

/// The scaled Jacobian of every cell, in parallel (what the preview colours by).
pub fn cell_quality(mesh: &VolumeMesh) -> Vec<f32> {
    mesh.cells
        .par_iter()
        .map(|cell| scaled_jacobian(cell.kind, mesh.cell_points(cell).points()) as f32)
        .collect()
}

/// The order of the worst cells: by scaled Jacobian, except that Verdict's
/// sentinel for a cell with a zero-length edge (10³⁰) and NaN come first:
/// such a cell is degenerate, not perfect.
fn badness(quality: f32) -> f32 {
    if quality.is_nan() || quality > 1.0 + 1e-6 {
        f32::NEG_INFINITY
    } else {
        quality
    }
}

/// Triangles of one cell face (a quadrilateral as two), outward as the face.
fn push_face(face: &[u32], out: &mut Vec<[u32; 3]>) {
    out.push([face[0], face[1], face[2]]);
    if face.len() == 4 {
        out.push([face[0], face[2], face[3]]);
    }
}

fn cell_faces(cell: &Cell) -> impl Iterator<Item = Vec<u32>> + '_ {
    cell.kind
        .faces()
        .iter()
        .map(move |local| local.iter().map(|&l| cell.nodes()[l]).collect())
}

/// Triangles, and the cell each belongs to.
type Part = (Vec<[u32; 3]>, Vec<u32>);

/// What every preview of one mesh shares: its cells' quality, its bounding
/// box, its boundary and its worst cells (on a 1M-cell mesh the boundary
/// alone is most of a preview's time; a clip plane that moves needs it once).
pub struct PreviewBase {
    quality: Vec<f32>,
    /// The lowest quality, degenerate cells ranked lowest ([`badness`]).
    min_quality: f32,
    min: [f64; 3],
    max: [f64; 3],
    boundary: Part,
    worst: Part,
    worst_count: usize,
}

impl PreviewBase {
    /// `quality` from [`cell_quality`], one per cell of `mesh`.
    pub fn new(mesh: &VolumeMesh, quality: Vec<f32>) -> PreviewBase {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for p in &mesh.points {
            for a in 0..3 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        // Each part: triangles and the cell each belongs to.
        let mut boundary = (Vec::new(), Vec::new());
        for (cell, face) in mesh.boundary_faces_and_cells() {
            let before = boundary.0.len();
            push_face(&face, &mut boundary.0);
            boundary.1.resize(boundary.0.len(), cell);
            debug_assert!(boundary.0.len() > before);
        }
        let mut order: Vec<u32> = (0..mesh.cells.len() as u32).collect();
        let worst_count = WORST_CELLS.min(order.len());
        let rank = |c: u32| badness(quality[c as usize]);
        let min_quality = quality
            .iter()
            .copied()
            .map(badness)
            .fold(f32::INFINITY, f32::min);
        if worst_count > 0 && worst_count < order.len() {
            order.select_nth_unstable_by(worst_count - 1, |&a, &b| rank(a).total_cmp(&rank(b)));
        }
        let mut worst_cells = order[..worst_count].to_vec();
        worst_cells.sort_by(|&a, &b| rank(a).total_cmp(&rank(b)));
        let mut worst = (Vec::new(), Vec::new());
        for &c in &worst_cells {
            for face in cell_faces(&mesh.cells[c as usize]) {
                push_face(&face, &mut worst.0);
            }
            worst.1.resize(worst.0.len(), c);
        }
        PreviewBase {
            quality,
            min_quality,
            min,
            max,
            boundary,
            worst,
            worst_count,
        }
    }
}

/// The preview of `mesh` (`quality` from [`cell_quality`]); with `clip`,
/// also the faces of the cells the plane cuts that no other cut cell shares.
pub fn preview(mesh: &VolumeMesh, quality: &[f32], clip: Option<Clip>) -> Vec<u8> {
    preview_from(&PreviewBase::new(mesh, quality.to_vec()), mesh, clip)
}

/// [`preview`] on the parts `base` made of the same mesh.
pub fn preview_from(base: &PreviewBase, mesh: &VolumeMesh, clip: Option<Clip>) -> Vec<u8> {
    let PreviewBase {
        quality,
        min_quality,
        min,
        max,
        boundary,
        worst,
        worst_count,
    } = base;
    let (min, max, worst_count, min_quality) = (*min, *max, *worst_count, *min_quality);
    let mut clipped: Part = (Vec::new(), Vec::new());
    let clip_at = clip.map(|c| min[c.axis] + c.fraction * (max[c.axis] - min[c.axis]));
    if let (Some(clip), Some(at)) = (clip, clip_at) {
        let cut: Vec<u32> = (0..mesh.cells.len() as u32)
            .into_par_iter()
            .filter(|&c| {
                let cell = &mesh.cells[c as usize];
                let (lo, hi) =
                    cell.nodes()
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &n| {
                            let x = mesh.points[n as usize][clip.axis];
                            (lo.min(x), hi.max(x))
                        });
                lo <= at && at <= hi
            })
            .collect();
        // Faces two cut cells share are inside the cut layer: never seen.
        let mut uses: FxHashMap<FaceKey, u32> = FxHashMap::default();
        for &c in &cut {
            for face in cell_faces(&mesh.cells[c as usize]) {
                *uses.entry(face_key(&face)).or_insert(0) += 1;
            }
        }
        for &c in &cut {
            for face in cell_faces(&mesh.cells[c as usize]) {
                if uses[&face_key(&face)] == 1 {
                    push_face(&face, &mut clipped.0);
                }
            }
            clipped.1.resize(clipped.0.len(), c);
        }
    }
    // Only the nodes the triangles use, renumbered.
    let mut new_index = vec![u32::MAX; mesh.points.len()];
    let mut positions: Vec<f32> = Vec::new();
    let mut triangles: Vec<u32> = Vec::new();
    let mut cells: Vec<u32> = Vec::new();
    for part in [boundary, worst, &clipped] {
        for (tri, &cell) in part.0.iter().zip(&part.1) {
            for &n in tri {
                if new_index[n as usize] == u32::MAX {
                    new_index[n as usize] = (positions.len() / 3) as u32;
                    let p = mesh.points[n as usize];
                    positions.extend([p.x as f32, p.y as f32, p.z as f32]);
                }
                triangles.push(new_index[n as usize]);
            }
            cells.push(cell);
        }
    }
    let header = json!({
        "points": positions.len() / 3,
        "boundary_triangles": boundary.0.len(),
        "worst_triangles": worst.0.len(),
        "clip_triangles": clipped.0.len(),
        "bounds": [min, max],
        "cells": mesh.cells.len(),
        "worst_cells": worst_count,
        "min_scaled_jacobian": if min_quality.is_finite() { json!(min_quality) } else { json!(null) },
        "clip": match (clip, clip_at) {
            (Some(c), Some(at)) => {
                let axis = ["x", "y", "z"][c.axis];
                json!({"axis": axis, "fraction": c.fraction, "at": at})
            }
            _ => json!(null),
        },
    })
    .to_string();
    let mut out = Vec::with_capacity(
        16 + header.len() + positions.len() * 4 + triangles.len() * 4 + cells.len() * 5,
    );
    out.extend_from_slice(PREVIEW_MAGIC);
    out.extend_from_slice(&PREVIEW_VERSION.to_le_bytes());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    pad4(&mut out);
    for x in &positions {
        out.extend_from_slice(&x.to_le_bytes());
    }
    for i in &triangles {
        out.extend_from_slice(&i.to_le_bytes());
    }
    for &c in &cells {
        out.extend_from_slice(&quality[c as usize].to_le_bytes());
    }
    for &c in &cells {
        out.push(u8::from(mesh.cells[c as usize].tags.region == Region::Roi));
    }
    pad4(&mut out);
    out
}

fn pad4(out: &mut Vec<u8>) {
    while !out.len().is_multiple_of(4) {
        out.push(0);
    }
}

/// A preview read back (for tests and tools).
#[derive(Debug, Clone, PartialEq)]
pub struct Preview {
    pub header: serde_json::Value,
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub quality: Vec<f32>,
    pub region: Vec<u8>,
}

/// Reads a preview, checking its layout; `None` if it is not one.
pub fn read_preview(bytes: &[u8]) -> Option<Preview> {
    let word = |at: usize| -> Option<u32> {
        Some(u32::from_le_bytes(bytes.get(at..at + 4)?.try_into().ok()?))
    };
    if bytes.get(..4)? != PREVIEW_MAGIC || word(4)? != PREVIEW_VERSION {
        return None;
    }
    let header_len = word(8)? as usize;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(12..12 + header_len)?).ok()?;
    let count = |key: &str| header[key].as_u64().map(|n| n as usize);
    let points = count("points")?;
    let triangles =
        count("boundary_triangles")? + count("worst_triangles")? + count("clip_triangles")?;
    let mut at = (12 + header_len).div_ceil(4) * 4;
    let mut take = |n: usize| -> Option<&[u8]> {
        let slice = bytes.get(at..at.checked_add(n)?)?;
        at += n;
        Some(slice)
    };
    let floats = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    };
    let positions = floats(take(points.checked_mul(12)?)?)
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let triangles_list = take(triangles.checked_mul(12)?)?
        .chunks_exact(12)
        .map(|c| {
            std::array::from_fn(|k| {
                u32::from_le_bytes(c[4 * k..4 * k + 4].try_into().expect("4 bytes"))
            })
        })
        .collect();
    let quality = floats(take(triangles * 4)?);
    let region = take(triangles)?.to_vec();
    Some(Preview {
        header,
        positions,
        triangles: triangles_list,
        quality,
        region,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{CellTags, Point};

    /// `n` × 1 × 1 unit hexahedra in a row along x; the first is in a RoI,
    /// the last squashed (a poor cell).
    fn row(n: usize) -> VolumeMesh {
        let mut points = Vec::new();
        for i in 0..=n {
            for (y, z) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
                let squash = if i == n { 0.2 } else { 1.0 };
                points.push(Point::new(i as f64, y * squash, z));
            }
        }
        let cells = (0..n as u32)
            .map(|i| {
                let (a, b) = (4 * i, 4 * i + 4);
                let cell = Cell::hex([a, b, b + 1, a + 1, a + 3, b + 3, b + 2, a + 2]);
                cell.with_tags(CellTags::in_roi(u8::from(i == 0)))
            })
            .collect();
        VolumeMesh::new(points, cells)
    }

    #[test]
    fn a_row_of_cells_sends_its_surface_and_its_worst_cells() {
        let mesh = row(4);
        let quality = cell_quality(&mesh);
        let bytes = preview(&mesh, &quality, None);
        let p = read_preview(&bytes).expect("a preview");
        // 4 cells: 2 ends + 4 × 4 sides = 18 quads = 36 triangles.
        assert_eq!(p.header["boundary_triangles"], 36);
        assert_eq!(p.header["points"], 20);
        assert_eq!(p.header["worst_cells"], 4);
        // The worst cell first: the squashed one, 12 triangles.
        assert_eq!(p.header["worst_triangles"], 48);
        let worst = quality.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(worst < 0.9, "{worst}");
        assert_eq!(p.quality[36], worst);
        assert_eq!(p.header["clip_triangles"], 0);
        assert_eq!(
            p.header["bounds"],
            json!([[0.0, 0.0, 0.0], [4.0, 1.0, 1.0]])
        );
        // The RoI cell's boundary faces are marked, the others not.
        assert_eq!(p.region[..36].iter().filter(|&&r| r == 1).count(), 2 * 5);
        // Every boundary triangle faces outward: its normal leaves the box centre.
        let centre = [2.0f32, 0.5, 0.5];
        for t in &p.triangles[..36] {
            let [a, b, c] = t.map(|i| p.positions[i as usize]);
            let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [
                e1[1] * e2[2] - e1[2] * e2[1],
                e1[2] * e2[0] - e1[0] * e2[2],
                e1[0] * e2[1] - e1[1] * e2[0],
            ];
            let out = [a[0] - centre[0], a[1] - centre[1], a[2] - centre[2]];
            assert!(n[0] * out[0] + n[1] * out[1] + n[2] * out[2] > 0.0);
        }
        assert_eq!(bytes.len() % 4, 0);
        // A degenerate cell (Verdict's 1e30 for a zero-length edge) is the worst, not the best.
        let mut degenerate = quality.clone();
        degenerate[1] = 1e30;
        let p = read_preview(&preview(&mesh, &degenerate, None)).unwrap();
        assert_eq!(p.quality[36], 1e30);
        assert_eq!(p.header["min_scaled_jacobian"], serde_json::Value::Null);
    }

    #[test]
    fn a_clip_sends_the_cells_the_plane_cuts() {
        let mesh = row(4);
        let quality = cell_quality(&mesh);
        // x = 1.6: cuts the second cell only; its six faces.
        let p = read_preview(&preview(
            &mesh,
            &quality,
            Some(Clip {
                axis: 0,
                fraction: 0.4,
            }),
        ))
        .unwrap();
        assert_eq!(p.header["clip_triangles"], 12);
        assert_eq!(p.header["clip"]["at"], 1.6);
        // x = 2: on the shared face of cells 1 and 2; the face they share is left out.
        let p = read_preview(&preview(
            &mesh,
            &quality,
            Some(Clip {
                axis: 0,
                fraction: 0.5,
            }),
        ))
        .unwrap();
        assert_eq!(p.header["clip_triangles"], 20);
        assert_eq!(
            Clip::parse("z:1"),
            Ok(Clip {
                axis: 2,
                fraction: 1.0
            })
        );
        for bad in ["x", "w:0.5", "x:1.5", "x:nan", "y:-0.1"] {
            assert!(Clip::parse(bad).is_err(), "{bad}");
        }
        assert!(read_preview(b"RMPV").is_none());
        assert!(read_preview(&[0u8; 64]).is_none());
    }
}

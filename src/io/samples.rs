//! Small meshes built in code, for round-trip tests, fuzz seeds and the
//! sample files checked with VTK (`examples/write_samples.rs`).

use crate::mesh::{Cell, CellTags, Point, VolumeMesh};

/// A conforming mixed mesh with one cell of each kind, all valid (positive
/// volume in VTK's convention): a unit hexahedron, a prism on its x = 1 face,
/// a pyramid on its top face and a tetrahedron on one of the pyramid's
/// triangles. The hexahedron is in RoI 1 and the pyramid in RoI 2; the boundary is
/// marked from the faces used once (here every cell touches it).
pub fn mixed_mesh() -> VolumeMesh {
    let p = Point::new;
    let points = vec![
        p(0., 0., 0.),
        p(1., 0., 0.),
        p(1., 1., 0.),
        p(0., 1., 0.),
        p(0., 0., 1.),
        p(1., 0., 1.),
        p(1., 1., 1.),
        p(0., 1., 1.),
        p(2., 0., 0.),
        p(2., 1., 0.),
        p(0.5, 0.5, 1.6),
        p(0.5, -0.6, 1.3),
    ];
    let cells = vec![
        Cell::hex([0, 1, 2, 3, 4, 5, 6, 7]).with_tags(CellTags::in_roi(1)),
        Cell::prism([1, 5, 8, 2, 6, 9]),
        Cell::pyramid([4, 5, 6, 7, 10]).with_tags(CellTags::in_roi(2)),
        Cell::tet([4, 5, 10, 11]),
    ];
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.mark_boundary();
    mesh
}

/// A block of `n`×`n`×`n` unit hexahedra with an interior (cells not on the
/// boundary) and every eighth cell in a RoI (RoI 1 or 2 by the parity of
/// its x index); for tests that need interior
/// cells and nodes.
pub fn hex_block(n: u32) -> VolumeMesh {
    let id = |i: u32, j: u32, k: u32| (k * (n + 1) + j) * (n + 1) + i;
    let mut points = Vec::new();
    for k in 0..=n {
        for j in 0..=n {
            for i in 0..=n {
                points.push(Point::new(i as f64, j as f64, k as f64));
            }
        }
    }
    let mut cells = Vec::new();
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let c = Cell::hex([
                    id(i, j, k),
                    id(i + 1, j, k),
                    id(i + 1, j + 1, k),
                    id(i, j + 1, k),
                    id(i, j, k + 1),
                    id(i + 1, j, k + 1),
                    id(i + 1, j + 1, k + 1),
                    id(i, j + 1, k + 1),
                ]);
                let roi_id = if (i + j + k) % 8 == 0 {
                    1 + (i % 2) as u8
                } else {
                    0
                };
                cells.push(c.with_tags(CellTags::in_roi(roi_id)));
            }
        }
    }
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.mark_boundary();
    mesh
}

//! Label images as input (issue 21): files written by the reference tools
//! (nibabel, pynrrd) read with the transform they state, and phantoms made
//! here as label images meshed by the default pipeline: the mesh's
//! boundary within half a voxel of the analytic surface (both ways), its
//! volume within 2%, no inverted cell, minimum scaled Jacobian ≥ 0.2; the
//! same phantom saved as NIfTI and as NRRD gives the same mesh.

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use roimesh::fit::report::boundary_surface;
use roimesh::labels::{
    write_nifti1, write_nrrd, Coordinates, ExtractOptions, LabelImage, LabelRef, LabelSelection,
};
use roimesh::mesh::{Point, VolumeMesh};
use roimesh::pipeline::labels::{parse_label_image, surfaces_from_labels, Limits};
use roimesh::pipeline::mesh::{run_mesh, MeshReport};
use roimesh::pipeline::{MeshOptions, MeshRequest, Progress, RoiSpec};
use roimesh::quality::jacobian::corner_determinants;
use roimesh::quality::scaled_jacobian::scaled_jacobian;
use roimesh::surface::bvh::Bvh;
use std::path::Path;

fn fixtures() -> &'static Path {
    Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/labels"
    ))
}

#[test]
fn label_images_written_by_nibabel_and_pynrrd_read_with_their_transforms() {
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixtures().join("expected.json")).unwrap()).unwrap();
    let expected = expected.as_object().unwrap();
    assert_eq!(expected.len(), 6);
    for (name, want) in expected {
        let bytes = std::fs::read(fixtures().join(name)).unwrap();
        let image = parse_label_image(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        let shape: Vec<usize> = serde_json::from_value(want["shape"].clone()).unwrap();
        assert_eq!(image.dims.to_vec(), shape, "{name}");
        let affine: Vec<Vec<f64>> = serde_json::from_value(want["ras_affine"].clone()).unwrap();
        let affine = Matrix4::from_fn(|r, c| affine[r][c]);
        let linear = affine.fixed_view::<3, 3>(0, 0).into_owned();
        let offset = affine.fixed_view::<3, 1>(0, 3).into_owned();
        assert!(
            (image.linear - linear).abs().max() < 1e-6,
            "{name}: {} vs {linear}",
            image.linear
        );
        assert!((image.offset - offset).abs().max() < 1e-6, "{name}");
        for (label, count) in want["label_counts"].as_object().unwrap() {
            let value: i32 = label.parse().unwrap();
            let found = image.layers[0].iter().filter(|&&v| v == value).count();
            assert_eq!(
                found as u64,
                count.as_u64().unwrap(),
                "{name}: label {label}"
            );
        }
        // The label-1 voxels' centroid in RAS, as the tool computed it.
        let [nx, ny, _] = image.dims;
        let (mut sum, mut n) = (Vector3::zeros(), 0.0);
        for (v, &label) in image.layers[0].iter().enumerate() {
            if label == 1 {
                let index = Vector3::new(
                    (v % nx) as f64,
                    ((v / nx) % ny) as f64,
                    (v / (nx * ny)) as f64,
                );
                sum += image.linear * index + image.offset;
                n += 1.0;
            }
        }
        let centroid: Vec<f64> =
            serde_json::from_value(want["centroid_ras_label1"].clone()).unwrap();
        assert!(
            (sum / n - Vector3::from_vec(centroid)).norm() < 1e-5,
            "{name}"
        );
        if let Some(segments) = want.get("segments") {
            let names: Vec<(String, i32)> = image
                .segments
                .iter()
                .map(|s| (s.name.clone(), s.label_value))
                .collect();
            let want: Vec<(String, i32)> = segments
                .as_array()
                .unwrap()
                .iter()
                .map(|s| {
                    (
                        s["name"].as_str().unwrap().to_string(),
                        s["label_value"].as_i64().unwrap() as i32,
                    )
                })
                .collect();
            assert_eq!(names, want, "{name}");
        }
    }
    // The same volume saved in LPS by pynrrd and in RAS by nibabel: one
    // surface in world coordinates (NIfTI-1 keeps the map in f32).
    let surface = |file: &str| {
        let image = parse_label_image(&std::fs::read(fixtures().join(file)).unwrap()).unwrap();
        let tumour = LabelSelection(vec![LabelRef::Value(2)]);
        roimesh::labels::extract_surface(&image, &tumour, &ExtractOptions::default())
            .unwrap()
            .surface
    };
    let (nrrd, nifti) = (surface("lps.nrrd"), surface("oblique.nii.gz"));
    assert_eq!(nrrd.triangles, nifti.triangles);
    let gap = nrrd
        .vertices
        .iter()
        .zip(&nifti.vertices)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(gap < 1e-5, "{gap}");
}

/// A map from voxel index to RAS mm: rotated, with these voxel edges, and
/// rounded to f32 as NIfTI-1 stores it, so that the NIfTI and NRRD copies
/// of a phantom hold the same geometry to the bit.
fn grid(spacing: [f64; 3], angles: (f64, f64, f64)) -> Matrix3<f64> {
    let linear = Rotation3::from_euler_angles(angles.0, angles.1, angles.2).matrix()
        * Matrix3::from_diagonal(&Vector3::from(spacing));
    linear.map(|v| v as f32 as f64)
}

/// The label image of `inside` on a grid of `dims` voxels centred on `centre`.
fn phantom(
    dims: [usize; 3],
    linear: Matrix3<f64>,
    centre: Vector3<f64>,
    label: impl Fn(&Vector3<f64>) -> i32 + Sync,
) -> LabelImage {
    let middle = linear
        * Vector3::new(
            (dims[0] - 1) as f64 / 2.0,
            (dims[1] - 1) as f64 / 2.0,
            (dims[2] - 1) as f64 / 2.0,
        );
    let offset = (centre - middle).map(|v| v as f32 as f64);
    LabelImage::sampled(dims, linear, offset, label)
}

/// Distance of a point from an analytic surface.
type Distance<'a> = Box<dyn Fn(&Vector3<f64>) -> f64 + 'a>;

struct Analytic<'a> {
    name: &'a str,
    /// Distance of a point from the analytic surface.
    distance: Distance<'a>,
    /// Points on it, dense enough that the mesh's distance from them is
    /// the surface's.
    samples: Vec<Point>,
    volume: f64,
    /// Half a voxel (of its longest edge), mm.
    half_voxel: f64,
}

fn mesh_labels(
    image: &LabelImage,
    organ: LabelSelection,
    roi: RoiSpec,
    label_rois: &[(usize, LabelSelection)],
    budget: usize,
) -> (MeshReport, VolumeMesh) {
    let made = surfaces_from_labels(
        image,
        &organ,
        label_rois,
        &ExtractOptions::default(),
        &Limits::default(),
    )
    .unwrap();
    let mut rois = vec![roi];
    rois.extend(made.rois.into_iter().map(RoiSpec::Surface));
    let request = MeshRequest {
        surface: made.surface,
        rois,
        node_budget: budget,
        options: MeshOptions::default(),
    };
    let out = run_mesh(&request, &Progress::silent()).unwrap();
    (out.report, out.mesh)
}

/// The checks every phantom's mesh must pass; prints the figures.
fn check(analytic: &Analytic, report: &MeshReport, mesh: &VolumeMesh) {
    let name = analytic.name;
    let fit = report.fit.as_ref().expect("fitted by default");
    assert!(report.nodes <= report.node_budget, "{name}");
    assert_eq!(report.invalid_elements, 0, "{name}");
    let mut worst_sj: f64 = 1.0;
    for cell in &mesh.cells {
        let cp = mesh.cell_points(cell);
        assert!(
            corner_determinants(cell.kind, cp.points()).min() > 0.0,
            "{name}: an inverted {:?}",
            cell.kind
        );
        worst_sj = worst_sj.min(scaled_jacobian(cell.kind, cp.points()));
    }
    assert!(worst_sj >= 0.2, "{name}: scaled Jacobian {worst_sj}");
    // Mesh boundary → analytic surface: nodes and face centroids.
    let boundary = boundary_surface(mesh);
    let mut to_analytic: f64 = 0.0;
    for t in 0..boundary.triangles.len() {
        let [a, b, c] = boundary.triangle(t);
        for p in [
            a.coords,
            b.coords,
            c.coords,
            (a.coords + b.coords + c.coords) / 3.0,
        ] {
            to_analytic = to_analytic.max((analytic.distance)(&p));
        }
    }
    // Analytic surface → mesh boundary.
    let (to_mesh, _) =
        Bvh::build(&boundary).max_and_strided_distances(&analytic.samples, usize::MAX);
    let volume = roimesh::fit::report::enclosed_volume(&boundary);
    let volume_error = volume / analytic.volume - 1.0;
    eprintln!(
        "{name}: {} of {} nodes, RoI share {:.3}, boundary → surface {:.3} mm, surface → boundary {:.3} mm (half a voxel {:.3} mm), volume {:+.3}%, min scaled Jacobian {worst_sj:.3}, fit Hausdorff to the label surface {:.3}%",
        report.nodes,
        report.node_budget,
        report.roi_node_share,
        to_analytic,
        to_mesh,
        analytic.half_voxel,
        100.0 * volume_error,
        100.0 * fit.hausdorff_relative
    );
    assert!(
        report.nodes as f64 >= 0.9 * report.node_budget as f64,
        "{name}: {} nodes",
        report.nodes
    );
    assert!(
        to_analytic <= analytic.half_voxel,
        "{name}: boundary {to_analytic} mm from the surface"
    );
    assert!(
        to_mesh <= analytic.half_voxel,
        "{name}: surface {to_mesh} mm from the boundary"
    );
    assert!(
        volume_error.abs() <= 0.02,
        "{name}: volume {volume_error:+}"
    );
}

/// A ball as the analytic surface.
fn ball(name: &str, centre: Vector3<f64>, radius: f64, half_voxel: f64) -> Analytic<'_> {
    Analytic {
        name,
        distance: Box::new(move |p| ((p - centre).norm() - radius).abs()),
        samples: roimesh::shapes::icosphere(Point::from(centre), radius, 5).vertices,
        volume: 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3),
        half_voxel,
    }
}

#[test]
fn a_ball_phantom_is_meshed_within_half_a_voxel() {
    let (centre, radius) = (Vector3::new(10.0, -20.0, 35.0), 12.0);
    let image = phantom([34, 34, 34], grid([1.0; 3], (0.0, 0.0, 0.0)), centre, |p| {
        i32::from((p - centre).norm() <= radius)
    });
    let (report, mesh) = mesh_labels(
        &image,
        LabelSelection::all(),
        RoiSpec::Sphere {
            centre: (centre + Vector3::new(4.0, 0.0, 0.0)).into(),
            radius: 5.0,
        },
        &[],
        20_000,
    );
    check(&ball("ball", centre, radius, 0.5), &report, &mesh);
}

#[test]
fn a_torus_phantom_is_meshed_within_half_a_voxel() {
    let centre = Vector3::new(0.0, 0.0, 0.0);
    let (major, minor) = (13.0, 5.0);
    let distance = move |p: &Vector3<f64>| {
        let q = p - centre;
        let ring = (q.x * q.x + q.y * q.y).sqrt() - major;
        ((ring * ring + q.z * q.z).sqrt() - minor).abs()
    };
    let image = phantom([42, 42, 16], grid([1.0; 3], (0.0, 0.0, 0.0)), centre, |p| {
        let q = p - centre;
        let ring = (q.x * q.x + q.y * q.y).sqrt() - major;
        i32::from(ring * ring + q.z * q.z <= minor * minor)
    });
    let samples: Vec<Point> = (0..720)
        .flat_map(|i| {
            (0..240).map(move |j| {
                let (u, v) = (
                    i as f64 / 720.0 * std::f64::consts::TAU,
                    j as f64 / 240.0 * std::f64::consts::TAU,
                );
                let r = major + minor * v.cos();
                Point::new(r * u.cos(), r * u.sin(), minor * v.sin())
            })
        })
        .collect();
    let (report, mesh) = mesh_labels(
        &image,
        LabelSelection::all(),
        RoiSpec::Sphere {
            centre: [major, 0.0, 0.0],
            radius: 6.0,
        },
        &[],
        20_000,
    );
    check(
        &Analytic {
            name: "torus",
            distance: Box::new(distance),
            samples,
            volume: 2.0 * std::f64::consts::PI.powi(2) * major * minor * minor,
            half_voxel: 0.5,
        },
        &report,
        &mesh,
    );
}

#[test]
fn two_touching_labels_mesh_as_one_body_and_a_label_is_a_roi() {
    // A ball whose half x > 0 is label 1 and the rest label 2, with a small
    // tumour (label 3) inside label 1.
    let (centre, radius) = (Vector3::new(0.0, 0.0, 0.0), 12.0);
    let tumour = Vector3::new(5.0, 0.0, 0.0);
    let image = phantom([34, 34, 34], grid([1.0; 3], (0.0, 0.0, 0.0)), centre, |p| {
        if (p - tumour).norm() <= 3.5 {
            3
        } else if (p - centre).norm() <= radius {
            if p.x > 0.0 {
                1
            } else {
                2
            }
        } else {
            0
        }
    });
    let (report, mesh) = mesh_labels(
        &image,
        LabelSelection::all(),
        RoiSpec::Box {
            min: [-1.0, -1.0, -1.0],
            max: [1.0, 1.0, 1.0],
        },
        &[(1, LabelSelection(vec![LabelRef::Value(3)]))],
        20_000,
    );
    assert_eq!(
        report.surface.as_ref().unwrap().components,
        1,
        "one body, no interface between the labels"
    );
    check(&ball("two labels", centre, radius, 0.5), &report, &mesh);
    // The tumour's RoI took its share: the nodes within it are refined.
    let in_tumour = mesh
        .points
        .iter()
        .filter(|p| (p.coords - tumour).norm() <= 3.5)
        .count();
    assert!(in_tumour >= 150, "{in_tumour} nodes in the tumour");
}

#[test]
fn an_oblique_anisotropic_phantom_is_the_same_mesh_from_nifti_and_from_nrrd() {
    // 0.5 × 0.5 × 2 mm voxels, the grid turned about all three axes.
    let linear = grid([0.5, 0.5, 2.0], (0.35, -0.25, 0.6));
    let (centre, radius) = (Vector3::new(-30.0, 12.0, 48.0), 9.0);
    let image = phantom([48, 48, 16], linear, centre, |p| {
        i32::from((p - centre).norm() <= radius)
    });
    let from = |bytes: Vec<u8>| {
        let image = parse_label_image(&bytes).unwrap();
        mesh_labels(
            &image,
            LabelSelection::all(),
            RoiSpec::Sphere {
                centre: (centre + Vector3::new(0.0, 0.0, 4.0)).into(),
                radius: 4.0,
            },
            &[],
            20_000,
        )
    };
    let (report, mesh) = from(write_nifti1(&image, true));
    let (_, from_nrrd) = from(write_nrrd(&image, Coordinates::Lps, true));
    assert_eq!(
        mesh.points, from_nrrd.points,
        "the NRRD (LPS) copy gives the same mesh"
    );
    assert_eq!(mesh.cells, from_nrrd.cells);
    // The two-sided bound is half the voxel's longest edge; the figures
    // printed show it in the finest edge too.
    check(
        &ball("oblique 0.5 × 0.5 × 2 mm", centre, radius, 1.0),
        &report,
        &mesh,
    );
}

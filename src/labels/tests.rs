use super::*;
use crate::surface::{validate, validate_with};
use nalgebra::{Matrix3, Rotation3, Vector3};

fn ball_image(
    dims: [usize; 3],
    linear: Matrix3<f64>,
    offset: Vector3<f64>,
    centre: Vector3<f64>,
    radius: f64,
) -> LabelImage {
    LabelImage::sampled(dims, linear, offset, |p| {
        i32::from((p - centre).norm() <= radius)
    })
}

fn oblique(spacing: [f64; 3]) -> Matrix3<f64> {
    let rotation = Rotation3::from_euler_angles(0.3, -0.2, 0.5);
    rotation.matrix() * Matrix3::from_diagonal(&Vector3::from(spacing))
}

/// The largest distance of the surface's vertices from the sphere.
fn radial_error(
    surface: &crate::surface::TriangleSurface,
    centre: Vector3<f64>,
    radius: f64,
) -> f64 {
    surface
        .vertices
        .iter()
        .map(|p| ((p.coords - centre).norm() - radius).abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_ball_gives_a_closed_outward_surface_within_half_a_voxel_and_its_volume() {
    let centre = Vector3::new(16.3, 15.8, 16.1);
    let image = ball_image(
        [32, 32, 32],
        Matrix3::identity(),
        Vector3::zeros(),
        centre,
        10.0,
    );
    let made = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    let error = radial_error(&made.surface, centre, 10.0);
    let valid = validate(made.surface).expect("closed, manifold, not self-intersecting");
    assert_eq!(valid.report().components, 1);
    assert!(
        !valid.report().flipped,
        "the triangles face outwards as made"
    );
    let exact = 4.0 / 3.0 * std::f64::consts::PI * 1000.0;
    let volume_error = (made.report.volume_mm3 - exact) / exact;
    // The labels leave the boundary anywhere between an inside and an
    // outside voxel centre; at the poles, where the ball's cap is flattest
    // on the grid, the smooth surface stays 0.44 voxels inside it.
    assert!(error < 0.45, "{error} voxels");
    assert!(volume_error.abs() < 0.002, "{volume_error}");
    assert!((valid.report().enclosed_volume - made.report.volume_mm3).abs() < 1e-6 * exact);
    assert_eq!(made.report.labels, vec![1]);
}

#[test]
fn an_oblique_anisotropic_grid_keeps_the_ball_within_half_its_finest_voxel() {
    let spacing = [0.5, 0.5, 2.0];
    let linear = oblique(spacing);
    let centre = Vector3::new(3.0, -4.0, 7.5);
    let radius = 6.0;
    // Index space of a 36 × 36 × 12 grid centred on the ball.
    let middle = linear * Vector3::new(17.5, 17.5, 5.5);
    let image = ball_image([36, 36, 12], linear, centre - middle, centre, radius);
    let made = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    let error = radial_error(&made.surface, centre, radius);
    let exact = 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3);
    let volume_error = (made.report.volume_mm3 - exact) / exact;
    validate(made.surface).expect("closed and manifold");
    // Half the coarsest voxel edge; the volume as the voxels'.
    assert!(error < 0.5 * 2.0, "{error} mm");
    assert!(volume_error.abs() < 0.01, "{volume_error}");
}

#[test]
fn a_reversing_transform_reverses_the_triangles() {
    let linear = Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0));
    let centre = Vector3::new(-10.0, 10.0, 10.0);
    let image = ball_image(
        [20, 20, 20],
        linear,
        Vector3::new(0.0, 0.0, 0.0),
        centre,
        6.0,
    );
    let made = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    assert!(made.surface.signed_volume() > 0.0);
    let valid = validate(made.surface).unwrap();
    assert!(!valid.report().flipped);
}

#[test]
fn a_plate_one_voxel_thick_is_kept_and_a_speck_is_dropped_with_a_warning() {
    let image = LabelImage::sampled([30, 30, 30], Matrix3::identity(), Vector3::zeros(), |p| {
        let plate = (5.0..=24.0).contains(&p.x) && (5.0..=24.0).contains(&p.y) && p.z == 15.0;
        let speck = p.x == 2.0 && p.y == 2.0 && p.z == 2.0;
        i32::from(plate || speck)
    });
    // The speck is a quarter of a percent of the plate.
    let options = ExtractOptions {
        min_component_share: 0.01,
        ..ExtractOptions::default()
    };
    let made = extract_surface(&image, &LabelSelection::all(), &options).unwrap();
    assert_eq!(made.report.components, 1);
    assert_eq!(made.report.dropped_components, 1);
    assert_eq!(made.warnings.len(), 1, "{:?}", made.warnings);
    let valid = validate(made.surface).unwrap();
    // The plate is 20 × 20 × 1 voxels, and its surface encloses as much.
    assert!(
        (valid.report().enclosed_volume - 400.0).abs() < 4.0,
        "{}",
        valid.report().enclosed_volume
    );
}

#[test]
fn a_hollow_ball_keeps_its_cavity() {
    let centre = Vector3::new(15.0, 15.0, 15.0);
    let image = LabelImage::sampled([30, 30, 30], Matrix3::identity(), Vector3::zeros(), |p| {
        let r = (p - centre).norm();
        i32::from((5.0..=11.0).contains(&r))
    });
    let made = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    assert_eq!(made.report.components, 2);
    let exact = 4.0 / 3.0 * std::f64::consts::PI * (11f64.powi(3) - 5f64.powi(3));
    assert!(
        (made.report.volume_mm3 - exact).abs() < 0.03 * exact,
        "{} vs {exact}",
        made.report.volume_mm3
    );
    let valid = validate(made.surface).unwrap();
    assert_eq!(valid.report().components, 2);
}

#[test]
fn labels_are_selected_by_value_and_by_segment_name() {
    let mut image = LabelImage::sampled([20, 20, 20], Matrix3::identity(), Vector3::zeros(), |p| {
        if (p - Vector3::new(10.0, 10.0, 10.0)).norm() <= 3.0 {
            2
        } else if (p - Vector3::new(10.0, 10.0, 10.0)).norm() <= 7.0 {
            1
        } else {
            0
        }
    });
    image.segments = vec![
        Segment {
            name: "Brain".into(),
            layer: 0,
            label_value: 1,
        },
        Segment {
            name: "Tumor".into(),
            layer: 0,
            label_value: 2,
        },
    ];
    assert_eq!(
        LabelSelection::all().resolve(&image).unwrap(),
        vec![(0, 1), (0, 2)]
    );
    let tumour = LabelSelection(vec![LabelRef::parse("tumor")]);
    assert_eq!(tumour.resolve(&image).unwrap(), vec![(0, 2)]);
    let err = LabelSelection(vec![LabelRef::Value(17)])
        .resolve(&image)
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "label 17 is not in the image: it holds 1, 2; segments Brain, Tumor"
    );
    // The tumour alone is a smaller ball than the union.
    let small = extract_surface(&image, &tumour, &ExtractOptions::default()).unwrap();
    let all = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    assert!(small.report.volume_mm3 < 0.2 * all.report.volume_mm3);
    // In JSON a number-like string is a value, as on the command line.
    let from_json: Vec<LabelRef> = serde_json::from_str(r#"[17, "18", "Tumor"]"#).unwrap();
    assert_eq!(
        from_json,
        vec![
            LabelRef::Value(17),
            LabelRef::Value(18),
            LabelRef::Name("Tumor".into())
        ]
    );
    assert!(matches!(
        LabelRef::parse_list("3,,4"),
        Err(LabelError::InvalidLabelList { .. })
    ));
}

#[test]
fn lps_output_is_the_ras_surface_turned_about_z() {
    let image = ball_image(
        [20, 20, 20],
        Matrix3::identity(),
        Vector3::new(1.0, 2.0, 3.0),
        Vector3::new(11.0, 12.0, 13.0),
        5.0,
    );
    let ras = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default()).unwrap();
    let lps = extract_surface(
        &image,
        &LabelSelection::all(),
        &ExtractOptions {
            coordinates: Coordinates::Lps,
            ..ExtractOptions::default()
        },
    )
    .unwrap();
    for (a, b) in ras.surface.vertices.iter().zip(&lps.surface.vertices) {
        assert_eq!((a.x, a.y, a.z), (-b.x, -b.y, b.z));
    }
    assert!(lps.surface.signed_volume() > 0.0);
}

#[test]
fn nifti_and_nrrd_written_here_read_back_the_same_image() {
    let linear = oblique([0.8, 0.9, 1.5]);
    let image = ball_image(
        [12, 10, 8],
        linear,
        Vector3::new(-3.0, 4.0, 5.0),
        Vector3::new(0.0, 8.0, 10.0),
        4.0,
    );
    for bytes in [
        write_nifti1(&image, false),
        write_nifti1(&image, true),
        write_nrrd(&image, Coordinates::Lps, true),
        write_nrrd(&image, Coordinates::Ras, false),
    ] {
        let read = parse_label_image(&bytes).unwrap();
        assert_eq!(read.dims, image.dims);
        assert_eq!(read.layers, image.layers);
        // NIfTI-1 keeps the map in f32.
        assert!(
            (read.linear - image.linear).abs().max() < 1e-6,
            "{:?}",
            read.format
        );
        assert!(
            (read.offset - image.offset).abs().max() < 1e-5,
            "{:?}",
            read.format
        );
    }
}

fn nifti_header() -> Vec<u8> {
    let image = LabelImage::sampled([4, 4, 4], Matrix3::identity(), Vector3::zeros(), |_| 1);
    write_nifti1(&image, false)
}

fn set(bytes: &mut [u8], at: usize, value: &[u8]) {
    bytes[at..at + value.len()].copy_from_slice(value);
}

#[test]
fn bad_nifti_headers_are_typed_errors_naming_the_field() {
    let good = nifti_header();
    assert!(parse_label_image(&good).is_ok());

    let err = parse_label_image(&good[..200]).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::Truncated {
                what: "the header",
                ..
            }
        ),
        "{err}"
    );
    let err = parse_label_image(&good[..good.len() - 1]).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::Truncated {
                what: "the voxels",
                ..
            }
        ),
        "{err}"
    );

    let mut complex = good.clone();
    set(&mut complex, 70, &32i16.to_le_bytes());
    let err = parse_label_image(&complex).unwrap_err();
    assert_eq!(
        err.to_string(),
        "NIfTI-1: voxel type complex64 is not supported (use an integer or float type)"
    );

    let mut huge = good.clone();
    for n in 0..3 {
        set(&mut huge, 42 + 2 * n, &10000i16.to_le_bytes());
    }
    let err = parse_label_image(&huge).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::TooLarge {
                voxels: 1_000_000_000_000,
                ..
            }
        ),
        "{err}"
    );

    let mut four_d = good.clone();
    set(&mut four_d, 40, &4i16.to_le_bytes());
    set(&mut four_d, 48, &2i16.to_le_bytes());
    let err = parse_label_image(&four_d).unwrap_err();
    assert!(err.to_string().contains("dim[4]"), "{err}");

    let mut flat = good.clone();
    set(&mut flat, 280 + 32 + 8, &0f32.to_le_bytes());
    let err = parse_label_image(&flat).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::SingularTransform {
                source_name: "sform",
                ..
            }
        ),
        "{err}"
    );

    let mut pair = good.clone();
    set(&mut pair, 344, b"ni1\0");
    let err = parse_label_image(&pair).unwrap_err();
    assert!(err.to_string().contains(".hdr/.img pair"), "{err}");

    let mut floats = good[..352].to_vec();
    set(&mut floats, 70, &16i16.to_le_bytes());
    set(&mut floats, 72, &32i16.to_le_bytes());
    for v in 0..64 {
        let value = if v == 5 { f32::NAN } else { 1.0 };
        floats.extend_from_slice(&value.to_le_bytes());
    }
    let err = parse_label_image(&floats).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::NotALabel {
                i: 1,
                j: 1,
                k: 0,
                ..
            }
        ),
        "{err}"
    );

    let err = parse_label_image(b"hello, world").unwrap_err();
    assert!(matches!(err, LabelError::UnknownFormat(_)), "{err}");
}

#[test]
fn a_gzip_bomb_is_refused_on_its_header_and_a_short_stream_on_its_length() {
    use std::io::Write;
    // A header claiming 10^12 voxels: refused before any voxel is inflated.
    let mut huge = nifti_header();
    for n in 0..3 {
        set(&mut huge, 42 + 2 * n, &10000i16.to_le_bytes());
    }
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    encoder.write_all(&huge).unwrap();
    // 64 MiB of zeros after it, which must never be inflated.
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..64 {
        encoder.write_all(&zeros).unwrap();
    }
    let bomb = encoder.finish().unwrap();
    assert!(bomb.len() < 1 << 20);
    let err = parse_label_image(&bomb).unwrap_err();
    assert!(matches!(err, LabelError::TooLarge { .. }), "{err}");

    // A header within the limit (2^27 voxels) whose stream ends early.
    let mut big = nifti_header();
    for n in 0..3 {
        set(&mut big, 42 + 2 * n, &512i16.to_le_bytes());
    }
    let gz = write_gz(&big);
    let err = parse_label_image(&gz).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::Truncated {
                what: "the voxels",
                ..
            }
        ),
        "{err}"
    );

    let mut corrupt = write_gz(&nifti_header());
    let n = corrupt.len();
    corrupt[n / 2] ^= 0xff;
    assert!(parse_label_image(&corrupt).is_err());
}

#[test]
fn the_guarantees_are_trusted_only_on_a_well_conditioned_grid() {
    let grid =
        |linear: Matrix3<f64>| LabelImage::sampled([256; 3], linear, Vector3::zeros(), |_| 0);
    let trusted = extract::GUARANTEES;
    assert_eq!(
        extract::guarantees_for(&grid(Matrix3::identity() * 0.7)),
        trusted
    );
    assert_eq!(
        extract::guarantees_for(&grid(oblique([0.5, 0.5, 2.0]))),
        trusted
    );
    // 1 µm slices of a 1 mm grid, or a shear to nearly flat: the full validation.
    let untrusted = crate::surface::Guarantees::default();
    let thin = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 1e-3));
    assert_eq!(extract::guarantees_for(&grid(thin)), untrusted);
    let mut sheared = Matrix3::identity();
    sheared[(0, 2)] = 1.0;
    sheared[(1, 2)] = 1.0;
    sheared[(2, 2)] = 1e-4;
    assert_eq!(extract::guarantees_for(&grid(sheared)), untrusted);
}

/// A checkerboard of `n`³ voxels: every voxel its own speck, the most
/// triangles per voxel a label image can make (and a file of a few bytes).
fn checkerboard(n: usize) -> LabelImage {
    let mut image = LabelImage::sampled([n; 3], Matrix3::identity(), Vector3::zeros(), |_| 0);
    image.layers = vec![(0..n * n * n)
        .map(|v| i32::from((v % n + (v / n) % n + v / (n * n)).is_multiple_of(2)))
        .collect()];
    image
}

#[test]
fn limits_refuse_an_image_on_its_header_and_a_surface_while_it_is_made() {
    let image = checkerboard(24);
    let bytes = write_nifti1(&image, true);
    assert!(bytes.len() < 4096, "{} bytes", bytes.len());
    // On the header: one voxel past the limit, in either format.
    let voxels = 24u64 * 24 * 24;
    let tight = Limits {
        max_voxels: voxels - 1,
        ..Limits::default()
    };
    for file in [bytes.clone(), write_nrrd(&image, Coordinates::Ras, true)] {
        match parse_label_image_within(&file, &tight).unwrap_err() {
            LabelError::TooLarge { voxels: v, max, .. } => {
                assert_eq!((v, max), (voxels, voxels - 1))
            }
            other => panic!("{other}"),
        }
        let exact = Limits {
            max_voxels: voxels,
            ..Limits::default()
        };
        assert!(parse_label_image_within(&file, &exact).is_ok());
    }
    // While the triangles are made: the limit is exact, and the march stops
    // early (the count it reached is near the limit, not the whole surface).
    let options = ExtractOptions {
        min_component_share: 0.0,
        ..ExtractOptions::default()
    };
    let all = LabelSelection::all();
    let whole = extract_surface(&image, &all, &options)
        .unwrap()
        .report
        .triangles;
    assert!(whole > 50_000, "{whole}");
    let exact = Limits {
        max_triangles: whole,
        ..Limits::default()
    };
    assert_eq!(
        extract_surface_within(&image, &all, &options, &exact)
            .unwrap()
            .report
            .triangles,
        whole
    );
    let short = Limits {
        max_triangles: whole - 1,
        ..Limits::default()
    };
    assert!(matches!(
        extract_surface_within(&image, &all, &options, &short),
        Err(LabelError::TooManyTriangles { made, max, .. }) if made == whole && max == whole - 1
    ));
    let small = Limits {
        max_triangles: 1000,
        ..Limits::default()
    };
    match extract_surface_within(&image, &all, &options, &small) {
        Err(LabelError::TooManyTriangles { made, .. }) => {
            assert!(made < whole / 4, "{made} of {whole}")
        }
        other => panic!("{other:?}"),
    }
    // One long row (N × 1 × 1 voxels): the count is looked at within the row,
    // so the march stops a few thousand triangles past the limit, not at the row's end.
    let n = 200_000;
    let mut row = LabelImage::sampled([n, 1, 1], Matrix3::identity(), Vector3::zeros(), |_| 0);
    row.layers = vec![(0..n).map(|i| i32::from(i.is_multiple_of(2))).collect()];
    let whole = extract_surface(&row, &all, &options)
        .unwrap()
        .report
        .triangles;
    assert!(whole > 1_000_000, "{whole}");
    match extract_surface_within(&row, &all, &options, &small) {
        Err(LabelError::TooManyTriangles { made, .. }) => {
            assert!(made < 1000 + 4 * 4200, "{made} of {whole}")
        }
        other => panic!("{other:?}"),
    }
}

fn write_gz(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    encoder.write_all(bytes).unwrap();
    encoder.finish().unwrap()
}

#[test]
fn bad_nrrd_headers_are_typed_errors_naming_the_field() {
    let header = |fields: &str| format!("NRRD0004\n{fields}\n").into_bytes();
    let cases: [(&str, &str); 7] = [
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\ndata file: x.raw\n", "data file"),
        ("type: block\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n", "block"),
        ("type: uchar\ndimension: 2\nsizes: 2 2\nencoding: raw\n", "dimension"),
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: bzip2\n", "encoding"),
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nspace: left-posterior-inferior\nencoding: raw\n", "space"),
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nspace: RAS\nspace directions: (1,0,0) (0,1,0) (1,1,0)\nencoding: raw\n", "singular"),
        ("type: uchar\ndimension: 3\nsizes: 100000 100000 100000\nencoding: raw\n", "more than"),
    ];
    for (fields, expected) in cases {
        let err = parse_label_image(&header(fields)).unwrap_err();
        assert!(err.to_string().contains(expected), "{fields:?}: {err}");
    }
    // A segment in a layer the image lacks; a skip beyond the bound; lines to skip.
    for (fields, expected) in [
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\nSegment0_Name:=Brain\nSegment0_Layer:=1\n", "1 layer(s)"),
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: gzip\nbyte skip: 9000000000000\n", "byte skip"),
        ("type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\nline skip: 2\n", "line skip"),
    ] {
        let mut bytes = header(fields);
        bytes.extend_from_slice(&[1u8; 8]);
        let err = parse_label_image(&bytes).unwrap_err();
        assert!(err.to_string().contains(expected), "{fields:?}: {err}");
    }
    let mut short =
        header("type: short\ndimension: 3\nsizes: 2 2 2\nendian: little\nencoding: raw\n");
    short.extend_from_slice(&[0u8; 15]);
    let err = parse_label_image(&short).unwrap_err();
    assert!(
        matches!(
            err,
            LabelError::Truncated {
                needed: 16,
                got: 15,
                ..
            }
        ),
        "{err}"
    );
    let err = parse_label_image(b"NRRD0004\ntype: uchar\n").unwrap_err();
    assert!(matches!(err, LabelError::Truncated { .. }), "{err}");
}

#[test]
fn a_layered_segmentation_keeps_its_segments_apart() {
    // Two layers interleaved per voxel: segment A (layer 0, value 1) and
    // segment B (layer 1, value 1) overlap.
    let mut text = String::from("NRRD0004\ntype: uint8\ndimension: 4\nsizes: 2 3 3 3\nspace: left-posterior-superior\nspace directions: none (1,0,0) (0,1,0) (0,0,1)\nkinds: list domain domain domain\nencoding: raw\nspace origin: (0,0,0)\n");
    text.push_str("Segment0_Name:=A\nSegment0_Layer:=0\nSegment0_LabelValue:=1\nSegment1_Name:=B\nSegment1_Layer:=1\nSegment1_LabelValue:=1\n\n");
    let mut bytes = text.into_bytes();
    for v in 0..27 {
        bytes.push(u8::from(v < 9));
        bytes.push(u8::from(v >= 3));
    }
    let image = parse_label_image(&bytes).unwrap();
    assert_eq!(image.layers.len(), 2);
    assert_eq!(image.layers[0].iter().filter(|&&v| v == 1).count(), 9);
    assert_eq!(image.layers[1].iter().filter(|&&v| v == 1).count(), 24);
    assert_eq!(image.source_space, "LPS");
    assert_eq!(
        image.linear,
        Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0))
    );
    let b = LabelSelection(vec![LabelRef::parse("B")]);
    assert_eq!(b.resolve(&image).unwrap(), vec![(1, 1)]);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

    /// What [`extract::GUARANTEES`] claims, tested where it is hardest: voxel
    /// noise (every configuration of the Kuhn tetrahedra, many components and
    /// cavities, vertices pushed to the ends of their edges by the smoothing)
    /// on oblique, anisotropic, possibly reversing grids. The full validation
    /// (merge, self-intersection) finds nothing and gives what the trusting
    /// one gives.
    #[test]
    fn extracted_surfaces_are_what_the_guarantees_say(
        voxels in proptest::collection::vec(proptest::bool::weighted(0.45), 7 * 6 * 5),
        spacing in proptest::array::uniform3(0.4f64..2.5),
        angles in proptest::array::uniform3(-3.1f64..3.1),
        mirror in proptest::bool::ANY,
        smoothing_steps in 0usize..80,
    ) {
        let rotation = Rotation3::from_euler_angles(angles[0], angles[1], angles[2]);
        let mut linear = rotation.matrix() * Matrix3::from_diagonal(&Vector3::from(spacing));
        if mirror {
            linear.set_column(0, &-linear.column(0));
        }
        let mut image = LabelImage::sampled([7, 6, 5], linear, Vector3::new(3.0, -2.0, 1.0), |_| 0);
        image.layers = vec![voxels.iter().map(|&b| i32::from(b)).collect()];
        let options = ExtractOptions { smoothing_steps, min_component_share: 0.0, ..ExtractOptions::default() };
        let Ok(made) = extract_surface(&image, &LabelSelection::all(), &options) else {
            return Ok(());
        };
        let checked = validate(made.surface.clone());
        proptest::prop_assert!(checked.is_ok(), "{:?}", checked.err());
        let checked = checked.unwrap();
        proptest::prop_assert_eq!(checked.report().merged_vertices, 0);
        proptest::prop_assert_eq!(extract::guarantees_for(&image), extract::GUARANTEES);
        let trusted = validate_with(made.surface, extract::GUARANTEES).unwrap();
        proptest::prop_assert!(checked == trusted);
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(256))]

    /// Valid files with bytes overwritten or cut short: a typed error or an
    /// image, never a panic.
    #[test]
    fn damaged_label_images_never_panic(
        which in 0usize..4,
        edits in proptest::collection::vec((0usize..4096, proptest::num::u8::ANY), 0..8),
        cut in 0usize..5000,
    ) {
        let image = ball_image([9, 8, 7], oblique([1.0, 1.2, 1.5]), Vector3::zeros(), Vector3::new(4.0, 4.0, 4.0), 3.0);
        let mut bytes = match which {
            0 => write_nifti1(&image, false),
            1 => write_nifti1(&image, true),
            2 => write_nrrd(&image, Coordinates::Lps, true),
            _ => write_nrrd(&image, Coordinates::Ras, false),
        };
        for (at, value) in edits {
            let n = bytes.len();
            bytes[at % n] = value;
        }
        bytes.truncate(cut.max(1));
        if let Ok(image) = parse_label_image(&bytes) {
            if image.voxel_count() <= 1 << 16 {
                let _ = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default());
            }
        }
    }
}

//! NIfTI-1 and NIfTI-2 single-file images (`.nii`, `.nii.gz`).
//!
//! Hand-written rather than the `nifti` crate: it reads NIfTI-1 only
//! (nifti-rs issue 89, NIfTI-2 is open since 2021) and sizes its buffers
//! from the header before any check of ours could run. The header layouts
//! are those of `nifti1.h` (348 bytes) and `nifti2.h` (540 bytes); fields are
//! read at their fixed offsets, in the byte order `sizeof_hdr` reveals.

use super::{
    check_transform, checked_voxels, decode_labels, gz, LabelError, LabelFormat, LabelImage,
    VoxelType,
};
use nalgebra::{Matrix3, Vector3};
use std::io::Read;

const NIFTI1_HEADER: usize = 348;
const NIFTI2_HEADER: usize = 540;
/// Extensions between the header and the voxels (NIfTI's `vox_offset`) are
/// skipped; more than this is not a label image's.
const MAX_EXTENSION_BYTES: u64 = 64 << 20;

/// (version, big-endian) from `sizeof_hdr`, the first four bytes.
pub(super) fn sniff(bytes: &[u8]) -> Option<(u8, bool)> {
    let word: [u8; 4] = bytes.get(..4)?.try_into().ok()?;
    match (i32::from_le_bytes(word), i32::from_be_bytes(word)) {
        (348, _) => Some((1, false)),
        (_, 348) => Some((1, true)),
        (540, _) => Some((2, false)),
        (_, 540) => Some((2, true)),
        _ => None,
    }
}

struct Header {
    format: LabelFormat,
    big_endian: bool,
    dims: [u64; 3],
    kind: VoxelType,
    vox_offset: u64,
    scale: Option<(f64, f64)>,
    linear: Matrix3<f64>,
    offset: Vector3<f64>,
    transform_source: &'static str,
}

impl Header {
    fn name(&self) -> &'static str {
        self.format.name()
    }

    fn data_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.kind.bytes() as u64
    }
}

/// Reads little- or big-endian fields at fixed offsets.
struct Fields<'a> {
    bytes: &'a [u8],
    big_endian: bool,
}

impl Fields<'_> {
    fn take<const N: usize>(&self, at: usize) -> [u8; N] {
        self.bytes[at..at + N]
            .try_into()
            .expect("header length checked")
    }
    fn i16(&self, at: usize) -> i64 {
        let b = self.take::<2>(at);
        (if self.big_endian {
            i16::from_be_bytes(b)
        } else {
            i16::from_le_bytes(b)
        }) as i64
    }
    fn i32(&self, at: usize) -> i64 {
        let b = self.take::<4>(at);
        (if self.big_endian {
            i32::from_be_bytes(b)
        } else {
            i32::from_le_bytes(b)
        }) as i64
    }
    fn i64(&self, at: usize) -> i64 {
        let b = self.take::<8>(at);
        if self.big_endian {
            i64::from_be_bytes(b)
        } else {
            i64::from_le_bytes(b)
        }
    }
    fn f32(&self, at: usize) -> f64 {
        let b = self.take::<4>(at);
        (if self.big_endian {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        }) as f64
    }
    fn f64(&self, at: usize) -> f64 {
        let b = self.take::<8>(at);
        if self.big_endian {
            f64::from_be_bytes(b)
        } else {
            f64::from_le_bytes(b)
        }
    }
}

fn header_error(format: LabelFormat, field: &str, message: impl Into<String>) -> LabelError {
    LabelError::Header {
        format: format.name(),
        field: field.to_string(),
        message: message.into(),
    }
}

/// The header's field offsets differ between the versions; the meaning does not.
struct Layout {
    dim: usize,
    dim_is_i64: bool,
    datatype: usize,
    pixdim: usize,
    real_is_f64: bool,
    vox_offset: usize,
    scl_slope: usize,
    scl_inter: usize,
    qform_code: usize,
    sform_code: usize,
    code_is_i32: bool,
    quatern: usize,
    srow: usize,
    xyzt_units: usize,
    units_is_i32: bool,
}

const LAYOUT_1: Layout = Layout {
    dim: 40,
    dim_is_i64: false,
    datatype: 70,
    pixdim: 76,
    real_is_f64: false,
    vox_offset: 108,
    scl_slope: 112,
    scl_inter: 116,
    qform_code: 252,
    sform_code: 254,
    code_is_i32: false,
    quatern: 256,
    srow: 280,
    xyzt_units: 123,
    units_is_i32: false,
};

const LAYOUT_2: Layout = Layout {
    dim: 16,
    dim_is_i64: true,
    datatype: 12,
    pixdim: 104,
    real_is_f64: true,
    vox_offset: 168,
    scl_slope: 176,
    scl_inter: 184,
    qform_code: 344,
    sform_code: 348,
    code_is_i32: true,
    quatern: 352,
    srow: 400,
    xyzt_units: 500,
    units_is_i32: true,
};

fn parse_header(bytes: &[u8], max_voxels: u64) -> Result<Header, LabelError> {
    let (version, big_endian) = sniff(bytes).ok_or_else(|| {
        LabelError::UnknownFormat("sizeof_hdr is neither 348 (NIfTI-1) nor 540 (NIfTI-2)".into())
    })?;
    let (format, size, layout) = match version {
        1 => (LabelFormat::Nifti1, NIFTI1_HEADER, &LAYOUT_1),
        _ => (LabelFormat::Nifti2, NIFTI2_HEADER, &LAYOUT_2),
    };
    if bytes.len() < size {
        return Err(LabelError::Truncated {
            format: format.name(),
            what: "the header",
            needed: size as u64,
            got: bytes.len() as u64,
        });
    }
    let f = Fields { bytes, big_endian };
    let magic_at = if version == 1 { 344 } else { 4 };
    let magic = &bytes[magic_at..magic_at + 3];
    let single = if version == 1 { b"n+1" } else { b"n+2" };
    let pair = if version == 1 { b"ni1" } else { b"ni2" };
    if magic == pair {
        return Err(header_error(
            format,
            "magic",
            "a .hdr/.img pair; save the image as one .nii file",
        ));
    }
    if magic != single || bytes[magic_at + 3] != 0 {
        return Err(header_error(
            format,
            "magic",
            format!(
                "{:?} is not {:?}",
                String::from_utf8_lossy(magic),
                String::from_utf8_lossy(single)
            ),
        ));
    }
    let dim = |n: usize| {
        if layout.dim_is_i64 {
            f.i64(layout.dim + 8 * n)
        } else {
            f.i16(layout.dim + 2 * n)
        }
    };
    let real = |at: usize| {
        if layout.real_is_f64 {
            f.f64(at)
        } else {
            f.f32(at)
        }
    };
    let code = |at: usize| {
        if layout.code_is_i32 {
            f.i32(at)
        } else {
            f.i16(at)
        }
    };

    let rank = dim(0);
    if !(3..=7).contains(&rank) {
        return Err(header_error(
            format,
            "dim[0]",
            format!("{rank} dimensions; a label image has 3"),
        ));
    }
    let mut dims = [0u64; 3];
    for (n, d) in dims.iter_mut().enumerate() {
        let value = dim(n + 1);
        if value < 1 {
            return Err(header_error(
                format,
                &format!("dim[{}]", n + 1),
                format!("{value}; every dimension is at least 1"),
            ));
        }
        *d = value as u64;
    }
    for n in 4..=rank as usize {
        let value = dim(n);
        if value > 1 {
            return Err(header_error(
                format,
                &format!("dim[{n}]"),
                format!("{value}: a {rank}-D image; give one 3-D volume"),
            ));
        }
    }
    checked_voxels(&dims, max_voxels)?;

    let datatype = f.i16(layout.datatype);
    let kind = match datatype {
        2 => VoxelType::U8,
        4 => VoxelType::I16,
        8 => VoxelType::I32,
        16 => VoxelType::F32,
        64 => VoxelType::F64,
        256 => VoxelType::I8,
        512 => VoxelType::U16,
        768 => VoxelType::U32,
        1024 => VoxelType::I64,
        1280 => VoxelType::U64,
        other => {
            let type_name = match other {
                1 => "binary (1 bit)".to_string(),
                32 => "complex64".to_string(),
                128 => "RGB24".to_string(),
                1536 => "float128".to_string(),
                1792 => "complex128".to_string(),
                2048 => "complex256".to_string(),
                2304 => "RGBA32".to_string(),
                n => format!("code {n}"),
            };
            return Err(LabelError::UnsupportedType {
                format: format.name(),
                type_name,
            });
        }
    };

    let raw_offset = if version == 1 {
        f.f32(layout.vox_offset)
    } else {
        f.i64(layout.vox_offset) as f64
    };
    if !(raw_offset.is_finite()
        && raw_offset >= size as f64
        && raw_offset <= (size as u64 + MAX_EXTENSION_BYTES) as f64)
    {
        return Err(header_error(format, "vox_offset", format!("{raw_offset}: the voxels start after the {size}-byte header and at most {MAX_EXTENSION_BYTES} bytes of extensions")));
    }
    let vox_offset = raw_offset as u64;

    let slope = real(layout.scl_slope);
    let intercept = real(layout.scl_inter);
    let scale = (slope.is_finite()
        && slope != 0.0
        && !(slope == 1.0 && (intercept == 0.0 || !intercept.is_finite())))
    .then_some((
        slope,
        if intercept.is_finite() {
            intercept
        } else {
            0.0
        },
    ));

    let pixdim: Vec<f64> = (0..8)
        .map(|n| real(layout.pixdim + n * if layout.real_is_f64 { 8 } else { 4 }))
        .collect();
    let units = if layout.units_is_i32 {
        f.i32(layout.xyzt_units)
    } else {
        bytes[layout.xyzt_units] as i64
    } & 0x07;
    let to_mm = match units {
        1 => 1000.0,
        3 => 0.001,
        _ => 1.0,
    };
    let step = if layout.real_is_f64 { 8 } else { 4 };
    let (linear, offset, transform_source) = if code(layout.sform_code) > 0 {
        let row =
            |r: usize| -> [f64; 4] { [0, 1, 2, 3].map(|c| real(layout.srow + (4 * r + c) * step)) };
        let rows = [row(0), row(1), row(2)];
        let linear = Matrix3::from_fn(|r, c| rows[r][c]);
        (
            linear,
            Vector3::new(rows[0][3], rows[1][3], rows[2][3]),
            "sform",
        )
    } else if code(layout.qform_code) > 0 {
        let [b, c, d] = [0, 1, 2].map(|n| real(layout.quatern + n * step));
        let offset = Vector3::from_fn(|n, _| real(layout.quatern + (3 + n) * step));
        // nifti1_io: a quaternion past unit length is renormalised with a = 0.
        let norm = b * b + c * c + d * d;
        let (b, c, d) = if norm > 1.0 {
            let n = norm.sqrt();
            (b / n, c / n, d / n)
        } else {
            (b, c, d)
        };
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let rotation = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let scaling = Matrix3::from_diagonal(&Vector3::new(pixdim[1], pixdim[2], qfac * pixdim[3]));
        (rotation * scaling, offset, "qform")
    } else {
        (
            Matrix3::from_diagonal(&Vector3::new(pixdim[1], pixdim[2], pixdim[3])),
            Vector3::zeros(),
            "pixdim",
        )
    };
    let (linear, offset) = (linear * to_mm, offset * to_mm);
    check_transform(format.name(), transform_source, &linear)?;
    Ok(Header {
        format,
        big_endian,
        dims,
        kind,
        vox_offset,
        scale,
        linear,
        offset,
        transform_source,
    })
}

fn image(header: &Header, data: &[u8]) -> Result<LabelImage, LabelError> {
    let dims = header.dims.map(|d| d as usize);
    let labels = decode_labels(data, header.kind, header.big_endian, header.scale, dims)?;
    Ok(LabelImage {
        format: header.format,
        dims,
        layers: vec![labels],
        linear: header.linear,
        offset: header.offset,
        transform_source: header.transform_source,
        source_space: "RAS",
        segments: Vec::new(),
    })
}

/// An uncompressed `.nii`.
pub(super) fn parse(bytes: &[u8], max_voxels: u64) -> Result<LabelImage, LabelError> {
    let header = parse_header(bytes, max_voxels)?;
    let needed = header.data_bytes();
    let start = header.vox_offset as usize;
    let available = bytes.len().saturating_sub(start) as u64;
    if available < needed {
        return Err(LabelError::Truncated {
            format: header.name(),
            what: "the voxels",
            needed,
            got: available,
        });
    }
    image(&header, &bytes[start..start + needed as usize])
}

/// A gzipped `.nii.gz`: the header is decompressed first, and then exactly
/// the voxels it declares.
pub(super) fn parse_gzipped(bytes: &[u8], max_voxels: u64) -> Result<LabelImage, LabelError> {
    let mut decoder = flate2::read::MultiGzDecoder::new(bytes);
    let mut head = gz::read_exactly(&mut decoder, NIFTI1_HEADER as u64, "NIfTI", "the header")?;
    if let Some((2, _)) = sniff(&head) {
        head.extend(gz::read_exactly(
            &mut decoder,
            (NIFTI2_HEADER - NIFTI1_HEADER) as u64,
            "NIfTI-2",
            "the header",
        )?);
    }
    let header = parse_header(&head, max_voxels)?;
    let gap = header.vox_offset - head.len() as u64;
    let skipped =
        std::io::copy(&mut (&mut decoder).take(gap), &mut std::io::sink()).map_err(|e| {
            LabelError::Decompress {
                format: header.name(),
                message: e.to_string(),
            }
        })?;
    if skipped < gap {
        return Err(LabelError::Truncated {
            format: header.name(),
            what: "the header extensions",
            needed: gap,
            got: skipped,
        });
    }
    let data = gz::read_exactly(
        &mut decoder,
        header.data_bytes(),
        header.name(),
        "the voxels",
    )?;
    image(&header, &data)
}

/// A NIfTI-1 image of labels in the narrowest of uint8, int16 and int32:
/// little-endian, millimetres, the map in the sform (code 2, aligned to
/// another image), qform code 0.
pub(super) fn write_nifti1(
    dims: [usize; 3],
    labels: &[i32],
    linear: &Matrix3<f64>,
    offset: &Vector3<f64>,
) -> Vec<u8> {
    let mut h = vec![0u8; NIFTI1_HEADER];
    let mut put = |at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
    put(0, &(NIFTI1_HEADER as i32).to_le_bytes());
    put(40, &3i16.to_le_bytes());
    for (n, d) in dims.iter().enumerate() {
        put(42 + 2 * n, &(*d as i16).to_le_bytes());
    }
    for n in 4..8 {
        put(40 + 2 * n, &1i16.to_le_bytes());
    }
    let (lo, hi) = labels
        .iter()
        .fold((0, 0), |(lo, hi), &v| (v.min(lo), v.max(hi)));
    let (datatype, bits): (i16, i16) = if lo >= 0 && hi <= 255 {
        (2, 8)
    } else if lo >= i16::MIN as i32 && hi <= i16::MAX as i32 {
        (4, 16)
    } else {
        (8, 32)
    };
    put(70, &datatype.to_le_bytes());
    put(72, &bits.to_le_bytes());
    put(76, &1f32.to_le_bytes());
    for c in 0..3 {
        put(80 + 4 * c, &(linear.column(c).norm() as f32).to_le_bytes());
    }
    put(108, &352f32.to_le_bytes());
    put(112, &1f32.to_le_bytes());
    put(123, &[2]); // millimetres
    put(254, &2i16.to_le_bytes());
    for r in 0..3 {
        for c in 0..3 {
            put(280 + 16 * r + 4 * c, &(linear[(r, c)] as f32).to_le_bytes());
        }
        put(280 + 16 * r + 12, &(offset[r] as f32).to_le_bytes());
    }
    put(344, b"n+1\0");
    h.extend_from_slice(&[0u8; 4]);
    h.reserve(labels.len() * bits as usize / 8);
    for &v in labels {
        match bits {
            8 => h.push(v as u8),
            16 => h.extend_from_slice(&(v as i16).to_le_bytes()),
            _ => h.extend_from_slice(&v.to_le_bytes()),
        }
    }
    h
}

//! Label images as input: a segmentation (NIfTI-1, NIfTI-2, NRRD and 3D
//! Slicer's `.seg.nrrd`) turned into the closed, smooth organ surface Ω_s the
//! rest of the pipeline meshes, and into RoI surfaces for labels that mark a
//! region of interest (a tumour segmented with the brain).
//!
//! Reading ([`parse_label_image`]) decodes the header, refuses what it cannot
//! represent (unsupported types, singular transforms, more voxels than
//! [`MAX_LABEL_VOXELS`]) before allocating the voxels, and never reads more of
//! a gzip stream than the header's voxels need, so a bomb costs nothing.
//! [`extract_surface`] then makes the surface: see [`extract`].
//!
//! Coordinates are world millimetres. NIfTI's world is RAS+ (x grows to the
//! patient's right, y to anterior, z to superior); NRRD states its own
//! `space` (3D Slicer writes LPS: x to the left, y to posterior). Both are brought to one convention,
//! [`Coordinates`], RAS by default, so the same segmentation saved by either
//! tool gives the same mesh, and a RoI surface exported in that convention
//! lines up with it.

mod error;
pub mod extract;
mod gz;
mod nifti;
mod nrrd;

pub use error::LabelError;
pub use extract::{extract_surface, extract_surface_within, ExtractOptions, Extraction};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The most voxels a label image may have: 2^28 (e.g. 512 × 512 × 1024),
/// 1 GiB as the 32-bit labels this module keeps. Checked against the
/// header's dimensions before anything is allocated or decompressed.
pub const MAX_LABEL_VOXELS: u64 = 1 << 28;

/// The label-image file formats read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum LabelFormat {
    #[serde(rename = "NIfTI-1")]
    Nifti1,
    #[serde(rename = "NIfTI-2")]
    Nifti2,
    #[serde(rename = "NRRD")]
    Nrrd,
}

impl LabelFormat {
    pub const fn name(self) -> &'static str {
        match self {
            LabelFormat::Nifti1 => "NIfTI-1",
            LabelFormat::Nifti2 => "NIfTI-2",
            LabelFormat::Nrrd => "NRRD",
        }
    }
}

/// The file-name endings of label images, longest first (`.seg.nrrd` before
/// `.nrrd`), as the service stores and names them.
pub const LABEL_EXTENSIONS: [&str; 4] = ["nii.gz", "nii", "seg.nrrd", "nrrd"];

/// The label-image ending of a file name (`brain.nii.gz` → `nii.gz`), if it has one.
pub fn label_extension(file_name: &str) -> Option<&'static str> {
    let lower = file_name.to_ascii_lowercase();
    LABEL_EXTENSIONS
        .into_iter()
        .find(|ext| lower.ends_with(&format!(".{ext}")) || lower == *ext)
}

/// The world convention of the output coordinates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Coordinates {
    /// x grows to the patient's right, y to anterior, z to superior (NIfTI, FreeSurfer).
    #[default]
    Ras,
    /// x grows to the left, y to posterior, z to superior (DICOM, ITK, 3D Slicer's files).
    Lps,
}

impl Coordinates {
    /// The matrix from RAS to this convention (a rotation by π about z for LPS).
    pub(crate) fn matrix_from_ras(self) -> Matrix3<f64> {
        match self {
            Coordinates::Ras => Matrix3::identity(),
            Coordinates::Lps => Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0)),
        }
    }

    pub fn parse(text: &str) -> Option<Coordinates> {
        match text.to_ascii_uppercase().as_str() {
            "RAS" => Some(Coordinates::Ras),
            "LPS" => Some(Coordinates::Lps),
            _ => None,
        }
    }
}

/// A named segment of a 3D Slicer segmentation: which value in which layer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    pub name: String,
    pub layer: usize,
    pub label_value: i32,
}

/// A decoded label image: one or more layers of integer labels on a regular
/// grid, index (i, j, k) at `i + nx·(j + ny·k)`, and the affine map from an
/// index to RAS millimetres (of the voxel's centre).
#[derive(Clone, Debug)]
pub struct LabelImage {
    pub format: LabelFormat,
    pub dims: [usize; 3],
    /// One label per voxel per layer (one layer but for layered `.seg.nrrd`).
    pub layers: Vec<Vec<i32>>,
    /// index → RAS mm: `world = linear · (i, j, k) + offset`.
    pub linear: Matrix3<f64>,
    pub offset: Vector3<f64>,
    /// Which header fields gave the transform (`sform`, `qform`, `pixdim`,
    /// `space directions`, `spacings`) and the space they were in.
    pub transform_source: &'static str,
    pub source_space: &'static str,
    /// Named segments (`.seg.nrrd`); empty otherwise.
    pub segments: Vec<Segment>,
}

impl LabelImage {
    pub fn voxel_count(&self) -> usize {
        self.dims.iter().product()
    }

    /// The voxel's edge lengths in mm (the columns' norms of the linear map).
    pub fn voxel_size(&self) -> [f64; 3] {
        [0, 1, 2].map(|c| self.linear.column(c).norm())
    }

    /// The distinct non-zero labels present, per layer, ascending.
    pub fn present_labels(&self) -> Vec<(usize, Vec<i32>)> {
        use rayon::prelude::*;
        self.layers
            .iter()
            .enumerate()
            .map(|(layer, values)| {
                let mut found: Vec<i32> = values
                    .par_chunks(1 << 16)
                    .map(|chunk| {
                        let mut seen: Vec<i32> =
                            chunk.iter().copied().filter(|&v| v != 0).collect();
                        seen.sort_unstable();
                        seen.dedup();
                        seen
                    })
                    .flatten()
                    .collect();
                found.sort_unstable();
                found.dedup();
                (layer, found)
            })
            .collect()
    }
}

/// One entry of a label selection: a value, or a segment's name. In JSON
/// a number or a string; a string that reads as a whole number (`"17"`) is
/// the value, as on the command line.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum LabelRef {
    Value(i32),
    Name(String),
}

impl<'de> Deserialize<'de> for LabelRef {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Value(i32),
            Text(String),
        }
        Ok(match Raw::deserialize(deserializer)? {
            Raw::Value(v) => LabelRef::Value(v),
            Raw::Text(text) => LabelRef::parse(&text),
        })
    }
}

impl std::fmt::Display for LabelRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LabelRef::Value(v) => write!(f, "{v}"),
            LabelRef::Name(n) => write!(f, "`{n}`"),
        }
    }
}

impl LabelRef {
    /// `17` is a value, anything else a segment name.
    pub fn parse(text: &str) -> LabelRef {
        let text = text.trim();
        match text.parse::<i32>() {
            Ok(v) => LabelRef::Value(v),
            Err(_) => LabelRef::Name(text.to_string()),
        }
    }

    /// `3,42` or `Brain,Tumor` (as `--labels` takes them).
    pub fn parse_list(text: &str) -> Result<Vec<LabelRef>, LabelError> {
        let items: Vec<&str> = text.split(',').map(str::trim).collect();
        if items.iter().any(|s| s.is_empty()) {
            return Err(LabelError::InvalidLabelList {
                text: text.to_string(),
                message: "an empty entry; give values or segment names separated by commas".into(),
            });
        }
        Ok(items.into_iter().map(LabelRef::parse).collect())
    }
}

/// Which voxels are the organ (or a RoI): the labels given, or every
/// non-zero label when none is.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct LabelSelection(pub Vec<LabelRef>);

impl LabelSelection {
    pub fn all() -> LabelSelection {
        LabelSelection(Vec::new())
    }

    pub fn describe(&self) -> String {
        if self.0.is_empty() {
            "every non-zero label".to_string()
        } else {
            let names: Vec<String> = self.0.iter().map(ToString::to_string).collect();
            format!("label {}", names.join(", "))
        }
    }

    /// The (layer, value) pairs selected in `image`: names through its
    /// segments, values in every layer. A label the image does not hold is an
    /// error naming what it does hold.
    pub fn resolve(&self, image: &LabelImage) -> Result<Vec<(usize, i32)>, LabelError> {
        let present = image.present_labels();
        if self.0.is_empty() {
            let all: Vec<(usize, i32)> = present
                .iter()
                .flat_map(|(layer, values)| values.iter().map(move |&v| (*layer, v)))
                .collect();
            if all.is_empty() {
                return Err(LabelError::EmptySelection {
                    what: "a non-zero label".into(),
                });
            }
            return Ok(all);
        }
        let available = || {
            let all: Vec<String> = present
                .iter()
                .flat_map(|(_, v)| v.iter().map(ToString::to_string))
                .collect();
            // An image of a million labels is named by its first few.
            let mut values: Vec<String> = all.iter().take(20).cloned().collect();
            if all.len() > 20 {
                values.push(format!("… ({} labels in all)", all.len()));
            }
            let mut text = format!(
                "it holds {}",
                if values.is_empty() {
                    "no non-zero label".to_string()
                } else {
                    values.join(", ")
                }
            );
            if !image.segments.is_empty() {
                let names: Vec<&str> = image.segments.iter().map(|s| s.name.as_str()).collect();
                text.push_str(&format!("; segments {}", names.join(", ")));
            }
            text
        };
        let mut pairs = Vec::new();
        for entry in &self.0 {
            let before = pairs.len();
            match entry {
                LabelRef::Value(v) => {
                    for (layer, values) in &present {
                        if values.binary_search(v).is_ok() {
                            pairs.push((*layer, *v));
                        }
                    }
                }
                LabelRef::Name(name) => {
                    for s in image
                        .segments
                        .iter()
                        .filter(|s| s.name.eq_ignore_ascii_case(name))
                    {
                        pairs.push((s.layer, s.label_value));
                    }
                }
            }
            if pairs.len() == before {
                return Err(LabelError::UnknownLabel {
                    label: entry.to_string(),
                    available: available(),
                });
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        Ok(pairs)
    }
}

/// How large an image, and the surface made from it, may be: what a
/// server's per-job memory allows. Both are checked before the memory is
/// taken (the voxels on the header, the triangles while they are made), so
/// a small file that claims or makes too much costs nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// At most [`MAX_LABEL_VOXELS`], whatever is set here.
    pub max_voxels: u64,
    /// Triangles of one extracted surface.
    pub max_triangles: usize,
}

impl Default for Limits {
    /// The format's limits: [`MAX_LABEL_VOXELS`], and the most triangles
    /// validation accepts (their corners must fit 32-bit indices).
    fn default() -> Self {
        Limits {
            max_voxels: MAX_LABEL_VOXELS,
            max_triangles: (u32::MAX / 3) as usize,
        }
    }
}

impl Limits {
    /// Peak bytes per voxel while an image is decoded and its indicator
    /// made, at worst: the file's voxels (up to 8 bytes, float64), the
    /// 32-bit labels kept and the indicator's byte.
    pub const BYTES_PER_VOXEL: u64 = 13;
}

/// Decodes a label image held in memory; the format comes from its magic
/// bytes (a gzip stream is a gzipped NIfTI file).
pub fn parse_label_image(bytes: &[u8]) -> Result<LabelImage, LabelError> {
    parse_label_image_within(bytes, &Limits::default())
}

/// [`parse_label_image`], refusing an image with more voxels than `limits` allow.
pub fn parse_label_image_within(bytes: &[u8], limits: &Limits) -> Result<LabelImage, LabelError> {
    let max_voxels = limits.max_voxels.min(MAX_LABEL_VOXELS);
    if bytes.starts_with(b"NRRD") {
        nrrd::parse(bytes, max_voxels)
    } else if bytes.starts_with(&[0x1f, 0x8b]) {
        nifti::parse_gzipped(bytes, max_voxels)
    } else if nifti::sniff(bytes).is_some() {
        nifti::parse(bytes, max_voxels)
    } else {
        let head: String = bytes
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect::<Vec<_>>()
            .join(" ");
        Err(LabelError::UnknownFormat(format!(
            "the file starts with bytes {head}"
        )))
    }
}

/// Reads a label image file.
pub fn read_label_image(path: &Path) -> Result<LabelImage, LabelError> {
    let bytes = std::fs::read(path).map_err(|e| LabelError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    parse_label_image(&bytes)
}

/// Checks a grid's size against `max` (at most [`MAX_LABEL_VOXELS`]) and returns its voxel count.
pub(crate) fn checked_voxels(dims: &[u64], max: u64) -> Result<u64, LabelError> {
    let mut voxels: u64 = 1;
    for &d in dims {
        voxels = voxels.saturating_mul(d);
    }
    if voxels > max {
        return Err(LabelError::TooLarge {
            voxels,
            dims: dims.to_vec(),
            max,
        });
    }
    Ok(voxels)
}

/// The voxel types of both formats, decoded to labels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum VoxelType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl VoxelType {
    pub(crate) const fn bytes(self) -> usize {
        match self {
            VoxelType::I8 | VoxelType::U8 => 1,
            VoxelType::I16 | VoxelType::U16 => 2,
            VoxelType::I32 | VoxelType::U32 | VoxelType::F32 => 4,
            VoxelType::I64 | VoxelType::U64 | VoxelType::F64 => 8,
        }
    }
}

/// Decodes `count` voxels of `kind` from `data` into labels, applying
/// `value · slope + intercept` when the header scales them (NIfTI's
/// scl_slope). Floats are rounded to the nearest integer (a probability
/// mask thresholds at one half); a non-finite or out-of-range value is an
/// error naming its voxel.
pub(crate) fn decode_labels(
    data: &[u8],
    kind: VoxelType,
    big_endian: bool,
    scale: Option<(f64, f64)>,
    dims: [usize; 3],
) -> Result<Vec<i32>, LabelError> {
    use rayon::prelude::*;
    let size = kind.bytes();
    let count = dims[0] * dims[1] * dims[2];
    debug_assert!(data.len() >= count * size);
    let read = |bytes: &[u8]| -> f64 {
        macro_rules! num {
            ($t:ty) => {{
                let arr: [u8; std::mem::size_of::<$t>()] = bytes.try_into().expect("sized chunk");
                if big_endian {
                    <$t>::from_be_bytes(arr) as f64
                } else {
                    <$t>::from_le_bytes(arr) as f64
                }
            }};
        }
        match kind {
            VoxelType::I8 => bytes[0] as i8 as f64,
            VoxelType::U8 => bytes[0] as f64,
            VoxelType::I16 => num!(i16),
            VoxelType::U16 => num!(u16),
            VoxelType::I32 => num!(i32),
            VoxelType::U32 => num!(u32),
            VoxelType::I64 => num!(i64),
            VoxelType::U64 => num!(u64),
            VoxelType::F32 => num!(f32),
            VoxelType::F64 => num!(f64),
        }
    };
    let mut labels = vec![0i32; count];
    let bad = labels
        .par_chunks_mut(1 << 16)
        .enumerate()
        .find_map_any(|(chunk, out)| {
            let start = chunk << 16;
            for (n, label) in out.iter_mut().enumerate() {
                let at = (start + n) * size;
                let mut value = read(&data[at..at + size]);
                if let Some((slope, intercept)) = scale {
                    value = value * slope + intercept;
                }
                let rounded = value.round();
                if !(rounded.is_finite() && rounded.abs() <= i32::MAX as f64) {
                    return Some((start + n, value));
                }
                *label = rounded as i32;
            }
            None
        });
    if let Some((index, value)) = bad {
        let (i, j, k) = (
            index % dims[0],
            (index / dims[0]) % dims[1],
            index / (dims[0] * dims[1]),
        );
        return Err(LabelError::NotALabel { i, j, k, value });
    }
    Ok(labels)
}

/// Refuses a transform that maps the grid onto a plane or a point.
pub(crate) fn check_transform(
    format: &'static str,
    source_name: &'static str,
    linear: &Matrix3<f64>,
) -> Result<(), LabelError> {
    let determinant = linear.determinant();
    let scale = linear.column(0).norm() * linear.column(1).norm() * linear.column(2).norm();
    if !(determinant.is_finite()
        && scale.is_finite()
        && determinant.abs() > 1e-9 * scale
        && scale > 0.0)
    {
        return Err(LabelError::SingularTransform {
            format,
            source_name,
            determinant,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests;

/// The label image and the surfaces made from it, for the job's report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelImageReport {
    pub format: LabelFormat,
    pub dims: [usize; 3],
    /// Voxel edge lengths, mm.
    pub voxel_size_mm: [f64; 3],
    /// The header fields the voxel-to-world map came from.
    pub transform: String,
    /// The world the file states (RAS for NIfTI; NRRD's `space`).
    pub source_space: String,
    /// The convention of the mesh's coordinates (RAS or LPS), in mm.
    pub coordinates: Coordinates,
    pub segments: Vec<Segment>,
    /// Steps of constrained smoothing the surface took.
    pub smoothing_steps: usize,
    /// The organ's surface.
    pub organ: extract::ExtractionReport,
    /// Each label RoI's surface, in the order the RoIs were given.
    pub rois: Vec<extract::ExtractionReport>,
}

impl LabelImageReport {
    pub fn new(
        image: &LabelImage,
        options: &ExtractOptions,
        organ: extract::ExtractionReport,
    ) -> LabelImageReport {
        LabelImageReport {
            format: image.format,
            dims: image.dims,
            voxel_size_mm: image.voxel_size(),
            transform: image.transform_source.to_string(),
            source_space: image.source_space.to_string(),
            coordinates: options.coordinates,
            segments: image.segments.clone(),
            smoothing_steps: options.smoothing_steps,
            organ,
            rois: Vec::new(),
        }
    }
}

impl LabelImage {
    /// An image sampled from a function of the world position (RAS mm) of
    /// each voxel's centre: phantoms for tests and benchmarks, or a label
    /// image built by a caller in code.
    pub fn sampled(
        dims: [usize; 3],
        linear: Matrix3<f64>,
        offset: Vector3<f64>,
        label: impl Fn(&Vector3<f64>) -> i32 + Sync,
    ) -> LabelImage {
        use rayon::prelude::*;
        let [nx, ny, _] = dims;
        let count: usize = dims.iter().product();
        let labels: Vec<i32> = (0..count)
            .into_par_iter()
            .map(|v| {
                let index = Vector3::new(
                    (v % nx) as f64,
                    ((v / nx) % ny) as f64,
                    (v / (nx * ny)) as f64,
                );
                label(&(linear * index + offset))
            })
            .collect();
        LabelImage {
            format: LabelFormat::Nifti1,
            dims,
            layers: vec![labels],
            linear,
            offset,
            transform_source: "sform",
            source_space: "RAS",
            segments: Vec::new(),
        }
    }
}

/// Writes the first layer as a NIfTI-1 image (sform, mm, little-endian) of
/// the narrowest type that holds its labels (uint8, int16 or int32, as the
/// segmentation tools write them), gzipped when `gzip`.
pub fn write_nifti1(image: &LabelImage, gzip: bool) -> Vec<u8> {
    let bytes = nifti::write_nifti1(image.dims, &image.layers[0], &image.linear, &image.offset);
    if gzip {
        gzip_bytes(&bytes)
    } else {
        bytes
    }
}

/// Writes the first layer as a NRRD image of 32-bit labels in `space`
/// (the map converted from RAS), gzip-encoded when `gzip`.
pub fn write_nrrd(image: &LabelImage, space: Coordinates, gzip: bool) -> Vec<u8> {
    let linear = space.matrix_from_ras() * image.linear;
    let origin = space.matrix_from_ras() * image.offset;
    let vector = |v: nalgebra::VectorView3<f64>| format!("({:?},{:?},{:?})", v[0], v[1], v[2]);
    let mut header = format!(
        "NRRD0004\ntype: int32\ndimension: 3\nspace: {}\nsizes: {} {} {}\nspace directions: {} {} {}\nkinds: domain domain domain\nendian: little\nencoding: {}\nspace origin: {}\n",
        match space {
            Coordinates::Ras => "right-anterior-superior",
            Coordinates::Lps => "left-posterior-superior",
        },
        image.dims[0],
        image.dims[1],
        image.dims[2],
        vector(linear.column(0)),
        vector(linear.column(1)),
        vector(linear.column(2)),
        if gzip { "gzip" } else { "raw" },
        vector(origin.column(0)),
    );
    for s in &image.segments {
        let n = image.segments.iter().position(|x| x == s).unwrap_or(0);
        header.push_str(&format!(
            "Segment{n}_Name:={}\nSegment{n}_LabelValue:={}\nSegment{n}_Layer:={}\n",
            s.name, s.label_value, s.layer
        ));
    }
    header.push('\n');
    let mut data = Vec::with_capacity(image.layers[0].len() * 4);
    for v in &image.layers[0] {
        data.extend_from_slice(&v.to_le_bytes());
    }
    let mut out = header.into_bytes();
    out.extend(if gzip { gzip_bytes(&data) } else { data });
    out
}

fn gzip_bytes(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    encoder.write_all(bytes).expect("writing to memory");
    encoder.finish().expect("writing to memory")
}

//! Why a label image was refused: each error names the header field, the
//! voxel or the label at fault.

/// A label image refused before or while it was turned into a surface.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LabelError {
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },
    #[error("not a label image: {0} (expected NIfTI-1 or NIfTI-2, optionally gzipped, or NRRD)")]
    UnknownFormat(String),
    #[error("{format}: the file ends after {got} bytes of {what}, {needed} were expected")]
    Truncated {
        format: &'static str,
        what: &'static str,
        needed: u64,
        got: u64,
    },
    #[error("{format}: the gzip stream is corrupt: {message}")]
    Decompress {
        format: &'static str,
        message: String,
    },
    #[error("{format}: header field `{field}`: {message}")]
    Header {
        format: &'static str,
        field: String,
        message: String,
    },
    #[error("{format}: voxel type {type_name} is not supported (use an integer or float type)")]
    UnsupportedType {
        format: &'static str,
        type_name: String,
    },
    #[error(
        "the image has {voxels} voxels ({dims:?}), more than the {max} a label image may have here"
    )]
    TooLarge {
        voxels: u64,
        dims: Vec<u64>,
        max: u64,
    },
    #[error("the surface of {what} has more than {max} triangles, the most a job may make here (it stopped at {made}); select fewer labels, or resample the image to coarser voxels")]
    TooManyTriangles {
        what: String,
        made: usize,
        max: usize,
    },
    #[error("{format}: the voxel-to-world transform ({source_name}) is singular (determinant {determinant:e}); the image has no geometry")]
    SingularTransform {
        format: &'static str,
        source_name: &'static str,
        determinant: f64,
    },
    #[error("voxel ({i}, {j}, {k}) holds {value}, not a label (labels are finite integers within ±2^31)")]
    NotALabel {
        i: usize,
        j: usize,
        k: usize,
        value: f64,
    },
    #[error("label {label} is not in the image: {available}")]
    UnknownLabel { label: String, available: String },
    #[error("no voxel carries {what}: the selection is empty")]
    EmptySelection { what: String },
    #[error("{what} gives no surface: every component encloses less than {share} of the largest")]
    NoSurface { what: String, share: f64 },
    #[error("invalid label list `{text}`: {message}")]
    InvalidLabelList { text: String, message: String },
}

//! Job submissions (multipart and JSON), their fast checks, what is persisted
//! of them, and the JSON a client sees of a job.
//!
//! A submission is checked before it is acknowledged: everything cheap
//! (the surface parses and is closed and manifold, the node budget is in
//! range, every RoI is well formed and meets the domain) fails at once with a
//! 422 carrying the validator's message. What passes is written to the job's
//! input directory and the job row is committed before the 202 goes out.

use super::error::ApiError;
use super::executor::{InputError, JobExecutor};
use super::files::DataDir;
use super::store::{JobKind, JobRecord, JobStatus};
use super::uploads::{self, multipart_error, Content, MemoryBudget};
use crate::io::VolumeFormat;
use crate::mesh::{Point, VolumeMesh};
use crate::pipeline::labels::{label_extension, ExtractOptions, LabelRef, LabelSelection, Limits};
use crate::pipeline::{MeshOptions, RepairOptions, RoiSpec};
use crate::surface::ValidSurface;
use axum::body::Bytes;
use axum::extract::multipart::Multipart;
use base64::Engine;
use chrono::{DateTime, SecondsFormat, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use uuid::Uuid;

/// More RoIs than the pipeline takes is refused before the job is queued.
pub use crate::pipeline::MAX_ROIS;

/// An uploaded file: its content and its format (the lower-case extension).
#[derive(Debug)]
pub struct RawFile {
    pub content: Content,
    pub format: String,
}

impl RawFile {
    fn memory(bytes: impl Into<Bytes>, format: String) -> RawFile {
        RawFile {
            content: Content::Memory(bytes.into()),
            format,
        }
    }

    /// The bytes, read back from disk if the file was spooled.
    pub fn load(&self) -> Result<Bytes, ApiError> {
        self.content
            .load()
            .map_err(|e| ApiError::storage("cannot read an upload back", &e))
    }
}

/// Where a form's file parts go as they arrive, and the memory they may use.
#[derive(Clone, Copy)]
pub struct Spool<'a> {
    pub dir: &'a std::path::Path,
    pub budget: &'a MemoryBudget,
    /// The body limit, named in a 413.
    pub limit: usize,
}

#[derive(Debug)]
pub enum RawRoi {
    File(RawFile),
    Shape(RoiSpec),
    /// Labels of the label image the surface is (`{"type": "label", "value": 17}`).
    Label(LabelSelection),
}

/// A meshing submission as received, not yet checked.
#[derive(Debug)]
pub struct MeshSubmission {
    pub surface: RawFile,
    pub rois: Vec<RawRoi>,
    pub node_budget: usize,
    pub options: MeshOptions,
    /// With a label image: the labels that are the organ (empty: every non-zero one).
    pub labels: LabelSelection,
    /// With a label image: how its surface is made.
    pub label_options: ExtractOptions,
}

/// A repair submission as received, not yet checked.
#[derive(Debug)]
pub struct RepairSubmission {
    pub mesh: RawFile,
    pub format: VolumeFormat,
    pub options: RepairOptions,
}

/// What is persisted of a job (the `spec` column): parameters and the names
/// of its input files, enough to run it again after a restart.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum JobSpec {
    Mesh(MeshSpec),
    Repair(RepairSpec),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredFile {
    pub file: String,
    pub format: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "lowercase")]
pub enum StoredRoi {
    File(StoredFile),
    Shape { shape: RoiSpec },
    Label { labels: LabelSelection },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshSpec {
    pub surface: StoredFile,
    pub rois: Vec<StoredRoi>,
    pub node_budget: usize,
    pub options: MeshOptions,
    /// With a label image (absent in specs stored before label images were read).
    #[serde(default)]
    pub labels: LabelSelection,
    #[serde(default)]
    pub label_options: ExtractOptions,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RepairSpec {
    pub mesh: StoredFile,
    pub options: RepairOptions,
}

impl JobSpec {
    pub fn kind(&self) -> JobKind {
        match self {
            JobSpec::Mesh(_) => JobKind::Mesh,
            JobSpec::Repair(_) => JobKind::Repair,
        }
    }
}

// ---------------------------------------------------------------- parsing

/// The format of an uploaded file: an explicit `*_format` field wins, else the file name's extension.
fn format_of(
    field: &str,
    file_name: Option<&str>,
    explicit: Option<&str>,
) -> Result<String, ApiError> {
    if let Some(f) = explicit {
        return Ok(f.trim().trim_start_matches('.').to_ascii_lowercase());
    }
    if let Some(ext) = file_name.and_then(label_extension) {
        return Ok(ext.to_string());
    }
    file_name
        .and_then(|n| n.rsplit_once('.'))
        .map(|(_, ext)| ext.to_ascii_lowercase())
        .filter(|ext| !ext.is_empty())
        .ok_or_else(|| {
            ApiError::unprocessable(
                "unknown_format",
                format!("the `{field}` file has no extension to tell its format; name it like brain.stl or send `{field}_format`"),
            )
        })
}

fn parse_budget(value: &Value, max: usize) -> Result<usize, ApiError> {
    let shown = match value {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    let out_of_range = || {
        ApiError::unprocessable(
            "node_budget_out_of_range",
            format!("`node_budget` must be a whole number from 1 to {max} (--max-node-budget), got {shown}"),
        )
    };
    match value {
        Value::Number(n) => {
            let budget = n
                .as_u64()
                .or_else(|| {
                    n.as_f64()
                        .filter(|f| f.fract() == 0.0 && *f >= 0.0)
                        .map(|_| u64::MAX)
                })
                .ok_or_else(out_of_range)?;
            match usize::try_from(budget) {
                Ok(b) if (1..=max).contains(&b) => Ok(b),
                _ => Err(out_of_range()),
            }
        }
        Value::String(s) => {
            let s = s.trim();
            if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) {
                // Digits beyond u64 are still a (too large) whole number.
                match s.parse::<usize>() {
                    Ok(b) if (1..=max).contains(&b) => Ok(b),
                    _ => Err(out_of_range()),
                }
            } else {
                Err(out_of_range())
            }
        }
        _ => Err(out_of_range()),
    }
}

fn parse_mesh_options(value: Value) -> Result<MeshOptions, ApiError> {
    let options: MeshOptions = serde_json::from_value(value)
        .map_err(|e| ApiError::unprocessable("invalid_options", format!("`options`: {e}")))?;
    options
        .check()
        .map_err(|e| ApiError::unprocessable("invalid_options", format!("`options`: {e}")))?;
    Ok(options)
}

fn parse_repair_options(value: Value) -> Result<RepairOptions, ApiError> {
    let options: RepairOptions = serde_json::from_value(value)
        .map_err(|e| ApiError::unprocessable("invalid_options", format!("`options`: {e}")))?;
    if !(options.threshold.is_finite() && options.threshold >= 1.0) {
        return Err(ApiError::unprocessable(
            "invalid_options",
            format!(
                "`options.threshold` must be a Jacobian ratio of at least 1, got {}",
                options.threshold
            ),
        ));
    }
    options
        .check()
        .map_err(|e| ApiError::unprocessable("invalid_options", format!("`options`: {e}")))?;
    Ok(options)
}

fn parse_json_text(field: &str, text: &str) -> Result<Value, ApiError> {
    serde_json::from_str(text).map_err(|e| {
        ApiError::unprocessable("invalid_json", format!("`{field}` is not valid JSON: {e}"))
    })
}

/// A RoI given as JSON: a shape (`box`, `sphere`, `capsule`) or an inline surface (`"type": "surface"`).
fn parse_roi_json(index: usize, value: Value) -> Result<RawRoi, ApiError> {
    if value.get("type").and_then(Value::as_str) == Some("label") {
        return parse_label_roi(index, value);
    }
    if value.get("type").and_then(Value::as_str) == Some("surface") {
        let mut object = value;
        if let Some(map) = object.as_object_mut() {
            map.remove("type");
        }
        let file = parse_inline_surface(&format!("rois[{index}]"), object)?;
        return Ok(RawRoi::File(file));
    }
    serde_json::from_value::<RoiSpec>(value)
        .map(RawRoi::Shape)
        .map_err(|e| {
            ApiError::unprocessable(
                "invalid_roi",
                format!("region of interest {index}: {e} (a RoI is {{\"type\": \"box\"|\"sphere\"|\"capsule\"|\"surface\", ...}})"),
            )
        })
}

/// `{"type": "label", "value": 17}`, `{"type": "label", "value": "Tumor"}` or
/// `{"type": "label", "values": [17, 18]}`.
fn parse_label_roi(index: usize, value: Value) -> Result<RawRoi, ApiError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct LabelRoi {
        #[allow(dead_code)]
        r#type: String,
        value: Option<LabelRef>,
        values: Option<Vec<LabelRef>>,
    }
    let bad = |message: String| {
        ApiError::unprocessable(
            "invalid_roi",
            format!("region of interest {index}: {message}"),
        )
    };
    let roi: LabelRoi = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
    match (roi.value, roi.values) {
        (Some(v), None) => Ok(RawRoi::Label(LabelSelection(vec![v]))),
        (None, Some(vs)) if !vs.is_empty() => Ok(RawRoi::Label(LabelSelection(vs))),
        _ => Err(bad(
            "a label RoI has `value` (a label or a segment name) or a non-empty `values`".into(),
        )),
    }
}

/// `labels`: `[3, 42]`, `["Brain"]`, or (in a multipart text field) `3,42`.
fn parse_labels(value: Value) -> Result<LabelSelection, ApiError> {
    let bad =
        |message: String| ApiError::unprocessable("invalid_labels", format!("`labels`: {message}"));
    match value {
        Value::String(text) => LabelRef::parse_list(&text)
            .map(LabelSelection)
            .map_err(|e| bad(e.to_string())),
        other => serde_json::from_value::<Vec<LabelRef>>(other)
            .map(LabelSelection)
            .map_err(|e| bad(format!("{e} (a list of label values or segment names)"))),
    }
}

fn parse_label_options(value: Value) -> Result<ExtractOptions, ApiError> {
    let options: ExtractOptions = serde_json::from_value(value)
        .map_err(|e| ApiError::unprocessable("invalid_options", format!("`label_options`: {e}")))?;
    options
        .check()
        .map_err(|m| ApiError::unprocessable("invalid_options", format!("`label_options`: {m}")))?;
    Ok(options)
}

/// Inline surface JSON: `{"vertices": [[x,y,z],...], "triangles": [[a,b,c],...]}`
/// or `{"format": "off", "content": "..."}` / `{"format": "stl", "content_base64": "..."}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InlineSurface {
    vertices: Option<Vec<[f64; 3]>>,
    triangles: Option<Vec<[u32; 3]>>,
    format: Option<String>,
    content: Option<String>,
    content_base64: Option<String>,
}

fn parse_inline_surface(field: &str, value: Value) -> Result<RawFile, ApiError> {
    let inline: InlineSurface = serde_json::from_value(value)
        .map_err(|e| ApiError::unprocessable("invalid_request", format!("`{field}`: {e}")))?;
    match inline {
        InlineSurface {
            vertices: Some(vertices),
            triangles: Some(triangles),
            format: None,
            content: None,
            content_base64: None,
        } => {
            // Arrays are kept as OFF text so that every input, inline or
            // uploaded, is persisted and re-read through the same reader.
            // `{}` of an f64 is its shortest exact round-trip form.
            let mut off = format!("OFF\n{} {} 0\n", vertices.len(), triangles.len());
            for [x, y, z] in &vertices {
                off.push_str(&format!("{x} {y} {z}\n"));
            }
            for [a, b, c] in &triangles {
                off.push_str(&format!("3 {a} {b} {c}\n"));
            }
            Ok(RawFile::memory(off, "off".to_string()))
        }
        InlineSurface {
            vertices: None,
            triangles: None,
            format: Some(format),
            content,
            content_base64,
        } => {
            let bytes = match (content, content_base64) {
                (Some(text), None) => Bytes::from(text),
                (None, Some(b64)) => Bytes::from(
                    base64::engine::general_purpose::STANDARD
                        .decode(b64.trim())
                        .map_err(|e| {
                            ApiError::unprocessable("invalid_request", format!("`{field}.content_base64`: {e}"))
                        })?,
                ),
                _ => {
                    return Err(ApiError::unprocessable(
                        "invalid_request",
                        format!("`{field}` needs exactly one of `content` and `content_base64` beside `format`"),
                    ))
                }
            };
            Ok(RawFile::memory(
                bytes,
                format.trim().trim_start_matches('.').to_ascii_lowercase(),
            ))
        }
        _ => Err(ApiError::unprocessable(
            "invalid_request",
            format!("`{field}` is either {{\"vertices\", \"triangles\"}} or {{\"format\", \"content\" | \"content_base64\"}}"),
        )),
    }
}

fn unknown_field(name: &str, known: &str) -> ApiError {
    ApiError::unprocessable(
        "unknown_field",
        format!("unknown field `{name}`; the fields are {known}"),
    )
}

/// A form field that may appear once, seen a second time: a 422 rather than
/// the last value winning (a client sending `node_budget` twice has a bug
/// that must not pick its budget by accident).
fn once(seen: &mut Vec<String>, name: &str) -> Result<(), ApiError> {
    if seen.iter().any(|n| n == name) {
        return Err(ApiError::unprocessable(
            "repeated_field",
            format!("the field `{name}` is given more than once; send it once"),
        ));
    }
    seen.push(name.to_string());
    Ok(())
}

fn missing(field: &str) -> ApiError {
    ApiError::unprocessable("missing_field", format!("the field `{field}` is required"))
}

/// Parses `curl -F surface=@brain.stl -F roi=@roi.off -F roi='{"type":"sphere",...}' -F node_budget=2000 -F options='{...}'`.
pub async fn mesh_from_multipart(
    mut multipart: Multipart,
    max_budget: usize,
    spool: Spool<'_>,
) -> Result<MeshSubmission, ApiError> {
    const KNOWN: &str =
        "surface, surface_format, roi (repeatable), node_budget, options, labels, label_options";
    let limit = spool.limit;
    let mut surface: Option<(Content, Option<String>)> = None;
    let mut surface_format: Option<String> = None;
    let mut rois = Vec::new();
    let mut budget: Option<String> = None;
    let mut options = MeshOptions::default();
    let mut labels = LabelSelection::all();
    let mut label_options = ExtractOptions::default();
    let mut seen = Vec::new();
    while let Some(field) = multipart
        .next_field()
        .await
        .map_err(|e| multipart_error(e, limit))?
    {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        if name != "roi" && name != "rois" {
            once(&mut seen, &name)?;
        }
        match name.as_str() {
            "surface" => {
                let content = uploads::spool(field, spool.dir, spool.budget, limit).await?;
                surface = Some((Content::Spooled(content), file_name));
            }
            "surface_format" => surface_format = Some(uploads::text(field, &name, limit).await?),
            "roi" | "rois" => {
                let index = rois.len();
                if file_name.is_some() && !file_name.as_deref().unwrap_or("").ends_with(".json") {
                    let format = format_of("roi", file_name.as_deref(), None)?;
                    let content = uploads::spool(field, spool.dir, spool.budget, limit).await?;
                    rois.push(RawRoi::File(RawFile {
                        content: Content::Spooled(content),
                        format,
                    }));
                } else {
                    let bytes = uploads::text_bytes(field, &name, limit).await?;
                    let text = String::from_utf8(bytes).map_err(|_| {
                        ApiError::unprocessable("invalid_roi", format!("region of interest {index} is neither a surface file nor JSON text"))
                    })?;
                    match parse_json_text("roi", &text)? {
                        Value::Array(items) => {
                            for item in items {
                                let i = rois.len();
                                rois.push(parse_roi_json(i, item)?);
                            }
                        }
                        item => rois.push(parse_roi_json(index, item)?),
                    }
                }
            }
            "node_budget" => budget = Some(uploads::text(field, &name, limit).await?),
            "options" => {
                let text = uploads::text(field, &name, limit).await?;
                options = parse_mesh_options(parse_json_text("options", &text)?)?;
            }
            "labels" => {
                let text = uploads::text(field, &name, limit).await?;
                labels = parse_labels(if text.trim_start().starts_with('[') {
                    parse_json_text("labels", &text)?
                } else {
                    Value::String(text)
                })?;
            }
            "label_options" => {
                let text = uploads::text(field, &name, limit).await?;
                label_options = parse_label_options(parse_json_text("label_options", &text)?)?;
            }
            other => return Err(unknown_field(other, KNOWN)),
        }
    }
    let (content, file_name) = surface.ok_or_else(|| missing("surface"))?;
    let format = format_of("surface", file_name.as_deref(), surface_format.as_deref())?;
    let node_budget = parse_budget(
        &Value::String(budget.ok_or_else(|| missing("node_budget"))?),
        max_budget,
    )?;
    Ok(MeshSubmission {
        surface: RawFile { content, format },
        rois,
        node_budget,
        options,
        labels,
        label_options,
    })
}

/// Parses `{"surface": {...}, "rois": [...], "node_budget": 2000, "options": {...}}`.
pub fn mesh_from_json(body: &[u8], max_budget: usize) -> Result<MeshSubmission, ApiError> {
    let value: Value = serde_json::from_slice(body).map_err(|e| {
        ApiError::bad_request("invalid_json", format!("the body is not valid JSON: {e}"))
    })?;
    let Value::Object(mut map) = value else {
        return Err(ApiError::unprocessable(
            "invalid_request",
            "the body must be a JSON object",
        ));
    };
    const KNOWN: &str = "surface, rois (or roi), node_budget, options, labels, label_options";
    if let Some(other) = map.keys().find(|k| {
        !matches!(
            k.as_str(),
            "surface" | "rois" | "roi" | "node_budget" | "options" | "labels" | "label_options"
        )
    }) {
        return Err(unknown_field(other, KNOWN));
    }
    let surface = parse_inline_surface(
        "surface",
        map.remove("surface").ok_or_else(|| missing("surface"))?,
    )?;
    let mut rois = Vec::new();
    for key in ["rois", "roi"] {
        match map.remove(key) {
            Some(Value::Array(items)) => {
                for item in items {
                    let i = rois.len();
                    rois.push(parse_roi_json(i, item)?);
                }
            }
            Some(item) => {
                let i = rois.len();
                rois.push(parse_roi_json(i, item)?)
            }
            None => {}
        }
    }
    let node_budget = parse_budget(
        &map.remove("node_budget")
            .ok_or_else(|| missing("node_budget"))?,
        max_budget,
    )?;
    let options = match map.remove("options") {
        Some(v) => parse_mesh_options(v)?,
        None => MeshOptions::default(),
    };
    let labels = match map.remove("labels") {
        Some(v) => parse_labels(v)?,
        None => LabelSelection::all(),
    };
    let label_options = match map.remove("label_options") {
        Some(v) => parse_label_options(v)?,
        None => ExtractOptions::default(),
    };
    Ok(MeshSubmission {
        surface,
        rois,
        node_budget,
        options,
        labels,
        label_options,
    })
}

fn volume_format(format: &str) -> Result<VolumeFormat, ApiError> {
    VolumeFormat::from_extension(format).ok_or_else(|| {
        ApiError::unprocessable(
            "unknown_format",
            format!("`{format}` is not a volume mesh format; use vtu, vtk, msh, inp or feb"),
        )
    })
}

/// Parses `curl -F mesh=@registered.vtu -F options='{"threshold": 30, "boundary": "slide"}'`.
pub async fn repair_from_multipart(
    mut multipart: Multipart,
    spool: Spool<'_>,
) -> Result<RepairSubmission, ApiError> {
    const KNOWN: &str = "mesh, mesh_format, options";
    let limit = spool.limit;
    let mut mesh: Option<(Content, Option<String>)> = None;
    let mut mesh_format = None;
    let mut options = RepairOptions::default();
    let mut seen = Vec::new();
    while let Some(field) = multipart
        .next_field()
        .await
        .map_err(|e| multipart_error(e, limit))?
    {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        once(&mut seen, &name)?;
        match name.as_str() {
            "mesh" => {
                let content = uploads::spool(field, spool.dir, spool.budget, limit).await?;
                mesh = Some((Content::Spooled(content), file_name))
            }
            "mesh_format" => mesh_format = Some(uploads::text(field, &name, limit).await?),
            "options" => {
                let text = uploads::text(field, &name, limit).await?;
                options = parse_repair_options(parse_json_text("options", &text)?)?;
            }
            other => return Err(unknown_field(other, KNOWN)),
        }
    }
    let (content, file_name) = mesh.ok_or_else(|| missing("mesh"))?;
    let format_name = format_of("mesh", file_name.as_deref(), mesh_format.as_deref())?;
    let format = volume_format(&format_name)?;
    Ok(RepairSubmission {
        mesh: RawFile {
            content,
            format: format_name,
        },
        format,
        options,
    })
}

/// Parses `{"mesh": {"format": "vtk", "content": "..."}, "options": {...}}`.
pub fn repair_from_json(body: &[u8]) -> Result<RepairSubmission, ApiError> {
    let value: Value = serde_json::from_slice(body).map_err(|e| {
        ApiError::bad_request("invalid_json", format!("the body is not valid JSON: {e}"))
    })?;
    let Value::Object(mut map) = value else {
        return Err(ApiError::unprocessable(
            "invalid_request",
            "the body must be a JSON object",
        ));
    };
    if let Some(other) = map
        .keys()
        .find(|k| !matches!(k.as_str(), "mesh" | "options"))
    {
        return Err(unknown_field(other, "mesh, options"));
    }
    let mesh_value = map.remove("mesh").ok_or_else(|| missing("mesh"))?;
    if mesh_value.get("vertices").is_some() || mesh_value.get("triangles").is_some() {
        return Err(ApiError::unprocessable(
            "invalid_request",
            "`mesh` is a volume mesh file: {\"format\": \"vtu\"|\"vtk\"|\"msh\"|\"inp\", \"content\" | \"content_base64\"}",
        ));
    }
    let mesh = parse_inline_surface("mesh", mesh_value)?;
    let format = volume_format(&mesh.format)?;
    let options = match map.remove("options") {
        Some(v) => parse_repair_options(v)?,
        None => RepairOptions::default(),
    };
    Ok(RepairSubmission {
        mesh,
        format,
        options,
    })
}

// ---------------------------------------------------------------- idempotency

/// SHA-256 of what a submission asks for (not of its bytes on the wire: a
/// retried multipart body has a new boundary), as hex.
fn digest(parts: impl FnOnce(&mut dyn FnMut(&[u8]))) -> String {
    use sha2::{Digest, Sha256};
    let mut hasher = Sha256::new();
    parts(&mut |bytes: &[u8]| {
        // Length-prefixed, so no two different part lists hash alike.
        hasher.update((bytes.len() as u64).to_le_bytes());
        hasher.update(bytes);
    });
    hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl MeshSubmission {
    /// Bytes a check reads back from disk (what it holds from the upload budget).
    pub fn spooled_len(&self) -> u64 {
        let rois = self.rois.iter().map(|roi| match roi {
            RawRoi::File(file) => file.content.spooled_len(),
            RawRoi::Shape(_) | RawRoi::Label(_) => 0,
        });
        self.surface.content.spooled_len() + rois.sum::<u64>()
    }

    pub fn fingerprint(&self) -> String {
        digest(|add| {
            add(b"mesh");
            add(self.surface.format.as_bytes());
            add(&self.surface.content.sha256());
            for roi in &self.rois {
                match roi {
                    RawRoi::File(file) => {
                        add(b"file");
                        add(file.format.as_bytes());
                        add(&file.content.sha256());
                    }
                    RawRoi::Shape(shape) => {
                        add(b"shape");
                        add(serde_json::to_string(shape).unwrap_or_default().as_bytes());
                    }
                    RawRoi::Label(labels) => {
                        add(b"label");
                        add(serde_json::to_string(labels).unwrap_or_default().as_bytes());
                    }
                }
            }
            add(&(self.node_budget as u64).to_le_bytes());
            add(serde_json::to_string(&self.options)
                .unwrap_or_default()
                .as_bytes());
            // Only when given, so a key stored before label images keeps
            // its fingerprint (a retried request is still a replay).
            if self.labels != LabelSelection::all()
                || self.label_options != ExtractOptions::default()
            {
                add(b"labels");
                add(serde_json::to_string(&self.labels)
                    .unwrap_or_default()
                    .as_bytes());
                add(serde_json::to_string(&self.label_options)
                    .unwrap_or_default()
                    .as_bytes());
            }
        })
    }
}

impl RepairSubmission {
    pub fn spooled_len(&self) -> u64 {
        self.mesh.content.spooled_len()
    }

    pub fn fingerprint(&self) -> String {
        digest(|add| {
            add(b"repair");
            add(self.mesh.format.as_bytes());
            add(&self.mesh.content.sha256());
            add(serde_json::to_string(&self.options)
                .unwrap_or_default()
                .as_bytes());
        })
    }
}

/// The `Idempotency-Key` header, if given: 1 to 255 visible ASCII characters.
pub fn idempotency_key(headers: &axum::http::HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let text = value.to_str().ok().map(str::trim).unwrap_or("");
    if text.is_empty() || text.len() > 255 || !text.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(ApiError::bad_request(
            "invalid_idempotency_key",
            "`Idempotency-Key` must be 1 to 255 visible ASCII characters (a UUID, say)",
        ));
    }
    Ok(Some(text.to_string()))
}

// ---------------------------------------------------------------- fast checks

fn input_error(e: InputError) -> ApiError {
    ApiError::unprocessable(e.code, e.message)
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Bounds {
    pub fn of_points(points: &[Point]) -> Option<Bounds> {
        let first = points.first()?;
        let mut b = Bounds {
            min: [first.x, first.y, first.z],
            max: [first.x, first.y, first.z],
        };
        for p in points {
            for k in 0..3 {
                b.min[k] = b.min[k].min(p[k]);
                b.max[k] = b.max[k].max(p[k]);
            }
        }
        Some(b)
    }

    pub fn meets(&self, other: &Bounds) -> bool {
        (0..3).all(|k| self.min[k] <= other.max[k] && other.min[k] <= self.max[k])
    }
}

/// The bounding box of a RoI shape, after checking that it is well formed.
pub fn shape_bounds(index: usize, shape: &RoiSpec) -> Result<Bounds, ApiError> {
    let bad = |message: String| {
        ApiError::unprocessable(
            "invalid_roi",
            format!("region of interest {index}: {message}"),
        )
    };
    let finite = |v: &[f64]| v.iter().all(|c| c.is_finite());
    match shape {
        RoiSpec::Box { min, max } => {
            if !finite(min) || !finite(max) {
                return Err(bad("the box has a non-finite coordinate".into()));
            }
            if let Some(k) = (0..3).find(|&k| min[k] >= max[k]) {
                return Err(bad(format!(
                    "the box's min must be below its max on every axis, but on axis {} min {} >= max {}",
                    ["x", "y", "z"][k],
                    min[k],
                    max[k]
                )));
            }
            Ok(Bounds {
                min: *min,
                max: *max,
            })
        }
        RoiSpec::Sphere { centre, radius } => {
            if !(finite(centre) && radius.is_finite() && *radius > 0.0) {
                return Err(bad(format!(
                    "a sphere needs a finite centre and a positive radius, got radius {radius}"
                )));
            }
            Ok(Bounds {
                min: centre.map(|c| c - radius),
                max: centre.map(|c| c + radius),
            })
        }
        RoiSpec::Capsule { a, b, radius } => {
            if !(finite(a) && finite(b) && radius.is_finite() && *radius > 0.0) {
                return Err(bad(format!(
                    "a capsule needs finite end points and a positive radius, got radius {radius}"
                )));
            }
            Ok(Bounds {
                min: [0, 1, 2].map(|k| a[k].min(b[k]) - radius),
                max: [0, 1, 2].map(|k| a[k].max(b[k]) + radius),
            })
        }
        RoiSpec::Surface(surface) => Bounds::of_points(&surface.vertices)
            .ok_or_else(|| bad("the surface has no vertices".into())),
    }
}

/// The checks done before a meshing job is acknowledged; returns the parsed inputs.
pub fn check_mesh(
    executor: &dyn JobExecutor,
    submission: &MeshSubmission,
    memory_limit: usize,
) -> Result<(ValidSurface, Vec<RoiSpec>), ApiError> {
    if submission.rois.len() > MAX_ROIS {
        return Err(ApiError::unprocessable(
            "invalid_roi",
            format!(
                "{} regions of interest given; at most {MAX_ROIS} are accepted",
                submission.rois.len()
            ),
        ));
    }
    let label_rois = label_rois(&submission.rois, |roi| match roi {
        RawRoi::Label(labels) => Some(labels),
        _ => None,
    });
    let MeshSurface {
        surface,
        label_rois: mut label_surfaces,
        ..
    } = read_mesh_surface(
        executor,
        &submission.surface.load()?,
        &submission.surface.format,
        (&submission.labels, &submission.label_options),
        &label_rois,
        &label_limits(submission.node_budget, memory_limit),
    )
    .map_err(input_error)?;
    let domain = Bounds::of_points(&surface.surface().vertices)
        .ok_or_else(|| ApiError::unprocessable("invalid_surface", "the surface has no vertices"))?;
    let mut rois = Vec::with_capacity(submission.rois.len());
    for (index, roi) in submission.rois.iter().enumerate() {
        let spec = match roi {
            RawRoi::Shape(shape) => shape.clone(),
            RawRoi::Label(_) => RoiSpec::Surface(label_surfaces.next().ok_or_else(|| {
                ApiError::unprocessable(
                    "invalid_roi",
                    format!("region of interest {index}: the label image gave no surface for it"),
                )
            })?),
            RawRoi::File(file) => RoiSpec::Surface(
                executor
                    .read_surface(&file.load()?, &file.format)
                    .map(ValidSurface::into_surface)
                    .map_err(|e| {
                        ApiError::unprocessable(
                            if e.code == "invalid_surface" {
                                "invalid_roi"
                            } else {
                                e.code
                            },
                            format!("region of interest {index}: {}", e.message),
                        )
                    })?,
            ),
        };
        let bounds = shape_bounds(index, &spec)?;
        if !bounds.meets(&domain) {
            return Err(ApiError::unprocessable(
                "roi_outside_domain",
                format!(
                    "region of interest {index} (bounds {:?} to {:?}) lies outside the surface's bounding box {:?} to {:?}",
                    bounds.min, bounds.max, domain.min, domain.max
                ),
            ));
        }
        rois.push(spec);
    }
    Ok((surface, rois))
}

/// Whether a stored or uploaded surface format is a label image's.
pub fn is_label_format(format: &str) -> bool {
    crate::pipeline::labels::LABEL_EXTENSIONS.contains(&format)
}

/// A meshing job's organ surface and what a label image adds to it.
pub struct MeshSurface {
    pub surface: ValidSurface,
    /// The label RoIs' surfaces, in the order of the RoIs.
    pub label_rois: std::vec::IntoIter<crate::surface::TriangleSurface>,
    pub label_image: Option<crate::pipeline::labels::LabelImageReport>,
    pub warnings: Vec<String>,
}

/// The organ's surface, from a surface file or a label image, and (for a
/// label image) the label RoIs' surfaces in order; what the submission
/// check and the worker both read. Label RoIs or `labels` with a surface
/// file are refused, naming the field.
pub fn read_mesh_surface(
    executor: &dyn JobExecutor,
    bytes: &[u8],
    format: &str,
    (labels, label_options): (&LabelSelection, &ExtractOptions),
    label_rois: &[(usize, LabelSelection)],
    limits: &Limits,
) -> Result<MeshSurface, InputError> {
    if is_label_format(format) {
        let made = executor.read_labels(bytes, labels, label_rois, label_options, limits)?;
        return Ok(MeshSurface {
            surface: made.surface,
            label_rois: made.rois.into_iter(),
            label_image: Some(made.report),
            warnings: made.warnings,
        });
    }
    if let Some((index, _)) = label_rois.first() {
        return Err(InputError::new(
            "invalid_roi",
            format!("region of interest {index}: a label RoI needs a label image (.nii, .nii.gz, .nrrd, .seg.nrrd) as the surface"),
        ));
    }
    if !labels.0.is_empty() || *label_options != ExtractOptions::default() {
        return Err(InputError::new(
            "invalid_labels",
            "`labels` and `label_options` apply to a label image (.nii, .nii.gz, .nrrd, .seg.nrrd) as the surface",
        ));
    }
    Ok(MeshSurface {
        surface: executor.read_surface(bytes, format)?,
        label_rois: Vec::new().into_iter(),
        label_image: None,
        warnings: Vec::new(),
    })
}

/// The label RoIs of a job: (the RoI's index, its labels).
pub fn label_rois<'a, T: 'a>(
    rois: impl IntoIterator<Item = &'a T>,
    labels_of: impl Fn(&T) -> Option<&LabelSelection>,
) -> Vec<(usize, LabelSelection)> {
    rois.into_iter()
        .enumerate()
        .filter_map(|(i, roi)| labels_of(roi).map(|l| (i, l.clone())))
        .collect()
}

/// Peak memory of a meshing run per node of its budget: the peak
/// `roimesh mesh` prints on the cortex from 94k to 984k nodes, fitting on,
/// with a margin of a fifth (figures: docs/benchmarks.md, "Figures behind code comments").
pub const BYTES_PER_NODE: usize = 1024;
/// ... per input triangle (the validation's maps and the BVH: the cortex
/// subdivided to 403k triangles against the original at the same budget),
/// with the same margin.
pub const BYTES_PER_TRIANGLE: usize = 256;
/// ... and the process' share that does not grow with the job.
pub const BYTES_PER_JOB: usize = 32 << 20;

/// The memory a meshing run of this size is estimated to need (bytes).
pub fn estimated_job_memory(node_budget: usize, triangles: usize) -> usize {
    node_budget
        .saturating_mul(BYTES_PER_NODE)
        .saturating_add(triangles.saturating_mul(BYTES_PER_TRIANGLE))
        .saturating_add(BYTES_PER_JOB)
}

/// What a label image may take of a job's memory, with `node_budget` nodes
/// to mesh after it: half the rest for the image ([`Limits::BYTES_PER_VOXEL`]
/// each), and a surface no larger than [`check_memory`] would accept, so
/// that a label image that would make one is refused while it is made.
pub fn label_limits(node_budget: usize, memory_limit: usize) -> Limits {
    let available = memory_limit.saturating_sub(estimated_job_memory(node_budget, 0));
    let format = Limits::default();
    Limits {
        max_voxels: (available as u64 / (2 * Limits::BYTES_PER_VOXEL)).min(format.max_voxels),
        max_triangles: (available / BYTES_PER_TRIANGLE).min(format.max_triangles),
    }
}

/// Refuses a run whose estimated memory exceeds the server's per-job limit,
/// naming the largest budget that fits.
pub fn check_memory(node_budget: usize, triangles: usize, limit: usize) -> Result<(), ApiError> {
    let need = estimated_job_memory(node_budget, triangles);
    if need <= limit {
        return Ok(());
    }
    let fits = limit
        .saturating_sub(estimated_job_memory(0, triangles))
        .checked_div(BYTES_PER_NODE)
        .unwrap_or(0);
    let mb = |b: usize| b as f64 / 1e6;
    Err(ApiError::unprocessable(
        "exceeds_memory_limit",
        format!(
            "a node budget of {node_budget} with {triangles} surface triangles needs about {:.0} MB, more than the {:.0} MB a job may use here (--max-job-memory); the largest budget that fits is {fits}",
            mb(need),
            mb(limit)
        ),
    ))
}

/// The checks done before a repair job is acknowledged.
pub fn check_repair(
    executor: &dyn JobExecutor,
    submission: &RepairSubmission,
) -> Result<VolumeMesh, ApiError> {
    executor
        .read_volume(&submission.mesh.load()?, submission.format)
        .map_err(input_error)
}

// ---------------------------------------------------------------- persistence

/// Writes a checked submission's input files and returns the spec that names them.
pub fn persist_mesh(
    dir: &DataDir,
    id: Uuid,
    submission: &MeshSubmission,
) -> std::io::Result<JobSpec> {
    let input = dir.input(id);
    let surface_name = format!("surface.{}", submission.surface.format);
    submission
        .surface
        .content
        .persist(&input.join(&surface_name))?;
    let mut rois = Vec::with_capacity(submission.rois.len());
    for (i, roi) in submission.rois.iter().enumerate() {
        rois.push(match roi {
            RawRoi::Shape(shape) => StoredRoi::Shape {
                shape: shape.clone(),
            },
            RawRoi::Label(labels) => StoredRoi::Label {
                labels: labels.clone(),
            },
            RawRoi::File(file) => {
                let name = format!("roi-{i}.{}", file.format);
                file.content.persist(&input.join(&name))?;
                StoredRoi::File(StoredFile {
                    file: name,
                    format: file.format.clone(),
                })
            }
        });
    }
    Ok(JobSpec::Mesh(MeshSpec {
        surface: StoredFile {
            file: surface_name,
            format: submission.surface.format.clone(),
        },
        rois,
        node_budget: submission.node_budget,
        options: submission.options.clone(),
        labels: submission.labels.clone(),
        label_options: submission.label_options.clone(),
    }))
}

pub fn persist_repair(
    dir: &DataDir,
    id: Uuid,
    submission: &RepairSubmission,
) -> std::io::Result<JobSpec> {
    let name = format!("mesh.{}", submission.format.name());
    submission
        .mesh
        .content
        .persist(&dir.input(id).join(&name))?;
    Ok(JobSpec::Repair(RepairSpec {
        mesh: StoredFile {
            file: name,
            format: submission.format.name().to_string(),
        },
        options: submission.options.clone(),
    }))
}

// ---------------------------------------------------------------- views

/// What a succeeded job reports in its `summary`.
pub fn mesh_summary(mesh: &VolumeMesh, seconds: f64) -> Value {
    let by_kind: serde_json::Map<String, Value> = mesh
        .count_by_kind()
        .iter()
        .map(|(kind, n)| (kind.name().to_string(), json!(n)))
        .collect();
    let bounds = Bounds::of_points(&mesh.points);
    json!({
        "nodes": mesh.points.len(),
        "cells": mesh.cells.len(),
        "cells_by_kind": by_kind,
        "boundary_nodes": mesh.boundary_nodes.len(),
        "bounds": bounds.map(|b| json!({"min": b.min, "max": b.max})),
        "run_seconds": seconds,
    })
}

pub fn timestamp(ms: i64) -> String {
    DateTime::<Utc>::from_timestamp_millis(ms)
        .unwrap_or_default()
        .to_rfc3339_opts(SecondsFormat::Millis, true)
}

pub fn now_ms() -> i64 {
    Utc::now().timestamp_millis()
}

/// Where a job stands in its run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProgressView {
    pub stage: Option<String>,
    pub fraction: f64,
}

/// The JSON of a job.
pub fn job_view(record: &JobRecord, live: Option<ProgressView>) -> Value {
    let id = record.id;
    let progress = match record.status {
        JobStatus::Queued => ProgressView {
            stage: None,
            fraction: 0.0,
        },
        JobStatus::Running => live.unwrap_or(ProgressView {
            stage: None,
            fraction: 0.0,
        }),
        JobStatus::Succeeded => ProgressView {
            stage: Some("done".into()),
            fraction: 1.0,
        },
        JobStatus::Failed | JobStatus::Cancelled => live.unwrap_or(ProgressView {
            stage: None,
            fraction: 0.0,
        }),
    };
    let error = match (&record.error_code, &record.error_message) {
        (Some(code), message) => {
            json!({"code": code, "message": message.clone().unwrap_or_default()})
        }
        _ => Value::Null,
    };
    let summary = record
        .summary
        .as_deref()
        .and_then(|s| serde_json::from_str::<Value>(s).ok())
        .unwrap_or(Value::Null);
    json!({
        "id": id,
        "kind": record.kind.as_str(),
        "status": record.status.as_str(),
        "progress": progress,
        "created_at": timestamp(record.created_at),
        "started_at": record.started_at.map(timestamp),
        "finished_at": record.finished_at.map(timestamp),
        "attempts": record.attempts,
        "error": error,
        "summary": summary,
        "links": {
            "self": format!("/v1/jobs/{id}"),
            "events": format!("/v1/jobs/{id}/events"),
            "mesh": format!("/v1/jobs/{id}/mesh"),
            "report": format!("/v1/jobs/{id}/report"),
            "preview": format!("/v1/jobs/{id}/preview"),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_outside_the_range_are_refused_with_their_value() {
        assert_eq!(parse_budget(&json!(2000), 10_000).unwrap(), 2000);
        assert_eq!(parse_budget(&json!("2000"), 10_000).unwrap(), 2000);
        for bad in [
            json!(0),
            json!(-5),
            json!(10_001),
            json!(1e30),
            json!(2.5),
            json!("99999999999999999999999"),
            json!("ten"),
            json!(null),
        ] {
            let err = parse_budget(&bad, 10_000).unwrap_err();
            assert_eq!(err.code, "node_budget_out_of_range", "{bad}");
            assert!(err.detail.contains("10000"), "{}", err.detail);
        }
    }

    #[test]
    fn roi_shapes_are_checked_and_bounded() {
        let sphere = RoiSpec::Sphere {
            centre: [1.0, 2.0, 3.0],
            radius: 0.5,
        };
        assert_eq!(
            shape_bounds(0, &sphere).unwrap(),
            Bounds {
                min: [0.5, 1.5, 2.5],
                max: [1.5, 2.5, 3.5]
            }
        );
        let capsule = RoiSpec::Capsule {
            a: [0.0; 3],
            b: [1.0, 0.0, 0.0],
            radius: 0.1,
        };
        assert_eq!(shape_bounds(0, &capsule).unwrap().max, [1.1, 0.1, 0.1]);
        let flat = RoiSpec::Box {
            min: [0.0; 3],
            max: [1.0, 0.0, 1.0],
        };
        let err = shape_bounds(2, &flat).unwrap_err();
        assert_eq!(err.code, "invalid_roi");
        assert!(
            err.detail.contains("region of interest 2") && err.detail.contains("axis y"),
            "{}",
            err.detail
        );
        let bad_radius = RoiSpec::Sphere {
            centre: [0.0; 3],
            radius: -1.0,
        };
        assert!(shape_bounds(0, &bad_radius).is_err());
        let far = Bounds {
            min: [10.0; 3],
            max: [11.0; 3],
        };
        let unit = Bounds {
            min: [0.0; 3],
            max: [1.0; 3],
        };
        assert!(!far.meets(&unit));
        assert!(unit.meets(&Bounds {
            min: [1.0; 3],
            max: [2.0; 3]
        }));
    }

    #[test]
    fn inline_arrays_become_off_text_that_keeps_every_digit() {
        let body = json!({
            "surface": {"vertices": [[0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                        "triangles": [[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]]},
            "rois": [{"type": "sphere", "centre": [0.2, 0.2, 0.2], "radius": 0.1}],
            "node_budget": 500,
        });
        let sub = mesh_from_json(body.to_string().as_bytes(), 1000).unwrap();
        assert_eq!(sub.surface.format, "off");
        let bytes = sub.surface.load().unwrap();
        let text = std::str::from_utf8(&bytes).unwrap();
        assert!(text.starts_with("OFF\n4 4 0\n0.1 0 0\n"), "{text}");
        assert!(text.ends_with("3 2 0 3\n"));
        assert_eq!(sub.rois.len(), 1);
        assert_eq!(sub.node_budget, 500);
        let unknown = mesh_from_json(
            br#"{"surface": {"format": "off", "content": ""}, "node_budget": 5, "nodes": 1}"#,
            10,
        )
        .unwrap_err();
        assert_eq!(unknown.code, "unknown_field");
        let bad_roi = mesh_from_json(br#"{"surface": {"format": "off", "content": ""}, "node_budget": 5, "rois": [{"type": "cube"}]}"#, 10).unwrap_err();
        assert_eq!(bad_roi.code, "invalid_roi");
    }

    #[test]
    fn a_spec_survives_its_json_round_trip() {
        let spec = JobSpec::Mesh(MeshSpec {
            surface: StoredFile {
                file: "surface.off".into(),
                format: "off".into(),
            },
            rois: vec![
                StoredRoi::Shape {
                    shape: RoiSpec::Sphere {
                        centre: [0.0; 3],
                        radius: 1.0,
                    },
                },
                StoredRoi::File(StoredFile {
                    file: "roi-1.stl".into(),
                    format: "stl".into(),
                }),
                StoredRoi::Label {
                    labels: LabelSelection(vec![LabelRef::Value(17)]),
                },
            ],
            node_budget: 1234,
            options: MeshOptions {
                background_level: Some(2),
                ..MeshOptions::default()
            },
            labels: LabelSelection(vec![LabelRef::Value(3), LabelRef::Name("Brain".into())]),
            label_options: ExtractOptions::default(),
        });
        let text = serde_json::to_string(&spec).unwrap();
        assert_eq!(serde_json::from_str::<JobSpec>(&text).unwrap(), spec);
    }
}

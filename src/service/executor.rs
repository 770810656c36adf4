//! The seam between the service and the meshing library: everything a job
//! needs from the domain (reading inputs, running the pipeline, writing
//! meshes) goes through [`JobExecutor`]. The service only ever builds
//! [`PipelineExecutor`]; the trait keeps the worker independent of the
//! library's internals and of the job store.

use crate::io::VolumeFormat;
use crate::mesh::VolumeMesh;
use crate::pipeline::labels::{
    parse_label_image_within, surfaces_from_labels, ExtractOptions, LabelError, LabelSelection,
    LabelSurfaces, Limits, MAX_LABEL_VOXELS,
};
use crate::pipeline::{MeshRequest, PipelineError, Progress, RepairRequest};
use crate::surface::{parse_surface, validate, SurfaceFormat, TriangleSurface, ValidSurface};
use std::io::Write;

/// A rejected input: a stable code and the validator's message.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct InputError {
    pub code: &'static str,
    pub message: String,
}

impl InputError {
    pub fn new(code: &'static str, message: impl Into<String>) -> InputError {
        InputError {
            code,
            message: message.into(),
        }
    }
}

/// What a finished run hands back: the mesh and its report as JSON.
#[derive(Clone, Debug)]
pub struct JobResult {
    pub mesh: VolumeMesh,
    /// What the writers add (units, a repair's displacement); the worker
    /// adds the job id.
    pub annotations: crate::io::Annotations,
    pub report: serde_json::Value,
    /// The run ended but its result must not be called a success (a repair
    /// that left invalid cells): the job fails with this error, and its
    /// report is kept for the client to see why.
    pub failure: Option<InputError>,
}

/// The domain operations a job uses. Implementations are called from
/// blocking threads and must not panic on bad input (a panic is still caught
/// and turned into a failed job).
pub trait JobExecutor: Send + Sync + 'static {
    /// Parses a surface file (`format` is its extension: off, stl, obj, ...)
    /// and validates it (closed, manifold, oriented).
    fn read_surface(&self, bytes: &[u8], format: &str) -> Result<ValidSurface, InputError>;
    /// Reads a label image and makes the organ's surface from the `organ`
    /// labels and one surface per label RoI (`(index, labels)`, the index
    /// the request gave the RoI).
    fn read_labels(
        &self,
        bytes: &[u8],
        organ: &LabelSelection,
        rois: &[(usize, LabelSelection)],
        options: &ExtractOptions,
        limits: &Limits,
    ) -> Result<LabelSurfaces, InputError>;
    /// Validates a surface given as arrays.
    fn validate_surface(&self, surface: TriangleSurface) -> Result<ValidSurface, InputError>;
    /// Parses a volume mesh file and checks its topology.
    fn read_volume(&self, bytes: &[u8], format: VolumeFormat) -> Result<VolumeMesh, InputError>;
    /// Writes a volume mesh (the I/O error kept whole: a full disk is told
    /// apart from a broken writer).
    fn write_volume(
        &self,
        writer: &crate::io::VolumeWriter,
        format: VolumeFormat,
        out: &mut dyn Write,
    ) -> std::io::Result<()>;
    fn mesh(&self, request: &MeshRequest, progress: &Progress) -> Result<JobResult, PipelineError>;
    fn repair(
        &self,
        request: &RepairRequest,
        progress: &Progress,
    ) -> Result<JobResult, PipelineError>;
}

/// The production executor: the library's own readers, pipeline and writers.
#[derive(Clone, Copy, Debug, Default)]
pub struct PipelineExecutor;

impl JobExecutor for PipelineExecutor {
    fn read_surface(&self, bytes: &[u8], format: &str) -> Result<ValidSurface, InputError> {
        let format = SurfaceFormat::from_extension(format).ok_or_else(|| {
            InputError::new(
                "unknown_format",
                format!("`{format}` is not a surface format; use off, stl, obj or ply"),
            )
        })?;
        let surface = parse_surface(bytes, format)
            .map_err(|e| InputError::new("invalid_surface", format!("{format} surface: {e}")))?;
        self.validate_surface(surface)
    }

    fn read_labels(
        &self,
        bytes: &[u8],
        organ: &LabelSelection,
        rois: &[(usize, LabelSelection)],
        options: &ExtractOptions,
        limits: &Limits,
    ) -> Result<LabelSurfaces, InputError> {
        // Past the job's memory rather than the format's limits: the code
        // says so, as a surface with too many triangles does.
        let code = |e: &LabelError| match e {
            LabelError::TooManyTriangles { .. } => "exceeds_memory_limit",
            LabelError::TooLarge { max, .. } if *max < MAX_LABEL_VOXELS => "exceeds_memory_limit",
            _ => "invalid_label_image",
        };
        let refusal = |code: &'static str, message: String| {
            if code == "exceeds_memory_limit" {
                InputError::new(code, format!("{message} (the limit follows from this server's per-job memory, --max-job-memory, less the node budget's share)"))
            } else {
                InputError::new(code, message)
            }
        };
        let image = parse_label_image_within(bytes, limits)
            .map_err(|e| refusal(code(&e), e.to_string()))?;
        surfaces_from_labels(&image, organ, rois, options, limits).map_err(|e| {
            let code = match &e {
                PipelineError::LabelImage(e) => code(e),
                other => other.code(),
            };
            refusal(code, e.to_string())
        })
    }

    fn validate_surface(&self, surface: TriangleSurface) -> Result<ValidSurface, InputError> {
        validate(surface).map_err(|e| InputError::new("invalid_surface", e.to_string()))
    }

    fn read_volume(&self, bytes: &[u8], format: VolumeFormat) -> Result<VolumeMesh, InputError> {
        let mesh = crate::io::read_volume(bytes, format)
            .map_err(|e| InputError::new("invalid_mesh", e.to_string()))?;
        mesh.check_topology()
            .map_err(|e| InputError::new("invalid_mesh", e.to_string()))?;
        Ok(mesh)
    }

    fn write_volume(
        &self,
        writer: &crate::io::VolumeWriter,
        format: VolumeFormat,
        mut out: &mut dyn Write,
    ) -> std::io::Result<()> {
        writer.write(format, &mut out)
    }

    fn mesh(&self, request: &MeshRequest, progress: &Progress) -> Result<JobResult, PipelineError> {
        let outcome = crate::pipeline::mesh::run_mesh(request, progress)?;
        Ok(JobResult {
            report: report_json(&outcome.report)?,
            mesh: outcome.mesh,
            annotations: outcome.annotations,
            failure: None,
        })
    }

    fn repair(
        &self,
        request: &RepairRequest,
        progress: &Progress,
    ) -> Result<JobResult, PipelineError> {
        let outcome = crate::pipeline::repair::run_repair(request, progress)?;
        Ok(JobResult {
            report: report_json(&outcome.report)?,
            failure: crate::pipeline::repair::unrepaired(&outcome.report)
                .map(|message| InputError::new("unrepaired_cells", message)),
            mesh: outcome.mesh,
            annotations: outcome.annotations,
        })
    }
}

fn report_json(report: &impl serde::Serialize) -> Result<serde_json::Value, PipelineError> {
    Ok(serde_json::to_value(report)?)
}

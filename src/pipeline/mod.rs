//! Strings the stages together: surface → RoI → octree → balance → transitions
//! → fitting → quality, with progress and cancellation; and the repair of a
//! registered mesh. The service and the CLI call only this module.

pub mod mesh;
pub mod progress;
pub mod repair;

pub use progress::{CancelToken, Cancelled, Progress};

use crate::mesh::VolumeMesh;
use crate::surface::{TriangleSurface, ValidSurface};
use serde::{Deserialize, Serialize};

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

/// Options of a meshing run; every field has a sensible default.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshOptions {
    /// Octree level of the cells outside the RoI (root = 0); default: chosen from the budget.
    pub background_level: Option<u32>,
    /// Use the smallest enclosing cube as the octree root instead of the bounding box.
    pub cube_root: bool,
    /// The surface fitting after the transitions (thesis 3.3.7, issue 4):
    /// `{}` for the defaults. Absent or `null`: not fitted, the octree mesh as
    /// the templates leave it (its boundary a staircase around Ω_s). Not yet
    /// the default: it costs seconds to tens of seconds (the cortex at 50k
    /// nodes: about 15 s, where the octree takes 2 s), and turning it on
    /// changes what an existing request without `fit` returns.
    pub fit: Option<crate::fit::FitOptions>,
    /// The share of the node budget (in [0, 1]) the surface-feature refinement
    /// may add between the background and the RoI refinement: leaves where
    /// Ω_s departs most from a plane are split first (see
    /// [`crate::octree::surface_refine`]). Absent: 0 (off) without `fit`,
    /// [`DEFAULT_FITTED_SURFACE_SHARE`] with it.
    pub surface_share: Option<f64>,
}

/// The surface-feature refinement's share of the budget when the mesh is
/// fitted and the request does not say.
///
/// Chosen on the cortex with its RoI, every boundary node on its closest
/// point of Ω_s (what the cells allow, whatever the fitting then untangles):
/// surface-to-boundary distance at 17k / 50k nodes 4.34% / 4.34% of the
/// diagonal with share 0, 2.89% / 1.50% with 0.3, 2.54% / 0.93% with 0.5;
/// the RoI's node share falls from 0.67 / 0.83 to 0.48 / 0.61 with 0.3 and
/// 0.34 / 0.44 with 0.5. 0.3 keeps most of the RoI's share (the thesis'
/// 66.8%) and reaches the 2% of issue 4 at 50k nodes.
pub const DEFAULT_FITTED_SURFACE_SHARE: f64 = 0.3;

impl MeshOptions {
    /// The surface-feature refinement's share of the budget this run uses.
    pub fn effective_surface_share(&self) -> f64 {
        self.surface_share.unwrap_or(if self.fit.is_some() {
            DEFAULT_FITTED_SURFACE_SHARE
        } else {
            0.0
        })
    }

    /// Checks the fields that serde's types do not bound (the fitting's own
    /// options included).
    pub fn check(&self) -> Result<(), PipelineError> {
        if let Some(share) = self.surface_share {
            if !(0.0..=1.0).contains(&share) {
                return Err(PipelineError::InvalidOption {
                    field: "surface_share",
                    message: format!("must be a share of the budget in [0, 1], got {share}"),
                });
            }
        }
        if let Some(fit) = &self.fit {
            crate::fit::check_options(fit)?;
        }
        Ok(())
    }
}

/// A meshing job: the organ surface, the RoIs, the node budget (a hard maximum).
///
/// The surface is already validated (the CLI and the service validate what
/// they read), so the run does not check it a second time.
#[derive(Clone, Debug)]
pub struct MeshRequest {
    pub surface: ValidSurface,
    pub rois: Vec<RoiSpec>,
    pub node_budget: usize,
    pub options: MeshOptions,
}

/// Options of a repair run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RepairOptions {
    /// Jacobian ratio at or above which a cell is poor (ANSYS: 30).
    pub threshold: f64,
    /// What boundary nodes may do.
    pub boundary: BoundaryMode,
}

impl Default for RepairOptions {
    fn default() -> Self {
        RepairOptions {
            threshold: 30.0,
            boundary: BoundaryMode::Slide,
        }
    }
}

/// How repair treats nodes on the mesh boundary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoundaryMode {
    /// Boundary nodes never move.
    Fixed,
    /// Boundary nodes move only along the boundary surface.
    #[default]
    Slide,
}

/// A repair job: a volume mesh whose nodes a registration moved.
#[derive(Clone, Debug)]
pub struct RepairRequest {
    pub mesh: VolumeMesh,
    pub options: RepairOptions,
}

/// The result of a run: the mesh and a report that serialises to JSON.
#[derive(Clone, Debug)]
pub struct Outcome<R> {
    pub mesh: VolumeMesh,
    pub report: R,
}

/// Why a run failed. `code()` is stable and is what the service reports.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("invalid surface: {0}")]
    InvalidSurface(String),
    #[error("invalid region of interest {index}: {message}")]
    InvalidRoi { index: usize, message: String },
    #[error("a node budget of {budget} is below the {minimum} nodes the coarsest faithful mesh of this domain needs")]
    BudgetTooSmall { budget: usize, minimum: usize },
    #[error("invalid option {field}: {message}")]
    InvalidOption {
        field: &'static str,
        message: String,
    },
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    #[error("{0}")]
    Failed(String),
    #[error("the job was cancelled")]
    Cancelled,
}

impl From<Cancelled> for PipelineError {
    fn from(_: Cancelled) -> Self {
        PipelineError::Cancelled
    }
}

impl PipelineError {
    /// A stable machine-readable code (`invalid_surface`, `budget_too_small`, ...).
    pub fn code(&self) -> &'static str {
        match self {
            PipelineError::InvalidSurface(_) => "invalid_surface",
            PipelineError::InvalidRoi { .. } => "invalid_roi",
            PipelineError::BudgetTooSmall { .. } => "budget_too_small",
            PipelineError::InvalidOption { .. } => "invalid_options",
            PipelineError::InvalidMesh(_) => "invalid_mesh",
            PipelineError::Failed(_) => "meshing_failed",
            PipelineError::Cancelled => "cancelled",
        }
    }
}

//! Strings the stages together: surface → RoI → octree → balance → transitions
//! → fitting → quality, with progress and cancellation; and the repair of a
//! registered mesh. The service and the CLI call only this module.

pub mod labels;
pub mod mesh;
pub mod repair;

// The facade the service and the command line use: the base types and
// the RoI spec live with the stages that need them.
pub use crate::roi::{RoiSpec, MAX_ROIS};
pub use crate::run::{CancelToken, Cancelled, Progress};

use crate::fit::FitError;
use crate::mesh::VolumeMesh;
use crate::octree::OctreeError;
use crate::repair::RepairError;
use crate::roi::RoiError;
use crate::surface::ValidSurface;
use serde::{Deserialize, Serialize};

/// Options of a meshing run; every field has a sensible default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshOptions {
    /// Octree level of the cells outside the RoI (root = 0); default: 3 for
    /// a mesh fitted by a buffer layer (refined where Ω is thin), else
    /// chosen from the budget.
    pub background_level: Option<u32>,
    /// The octree root: the smallest enclosing cube (`true`) or the bounding
    /// box (`false`). Absent: the cube for a mesh fitted by a buffer layer
    /// (isotropic cells: a flat domain's box root gives cells as flat as it,
    /// whose core a thin part loses), the box otherwise (the thesis').
    pub cube_root: Option<bool>,
    /// The surface fitting after the transitions (thesis 3.3.7). On by
    /// default (absent, `true` or `{}`: the default options, a buffer
    /// layer); `false` or `null` (`None` from Rust) for the octree mesh as
    /// the templates leave it, its boundary a staircase around Ω_s. (`null`
    /// keeps the meaning it had when fitting was off by default, so stored
    /// jobs and older clients get what they asked for.)
    #[serde(with = "fit_setting")]
    pub fit: Option<crate::fit::FitOptions>,
    /// The share of the node budget (in [0, 1]) the surface-feature refinement
    /// may add at most between the background and the RoI refinement:
    /// leaves where Ω_s departs most from a plane are split first (see
    /// [`crate::octree::surface_refine`]). Absent: 0 (off) without `fit`,
    /// [`DEFAULT_LAYER_SURFACE_SHARE`] for a buffer layer,
    /// [`DEFAULT_FITTED_SURFACE_SHARE`] for the other strategies.
    pub surface_share: Option<f64>,
    /// The surface error (model units) the surface refinement of a mesh fitted
    /// by a buffer layer aims at far from the RoIs (a quarter of it near
    /// them), within its share of the budget. Absent:
    /// [`DEFAULT_SURFACE_TOLERANCE`] of the surface's bounding-box diagonal.
    pub surface_tolerance: Option<f64>,
    /// The length unit of the surface's coordinates (`mm`, `m`, ...), carried
    /// into every output's header or field data and the report; the mesh is
    /// the same whatever it says. Absent: `unknown` (the input's, unstated).
    pub units: Option<String>,
}

impl Default for MeshOptions {
    fn default() -> Self {
        MeshOptions {
            background_level: None,
            cube_root: None,
            fit: Some(crate::fit::FitOptions::default()),
            surface_share: None,
            surface_tolerance: None,
            units: None,
        }
    }
}

/// Checks an optional `units` option (see [`crate::io::check_units`]).
fn check_units_option(units: &Option<String>) -> Result<(), PipelineError> {
    match units {
        Some(u) => crate::io::check_units(u).map_err(|e| PipelineError::InvalidOption {
            field: "units",
            message: e.to_string(),
        }),
        None => Ok(()),
    }
}

impl MeshOptions {
    /// Whether the octree's root is the enclosing cube for this run.
    pub fn uses_cube_root(&self) -> bool {
        self.cube_root.unwrap_or_else(|| {
            self.fit
                .as_ref()
                .is_some_and(|f| f.strategy == crate::fit::FitStrategy::Layer)
        })
    }

    /// The options of the octree mesh without fitting (`"fit": false`).
    pub fn unfitted() -> MeshOptions {
        MeshOptions {
            fit: None,
            ..MeshOptions::default()
        }
    }
}

/// `"fit"` in JSON: `false` or `null` for no fitting; `true` (or absent, by
/// `MeshOptions`' default) for the default options; an object for options
/// of its own.
mod fit_setting {
    use crate::fit::FitOptions;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(
        value: &Option<FitOptions>,
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        match value {
            Some(options) => options.serialize(serializer),
            None => serializer.serialize_bool(false),
        }
    }

    struct Setting;

    impl<'de> serde::de::Visitor<'de> for Setting {
        type Value = Option<FitOptions>;

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("false, true, null or an object of fitting options")
        }

        fn visit_bool<E: serde::de::Error>(self, on: bool) -> Result<Self::Value, E> {
            Ok(on.then(FitOptions::default))
        }

        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }

        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }

        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            d.deserialize_any(Setting)
        }

        // An object keeps FitOptions' own messages (which field is wrong).
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
            FitOptions::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(Some)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<Option<FitOptions>, D::Error> {
        deserializer.deserialize_any(Setting)
    }
}

/// The surface tolerance far from the RoIs, as a share of the surface's
/// bounding-box diagonal, when the request does not give one.
pub const DEFAULT_SURFACE_TOLERANCE: f64 = 0.005;

/// The share of the budget the surface refinement of a layered mesh may use
/// at most, when the request does not say: a smaller share keeps a few
/// more nodes in the RoI but leaves the boundary farther from Ω_s and thin
/// shapes short of their volume; on the cortex the tolerance is met at none
/// of the peer's budgets, so the share is what bounds the stage (the
/// figures behind the choice: docs/benchmarks.md, "Figures behind code comments").
pub const DEFAULT_LAYER_SURFACE_SHARE: f64 = 0.25;

/// The surface-feature refinement's share of the budget when the mesh is
/// fitted and the request does not say.
///
/// Without surface leaves the boundary cannot come near Ω_s whatever the
/// fitting does; 0.3 keeps most of the RoI's share of the nodes (the
/// thesis' 66.8%) and brings the boundary within 2% of the diagonal at
/// 50k nodes on the cortex (figures: docs/benchmarks.md, "Figures behind code comments").
pub const DEFAULT_FITTED_SURFACE_SHARE: f64 = 0.3;

impl MeshOptions {
    /// What the octree's surface stages do for this run, `diagonal` being the
    /// surface's bounding-box diagonal.
    pub fn surface_plan(&self, diagonal: f64) -> crate::octree::surface_refine::RefinePlan {
        use crate::octree::surface_refine::RefinePlan;
        match &self.fit {
            Some(f) if f.strategy == crate::fit::FitStrategy::Layer => RefinePlan {
                thin_parts: true,
                share: self.effective_surface_share(),
                tolerance: Some(
                    self.surface_tolerance
                        .unwrap_or(DEFAULT_SURFACE_TOLERANCE * diagonal),
                ),
                roi_order: crate::octree::refine::RoiOrder {
                    rim_lag: 1,
                    surface_first: true,
                },
                resolve: None,
            },
            _ => RefinePlan::share(self.effective_surface_share()),
        }
    }

    /// The surface-feature refinement's share of the budget this run uses
    /// (at most, for a buffer layer).
    pub fn effective_surface_share(&self) -> f64 {
        self.surface_share.unwrap_or(match &self.fit {
            None => 0.0,
            Some(f) if f.strategy == crate::fit::FitStrategy::Layer => DEFAULT_LAYER_SURFACE_SHARE,
            Some(_) => DEFAULT_FITTED_SURFACE_SHARE,
        })
    }

    /// Checks the fields that serde's types do not bound (the fitting's own
    /// options included).
    pub fn check(&self) -> Result<(), PipelineError> {
        if let Some(level) = self.background_level {
            if level > MAX_BACKGROUND_LEVEL {
                return Err(PipelineError::InvalidOption {
                    field: "background_level",
                    message: format!(
                        "must be at most {MAX_BACKGROUND_LEVEL} (a uniform level {MAX_BACKGROUND_LEVEL} has {} cells over the root), got {level}",
                        (1u64 << (3 * MAX_BACKGROUND_LEVEL))
                    ),
                });
            }
        }
        if let Some(share) = self.surface_share {
            if !(0.0..=1.0).contains(&share) {
                return Err(PipelineError::InvalidOption {
                    field: "surface_share",
                    message: format!("must be a share of the budget in [0, 1], got {share}"),
                });
            }
        }
        if let Some(tolerance) = self.surface_tolerance {
            if !(tolerance.is_finite() && tolerance > 0.0) {
                return Err(PipelineError::InvalidOption {
                    field: "surface_tolerance",
                    message: format!("must be a positive length in model units, got {tolerance}"),
                });
            }
        }
        if let Some(fit) = &self.fit {
            crate::fit::check_options(fit)?;
        }
        check_units_option(&self.units)
    }
}

/// The finest background level an option may ask for: level 8 is 256³ ≈ 16.8
/// million cells over the root, three times the largest node budget a
/// server accepts by default; a finer one can never fit a budget and would
/// only cost memory until it is refused.
pub const MAX_BACKGROUND_LEVEL: u32 = 8;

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
    /// The length unit of the mesh's coordinates, as in [`MeshOptions::units`].
    pub units: Option<String>,
}

impl Default for RepairOptions {
    fn default() -> Self {
        RepairOptions {
            threshold: 30.0,
            boundary: BoundaryMode::Slide,
            units: None,
        }
    }
}

impl RepairOptions {
    /// Checks the fields serde's types do not bound.
    pub fn check(&self) -> Result<(), PipelineError> {
        if !(self.threshold.is_finite() && self.threshold >= 1.0) {
            return Err(PipelineError::InvalidOption {
                field: "threshold",
                message: format!(
                    "must be a Jacobian ratio of at least 1, got {}",
                    self.threshold
                ),
            });
        }
        check_units_option(&self.units)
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
    /// What the writers add to the mesh: the units and, for a repair, each
    /// node's displacement (repaired − input).
    pub annotations: crate::io::Annotations,
}

/// Why a run failed. `code()` is stable and is what the service reports.
///
/// Each stage fails with its own typed error ([`OctreeError`], [`FitError`],
/// [`RepairError`], [`RoiError`]); the conversions below keep the variants
/// a caller matches on (a budget too small, a bad RoI, a cancel) and wrap
/// the rest whole.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("invalid surface: {0}")]
    InvalidSurface(String),
    #[error("invalid region of interest {index}: {message}")]
    InvalidRoi { index: usize, message: String },
    #[error("invalid label image: {0}")]
    LabelImage(#[from] crate::labels::LabelError),
    #[error("a node budget of {budget} is below the {minimum} nodes the coarsest faithful mesh of this domain needs")]
    BudgetTooSmall { budget: usize, minimum: usize },
    #[error("a background level of {level} leaves at least {minimum} cells inside the domain, more than the node budget of {budget}: choose a coarser options.background_level")]
    LevelTooFine {
        level: u32,
        budget: usize,
        minimum: usize,
    },
    #[error("invalid option {field}: {message}")]
    InvalidOption {
        field: &'static str,
        message: String,
    },
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    /// The octree stages' other failures (a leaf no template fills).
    #[error(transparent)]
    Octree(OctreeError),
    /// The fitting stage's failures.
    #[error(transparent)]
    Fit(FitError),
    /// The repair engine refused the mesh or its settings.
    #[error(transparent)]
    Repair(RepairError),
    /// The budget search ran out of attempts before a mesh kept the budget
    /// once the stage after the octree (`after`) had added its nodes.
    #[error(
        "no octree mesh within {attempts} attempts keeps the budget of {budget} nodes once {after}"
    )]
    NoMeshWithinBudget {
        attempts: usize,
        budget: usize,
        after: &'static str,
    },
    /// A mesh over the budget its stage planned for: a broken invariant,
    /// reported rather than returned.
    #[error("the {mesh} has {nodes} nodes, above the budget of {budget}")]
    OverBudget {
        mesh: &'static str,
        nodes: usize,
        budget: usize,
    },
    /// The run's report could not be turned into JSON.
    #[error("the report does not serialise: {0}")]
    Report(#[from] serde_json::Error),
    #[error("the job was cancelled")]
    Cancelled,
}

impl From<Cancelled> for PipelineError {
    fn from(_: Cancelled) -> Self {
        PipelineError::Cancelled
    }
}

impl From<RoiError> for PipelineError {
    fn from(RoiError { index, message }: RoiError) -> Self {
        PipelineError::InvalidRoi { index, message }
    }
}

impl From<OctreeError> for PipelineError {
    fn from(e: OctreeError) -> Self {
        match e {
            OctreeError::BudgetTooSmall { budget, minimum } => {
                PipelineError::BudgetTooSmall { budget, minimum }
            }
            OctreeError::LevelTooFine {
                level,
                budget,
                minimum,
            } => PipelineError::LevelTooFine {
                level,
                budget,
                minimum,
            },
            OctreeError::Cancelled => PipelineError::Cancelled,
            other => PipelineError::Octree(other),
        }
    }
}

impl From<FitError> for PipelineError {
    fn from(e: FitError) -> Self {
        match e {
            FitError::Cancelled => PipelineError::Cancelled,
            FitError::EmptySurface => PipelineError::InvalidSurface(e.to_string()),
            FitError::InvalidMesh(t) => PipelineError::InvalidMesh(t.to_string()),
            other => PipelineError::Fit(other),
        }
    }
}

impl From<RepairError> for PipelineError {
    fn from(e: RepairError) -> Self {
        match e {
            RepairError::Cancelled => PipelineError::Cancelled,
            RepairError::Topology(t) => PipelineError::InvalidMesh(t.to_string()),
            other => PipelineError::Repair(other),
        }
    }
}

impl PipelineError {
    /// A stable machine-readable code (`invalid_surface`, `budget_too_small`, ...).
    pub fn code(&self) -> &'static str {
        match self {
            PipelineError::InvalidSurface(_) => "invalid_surface",
            PipelineError::InvalidRoi { .. } => "invalid_roi",
            PipelineError::LabelImage(_) => "invalid_label_image",
            PipelineError::BudgetTooSmall { .. } | PipelineError::LevelTooFine { .. } => {
                "budget_too_small"
            }
            PipelineError::InvalidOption { .. }
            | PipelineError::Fit(FitError::InvalidOption { .. }) => "invalid_options",
            PipelineError::InvalidMesh(_) => "invalid_mesh",
            PipelineError::Octree(_)
            | PipelineError::Fit(_)
            | PipelineError::Repair(_)
            | PipelineError::NoMeshWithinBudget { .. }
            | PipelineError::OverBudget { .. }
            | PipelineError::Report(_) => "meshing_failed",
            PipelineError::Cancelled => "cancelled",
        }
    }

    /// Whether the run failed in the meshing itself (not on its input, its
    /// options or a cancel): the failures another fitting strategy may avoid.
    pub fn is_meshing_failure(&self) -> bool {
        self.code() == "meshing_failed"
    }
}

//! The `roimesh` command line: `quality`, `mesh`, `repair`, `serve`.

use clap::{Parser, Subcommand};
use roimesh::pipeline::{BoundaryMode, RepairOptions};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "roimesh",
    version,
    about = "Region-of-interest FE meshing and mesh repair"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Print the quality report of a volume mesh (VTU, VTK, MSH, INP, FEB) as JSON on stdout.
    Quality {
        /// The volume mesh file.
        mesh: PathBuf,
        /// Jacobian ratio at or above which a cell counts as poor (ANSYS: 30).
        #[arg(long, default_value_t = 30.0)]
        threshold: f64,
    },
    /// Mesh a closed surface with an octree refined in regions of interest
    /// under a hard node budget (thesis 3.3); writes the mesh and a JSON report.
    Mesh {
        /// The closed organ surface (OFF, STL, OBJ, PLY), or a label image
        /// (NIfTI .nii/.nii.gz, NRRD .nrrd/.seg.nrrd) whose labels are the organ.
        #[arg(long)]
        surface: PathBuf,
        /// A region of interest: a closed surface file, `box:x0,y0,z0,x1,y1,z1`,
        /// `sphere:x,y,z,r`, `capsule:x0,y0,z0,x1,y1,z1,r`, or with a label
        /// image `label:17` (values or segment names, comma-separated).
        /// Repeat for several.
        #[arg(long = "roi", required = true)]
        rois: Vec<String>,
        /// With a label image: the labels that are the organ, values or
        /// .seg.nrrd segment names, comma-separated (default: every non-zero label).
        #[arg(long)]
        labels: Option<String>,
        /// With a label image: the world convention of the mesh (RAS, as
        /// NIfTI; or LPS, as DICOM and 3D Slicer's files). RoI files and shapes
        /// are taken in the same convention.
        #[arg(long, default_value = "ras", value_parser = parse_coordinates)]
        coordinates: roimesh::labels::Coordinates,
        /// With a label image: steps of constrained smoothing of the surface
        /// made from the labels (0: the voxel-edge midpoints, a staircase).
        #[arg(long, default_value_t = roimesh::labels::ExtractOptions::default().smoothing_steps)]
        smoothing_steps: usize,
        /// With a label image: also write the surface made from it (.off, .stl or .ply).
        #[arg(long)]
        write_surface: Option<PathBuf>,
        /// The most nodes the final mesh may have.
        #[arg(long)]
        node_budget: usize,
        /// The volume mesh to write (.vtu, .vtk, .msh, .inp or .feb).
        #[arg(long)]
        output: PathBuf,
        /// Where to write the JSON report (stages, cell types, RoI share, warnings).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Octree level outside the RoI (default: 3 for a fitted mesh, refined
        /// where the domain is thin; chosen from the budget for --no-fit).
        #[arg(long)]
        background_level: Option<u32>,
        /// Use the smallest enclosing cube as the octree root (the default for
        /// the buffer layer).
        #[arg(long, conflicts_with = "box_root")]
        cube_root: bool,
        /// Use the surface's bounding box as the octree root (the default
        /// with --no-fit and the split strategies).
        #[arg(long)]
        box_root: bool,
        /// How the boundary is fitted to the surface (thesis 3.3.7): a buffer
        /// layer (the default), or the boundary cells split into tetrahedra and
        /// moved by projection, relaxation or damped projection.
        #[arg(long, value_enum, default_value_t = FitStrategyArg::Layer)]
        fit_strategy: FitStrategyArg,
        /// Do not fit: write the octree mesh as the templates leave it (its
        /// boundary a staircase around the surface).
        #[arg(long, conflicts_with_all = ["fit_strategy", "keep_roi_nodes_in_roi"])]
        no_fit: bool,
        /// Keep the nodes of the RoI inside it (damped projection and relaxation).
        #[arg(long)]
        keep_roi_nodes_in_roi: bool,
        /// Share of the budget (0..1) the surface refinement may use at most
        /// (default: 0.25 for the layer, 0.3 for the other strategies, 0 with
        /// --no-fit).
        #[arg(long)]
        surface_share: Option<f64>,
        /// Surface error (model units) the refinement aims at far from the
        /// RoIs, a quarter of it near them (default: 0.5% of the surface's
        /// bounding-box diagonal).
        #[arg(long)]
        surface_tolerance: Option<f64>,
        /// The length unit of the surface's coordinates (mm, m, ...), written
        /// into the mesh file and the report (default: unknown).
        #[arg(long)]
        units: Option<String>,
    },
    /// Repair a registered volume mesh (thesis 3.2): every cell valid, then every
    /// Jacobian ratio below the threshold; writes the mesh and a JSON report.
    Repair {
        /// The volume mesh to repair (.vtu, .vtk, .msh, .inp or .feb).
        #[arg(long)]
        input: PathBuf,
        /// The repaired mesh to write (.vtu, .vtk, .msh, .inp or .feb).
        #[arg(long)]
        output: PathBuf,
        /// Jacobian ratio at or above which a cell is poor (ANSYS: 30; down to 1.5).
        #[arg(long, default_value_t = 30.0)]
        threshold: f64,
        /// Boundary nodes never move.
        #[arg(long, conflicts_with = "slide_boundary")]
        fix_boundary: bool,
        /// Boundary nodes slide on the input boundary surface (the default).
        #[arg(long)]
        slide_boundary: bool,
        /// Where to write the JSON report (tables before/after, regions, displacement).
        #[arg(long)]
        report: Option<PathBuf>,
        /// The length unit of the mesh's coordinates, written into the
        /// repaired mesh and the report (default: unknown).
        #[arg(long)]
        units: Option<String>,
    },
    /// Run the HTTP meshing service (see api/openapi.yaml).
    Serve(roimesh::service::ServiceConfig),
    /// Exit 0 when the service at ROIMESH_BIND (or --bind) answers /healthz (the Docker HEALTHCHECK).
    Healthcheck {
        #[arg(long, env = "ROIMESH_BIND", default_value = roimesh::service::config::DEFAULT_BIND)]
        bind: std::net::SocketAddr,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Serve(_)) {
        // The other commands log warnings (and what ROIMESH_LOG asks for) on stderr.
        use tracing_subscriber::EnvFilter;
        let filter =
            EnvFilter::try_from_env("ROIMESH_LOG").unwrap_or_else(|_| EnvFilter::new("warn"));
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .init();
    }
    let result = match cli.command {
        Command::Quality { mesh, threshold } => quality(&mesh, threshold),
        Command::Mesh {
            surface,
            rois,
            labels,
            coordinates,
            smoothing_steps,
            write_surface,
            node_budget,
            output,
            report,
            background_level,
            cube_root,
            box_root,
            fit_strategy,
            no_fit,
            keep_roi_nodes_in_roi,
            surface_share,
            surface_tolerance,
            units,
        } => mesh(MeshArgs {
            surface,
            rois,
            labels: LabelArgs {
                labels,
                extract: roimesh::labels::ExtractOptions {
                    smoothing_steps,
                    coordinates,
                    ..roimesh::labels::ExtractOptions::default()
                },
                write_surface,
            },
            node_budget,
            output,
            report,
            options: roimesh::pipeline::MeshOptions {
                background_level,
                cube_root: if cube_root {
                    Some(true)
                } else if box_root {
                    Some(false)
                } else {
                    None
                },
                fit: (!no_fit).then(|| roimesh::fit::FitOptions {
                    strategy: fit_strategy.into(),
                    keep_roi_nodes_in_roi,
                    ..roimesh::fit::FitOptions::default()
                }),
                surface_share,
                surface_tolerance,
                units,
            },
        }),
        Command::Repair {
            input,
            output,
            threshold,
            fix_boundary,
            slide_boundary: _,
            report,
            units,
        } => repair(
            &input,
            &output,
            RepairOptions {
                threshold,
                boundary: if fix_boundary {
                    BoundaryMode::Fixed
                } else {
                    BoundaryMode::Slide
                },
                units,
            },
            report.as_deref(),
        ),
        Command::Serve(config) => serve(config),
        Command::Healthcheck { bind } => {
            roimesh::service::healthcheck(bind, std::time::Duration::from_secs(3))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("roimesh: {message}");
            ExitCode::FAILURE
        }
    }
}

/// `roimesh quality MESH`: read the volume mesh, evaluate it, print the report as JSON.
fn quality(path: &std::path::Path, threshold: f64) -> Result<(), String> {
    let mesh = roimesh::io::read_volume_file(path).map_err(|e| match e {
        // Already "cannot read PATH: why".
        roimesh::io::MeshReadError::Io { .. } => e.to_string(),
        _ => format!("cannot read {}: {e}", path.display()),
    })?;
    let report = roimesh::quality::QualityReport::try_evaluate(&mesh, threshold)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let json = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
    println!("{json}");
    Ok(())
}

/// `--fit-strategy` (the library's [`roimesh::fit::FitStrategy`], named as in JSON).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
enum FitStrategyArg {
    Layer,
    Projection,
    Relaxation,
    DampedProjection,
}

impl From<FitStrategyArg> for roimesh::fit::FitStrategy {
    fn from(arg: FitStrategyArg) -> Self {
        use roimesh::fit::FitStrategy;
        match arg {
            FitStrategyArg::Layer => FitStrategy::Layer,
            FitStrategyArg::Projection => FitStrategy::Projection,
            FitStrategyArg::Relaxation => FitStrategy::Relaxation,
            FitStrategyArg::DampedProjection => FitStrategy::DampedProjection,
        }
    }
}

struct MeshArgs {
    surface: PathBuf,
    rois: Vec<String>,
    labels: LabelArgs,
    node_budget: usize,
    output: PathBuf,
    report: Option<PathBuf>,
    options: roimesh::pipeline::MeshOptions,
}

/// The label-image flags of `roimesh mesh`.
struct LabelArgs {
    labels: Option<String>,
    extract: roimesh::labels::ExtractOptions,
    write_surface: Option<PathBuf>,
}

fn parse_coordinates(text: &str) -> Result<roimesh::labels::Coordinates, String> {
    roimesh::labels::Coordinates::parse(text)
        .ok_or_else(|| format!("`{text}` is neither ras nor lps"))
}

/// The organ's surface and the label RoIs' surfaces from a label image, the
/// surface written when asked.
fn label_input(
    path: &std::path::Path,
    args: &MeshArgs,
) -> Result<roimesh::pipeline::labels::LabelSurfaces, String> {
    use roimesh::labels::{LabelRef, LabelSelection};
    let started = std::time::Instant::now();
    let image = roimesh::pipeline::labels::read_label_image(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "label image read"
    );
    let organ = match &args.labels.labels {
        Some(text) => {
            LabelSelection(LabelRef::parse_list(text).map_err(|e| format!("--labels: {e}"))?)
        }
        None => LabelSelection::all(),
    };
    let mut label_rois = Vec::new();
    for (i, text) in args.rois.iter().enumerate() {
        if let Some(list) = text.strip_prefix("label:") {
            let selection = LabelSelection(
                LabelRef::parse_list(list).map_err(|e| format!("--roi {text}: {e}"))?,
            );
            label_rois.push((i, selection));
        }
    }
    let made = roimesh::pipeline::labels::surfaces_from_labels(
        &image,
        &organ,
        &label_rois,
        &args.labels.extract,
        &roimesh::pipeline::labels::Limits::default(),
    )
    .map_err(|e| format!("{}: {e}", path.display()))?;
    if let Some(out) = &args.labels.write_surface {
        let surface = made.surface.surface();
        let bytes = match roimesh::surface::SurfaceFormat::from_path(out) {
            Some(roimesh::surface::SurfaceFormat::Off) => {
                roimesh::surface::to_off(surface).into_bytes()
            }
            Some(roimesh::surface::SurfaceFormat::Stl) => roimesh::surface::to_binary_stl(surface),
            Some(roimesh::surface::SurfaceFormat::Ply) => roimesh::surface::to_binary_ply(surface),
            _ => {
                return Err(format!(
                    "--write-surface {}: use .off, .stl or .ply",
                    out.display()
                ))
            }
        };
        std::fs::write(out, bytes).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    Ok(made)
}

fn mesh(mut args: MeshArgs) -> Result<(), String> {
    use roimesh::pipeline::{mesh::run_mesh, MeshRequest, Progress, RoiSpec};
    use roimesh::surface::read_surface;
    if roimesh::io::VolumeFormat::from_path(&args.output).is_none() {
        return Err(format!(
            "{}: unknown volume mesh extension (use .vtu, .vtk, .msh, .inp or .feb)",
            args.output.display()
        ));
    }
    let is_label_image = args
        .surface
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(roimesh::labels::label_extension)
        .is_some();
    if !is_label_image && args.labels.labels.is_some() {
        return Err(
            "--labels needs a label image as --surface (.nii, .nii.gz, .nrrd, .seg.nrrd)".into(),
        );
    }
    let (surface, mut label_rois, label_report, label_warnings) = if is_label_image {
        let made = label_input(&args.surface, &args)?;
        if args.options.units.is_none() {
            args.options.units = Some("mm".into());
        }
        (
            made.surface,
            made.rois.into_iter(),
            Some(made.report),
            made.warnings,
        )
    } else {
        let surface = read_surface(&args.surface, None).map_err(|e| e.to_string())?;
        let surface = roimesh::surface::validate(surface)
            .map_err(|e| format!("invalid surface {}: {e}", args.surface.display()))?;
        (surface, Vec::new().into_iter(), None, Vec::new())
    };
    let mut rois = Vec::new();
    for (i, text) in args.rois.iter().enumerate() {
        let spec = match roimesh::roi::parse_shape(text) {
            Some(shape) => shape.map_err(|e| format!("--roi {text}: {e}"))?,
            None if text.starts_with("label:") => match label_rois.next() {
                Some(surface) => RoiSpec::Surface(surface),
                None => {
                    return Err(format!(
                        "--roi {text}: a label RoI needs a label image as --surface"
                    ))
                }
            },
            None => {
                let s = read_surface(std::path::Path::new(text), None)
                    .map_err(|e| format!("region of interest {i}: {e}"))?;
                let valid = roimesh::surface::validate(s)
                    .map_err(|e| format!("region of interest {i} ({text}): {e}"))?;
                RoiSpec::Surface(valid.into_surface())
            }
        };
        rois.push(spec);
    }
    let request = MeshRequest {
        surface,
        rois,
        node_budget: args.node_budget,
        options: args.options,
    };
    let mut outcome = run_mesh(&request, &Progress::silent()).map_err(|e| e.to_string())?;
    outcome.report.label_image = label_report;
    outcome.report.warnings.extend(label_warnings);
    roimesh::io::write_volume_file(&outcome.mesh, &outcome.annotations, &args.output)
        .map_err(|e| format!("{}: {e}", args.output.display()))?;
    let json = report_json(&outcome.report, &outcome.annotations)?;
    match &args.report {
        Some(path) => {
            std::fs::write(path, json + "\n").map_err(|e| format!("{}: {e}", path.display()))?
        }
        None => println!("{json}"),
    }
    let r = &outcome.report;
    for w in &r.warnings {
        eprintln!("roimesh: warning: {w}");
    }
    eprintln!(
        "roimesh: {} nodes ({:.1}% of the budget of {}), {} cells, {:.1}% of the nodes in the RoI, peak memory {:.0} MB -> {}",
        r.nodes,
        100.0 * r.budget_used,
        r.node_budget,
        r.elements,
        100.0 * r.roi_node_share,
        peak_memory_mb(),
        args.output.display()
    );
    Ok(())
}

/// The report as pretty JSON with the provenance the mesh file carries.
fn report_json(
    report: &impl serde::Serialize,
    notes: &roimesh::io::Annotations,
) -> Result<String, String> {
    let mut value = serde_json::to_value(report).map_err(|e| e.to_string())?;
    if let Some(object) = value.as_object_mut() {
        object.insert("provenance".into(), notes.provenance_json());
    }
    serde_json::to_string_pretty(&value).map_err(|e| e.to_string())
}

/// This process's peak resident memory (VmHWM), in MB; 0 where /proc has none.
fn peak_memory_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// `roimesh repair`: read, repair (validity, then quality), write the mesh and the report.
fn repair(
    input: &std::path::Path,
    output: &std::path::Path,
    options: RepairOptions,
    report: Option<&std::path::Path>,
) -> Result<(), String> {
    use roimesh::pipeline::{repair::run_repair, Progress, RepairRequest};
    if roimesh::io::VolumeFormat::from_path(output).is_none() {
        return Err(format!(
            "{}: unknown volume mesh extension (use .vtu, .vtk, .msh, .inp or .feb)",
            output.display()
        ));
    }
    let mesh = roimesh::io::read_volume_file(input).map_err(|e| match e {
        roimesh::io::MeshReadError::Io { .. } => e.to_string(),
        _ => format!("cannot read {}: {e}", input.display()),
    })?;
    let request = RepairRequest { mesh, options };
    let outcome = run_repair(&request, &Progress::silent()).map_err(|e| e.to_string())?;
    roimesh::io::write_volume_file(&outcome.mesh, &outcome.annotations, output)
        .map_err(|e| format!("{}: {e}", output.display()))?;
    let json = report_json(&outcome.report, &outcome.annotations)?;
    match report {
        Some(path) => {
            std::fs::write(path, json + "\n").map_err(|e| format!("{}: {e}", path.display()))?
        }
        None => println!("{json}"),
    }
    let r = &outcome.report;
    eprintln!(
        "roimesh: {} invalid / {} poor cells before, {} / {} after; {} nodes moved (max {:.4}, {:.3} of the local edge); {} + {} regions not repaired -> {}",
        r.before.invalid_cells,
        r.before.poor_cells,
        r.after.invalid_cells,
        r.after.poor_cells,
        r.displacement.nodes_moved,
        r.displacement.max,
        r.displacement.max_relative,
        r.validity.unrepaired.len(),
        r.quality.unrepaired.len(),
        output.display()
    );
    match roimesh::pipeline::repair::unrepaired(r) {
        Some(message) => Err(message),
        None => Ok(()),
    }
}

fn serve(config: roimesh::service::ServiceConfig) -> Result<(), String> {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("ROIMESH_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    if std::env::var("ROIMESH_LOG_FORMAT").as_deref() == Ok("json") {
        logs.json().init();
    } else {
        logs.init();
    }
    let runtime =
        tokio::runtime::Runtime::new().map_err(|e| format!("cannot start the runtime: {e}"))?;
    runtime
        .block_on(roimesh::service::run(config))
        .map_err(|e| e.to_string())
}

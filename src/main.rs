//! The `roimesh` command line: `quality`, `mesh`, `repair`, `serve`.

use clap::{Parser, Subcommand};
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
    /// Print the quality report of a volume mesh (VTU, VTK, MSH) as JSON on stdout.
    Quality {
        /// The volume mesh file.
        mesh: PathBuf,
        /// Jacobian ratio at or above which a cell counts as poor (ANSYS: 30).
        #[arg(long, default_value_t = 30.0)]
        threshold: f64,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Quality { mesh, threshold } => quality(&mesh, threshold),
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

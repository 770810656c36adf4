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

fn quality(_mesh: &std::path::Path, _threshold: f64) -> Result<(), String> {
    Err("the quality report is not wired in yet".to_string())
}

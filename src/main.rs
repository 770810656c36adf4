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
    let result = match cli.command {
        Command::Quality { mesh, threshold } => quality(&mesh, threshold),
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

fn quality(_mesh: &std::path::Path, _threshold: f64) -> Result<(), String> {
    Err("the quality report is not wired in yet".to_string())
}

fn serve(config: roimesh::service::ServiceConfig) -> Result<(), String> {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("ROIMESH_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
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

//! Configuration of `roimesh serve`: every flag also comes from the environment
//! (`ROIMESH_BIND`, `ROIMESH_DATA_DIR`, ...), and [`ServiceConfig::new`] gives
//! the same defaults to code that builds the service without a command line.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

pub const DEFAULT_BIND: &str = "127.0.0.1:8080";
pub const DEFAULT_QUEUE_CAPACITY: usize = 64;
pub const DEFAULT_JOB_TIMEOUT: &str = "10m";
pub const DEFAULT_REQUEST_TIMEOUT: &str = "2m";
pub const DEFAULT_MAX_UPLOAD_BYTES: &str = "256MiB";
pub const DEFAULT_MAX_NODE_BUDGET: usize = 5_000_000;

/// How the service runs. Build it from the command line (it is a `clap::Args`)
/// or with [`ServiceConfig::new`] and field updates.
#[derive(clap::Args, Clone, Debug)]
pub struct ServiceConfig {
    /// Address to listen on (port 0 picks a free port; the chosen address is printed).
    #[arg(long, env = "ROIMESH_BIND", default_value = DEFAULT_BIND)]
    pub bind: SocketAddr,
    /// Directory holding the job database and the job files.
    #[arg(long, env = "ROIMESH_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Jobs run at the same time (default: the number of cores).
    #[arg(long, env = "ROIMESH_WORKERS")]
    pub workers: Option<usize>,
    /// Queued jobs beyond which submissions get 429 with Retry-After.
    #[arg(long, env = "ROIMESH_QUEUE_CAPACITY", default_value_t = DEFAULT_QUEUE_CAPACITY)]
    pub queue_capacity: usize,
    /// Time limit of one job run (`90s`, `10m`, `250ms` or seconds); the job then fails with code `timeout`.
    #[arg(long, env = "ROIMESH_JOB_TIMEOUT", default_value = DEFAULT_JOB_TIMEOUT, value_parser = parse_duration)]
    pub job_timeout: Duration,
    /// Time limit of one HTTP request other than the event stream.
    #[arg(long, env = "ROIMESH_REQUEST_TIMEOUT", default_value = DEFAULT_REQUEST_TIMEOUT, value_parser = parse_duration)]
    pub request_timeout: Duration,
    /// Largest accepted request body (`256MiB`, `10MB`, or bytes); larger ones get 413.
    #[arg(long, env = "ROIMESH_MAX_UPLOAD_BYTES", default_value = DEFAULT_MAX_UPLOAD_BYTES, value_parser = parse_bytes)]
    pub max_upload_bytes: usize,
    /// Largest accepted node budget; larger ones get 422.
    #[arg(long, env = "ROIMESH_MAX_NODE_BUDGET", default_value_t = DEFAULT_MAX_NODE_BUDGET)]
    pub max_node_budget: usize,
    /// File of bearer tokens, one `token:tenant` per line (`#` starts a comment).
    /// With it (or ROIMESH_TOKENS) every /v1 request needs `Authorization: Bearer <token>`.
    #[arg(long, env = "ROIMESH_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,
    /// Tokens as `token:tenant,token:tenant`, only from the environment
    /// (ROIMESH_TOKENS) so that they never show in a process list.
    #[arg(skip = std::env::var("ROIMESH_TOKENS").ok())]
    pub tokens: Option<String>,
}

impl ServiceConfig {
    /// The defaults of the command line, with the given data directory and no auth.
    pub fn new(data_dir: impl Into<PathBuf>) -> ServiceConfig {
        ServiceConfig {
            bind: DEFAULT_BIND.parse().expect("valid default address"),
            data_dir: data_dir.into(),
            workers: None,
            queue_capacity: DEFAULT_QUEUE_CAPACITY,
            job_timeout: parse_duration(DEFAULT_JOB_TIMEOUT).expect("valid default"),
            request_timeout: parse_duration(DEFAULT_REQUEST_TIMEOUT).expect("valid default"),
            max_upload_bytes: parse_bytes(DEFAULT_MAX_UPLOAD_BYTES).expect("valid default"),
            max_node_budget: DEFAULT_MAX_NODE_BUDGET,
            auth_tokens_file: None,
            tokens: None,
        }
    }

    /// The number of workers: the configured one, else the number of cores.
    pub fn worker_count(&self) -> usize {
        self.workers
            .unwrap_or_else(|| {
                std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1)
            })
            .max(1)
    }
}

/// `"250ms"`, `"90s"`, `"10m"`, `"1h"` or plain (possibly fractional) seconds.
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let value: f64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a duration (like 90s, 10m, 250ms)"))?;
    let seconds = match unit.trim() {
        "" | "s" => value,
        "ms" => value / 1000.0,
        "m" | "min" => value * 60.0,
        "h" => value * 3600.0,
        other => return Err(format!("unknown duration unit `{other}` in `{text}`")),
    };
    if !seconds.is_finite() || seconds <= 0.0 {
        return Err(format!("the duration `{text}` must be positive"));
    }
    Ok(Duration::from_secs_f64(seconds))
}

/// `"256MiB"`, `"10MB"`, `"512k"` or plain bytes.
pub fn parse_bytes(text: &str) -> Result<usize, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !c.is_ascii_digit())
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let value: usize = number
        .parse()
        .map_err(|_| format!("`{text}` is not a size (like 256MiB, 10MB, 4096)"))?;
    let factor: usize = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" => 1000,
        "kib" => 1 << 10,
        "m" | "mb" => 1_000_000,
        "mib" => 1 << 20,
        "g" | "gb" => 1_000_000_000,
        "gib" => 1 << 30,
        other => return Err(format!("unknown size unit `{other}` in `{text}`")),
    };
    value
        .checked_mul(factor)
        .filter(|&b| b > 0)
        .ok_or_else(|| format!("the size `{text}` must be positive and fit in memory"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_and_sizes_parse_with_their_units() {
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert_eq!(parse_duration("90s").unwrap(), Duration::from_secs(90));
        assert_eq!(parse_duration("10m").unwrap(), Duration::from_secs(600));
        assert_eq!(parse_duration("1.5").unwrap(), Duration::from_millis(1500));
        assert!(parse_duration("0").is_err());
        assert!(parse_duration("ten").is_err());
        assert!(parse_duration("5d").is_err());
        assert_eq!(parse_bytes("256MiB").unwrap(), 256 << 20);
        assert_eq!(parse_bytes("10MB").unwrap(), 10_000_000);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert!(parse_bytes("0").is_err());
        assert!(parse_bytes("1XB").is_err());
    }
}

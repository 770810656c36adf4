//! Configuration of `roimesh serve`: every flag also comes from the environment
//! (`ROIMESH_BIND`, `ROIMESH_DATA_DIR`, ...), and [`ServiceConfig::new`] gives
//! the same defaults to code that builds the service without a command line.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

pub const DEFAULT_BIND: &str = "127.0.0.1:8080";
pub const DEFAULT_QUEUE_CAPACITY: usize = 64;
pub const DEFAULT_TENANT_QUEUE_SHARE: f64 = 0.5;
pub const DEFAULT_JOB_TIMEOUT: &str = "10m";
pub const DEFAULT_REQUEST_TIMEOUT: &str = "2m";
pub const DEFAULT_MAX_UPLOAD_BYTES: &str = "256MiB";
pub const DEFAULT_UPLOAD_MEMORY: &str = "256MiB";
pub const DEFAULT_MAX_NODE_BUDGET: usize = 5_000_000;
pub const DEFAULT_HEADER_READ_TIMEOUT: &str = "10s";
pub const DEFAULT_IDLE_TIMEOUT: &str = "3m";
pub const DEFAULT_RETENTION: &str = "7d";
pub const DEFAULT_MIN_FREE_SPACE: &str = "256MiB";
pub const DEFAULT_LEASE: &str = "30s";
pub const DEFAULT_VIEW_LINK_TTL: &str = "1h";
pub const DEFAULT_DATABASE_CONNECTIONS: u32 = 16;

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
    /// With several tenants, the share of the queue one tenant may fill
    /// (at least one job); beyond it its submissions get 429 while the
    /// others' are still taken.
    #[arg(long, env = "ROIMESH_TENANT_QUEUE_SHARE", default_value_t = DEFAULT_TENANT_QUEUE_SHARE)]
    pub tenant_queue_share: f64,
    /// Time limit of one job run (`90s`, `10m`, `250ms` or seconds); the job then fails with code `timeout`.
    #[arg(long, env = "ROIMESH_JOB_TIMEOUT", default_value = DEFAULT_JOB_TIMEOUT, value_parser = parse_duration)]
    pub job_timeout: Duration,
    /// Time limit of one HTTP request other than the event stream.
    #[arg(long, env = "ROIMESH_REQUEST_TIMEOUT", default_value = DEFAULT_REQUEST_TIMEOUT, value_parser = parse_duration)]
    pub request_timeout: Duration,
    /// Time a request's headers may take to arrive; also how long a
    /// keep-alive connection may wait idle for its next request.
    #[arg(long, env = "ROIMESH_HEADER_READ_TIMEOUT", default_value = DEFAULT_HEADER_READ_TIMEOUT, value_parser = parse_duration)]
    pub header_read_timeout: Duration,
    /// A connection on which no byte moved either way for this long is
    /// closed (keep it above --request-timeout: a request being answered
    /// moves no byte while its handler works).
    #[arg(long, env = "ROIMESH_IDLE_TIMEOUT", default_value = DEFAULT_IDLE_TIMEOUT, value_parser = parse_duration)]
    pub idle_timeout: Duration,
    /// Open connections at most; more wait in the kernel's backlog (default:
    /// the descriptor limit less 64, at most 4096).
    #[arg(long, env = "ROIMESH_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Below this much free space in the data directory `/readyz` says not
    /// ready and the workers wait before starting a job.
    #[arg(long, env = "ROIMESH_MIN_FREE_SPACE", default_value = DEFAULT_MIN_FREE_SPACE, value_parser = parse_bytes)]
    pub min_free_space: usize,
    /// Finished jobs and their files are removed this long after they ended
    /// (`7d`, `12h`, ...).
    #[arg(long, env = "ROIMESH_RETENTION", default_value = DEFAULT_RETENTION, value_parser = parse_duration)]
    pub retention: Duration,
    /// Largest accepted request body (`256MiB`, `10MB`, or bytes); larger ones get 413.
    #[arg(long, env = "ROIMESH_MAX_UPLOAD_BYTES", default_value = DEFAULT_MAX_UPLOAD_BYTES, value_parser = parse_bytes)]
    pub max_upload_bytes: usize,
    /// Uploaded bytes held in memory at once, by all requests together:
    /// uploads stream to disk through this budget, and a submission being
    /// checked or a job reading its inputs holds their size from it (a
    /// larger input waits its turn). Keep it at least --max-upload-bytes.
    #[arg(long, env = "ROIMESH_UPLOAD_MEMORY", default_value = DEFAULT_UPLOAD_MEMORY, value_parser = parse_bytes)]
    pub upload_memory: usize,
    /// Largest accepted node budget; larger ones get 422.
    #[arg(long, env = "ROIMESH_MAX_NODE_BUDGET", default_value_t = DEFAULT_MAX_NODE_BUDGET)]
    pub max_node_budget: usize,
    /// Memory one meshing job may use (`4GiB`, bytes, ...): a submission whose
    /// node budget and surface would need more (estimated from measured
    /// bytes per node and per triangle) gets 422. Default: 80% of the
    /// machine's memory shared among the workers.
    #[arg(long, env = "ROIMESH_MAX_JOB_MEMORY", value_parser = parse_bytes)]
    pub max_job_memory: Option<usize>,
    /// File of bearer tokens, one `token:tenant` per line (`#` starts a comment).
    /// With it (or ROIMESH_TOKENS) every /v1 request needs `Authorization: Bearer <token>`.
    #[arg(long, env = "ROIMESH_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,
    /// Serve without authentication on an address other machines can reach
    /// (without it, a non-loopback `--bind` needs tokens: patient data).
    #[arg(long, env = "ROIMESH_NO_AUTH")]
    pub no_auth: bool,
    /// The job store on PostgreSQL (`postgres://user@host:5432/db`), shared
    /// by every replica of the service; without it the store is SQLite in
    /// the data directory. The replicas must then share the data directory
    /// too (a volume every replica mounts at the same path).
    #[arg(long, env = "ROIMESH_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// This replica's name in the job leases, unique among the replicas
    /// (default: host name, process id and a random suffix). A replica
    /// restarted under its old name takes its interrupted jobs back at once.
    #[arg(long, env = "ROIMESH_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// With --database-url: how long a replica's claim on a running job
    /// lasts without renewal (renewed every quarter of it, at most every
    /// 500 ms); the jobs of a replica that died run again elsewhere after it.
    #[arg(long, env = "ROIMESH_LEASE", default_value = DEFAULT_LEASE, value_parser = parse_duration)]
    pub lease: Duration,
    /// With --database-url: pooled connections to the database at most.
    #[arg(long, env = "ROIMESH_DATABASE_CONNECTIONS", default_value_t = DEFAULT_DATABASE_CONNECTIONS)]
    pub database_connections: u32,
    /// Tokens as `token:tenant,token:tenant`, only from the environment
    /// (ROIMESH_TOKENS) so that they never show in a process list.
    #[arg(skip = std::env::var("ROIMESH_TOKENS").ok())]
    pub tokens: Option<String>,
    /// How long a job page's signed link (`links.view` in the job's JSON)
    /// opens the job's page, events, report, preview and downloads.
    #[arg(long, env = "ROIMESH_VIEW_LINK_TTL", default_value = DEFAULT_VIEW_LINK_TTL, value_parser = parse_duration)]
    pub view_link_ttl: Duration,
    /// The key job links are signed with, only from the environment
    /// (ROIMESH_VIEW_SECRET); replicas that share it accept each other's
    /// links. Without it each process signs with a random key of its own.
    #[arg(skip = std::env::var("ROIMESH_VIEW_SECRET").ok())]
    pub view_secret: Option<String>,
}

impl ServiceConfig {
    /// The defaults of the command line, with the given data directory and no auth.
    pub fn new(data_dir: impl Into<PathBuf>) -> ServiceConfig {
        ServiceConfig {
            bind: DEFAULT_BIND.parse().expect("valid default address"),
            data_dir: data_dir.into(),
            workers: None,
            queue_capacity: DEFAULT_QUEUE_CAPACITY,
            tenant_queue_share: DEFAULT_TENANT_QUEUE_SHARE,
            job_timeout: parse_duration(DEFAULT_JOB_TIMEOUT).expect("valid default"),
            request_timeout: parse_duration(DEFAULT_REQUEST_TIMEOUT).expect("valid default"),
            header_read_timeout: parse_duration(DEFAULT_HEADER_READ_TIMEOUT)
                .expect("valid default"),
            idle_timeout: parse_duration(DEFAULT_IDLE_TIMEOUT).expect("valid default"),
            max_connections: None,
            retention: parse_duration(DEFAULT_RETENTION).expect("valid default"),
            min_free_space: parse_bytes(DEFAULT_MIN_FREE_SPACE).expect("valid default"),
            max_upload_bytes: parse_bytes(DEFAULT_MAX_UPLOAD_BYTES).expect("valid default"),
            upload_memory: parse_bytes(DEFAULT_UPLOAD_MEMORY).expect("valid default"),
            max_node_budget: DEFAULT_MAX_NODE_BUDGET,
            max_job_memory: None,
            auth_tokens_file: None,
            no_auth: false,
            database_url: None,
            replica_id: None,
            lease: parse_duration(DEFAULT_LEASE).expect("valid default"),
            database_connections: DEFAULT_DATABASE_CONNECTIONS,
            tokens: None,
            view_link_ttl: parse_duration(DEFAULT_VIEW_LINK_TTL).expect("valid default"),
            view_secret: None,
        }
    }

    /// This replica's name: the configured one, else host, process id and
    /// a random suffix (a name is one process at a time).
    pub fn replica_name(&self) -> String {
        self.replica_id.clone().unwrap_or_else(|| {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .ok()
                .filter(|h| !h.is_empty())
                .map(|h| h.chars().take(40).collect::<String>())
                .unwrap_or_else(|| "roimesh".to_string());
            let suffix = uuid::Uuid::new_v4().simple().to_string();
            format!("{host}-{}-{}", std::process::id(), &suffix[..6])
        })
    }

    /// How often a replica renews its leases and looks for expired ones:
    /// a quarter of the lease, between 100 ms and 500 ms (a cancel sent to
    /// another replica reaches the job within about this).
    pub fn lease_tick(&self) -> Duration {
        (self.lease / 4).clamp(Duration::from_millis(100), Duration::from_millis(500))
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

    /// What one connection may cost (see [`super::server`]).
    pub fn connection_limits(&self) -> super::server::ConnectionLimits {
        super::server::ConnectionLimits {
            header_read_timeout: self.header_read_timeout,
            idle_timeout: self.idle_timeout,
            max_connections: self
                .max_connections
                .unwrap_or_else(super::server::default_max_connections),
        }
    }

    /// The memory one job may use: the configured one, else 80% of the
    /// machine's memory over the workers (8 GiB where it cannot be read).
    pub fn job_memory_limit(&self) -> usize {
        self.max_job_memory.unwrap_or_else(|| {
            let total = physical_memory().unwrap_or(8 << 30);
            (total as f64 * 0.8 / self.worker_count() as f64) as usize
        })
    }
}

/// The machine's memory in bytes (Linux: `MemTotal` of /proc/meminfo).
fn physical_memory() -> Option<usize> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// `"250ms"`, `"90s"`, `"10m"`, `"1h"`, `"7d"` or plain (possibly fractional) seconds.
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
        "d" => value * 86400.0,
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

    /// The settings `docker-compose.yml` gives the replicas are real ones,
    /// and it mounts the volume and maps the port the image uses.
    #[test]
    fn the_compose_example_fits_the_settings_and_the_image() {
        use clap::Args;
        let compose = include_str!("../../docker-compose.yml");
        let dockerfile = include_str!("../../Dockerfile");
        let command = ServiceConfig::augment_args(clap::Command::new("serve"));
        let mut known: Vec<String> = command
            .get_arguments()
            .filter_map(|a| a.get_env())
            .map(|e| e.to_string_lossy().into_owned())
            .collect();
        known.push("ROIMESH_TOKENS".into());
        let used: Vec<&str> = compose
            .lines()
            .filter_map(|l| l.trim().split(':').next())
            .filter(|k| k.starts_with("ROIMESH_"))
            .collect();
        assert!(used.contains(&"ROIMESH_DATABASE_URL"));
        for name in used {
            assert!(known.iter().any(|k| k == name), "{name} is not a setting");
        }
        assert!(dockerfile.contains("ROIMESH_DATA_DIR=/data"));
        assert!(compose.contains("roimesh-data:/data"));
        assert!(
            dockerfile.contains("ROIMESH_BIND=0.0.0.0:8080") && dockerfile.contains("EXPOSE 8080")
        );
        assert!(compose.contains(":8080\""));
    }

    #[test]
    fn durations_and_sizes_parse_with_their_units() {
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert_eq!(parse_duration("90s").unwrap(), Duration::from_secs(90));
        assert_eq!(parse_duration("10m").unwrap(), Duration::from_secs(600));
        assert_eq!(
            parse_duration("7d").unwrap(),
            Duration::from_secs(7 * 86400)
        );
        assert_eq!(parse_duration("1.5").unwrap(), Duration::from_millis(1500));
        assert!(parse_duration("0").is_err());
        assert!(parse_duration("ten").is_err());
        assert!(parse_duration("5w").is_err());
        assert_eq!(parse_bytes("256MiB").unwrap(), 256 << 20);
        assert_eq!(parse_bytes("10MB").unwrap(), 10_000_000);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert!(parse_bytes("0").is_err());
        assert!(parse_bytes("1XB").is_err());
    }
}

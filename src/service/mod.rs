//! The HTTP meshing service (`roimesh serve`): meshing and repair as jobs.
//!
//! A client submits a job (`POST /v1/jobs`, `POST /v1/repair-jobs`); what is
//! cheap to check is checked at once (422), the inputs are written to the data
//! directory and the job is committed to the [`store`] before the `202`. A
//! bounded pool of [`worker`]s runs the pipeline off the async runtime; results
//! are written atomically beside the inputs. After a crash, start-up re-queues
//! the interrupted runs. See `api/openapi.yaml` for the endpoints and
//! [`config::ServiceConfig`] for the settings.
//!
//! Layout: [`routes`] (route table and handlers) → [`jobs`] (submission
//! parsing, fast checks, views) → [`worker`] (pool, progress, events) →
//! [`executor`] (the seam to the library) and [`store`] (the job database,
//! mirrored in memory by [`cached`] so that status polls never touch it).

pub mod auth;
pub mod cached;
pub mod config;
pub mod error;
pub mod executor;
pub mod files;
pub mod jobs;
pub mod metrics;
pub mod pg_store;
pub mod retention;
pub mod routes;
pub mod server;
pub mod store;
pub mod uploads;
pub mod view;
pub mod web;
pub mod worker;

pub use cached::CachedStore;
pub use config::ServiceConfig;
pub use executor::{JobExecutor, PipelineExecutor};
pub use store::{JobStore, SqliteStore};

use axum::extract::DefaultBodyLimit;
use axum::http::{header, HeaderValue, StatusCode};
use axum::Router;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::compression::CompressionLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;
use worker::Shared;

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] store::StoreError),
    #[error("auth configuration: {0}")]
    Auth(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("server: {0}")]
    Serve(std::io::Error),
    #[error("start-up task failed: {0}")]
    Startup(String),
}

/// What a running service keeps besides its router: the workers and the shared state.
pub struct ServiceHandle {
    shared: Arc<Shared>,
    stop: watch::Sender<bool>,
    workers: Vec<JoinHandle<()>>,
}

impl ServiceHandle {
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// Stops the workers: running jobs are cancelled and go back to the queue
    /// for the next start; waits until every worker has let go.
    pub async fn shutdown(self) {
        self.shared.begin_shutdown();
        let _ = self.stop.send(true);
        for worker in self.workers {
            let _ = worker.await;
        }
    }
}

/// Opens the data directory and the store, recovers interrupted jobs, starts
/// the workers, and returns the router. Must run inside a Tokio runtime.
pub async fn build_app(config: ServiceConfig) -> Result<(Router, ServiceHandle), ServiceError> {
    build_app_with(config, Arc::new(PipelineExecutor)).await
}

/// [`build_app`] with another executor (the seam for other back ends).
pub async fn build_app_with(
    config: ServiceConfig,
    executor: Arc<dyn JobExecutor>,
) -> Result<(Router, ServiceHandle), ServiceError> {
    let tokens = auth::Tokens::load(config.auth_tokens_file.as_deref(), config.tokens.as_deref())
        .map_err(ServiceError::Auth)?;
    if !tokens.enabled() && !config.bind.ip().is_loopback() && !config.no_auth {
        return Err(ServiceError::Auth(format!(
            "{} can be reached from other machines and no tokens are configured: set ROIMESH_TOKENS or --auth-tokens-file, or pass --no-auth (ROIMESH_NO_AUTH=true) to serve every client as one tenant",
            config.bind
        )));
    }
    let startup = config.clone();
    let (data, store, queued) = worker::blocking(move || open_data_and_store(&startup))
        .await
        .map_err(ServiceError::Startup)??;
    let shared = Arc::new(Shared::new(
        config.clone(),
        store,
        executor,
        data,
        tokens,
        queued,
    ));
    // The pipeline's rayon threads run at the job priority too. Fails
    // harmlessly when the global pool already exists (another app in this process).
    let _ = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("roimesh-rayon-{i}"))
        .start_handler(|_| worker::lower_thread_priority())
        .build_global();
    let (stop, stop_rx) = watch::channel(false);
    let mut workers: Vec<_> = (0..config.worker_count())
        .map(|_| tokio::spawn(worker::worker_loop(shared.clone(), stop_rx.clone())))
        .collect();
    workers.push(tokio::spawn(retention::retention_loop(
        shared.clone(),
        stop_rx.clone(),
    )));
    if shared.store.is_shared() {
        workers.push(tokio::spawn(worker::lease_loop(
            shared.clone(),
            stop_rx.clone(),
        )));
    }
    let router = router(shared.clone());
    Ok((
        router,
        ServiceHandle {
            shared,
            stop,
            workers,
        },
    ))
}

/// The shortest `--lease` with a shared store.
const MIN_LEASE: std::time::Duration = std::time::Duration::from_secs(1);

/// How long start-up waits for PostgreSQL to answer (replicas may start
/// before their database).
const DATABASE_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// With a shared store, files in the data directory that other replicas may
/// be writing (an upload being received, a job's inputs just before its row
/// is committed) are left alone until they are this old.
pub const SHARED_FILES_GRACE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Opens the data directory and the job store (PostgreSQL with
/// `--database-url`, else SQLite in the data directory), recovers the jobs
/// interrupted by the last stop and clears what it left behind. Returns the
/// number of queued jobs (for the single-process queue count).
fn open_data_and_store(
    config: &ServiceConfig,
) -> Result<(files::DataDir, Arc<dyn JobStore>, usize), ServiceError> {
    let data =
        files::DataDir::create(&config.data_dir).map_err(|source| ServiceError::DataDir {
            path: config.data_dir.display().to_string(),
            source,
        })?;
    let (store, grace): (Arc<dyn JobStore>, _) = match &config.database_url {
        // Renewed every 100-500 ms, a lease under a second would lapse
        // between renewals of a healthy replica.
        Some(_) if config.lease < MIN_LEASE => {
            return Err(ServiceError::Startup(format!(
                "--lease {:.3} s is shorter than the {} s a lease needs to outlast its renewals",
                config.lease.as_secs_f64(),
                MIN_LEASE.as_secs()
            )))
        }
        Some(url) => {
            let replica = config.replica_name();
            // It names a directory of every run's results.
            if replica.is_empty()
                || replica.len() > 64
                || !replica
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
            {
                return Err(ServiceError::Startup(format!(
                    "--replica-id `{replica}`: 1 to 64 of A-Z, a-z, 0-9, `.`, `_`, `-`"
                )));
            }
            let options = pg_store::PgOptions {
                url: url.clone(),
                replica,
                lease: config.lease,
                connections: config.database_connections,
                connect_timeout: std::time::Duration::from_secs(3),
            };
            let store = pg_store::PgStore::open(&options, DATABASE_WAIT)?;
            tracing::info!(
                replica = store.replica(),
                "job store: PostgreSQL, shared by the replicas"
            );
            if config.view_secret.is_none() {
                tracing::warn!("ROIMESH_VIEW_SECRET is not set: each replica signs job links with a key of its own, so a link opens on the replica that made it only (404 on the others); give the replicas one secret");
            }
            // Other replicas read and write the same rows: no memory mirror.
            (Arc::new(store), Some(SHARED_FILES_GRACE))
        }
        None => {
            let store = SqliteStore::open(&data.database(), 4)?;
            // Status polls are answered from memory; SQLite stays the durable record.
            let store = CachedStore::new(store, cached::DEFAULT_FINISHED_CAPACITY);
            (Arc::new(store), None)
        }
    };
    match data.clear_incoming(grace) {
        Ok(0) => {}
        Ok(n) => tracing::warn!(uploads = n, "removed uploads cut short by the last stop"),
        Err(e) => tracing::warn!("cannot clear {}: {e}", data.incoming().display()),
    }
    let recovery = store.recover(worker::MAX_ATTEMPTS, jobs::now_ms())?;
    if recovery.requeued + recovery.abandoned + recovery.cancelled > 0 {
        tracing::warn!(
            requeued = recovery.requeued,
            abandoned = recovery.abandoned,
            cancelled = recovery.cancelled,
            "recovered jobs interrupted by the last stop"
        );
    }
    remove_orphans(&data, store.as_ref(), grace).map_err(|source| ServiceError::DataDir {
        path: data.jobs().display().to_string(),
        source,
    })?;
    let queued = store
        .counts()?
        .into_iter()
        .find(|(s, _)| *s == store::JobStatus::Queued)
        .map_or(0, |(_, n)| n as usize);
    Ok((data, store, queued))
}

/// Removes the job directories without a job row (inputs of a submission
/// that never got its 202, files of a deleted job whose removal was cut
/// short) not modified for `grace` (with a shared store: another replica
/// may be about to commit the row); returns how many.
pub fn remove_orphans(
    data: &files::DataDir,
    store: &dyn JobStore,
    grace: Option<std::time::Duration>,
) -> std::io::Result<usize> {
    let candidates = data.job_ids_on_disk(grace)?;
    if candidates.is_empty() {
        return Ok(0);
    }
    let known: std::collections::HashSet<_> = store
        .all_ids()
        .map_err(std::io::Error::other)?
        .into_iter()
        .collect();
    let mut removed = 0;
    for id in candidates {
        if !known.contains(&id) && data.remove_job(id).is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}

/// The router over the route table, with auth on `/v1`, limits, tracing,
/// request ids, compression and panic catching.
pub fn router(shared: Arc<Shared>) -> Router {
    let config = &shared.config;
    let timeout =
        TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, config.request_timeout);
    let (mut api, mut ops) = (Router::new(), Router::new());
    for route in routes::route_table() {
        let handler = if route.streaming {
            route.handler
        } else {
            route.handler.layer(timeout)
        };
        if route.path.starts_with("/v1/") {
            api = api.route(route.path, handler);
        } else {
            ops = ops.route(route.path, handler);
        }
    }
    // Jobs, reports and meshes describe patients: no cache may keep them.
    let api = api
        .route_layer(axum::middleware::from_fn_with_state(
            shared.clone(),
            routes::authenticate,
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::CACHE_CONTROL,
            HeaderValue::from_static("no-store"),
        ));
    api.merge(ops)
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(DefaultBodyLimit::max(config.max_upload_bytes))
        .layer(axum::middleware::from_fn(routes::close_after_unread_bodies))
        .layer(axum::middleware::from_fn_with_state(
            shared.clone(),
            routes::count_responses,
        ))
        .layer(CompressionLayer::new())
        // The path only: a query may carry a job link's capability (`?access=`),
        // which no log should hold.
        .layer(TraceLayer::new_for_http().make_span_with(
            |request: &axum::http::Request<axum::body::Body>| {
                tracing::debug_span!(
                    "request",
                    method = %request.method(),
                    path = %request.uri().path(),
                    version = ?request.version(),
                )
            },
        ))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .layer(CatchPanicLayer::custom(error::panic_response))
        .with_state(shared)
}

/// Serves on an already bound listener until `shutdown` resolves, then stops the workers.
pub async fn serve(
    listener: tokio::net::TcpListener,
    router: Router,
    handle: ServiceHandle,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    // The workers stop as soon as the signal comes: running jobs return to
    // the queue and their event streams end, so open connections drain.
    let shared = handle.shared.clone();
    let signal = async move {
        shutdown.await;
        shared.begin_shutdown();
    };
    let limits = handle.shared.config.connection_limits();
    let served = server::serve_connections(listener, router, limits, signal)
        .await
        .map_err(ServiceError::Serve);
    handle.shutdown().await;
    served
}

/// What the process says on stderr before it dies of SIGBUS.
const SIGBUS_MESSAGE: &[u8] =
    b"roimesh: fatal: SIGBUS, a memory-mapped file could not be read or extended \
(SQLite's shared-memory index in the data directory, most often because its filesystem is full); \
the jobs are safe in the database and resume at the next start\n";

/// A bus error (a mapped page the filesystem cannot back: SQLite maps its
/// WAL index, `jobs.db-shm`) cannot be recovered from, but it must not
/// kill the server without a word: the handler writes one line to stderr
/// (`write` is async-signal-safe) and dies of the same signal.
#[cfg(unix)]
fn report_fatal_bus_errors() {
    extern "C" fn on_bus_error(signal: libc::c_int) {
        // SAFETY: only async-signal-safe calls: write, signal, raise.
        unsafe {
            libc::write(2, SIGBUS_MESSAGE.as_ptr().cast(), SIGBUS_MESSAGE.len());
            libc::signal(signal, libc::SIG_DFL);
            libc::raise(signal);
        }
    }
    // On the alternate signal stack std sets up for its own fault handler
    // (SA_ONSTACK), once (SA_RESETHAND: the re-raised signal then kills).
    // SAFETY: the handler above only makes async-signal-safe calls; the
    // struct is zeroed and then filled as sigaction(2) describes.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_bus_error as extern "C" fn(libc::c_int) as libc::sighandler_t;
        action.sa_flags = libc::SA_ONSTACK | libc::SA_RESETHAND;
        libc::sigemptyset(&mut action.sa_mask);
        libc::sigaction(libc::SIGBUS, &action, std::ptr::null_mut());
    }
}

/// `roimesh serve`: binds, prints the address, serves until Ctrl-C or SIGTERM.
pub async fn run(config: ServiceConfig) -> Result<(), ServiceError> {
    // A write past the file-size limit must fail with EFBIG (and be reported
    // as a full disk) rather than kill the server with SIGXFSZ.
    // SAFETY: setting a signal's disposition to "ignore" has no handler to race.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    #[cfg(unix)]
    report_fatal_bus_errors();
    let addr = config.bind;
    let (router, handle) = build_app(config).await?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServiceError::Bind { addr, source })?;
    let local = listener.local_addr().map_err(ServiceError::Serve)?;
    // The first line on stdout: scripts and tests read the port from it.
    println!("roimesh: listening on http://{local}");
    tracing::info!(%local, workers = handle.shared.config.worker_count(), "serving");
    serve(listener, router, handle, shutdown_signal()).await
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
    tracing::info!("shutting down");
}

/// `roimesh healthcheck`: GET /healthz over plain TCP (the image has no curl).
pub fn healthcheck(addr: SocketAddr, timeout: std::time::Duration) -> Result<(), String> {
    use std::io::{Read, Write};
    // A wildcard bind address is reached through loopback.
    let target = match addr.ip() {
        ip if ip.is_unspecified() => {
            let loopback = if addr.is_ipv4() {
                std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)
            } else {
                std::net::IpAddr::V6(std::net::Ipv6Addr::LOCALHOST)
            };
            SocketAddr::new(loopback, addr.port())
        }
        _ => addr,
    };
    let mut stream = std::net::TcpStream::connect_timeout(&target, timeout)
        .map_err(|e| format!("cannot connect to {target}: {e}"))?;
    stream
        .set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    write!(
        stream,
        "GET /healthz HTTP/1.1\r\nHost: {target}\r\nConnection: close\r\n\r\n"
    )
    .map_err(|e| e.to_string())?;
    let mut answer = Vec::new();
    let _ = stream.take(4096).read_to_end(&mut answer);
    let status_line = String::from_utf8_lossy(&answer)
        .lines()
        .next()
        .unwrap_or("")
        .to_string();
    if status_line.starts_with("HTTP/1.1 200") {
        Ok(())
    } else {
        Err(format!("unhealthy: `{status_line}`"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directories_without_a_job_are_removed_once_past_their_grace() {
        let root = tempfile::tempdir().unwrap();
        let data = files::DataDir::create(root.path()).unwrap();
        let store = SqliteStore::open(&data.database(), 1).unwrap();
        let kept = store::tests::job("t", 1);
        store.insert(&kept).unwrap();
        let orphan = uuid::Uuid::new_v4();
        for id in [kept.id, orphan] {
            std::fs::create_dir_all(data.input(id)).unwrap();
        }
        // Young: another replica may be about to commit its row.
        let grace = Some(std::time::Duration::from_secs(3600));
        assert_eq!(remove_orphans(&data, &store, grace).unwrap(), 0);
        assert!(data.job(orphan).exists());
        assert_eq!(remove_orphans(&data, &store, None).unwrap(), 1);
        assert!(!data.job(orphan).exists() && data.job(kept.id).exists());
    }
}

//! The HTTP surface: the one route table (the router and the OpenAPI test
//! both read it) and the handlers.

use super::auth::Tenant;
use super::error::ApiError;
use super::executor::JobExecutor;
use super::files::DataDir;
use super::jobs::{self, job_view, now_ms, JobSpec, ProgressView};
use super::metrics::Snapshot;
use super::store::{
    Admitted, Idempotency, Inserted, JobRecord, JobStatus, ListQuery, NewJob, QueueLimits,
    IDEMPOTENCY_WINDOW_MS,
};
use super::view;
use super::web;
use super::worker::{blocking, CancelReason, EventKind, JobEvent, Shared};
use crate::io::VolumeFormat;
use axum::body::{Body, Bytes};
use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post, MethodRouter};
use axum::{Extension, Json};
use futures_util::stream::{self, Stream, StreamExt};
use serde::Deserialize;
use serde_json::{json, Value};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::broadcast;
use tokio::sync::OwnedSemaphorePermit;
use tower::ServiceExt;
use uuid::Uuid;

pub type AppState = Arc<Shared>;

/// One served route.
pub struct Route {
    pub method: Method,
    pub path: &'static str,
    /// Long-lived (the event stream): no request time limit.
    pub streaming: bool,
    pub handler: MethodRouter<AppState>,
}

/// Every route the service serves. The router is built from this list and a
/// test checks it against `api/openapi.yaml`, so neither can drift.
pub fn route_table() -> Vec<Route> {
    let r = |method: Method, path: &'static str, handler: MethodRouter<AppState>| Route {
        method,
        path,
        streaming: false,
        handler,
    };
    vec![
        r(Method::POST, "/v1/jobs", post(submit_mesh)),
        r(Method::GET, "/v1/jobs", get(list_jobs)),
        r(Method::POST, "/v1/repair-jobs", post(submit_repair)),
        r(Method::GET, "/v1/jobs/{id}", get(get_job)),
        r(Method::DELETE, "/v1/jobs/{id}", delete(delete_job)),
        r(Method::POST, "/v1/jobs/{id}/cancel", post(cancel_job)),
        Route {
            streaming: true,
            ..r(Method::GET, "/v1/jobs/{id}/events", get(job_events))
        },
        r(Method::GET, "/v1/jobs/{id}/mesh", get(download_mesh)),
        r(Method::GET, "/v1/jobs/{id}/report", get(download_report)),
        r(Method::GET, "/v1/jobs/{id}/preview", get(web::job_preview)),
        r(Method::GET, "/v1/jobs/{id}/view", get(web::job_page)),
        r(Method::GET, "/", get(web::index)),
        r(Method::GET, "/assets/{file}", get(web::asset)),
        r(Method::GET, "/v1/openapi.yaml", get(openapi)),
        r(Method::GET, "/healthz", get(healthz)),
        r(Method::GET, "/readyz", get(readyz)),
        r(Method::GET, "/metrics", get(metrics)),
    ]
}

/// (method, path) of every route, for the spec check.
pub fn route_list() -> Vec<(Method, &'static str)> {
    route_table()
        .into_iter()
        .map(|r| (r.method, r.path))
        .collect()
}

// ---------------------------------------------------------------- middleware

/// Resolves the tenant of a `/v1` request, or answers 401. A request
/// without `Authorization` may instead carry a job link's capability
/// (`?access=`, see [`super::view`]) for that job's read-only routes; the
/// parameter is taken out of the query before the route sees it.
pub async fn authenticate(
    State(state): State<AppState>,
    mut request: Request,
    next: Next,
) -> Response {
    let access = match request.uri().query().map(view::strip_access) {
        Some((Some(access), rest)) => {
            let mut parts = request.uri().clone().into_parts();
            let path = request.uri().path();
            let path_and_query = if rest.is_empty() {
                path.to_string()
            } else {
                format!("{path}?{rest}")
            };
            parts.path_and_query = path_and_query.parse().ok();
            if let Ok(uri) = axum::http::Uri::from_parts(parts) {
                *request.uri_mut() = uri;
            }
            Some(access)
        }
        _ => None,
    };
    if let (Some(access), false) = (
        access,
        request.headers().contains_key(header::AUTHORIZATION),
    ) {
        let Some(id) = view::opens(request.method(), request.uri().path()) else {
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "a job link opens only its job's page, events, report, preview and mesh; other requests need `Authorization: Bearer <token>`",
            )
            .into_response();
        };
        return match state.view_keys.verify(&access, id, now_ms()) {
            Ok(tenant) => {
                request.extensions_mut().insert(tenant);
                request.extensions_mut().insert(view::ViaLink(access));
                next.run(request).await
            }
            // As a job that does not exist: a guessed link learns nothing.
            Err(view::AccessError::Invalid) => ApiError::not_found("job").into_response(),
            Err(view::AccessError::Expired) => ApiError::new(
                StatusCode::UNAUTHORIZED,
                "link_expired",
                "this job link has expired; the job's JSON (`links.view`) gives a fresh one",
            )
            .into_response(),
        };
    }
    match state.tokens.authenticate(request.headers()) {
        Ok(tenant) => {
            request.extensions_mut().insert(tenant);
            next.run(request).await
        }
        Err(e) => e.into_response(),
    }
}

/// Asks the client to close the connection after an error answer to a
/// request that carried a body. Such answers (401, 413, 415, 429, ...) are
/// often given before the body is read, and the server then drops the
/// connection; a client that believed it kept alive would send its next
/// request into a closed socket (seen in the tests as hyper's
/// `IncompleteMessage` on the request after a 429). RFC 9112 §9.6: a server
/// that closes says so with `Connection: close`.
pub async fn close_after_unread_bodies(request: Request, next: Next) -> Response {
    let headers = request.headers();
    let has_body = headers.contains_key(axum::http::header::TRANSFER_ENCODING)
        || headers
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<u64>().ok())
            .is_some_and(|n| n > 0);
    let mut response = next.run(request).await;
    let status = response.status();
    if has_body && (status.is_client_error() || status.is_server_error()) {
        response.headers_mut().insert(
            axum::http::header::CONNECTION,
            axum::http::HeaderValue::from_static("close"),
        );
    }
    response
}

/// Counts answers by status for `/metrics`.
pub async fn count_responses(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let started = std::time::Instant::now();
    let method = request.method().clone();
    // The route's template, not the path: one series per endpoint, whatever the ids.
    let route = request
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or("unmatched", |p| p.as_str())
        .to_string();
    let response = next.run(request).await;
    state.metrics.count_http(response.status().as_u16());
    state
        .metrics
        .observe_http(method.as_str(), &route, started.elapsed());
    response
}

pub async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such endpoint; see api/openapi.yaml",
    )
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this endpoint does not take this method",
    )
}

pub async fn request_timeout() -> ApiError {
    ApiError::new(
        StatusCode::REQUEST_TIMEOUT,
        "request_timeout",
        "the request took longer than --request-timeout",
    )
}

// ---------------------------------------------------------------- helpers

pub(super) async fn run_blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    blocking(f)
        .await
        .map_err(|panic| ApiError::internal(format_args!("a blocking task panicked: {panic}")))
}

pub(super) fn parse_id(text: &str) -> Result<Uuid, ApiError> {
    // Not a UUID cannot name a job: the same 404 as an unknown id.
    Uuid::parse_str(text).map_err(|_| ApiError::not_found("job"))
}

/// The job, if it exists and belongs to the tenant (another tenant's job is a 404, not a 403).
pub(super) async fn load_job(
    state: &AppState,
    tenant: &Tenant,
    id: Uuid,
) -> Result<JobRecord, ApiError> {
    // The hot path (status polls) is a memory lookup on this thread; only a
    // job not in memory costs a blocking read.
    let record = match state.store.peek(id) {
        Some(record) => Some(record),
        None => {
            let store = state.store.clone();
            run_blocking(move || store.get(id))
                .await?
                .map_err(ApiError::from_store)?
        }
    };
    match record {
        Some(r) if r.tenant == tenant.0 => Ok(r),
        _ => Err(ApiError::not_found("job")),
    }
}

fn view(state: &AppState, record: &JobRecord) -> Value {
    view_as(state, record, None)
}

/// The job's JSON; `via` is the link the request came in by, if it did.
fn view_as(state: &AppState, record: &JobRecord, via: Option<&view::ViaLink>) -> Value {
    let mut json = job_view(record, progress_of(state, record));
    let link = match via {
        Some(view::ViaLink(presented)) => presented.clone(),
        None => state.view_keys.sign(record.id, &record.tenant, now_ms()),
    };
    json["links"]["view"] = Value::String(format!(
        "/v1/jobs/{}/view?{}={link}",
        record.id,
        view::ACCESS_PARAM
    ));
    json
}

/// A running job's progress: from memory when this process runs it, else
/// as the replica running it last stored it (shared store).
fn progress_of(state: &AppState, record: &JobRecord) -> Option<ProgressView> {
    if record.status != JobStatus::Running {
        return None;
    }
    state.live_progress(record.id).or_else(|| {
        record
            .progress
            .as_ref()
            .map(|(stage, fraction)| ProgressView {
                stage: Some(stage.clone()),
                fraction: *fraction,
            })
    })
}

fn check_content_length(headers: &HeaderMap, limit: usize) -> Result<(), ApiError> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    match declared {
        Some(n) if n > limit as u64 => Err(ApiError::too_large(limit)),
        _ => Ok(()),
    }
}

fn queue_full() -> ApiError {
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "queue_full",
        "the job queue is full; retry later (--queue-capacity)",
    )
    .with_retry_after(5)
}

enum Body2 {
    Multipart(Multipart),
    /// A JSON body is parsed in memory: its bytes hold their size from the
    /// upload budget until the submission is done with.
    Json(Bytes, OwnedSemaphorePermit),
}

async fn read_submission(state: &AppState, request: Request) -> Result<Body2, ApiError> {
    let limit = state.config.max_upload_bytes;
    check_content_length(request.headers(), limit)?;
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    if content_type.starts_with("multipart/form-data") {
        Multipart::from_request(request, state)
            .await
            .map(Body2::Multipart)
            .map_err(|e| ApiError::bad_request("invalid_multipart", e.body_text()))
    } else if content_type.starts_with("application/json") {
        // The declared length held before reading (a request never waits for
        // more while holding some, so requests cannot deadlock on the
        // budget); a body without one holds, and may be, at most
        // UNSIZED_JSON_LIMIT, so a slow sender cannot hold the whole budget.
        let Some(declared) = declared else {
            let cap = UNSIZED_JSON_LIMIT.min(limit);
            let held = state.upload_memory.hold(cap as u64).await;
            return read_unsized(request.into_body(), cap, limit)
                .await
                .map(|bytes| Body2::Json(bytes, held));
        };
        let held = state.upload_memory.hold(declared).await;
        Bytes::from_request(request, state)
            .await
            .map(|bytes| Body2::Json(bytes, held))
            .map_err(|e| {
                if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::too_large(limit)
                } else {
                    ApiError::bad_request("invalid_body", e.body_text())
                }
            })
    } else {
        Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("send multipart/form-data or application/json, not `{content_type}`"),
        ))
    }
}

/// A JSON body sent without a length (chunked, or HTTP/2) is at most this
/// large; a larger one needs `Content-Length` or a form (413 says so).
const UNSIZED_JSON_LIMIT: usize = 16 << 20;

/// Reads a body of at most `cap` bytes (`limit` is --max-upload-bytes).
async fn read_unsized(body: Body, cap: usize, limit: usize) -> Result<Bytes, ApiError> {
    let mut bytes = Vec::new();
    let mut stream = body.into_data_stream();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| {
            ApiError::bad_request("invalid_body", format!("cannot read the body: {e}"))
        })?;
        if bytes.len() + chunk.len() > cap {
            if cap == limit {
                return Err(ApiError::too_large(limit));
            }
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "payload_too_large",
                format!("a JSON body without Content-Length may be at most {UNSIZED_JSON_LIMIT} bytes; send its length, or the files as multipart/form-data"),
            ));
        }
        bytes.extend_from_slice(&chunk);
    }
    Ok(Bytes::from(bytes))
}

/// Removes the inputs of a submission that gets no job (an upload can be
/// large: not on an async thread).
async fn discard_inputs(state: &AppState, id: Uuid) {
    let data = state.data.clone();
    let _ = run_blocking(move || data.remove_job(id)).await;
}

/// Writes nothing more: takes a queue slot, commits the job row, wakes a worker, answers 202.
async fn accept(
    state: &AppState,
    tenant: &Tenant,
    id: Uuid,
    spec: JobSpec,
    idempotency: Option<Idempotency>,
) -> Result<Response, ApiError> {
    if state.store.is_shared() {
        return accept_shared(state, tenant, id, spec, idempotency).await;
    }
    let _admission = state.admission.lock().await;
    if let Some(limit) = state.tenant_queue_limit() {
        let store = state.store.clone();
        let name = tenant.0.clone();
        let queued = run_blocking(move || store.queued_count(&name))
            .await?
            .map_err(ApiError::from_store)?;
        if queued >= limit {
            discard_inputs(state, id).await;
            return Err(tenant_queue_full(queued));
        }
    }
    if !state.try_reserve() {
        discard_inputs(state, id).await;
        return Err(queue_full());
    }
    let record = new_record(tenant, id, &spec)?;
    let new = NewJob::from(&record);
    let store = state.store.clone();
    let since = now_ms() - IDEMPOTENCY_WINDOW_MS;
    let inserted = run_blocking(move || match &idempotency {
        Some(key) => store.insert_once(&new, key, since),
        None => store.insert(&new).map(|()| Inserted::New),
    })
    .await
    .and_then(|r| r.map_err(ApiError::from_store));
    match inserted {
        Ok(Inserted::New) => {}
        Ok(Inserted::Existing {
            id: original,
            same_request,
        }) => {
            // A concurrent request with the same key won the race.
            state.release_slot();
            discard_inputs(state, id).await;
            return replay(state, tenant, original, same_request).await;
        }
        Err(e) => {
            state.release_slot();
            discard_inputs(state, id).await;
            return Err(e);
        }
    }
    state.wake_worker();
    tracing::info!(job = %id, tenant = %tenant.0, kind = record.kind.as_str(), "job accepted");
    accepted(state, &record)
}

/// [`accept`] with a store shared by several replicas: the store checks the
/// queue limits and inserts in one transaction ([`JobStore::admit`]).
async fn accept_shared(
    state: &AppState,
    tenant: &Tenant,
    id: Uuid,
    spec: JobSpec,
    idempotency: Option<Idempotency>,
) -> Result<Response, ApiError> {
    let record = new_record(tenant, id, &spec)?;
    let new = NewJob::from(&record);
    let limits = QueueLimits {
        capacity: state.config.queue_capacity,
        tenant: state.tenant_queue_limit(),
    };
    let store = state.store.clone();
    let since = now_ms() - IDEMPOTENCY_WINDOW_MS;
    let admitted =
        match run_blocking(move || store.admit(&new, idempotency.as_ref(), since, &limits)).await {
            Ok(admitted) => admitted,
            Err(panicked) => {
                discard_inputs(state, id).await;
                return Err(panicked);
            }
        };
    match admitted {
        Ok(Admitted::Inserted(Inserted::New)) => {}
        Ok(Admitted::Inserted(Inserted::Existing {
            id: original,
            same_request,
        })) => {
            discard_inputs(state, id).await;
            return replay(state, tenant, original, same_request).await;
        }
        Ok(Admitted::QueueFull { .. }) => {
            discard_inputs(state, id).await;
            return Err(queue_full());
        }
        Ok(Admitted::TenantFull { queued }) => {
            discard_inputs(state, id).await;
            return Err(tenant_queue_full(queued));
        }
        Err(e) if e.is_unavailable() => {
            // The connection may have failed after the commit: the job may
            // exist, so its inputs stay (a sweep every ten minutes removes
            // those of jobs that do not, after an hour).
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "store_unavailable",
                "the job database cannot be reached; the job may or may not have been accepted: retry with the same Idempotency-Key to be sure of one job",
            )
            .with_retry_after(2));
        }
        Err(e) => {
            discard_inputs(state, id).await;
            return Err(ApiError::from_store(e));
        }
    }
    state.wake_worker();
    tracing::info!(job = %id, tenant = %tenant.0, kind = record.kind.as_str(), "job accepted");
    accepted(state, &record)
}

/// The 202 of an accepted job, with its `Location`.
fn accepted(state: &AppState, record: &JobRecord) -> Result<Response, ApiError> {
    let location =
        HeaderValue::from_str(&format!("/v1/jobs/{}", record.id)).map_err(ApiError::internal)?;
    let mut response = (StatusCode::ACCEPTED, Json(view(state, record))).into_response();
    response.headers_mut().insert(header::LOCATION, location);
    Ok(response)
}

/// The row of a job about to be inserted.
fn new_record(tenant: &Tenant, id: Uuid, spec: &JobSpec) -> Result<JobRecord, ApiError> {
    Ok(JobRecord {
        seq: 0,
        id,
        tenant: tenant.0.clone(),
        kind: spec.kind(),
        status: JobStatus::Queued,
        spec: serde_json::to_string(spec).map_err(ApiError::internal)?,
        created_at: now_ms(),
        started_at: None,
        finished_at: None,
        attempts: 0,
        error_code: None,
        error_message: None,
        summary: None,
        cancel_requested: false,
        progress: None,
        finished_by: None,
    })
}

fn tenant_queue_full(queued: usize) -> ApiError {
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "tenant_queue_full",
        format!("this tenant has {queued} jobs queued, its share of the queue (--tenant-queue-share); retry later"),
    )
    .with_retry_after(5)
}

/// The answer to a retried submission: the job its key named (200, with
/// its `Location`), or a 422 when the same key came with another request.
async fn replay(
    state: &AppState,
    tenant: &Tenant,
    id: Uuid,
    same_request: bool,
) -> Result<Response, ApiError> {
    if !same_request {
        return Err(ApiError::unprocessable(
            "idempotency_key_reused",
            format!("this `Idempotency-Key` was used for job {id} with a different request; use a new key for a new job"),
        ));
    }
    let record = load_job(state, tenant, id).await?;
    let location = HeaderValue::from_str(&format!("/v1/jobs/{id}")).map_err(ApiError::internal)?;
    let mut response = (StatusCode::OK, Json(view(state, &record))).into_response();
    response.headers_mut().insert(header::LOCATION, location);
    response
        .headers_mut()
        .insert("idempotent-replayed", HeaderValue::from_static("true"));
    Ok(response)
}

/// The key of a submission and the job it already names, if any. A keyed
/// retry is answered even when the queue is full: it adds no job.
async fn known_key(
    state: &AppState,
    tenant: &Tenant,
    headers: &HeaderMap,
) -> Result<(Option<String>, Option<(Uuid, String)>), ApiError> {
    let Some(key) = jobs::idempotency_key(headers)? else {
        return Ok((None, None));
    };
    let store = state.store.clone();
    let (tenant, lookup) = (tenant.0.clone(), key.clone());
    let since = now_ms() - IDEMPOTENCY_WINDOW_MS;
    let known = run_blocking(move || store.find_idempotent(&tenant, &lookup, since))
        .await?
        .map_err(ApiError::from_store)?;
    Ok((Some(key), known))
}

// ---------------------------------------------------------------- submissions

/// What a submission's `Idempotency-Key` makes of it.
enum Keyed {
    /// The key names a job already: answer with it (`true` when the same request).
    Replay(Uuid, bool),
    /// A new job, recorded under its key if it has one.
    New(Option<Idempotency>),
}

fn keyed(
    key: Option<String>,
    known: Option<(Uuid, String)>,
    fingerprint: impl FnOnce() -> String,
) -> Keyed {
    let Some(key) = key else {
        return Keyed::New(None);
    };
    let fingerprint = fingerprint();
    match known {
        Some((id, original)) => Keyed::Replay(id, original == fingerprint),
        None => Keyed::New(Some(Idempotency { key, fingerprint })),
    }
}

/// Counts a submission's outcome: accepted by kind, refused by its code.
fn count_submission(
    state: &AppState,
    kind: &str,
    outcome: Result<Response, ApiError>,
) -> Result<Response, ApiError> {
    match &outcome {
        Ok(_) => state.metrics.count_submitted(kind),
        Err(e) => state.metrics.count_rejected(&e.code),
    }
    outcome
}

async fn submit_mesh(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    request: Request,
) -> Result<Response, ApiError> {
    let outcome = submit_mesh_inner(state.clone(), tenant, request).await;
    count_submission(&state, "mesh", outcome)
}

async fn submit_repair(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    request: Request,
) -> Result<Response, ApiError> {
    let outcome = submit_repair_inner(state.clone(), tenant, request).await;
    count_submission(&state, "repair", outcome)
}

async fn submit_mesh_inner(
    state: AppState,
    tenant: Tenant,
    request: Request,
) -> Result<Response, ApiError> {
    let (key, known) = known_key(&state, &tenant, request.headers()).await?;
    // Refuse early when full; the slot itself is taken at commit time (a
    // shared store's queue is the store's to count, at admission).
    if known.is_none() && !state.store.is_shared() && state.queue_full() {
        return Err(queue_full());
    }
    let max_budget = state.config.max_node_budget;
    let incoming = state.data.incoming();
    let (submission, _held) = match read_submission(&state, request).await? {
        Body2::Multipart(m) => (
            jobs::mesh_from_multipart(m, max_budget, spool(&state, &incoming)).await?,
            None,
        ),
        Body2::Json(bytes, held) => (jobs::mesh_from_json(&bytes, max_budget)?, Some(held)),
    };
    let idempotency = match keyed(key, known, || submission.fingerprint()) {
        Keyed::Replay(id, same_request) => return replay(&state, &tenant, id, same_request).await,
        Keyed::New(idempotency) => idempotency,
    };
    let memory_limit = state.config.job_memory_limit();
    let spooled = submission.spooled_len();
    check_and_accept(
        state,
        &tenant,
        (submission, spooled),
        move |executor, submission| {
            let (surface, _) = jobs::check_mesh(executor, submission, memory_limit)?;
            jobs::check_memory(
                submission.node_budget,
                surface.surface().triangles.len(),
                memory_limit,
            )
        },
        jobs::persist_mesh,
        idempotency,
    )
    .await
}

async fn submit_repair_inner(
    state: AppState,
    tenant: Tenant,
    request: Request,
) -> Result<Response, ApiError> {
    let (key, known) = known_key(&state, &tenant, request.headers()).await?;
    if known.is_none() && !state.store.is_shared() && state.queue_full() {
        return Err(queue_full());
    }
    let incoming = state.data.incoming();
    let (submission, _held) = match read_submission(&state, request).await? {
        Body2::Multipart(m) => (
            jobs::repair_from_multipart(m, spool(&state, &incoming)).await?,
            None,
        ),
        Body2::Json(bytes, held) => (jobs::repair_from_json(&bytes)?, Some(held)),
    };
    let idempotency = match keyed(key, known, || submission.fingerprint()) {
        Keyed::Replay(id, same_request) => return replay(&state, &tenant, id, same_request).await,
        Keyed::New(idempotency) => idempotency,
    };
    let spooled = submission.spooled_len();
    check_and_accept(
        state,
        &tenant,
        (submission, spooled),
        |executor, submission| jobs::check_repair(executor, submission).map(drop),
        jobs::persist_repair,
        idempotency,
    )
    .await
}

fn spool<'a>(state: &'a AppState, incoming: &'a std::path::Path) -> jobs::Spool<'a> {
    jobs::Spool {
        dir: incoming,
        budget: &state.upload_memory,
        limit: state.config.max_upload_bytes,
    }
}

/// What every submission does once parsed: the fast checks and the writing of
/// its inputs, both off the async threads and bounded by the check permits,
/// then the 202. Inputs that could not be written leave no job behind. A
/// check reads the spooled files back, so it holds their size (`spooled`)
/// from the upload budget while it runs.
async fn check_and_accept<S: Send + 'static>(
    state: AppState,
    tenant: &Tenant,
    (submission, spooled): (S, u64),
    check: impl FnOnce(&dyn JobExecutor, &S) -> Result<(), ApiError> + Send + 'static,
    persist: fn(&DataDir, Uuid, &S) -> std::io::Result<JobSpec>,
    idempotency: Option<Idempotency>,
) -> Result<Response, ApiError> {
    // The budget first, then a check permit, as a JSON body (held since it
    // was read) does: one order for every request, so no deadlock.
    // Not `then_some`: it would wait for the budget even with nothing spooled.
    let held = if spooled > 0 {
        Some(state.upload_memory.hold(spooled).await)
    } else {
        None
    };
    let _permit = state
        .check_permits
        .acquire()
        .await
        .map_err(ApiError::internal)?;
    let id = Uuid::new_v4();
    let task_state = state.clone();
    let spec = run_blocking(move || {
        check(task_state.executor.as_ref(), &submission)?;
        drop(held);
        persist(&task_state.data, id, &submission).map_err(|e| {
            let _ = task_state.data.remove_job(id);
            ApiError::storage(&format!("cannot persist the inputs of job {id}"), &e)
        })
    })
    .await??;
    accept(&state, tenant, id, spec, idempotency).await
}

// ---------------------------------------------------------------- reading jobs

async fn get_job(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    via: Option<Extension<view::ViaLink>>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let record = load_job(&state, &tenant, parse_id(&id)?).await?;
    Ok(Json(view_as(
        &state,
        &record,
        via.as_ref().map(|Extension(v)| v),
    )))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ListParams {
    status: Option<String>,
    limit: Option<String>,
    cursor: Option<String>,
}

pub const DEFAULT_PAGE: usize = 20;
pub const MAX_PAGE: usize = 100;

async fn list_jobs(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    params: Result<Query<ListParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(params) =
        params.map_err(|e| ApiError::bad_request("invalid_query", e.body_text()))?;
    let status = params
        .status
        .as_deref()
        .map(|s| {
            JobStatus::parse(s).ok_or_else(|| {
                ApiError::bad_request("invalid_query", format!("`status` is one of queued, running, succeeded, failed, cancelled, not `{s}`"))
            })
        })
        .transpose()?;
    let limit = match params.limit.as_deref() {
        None => DEFAULT_PAGE,
        Some(text) => text
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_PAGE).contains(n))
            .ok_or_else(|| {
                ApiError::bad_request(
                    "invalid_query",
                    format!("`limit` is a number from 1 to {MAX_PAGE}, not `{text}`"),
                )
            })?,
    };
    let before_seq = params
        .cursor
        .as_deref()
        .map(|c| {
            c.strip_prefix("s")
                .and_then(|n| n.parse::<i64>().ok())
                .ok_or_else(|| {
                    ApiError::bad_request(
                        "invalid_query",
                        "`cursor` must be a `next_cursor` from a previous page",
                    )
                })
        })
        .transpose()?;
    let query = ListQuery {
        tenant: tenant.0.clone(),
        status,
        before_seq,
        limit: limit + 1,
    };
    let store = state.store.clone();
    let mut records = run_blocking(move || store.list(&query))
        .await?
        .map_err(ApiError::from_store)?;
    let next_cursor = if records.len() > limit {
        records.truncate(limit);
        records.last().map(|r| format!("s{}", r.seq))
    } else {
        None
    };
    let jobs: Vec<Value> = records.iter().map(|r| view(&state, r)).collect();
    Ok(Json(json!({ "jobs": jobs, "next_cursor": next_cursor })))
}

/// Waits (briefly) for a job's terminal event; with a shared store, also
/// for the store to show it ended (another replica may run the job).
async fn wait_for_end(
    state: &AppState,
    mut rx: broadcast::Receiver<JobEvent>,
    id: Uuid,
    within: Duration,
) -> bool {
    let events = async {
        loop {
            match rx.recv().await {
                Ok(event) if event.id == id && event.is_terminal() => return true,
                Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => return false,
            }
        }
    };
    let store_shows_end = async {
        if !state.store.is_shared() {
            return std::future::pending().await;
        }
        loop {
            tokio::time::sleep(SHARED_POLL).await;
            let store = state.store.clone();
            if let Ok(Ok(Some(record))) = blocking(move || store.get(id)).await {
                if record.status.is_terminal() {
                    return true;
                }
            }
        }
    };
    let wait = async {
        tokio::select! {
            ended = events => ended,
            ended = store_shows_end => ended,
        }
    };
    tokio::time::timeout(within, wait).await.unwrap_or(false)
}

/// How often a request following a job that may run on another replica
/// (an event stream, a cancel waiting for the end) reads it from a shared store.
const SHARED_POLL: Duration = Duration::from_millis(200);

/// `DELETE /v1/jobs/{id}`: removes a finished job and its files (204). A job
/// still queued or running is a 409: deleting is not cancelling, so that a
/// retried DELETE can never remove what a first one only meant to stop.
async fn delete_job(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let record = load_job(&state, &tenant, id).await?;
    if !record.status.is_terminal() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "job_not_finished",
            format!(
                "job {id} is {}; cancel it first (POST /v1/jobs/{id}/cancel), then delete it",
                record.status.as_str()
            ),
        ));
    }
    let store = state.store.clone();
    let deleted = run_blocking(move || store.delete_finished(id))
        .await?
        .map_err(ApiError::from_store)?;
    if !deleted {
        return Err(ApiError::not_found("job"));
    }
    state.previews.forget(id);
    let data = state.data.clone();
    run_blocking(move || data.remove_job(id))
        .await?
        .map_err(ApiError::internal)?;
    tracing::info!(job = %id, "job deleted");
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// `POST /v1/jobs/{id}/cancel`: stops a queued or running job. Idempotent: a
/// job already cancelled answers 200 with its state again; one that
/// succeeded or failed is a 409 (there is nothing left to stop).
async fn cancel_job(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let record = load_job(&state, &tenant, id).await?;
    match record.status {
        JobStatus::Cancelled => {
            return Ok((StatusCode::OK, Json(view(&state, &record))).into_response())
        }
        JobStatus::Succeeded | JobStatus::Failed => {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "job_finished",
                format!(
                    "job {id} already {}; there is nothing to cancel",
                    record.status.as_str()
                ),
            ))
        }
        JobStatus::Queued | JobStatus::Running => {}
    }
    let rx = state.events.subscribe();
    // With a shared store a running job may go back to the queue (its
    // replica stopped or died) between the two attempts below: try again.
    let mut status = record.status;
    for _ in 0..3 {
        let cancelled = cancel_once(&state, &tenant, id, status).await?;
        if let Some(response) = cancelled.0 {
            return Ok(response);
        }
        if cancelled.1 {
            break;
        }
        status = load_job(&state, &tenant, id).await?.status;
        if status.is_terminal() {
            break;
        }
    }
    let ended = wait_for_end(&state, rx, id, Duration::from_secs(2)).await;
    let record = load_job(&state, &tenant, id).await?;
    if record.status.is_terminal() {
        if !ended {
            // The job had ended before the cancellation reached it.
            state.forget_live(id);
        }
        Ok((StatusCode::OK, Json(view(&state, &record))).into_response())
    } else {
        // Still stopping: the client can follow it on /events.
        Ok((StatusCode::ACCEPTED, Json(view(&state, &record))).into_response())
    }
}

/// One attempt at cancelling: a queued job is cancelled at once (its
/// response returned); a running one has its cancellation recorded and
/// passed to its run (`true` when the store took it: it was running).
async fn cancel_once(
    state: &AppState,
    tenant: &Tenant,
    id: Uuid,
    status: JobStatus,
) -> Result<(Option<Response>, bool), ApiError> {
    if status == JobStatus::Queued {
        let store = state.store.clone();
        let cancelled = run_blocking(move || store.cancel_queued(id, now_ms()))
            .await?
            .map_err(ApiError::from_store)?;
        if cancelled {
            state.release_slot();
            state.emit(
                id,
                EventKind::Status {
                    status: JobStatus::Cancelled,
                    error: Some(("cancelled".into(), "the job was cancelled".into())),
                },
            );
            let record = load_job(state, tenant, id).await?;
            return Ok((
                Some((StatusCode::OK, Json(view(state, &record))).into_response()),
                true,
            ));
        }
        // A worker claimed it in the meantime: cancel the run instead.
    }
    // Durable before it is acted on: a restart then cancels the job instead
    // of running it again. False when the job was not running (it ended, or
    // went back to the queue).
    let store = state.store.clone();
    let recorded = run_blocking(move || store.request_cancel(id))
        .await?
        .map_err(ApiError::from_store)?;
    // With a shared store the job may run on another replica, which finds
    // the cancellation when it next renews its lease; a job claimed here but
    // not yet registered finds it the same way.
    if !state.store.is_shared() || state.is_live(id) {
        state.request_cancel(id, CancelReason::Client);
    }
    Ok((None, recorded || !state.store.is_shared()))
}

// ---------------------------------------------------------------- events

fn status_event(id: Uuid, status: JobStatus, error: Option<(String, String)>) -> Event {
    let error = error.map(|(code, message)| json!({"code": code, "message": message}));
    Event::default()
        .event("status")
        .data(json!({"id": id, "status": status.as_str(), "error": error}).to_string())
}

fn to_sse(event: &JobEvent) -> Event {
    match &event.kind {
        EventKind::Progress(p) => Event::default()
            .event("progress")
            .data(json!({"id": event.id, "stage": p.stage, "fraction": p.fraction}).to_string()),
        EventKind::Status { status, error } => status_event(event.id, *status, error.clone()),
    }
}

fn record_status_event(record: &JobRecord) -> Event {
    let error = record
        .error_code
        .clone()
        .map(|code| (code, record.error_message.clone().unwrap_or_default()));
    status_event(record.id, record.status, error)
}

/// How often an event stream reads its job from a shared store when another
/// replica runs it (its progress is stored at each lease renewal).
const SHARED_EVENTS_POLL: Duration = Duration::from_millis(500);

/// What an event stream follows a job with: this process' events, and with
/// a shared store the job's row, for what other replicas do.
struct Follow {
    rx: broadcast::Receiver<JobEvent>,
    state: AppState,
    /// The last status and stored progress sent.
    status: JobStatus,
    progress: Option<(String, f64)>,
    poll: Option<tokio::time::Interval>,
}

impl Follow {
    /// The next event the job's row shows that was not sent yet: a new
    /// status first, then new progress. Nothing while this process runs the
    /// job (its own events say it all) or the store does not answer.
    async fn changes_in_store(&mut self, id: Uuid) -> Option<JobEvent> {
        if self.state.is_live(id) {
            return None;
        }
        let store = self.state.store.clone();
        let record = blocking(move || store.get(id)).await.ok()?.ok()??;
        if record.status != self.status {
            self.status = record.status;
            let error = record
                .error_code
                .clone()
                .map(|code| (code, record.error_message.clone().unwrap_or_default()));
            return Some(JobEvent {
                id,
                kind: EventKind::Status {
                    status: record.status,
                    error,
                },
            });
        }
        if record.status == JobStatus::Running && record.progress != self.progress {
            self.progress = record.progress.clone();
            let (stage, fraction) = record.progress?;
            return Some(JobEvent {
                id,
                kind: EventKind::Progress(ProgressView {
                    stage: Some(stage),
                    fraction,
                }),
            });
        }
        None
    }
}

async fn job_events(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let id = parse_id(&id)?;
    // Subscribe before reading the state, so no event between the two is lost.
    let rx = state.events.subscribe();
    let record = load_job(&state, &tenant, id).await?;
    let mut first = vec![record_status_event(&record)];
    // A job that is running but has not reported a stage yet has no
    // progress to show: a progress event always names its stage.
    if let Some(p) = progress_of(&state, &record).filter(|p| p.stage.is_some()) {
        first.push(to_sse(&JobEvent {
            id,
            kind: EventKind::Progress(p),
        }));
    }
    let follow = (!record.status.is_terminal()).then(|| Follow {
        rx,
        state: state.clone(),
        status: record.status,
        progress: record.progress.clone(),
        poll: state.store.is_shared().then(|| {
            let mut poll = tokio::time::interval(SHARED_EVENTS_POLL);
            poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            poll
        }),
    });
    let rest = stream::unfold(follow, move |follow| async move {
        let mut follow = follow?;
        loop {
            let polled = match follow.poll.as_mut() {
                Some(poll) => tokio::select! {
                    event = follow.rx.recv() => Err(event),
                    _ = poll.tick() => Ok(()),
                },
                None => Err(follow.rx.recv().await),
            };
            match polled {
                // A stopping server ends the streams of jobs other replicas
                // run, so that the graceful shutdown can finish.
                Ok(()) if follow.state.stopping() && !follow.state.is_live(id) => return None,
                Ok(()) => {
                    if let Some(event) = follow.changes_in_store(id).await {
                        let next = (!event.is_terminal()).then_some(follow);
                        return Some((to_sse(&event), next));
                    }
                }
                Err(Ok(event)) if event.id != id => continue,
                Err(Ok(event)) => {
                    // A job put back in the queue by a stopping server ends
                    // the stream too, so the graceful shutdown can finish.
                    let requeued = follow.state.stopping()
                        && matches!(
                            event.kind,
                            EventKind::Status {
                                status: JobStatus::Queued,
                                ..
                            }
                        );
                    if let EventKind::Status { status, .. } = &event.kind {
                        follow.status = *status;
                    }
                    let next = (!event.is_terminal() && !requeued).then_some(follow);
                    return Some((to_sse(&event), next));
                }
                Err(Err(broadcast::error::RecvError::Lagged(_))) => {
                    // Missed events: the store has the truth.
                    let store = follow.state.store.clone();
                    let record = blocking(move || store.get(id)).await.ok()?.ok()??;
                    if record.status.is_terminal() {
                        return Some((record_status_event(&record), None));
                    }
                }
                Err(Err(broadcast::error::RecvError::Closed)) => return None,
            }
        }
    });
    let events = stream::iter(first).chain(rest).map(Ok);
    Ok(Sse::new(events).keep_alive(KeepAlive::default()))
}

// ---------------------------------------------------------------- results

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MeshParams {
    format: Option<String>,
}

/// `?format=` wins; else the best `Accept` match; else VTU.
pub fn negotiate(format: Option<&str>, accept: Option<&str>) -> Result<VolumeFormat, ApiError> {
    if let Some(name) = format {
        return VolumeFormat::from_extension(name).ok_or_else(|| {
            ApiError::bad_request(
                "unknown_format",
                format!("`format` is one of vtu, vtk, msh, inp, feb, not `{name}`"),
            )
        });
    }
    let Some(accept) = accept.filter(|a| !a.trim().is_empty()) else {
        return Ok(VolumeFormat::Vtu);
    };
    let mut best: Option<(f64, VolumeFormat)> = None;
    for range in accept.split(',') {
        let mut parts = range.split(';');
        let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
        let q = parts
            .filter_map(|p| p.trim().strip_prefix("q="))
            .find_map(|q| q.parse::<f64>().ok())
            .unwrap_or(1.0);
        if q <= 0.0 {
            continue;
        }
        let candidate = match media.as_str() {
            "*/*" | "application/*" => Some(VolumeFormat::Vtu),
            other => VolumeFormat::from_media_type(other),
        };
        if let Some(f) = candidate {
            if best.is_none_or(|(bq, _)| q > bq) {
                best = Some((q, f));
            }
        }
    }
    best.map(|(_, f)| f).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_ACCEPTABLE,
            "not_acceptable",
            format!(
                "no acceptable format in `{accept}`; the mesh is served as {}",
                VolumeFormat::ALL.map(|f| f.media_type()).join(", ")
            ),
        )
    })
}

pub(super) fn not_succeeded(record: &JobRecord, what: &str) -> ApiError {
    let mut detail = format!(
        "job {} is {}; its {what} exists once it has succeeded",
        record.id,
        record.status.as_str()
    );
    if let Some(message) = &record.error_message {
        detail.push_str(&format!(" (it failed: {message})"));
    }
    ApiError::new(StatusCode::CONFLICT, "job_not_succeeded", detail)
}

/// Streams a result file in chunks.
/// A result file as the answer to `request`'s headers: tower-http's file
/// service gives `Range` (206, 416), `ETag` / `If-None-Match` (304) and
/// `Last-Modified`; the media type and file name are ours.
async fn file_response(
    path: std::path::PathBuf,
    content_type: &'static str,
    filename: Option<String>,
    request_headers: &HeaderMap,
) -> Result<Response, ApiError> {
    if !tokio::fs::try_exists(&path).await.unwrap_or(false) {
        return Err(ApiError::internal(format_args!(
            "result file {} of a finished job is missing",
            path.display()
        )));
    }
    let mut request = axum::http::Request::new(Body::empty());
    for name in [
        header::RANGE,
        header::IF_RANGE,
        header::IF_NONE_MATCH,
        header::IF_MATCH,
        header::IF_MODIFIED_SINCE,
        header::IF_UNMODIFIED_SINCE,
    ] {
        if let Some(value) = request_headers.get(&name) {
            request.headers_mut().insert(name, value.clone());
        }
    }
    let served = tower_http::services::ServeFile::new(&path)
        .oneshot(request)
        .await
        .map_err(|e| ApiError::internal(format_args!("{}: {e}", path.display())))?;
    let mut response = served.map(Body::new);
    let success = response.status().is_success();
    let headers = response.headers_mut();
    if success {
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
        if let Some(name) = filename {
            if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
                headers.insert(header::CONTENT_DISPOSITION, v);
            }
        }
    }
    headers.insert(header::VARY, HeaderValue::from_static("accept"));
    Ok(response)
}

async fn download_mesh(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
    params: Result<Query<MeshParams>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let Query(params) =
        params.map_err(|e| ApiError::bad_request("invalid_query", e.body_text()))?;
    let record = load_job(&state, &tenant, id).await?;
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok());
    let format = negotiate(params.format.as_deref(), accept)?;
    if record.status != JobStatus::Succeeded {
        return Err(not_succeeded(&record, "mesh"));
    }
    let path = state
        .data
        .result_of(&record)
        .join(format!("mesh.{}", format.name()));
    file_response(
        path,
        format.media_type(),
        Some(format!("{id}.{}", format.name())),
        &headers,
    )
    .await
}

async fn download_report(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let record = load_job(&state, &tenant, id).await?;
    // A run that ended but was refused (a repair leaving invalid cells)
    // keeps its report: it says what is wrong.
    let refused = record.status == JobStatus::Failed
        && tokio::fs::try_exists(state.data.result_of(&record).join("report.json"))
            .await
            .unwrap_or(false);
    if record.status != JobStatus::Succeeded && !refused {
        return Err(not_succeeded(&record, "report"));
    }
    file_response(
        state.data.result_of(&record).join("report.json"),
        "application/json",
        None,
        &headers,
    )
    .await
}

// ---------------------------------------------------------------- operations

/// The API description this server implements (the same file as `api/openapi.yaml`).
pub const OPENAPI: &str = include_str!("../../api/openapi.yaml");

async fn openapi() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/yaml"),
        )],
        OPENAPI,
    )
        .into_response()
}

async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

async fn readyz(State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    let store = state.store.clone();
    let ping = run_blocking(move || store.ping()).await?;
    let workers = state.config.worker_count();
    let alive = state.workers_alive();
    let not_ready = |detail: String| {
        ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", detail).with_retry_after(1)
    };
    if let Err(e) = ping {
        return Err(not_ready(format!("the job store does not answer: {e}")));
    }
    if state.stopping() {
        return Err(not_ready("the service is shutting down".into()));
    }
    if alive < workers {
        return Err(not_ready(format!(
            "{alive} of {workers} workers are running"
        )));
    }
    let root = state.data.root().to_path_buf();
    let min_free = state.config.min_free_space as u64;
    if let Err(why) = run_blocking(move || super::files::storage_ready(&root, min_free)).await? {
        return Err(not_ready(why));
    }
    let queue_depth = match state.store.is_shared() {
        true => queue_depth_in_store(&state)
            .await
            .map_err(|e| not_ready(format!("the job store does not answer: {}", e.detail)))?,
        false => state.queue_depth(),
    };
    Ok(Json(json!({
        "status": "ready",
        "workers": workers,
        "running": state.running(),
        "queue_depth": queue_depth,
        "queue_capacity": state.config.queue_capacity,
    })))
}

fn queued_in(counts: &[(JobStatus, u64)]) -> usize {
    counts
        .iter()
        .find(|(s, _)| *s == JobStatus::Queued)
        .map_or(0, |(_, n)| *n as usize)
}

/// The queued jobs of every replica (shared store).
async fn queue_depth_in_store(state: &AppState) -> Result<usize, ApiError> {
    let store = state.store.clone();
    let counts = run_blocking(move || store.counts())
        .await?
        .map_err(ApiError::from_store)?;
    Ok(queued_in(&counts))
}

async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let store = state.store.clone();
    let jobs_by_status = run_blocking(move || store.counts())
        .await?
        .map_err(ApiError::from_store)?;
    // A shared queue's depth is the store's, not this replica's count.
    let queue_depth = match state.store.is_shared() {
        true => queued_in(&jobs_by_status),
        false => state.queue_depth(),
    };
    let text = state.metrics.render(&Snapshot {
        jobs_by_status,
        queue_depth,
        queue_capacity: state.config.queue_capacity,
        running: state.running(),
        workers: state.config.worker_count(),
        resident_memory: super::metrics::resident_memory(),
    });
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// api/openapi.yaml as JSON values (the document the routes serve).
    fn openapi() -> serde_json::Value {
        serde_saphyr::from_str(OPENAPI).expect("api/openapi.yaml is YAML")
    }

    /// The string literals that follow each of `markers` in `source`.
    fn literals_after(source: &str, markers: &[&str]) -> BTreeSet<String> {
        let mut found = BTreeSet::new();
        for marker in markers {
            for (at, _) in source.match_indices(marker) {
                let rest = source[at + marker.len()..].trim_start();
                if let Some(quoted) = rest.strip_prefix('"') {
                    let end = quoted.find('"').unwrap_or(0);
                    found.insert(quoted[..end].to_string());
                }
            }
        }
        found
    }

    #[test]
    fn every_error_code_the_service_gives_is_in_the_openapi_list() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let doc = openapi();
        let listed: BTreeSet<String> = doc["components"]["schemas"]["Problem"]["properties"]
            ["code"]["enum"]
            .as_array()
            .expect("the Problem code enum")
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
        let mut given = BTreeSet::new();
        let mut files = Vec::new();
        let mut dirs = vec![root.join("src/service")];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.extension().is_some_and(|e| e == "rs") {
                    files.push(path);
                }
            }
        }
        for path in files {
            let source = std::fs::read_to_string(&path).unwrap();
            // Only the code, not its tests (which build errors of their own).
            let source = source.split("#[cfg(test)]").next().unwrap();
            let codes = literals_after(
                source,
                &[
                    "unprocessable(",
                    "bad_request(",
                    "InputError::new(",
                    "code: \"",
                    "error_code = '",
                ],
            );
            given.extend(codes);
            for (at, _) in source.match_indices("ApiError::new(") {
                let call = &source[at..];
                // ApiError::new(StatusCode::X, "code", ...)
                if let Some(comma) = call.find(',') {
                    let rest = call[comma + 1..].trim_start();
                    if let Some(quoted) = rest.strip_prefix('"') {
                        given.insert(quoted[..quoted.find('"').unwrap()].to_string());
                    }
                }
            }
        }
        let pipeline = std::fs::read_to_string(root.join("src/pipeline/mod.rs")).unwrap();
        let codes = pipeline
            .split("fn code(&self)")
            .nth(1)
            .expect("PipelineError::code");
        given.extend(literals_after(
            &codes[..codes.find("\n    }").unwrap()],
            &["=> "],
        ));
        given.retain(|code| !code.is_empty());
        assert!(given.len() > 30, "the scan finds the codes: {given:?}");
        let missing: Vec<_> = given.difference(&listed).collect();
        assert!(
            missing.is_empty(),
            "codes missing from api/openapi.yaml: {missing:?}"
        );
    }

    #[test]
    fn the_openapi_bounds_are_the_limits_the_code_enforces() {
        let doc = openapi();
        let schemas = &doc["components"]["schemas"];
        let fit = &schemas["FitOptions"]["properties"];
        let options = &schemas["MeshOptions"]["properties"];
        let multipart = &doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
            ["multipart/form-data"]["schema"]["properties"];
        let list = doc["paths"]["/v1/jobs"]["get"]["parameters"]
            .as_array()
            .expect("the job list's parameters")
            .iter()
            .find(|p| p["name"] == "limit")
            .expect("the limit parameter")["schema"]
            .clone();
        let bounds = [
            (
                "MeshSubmission.rois maxItems",
                &schemas["MeshSubmission"]["properties"]["rois"]["maxItems"],
                crate::pipeline::MAX_ROIS,
            ),
            (
                "MeshSubmission.roi maxItems",
                &schemas["MeshSubmission"]["properties"]["roi"]["maxItems"],
                crate::pipeline::MAX_ROIS,
            ),
            (
                "multipart roi maxItems",
                &multipart["roi"]["maxItems"],
                crate::pipeline::MAX_ROIS,
            ),
            (
                "FitOptions.max_steps",
                &fit["max_steps"]["maximum"],
                crate::fit::MAX_STEPS,
            ),
            (
                "FitOptions.relaxation_rings",
                &fit["relaxation_rings"]["maximum"],
                crate::fit::MAX_RELAXATION_RINGS,
            ),
            (
                "FitOptions.damping_rings",
                &fit["damping_rings"]["maximum"],
                crate::fit::MAX_DAMPING_RINGS,
            ),
            (
                "FitOptions.max_quality_sweeps",
                &fit["max_quality_sweeps"]["maximum"],
                crate::fit::MAX_QUALITY_SWEEPS,
            ),
            (
                "MeshOptions.background_level",
                &options["background_level"]["maximum"],
                crate::pipeline::MAX_BACKGROUND_LEVEL as usize,
            ),
            (
                "LabelOptions.smoothing_steps maximum",
                &schemas["LabelOptions"]["properties"]["smoothing_steps"]["maximum"],
                crate::pipeline::labels::MAX_SMOOTHING_STEPS,
            ),
            (
                "LabelOptions.smoothing_steps default",
                &schemas["LabelOptions"]["properties"]["smoothing_steps"]["default"],
                crate::pipeline::labels::ExtractOptions::default().smoothing_steps,
            ),
            ("list limit maximum", &list["maximum"], MAX_PAGE),
            ("list limit default", &list["default"], DEFAULT_PAGE),
        ];
        for (what, spec, code) in bounds {
            assert_eq!(
                spec.as_u64(),
                Some(code as u64),
                "{what}: spec {spec}, code {code}"
            );
        }
        let capture = &fit["capture_tolerance"]["exclusiveMaximum"];
        assert_eq!(
            capture.as_f64(),
            Some(crate::fit::MAX_CAPTURE_TOLERANCE),
            "FitOptions.capture_tolerance: spec {capture}"
        );
        assert_eq!(
            fit["max_steps"]["minimum"].as_u64(),
            Some(1),
            "FitOptions.max_steps minimum"
        );
    }

    #[test]
    fn the_openapi_fitting_options_have_the_code_s_fields_and_defaults() {
        let doc = openapi();
        let schema = &doc["components"]["schemas"]["FitOptions"]["properties"];
        let defaults = serde_json::to_value(crate::fit::FitOptions::default()).unwrap();
        let fields = defaults.as_object().unwrap();
        let documented: BTreeSet<String> = schema
            .as_object()
            .expect("FitOptions properties")
            .keys()
            .cloned()
            .collect();
        assert_eq!(
            documented,
            fields.keys().cloned().collect::<BTreeSet<_>>(),
            "FitOptions fields"
        );
        for (name, value) in fields {
            let spec = &schema[name.as_str()]["default"];
            let same = match (spec.as_f64(), value.as_f64()) {
                (Some(a), Some(b)) => a == b,
                _ => spec == value,
            };
            assert!(same, "FitOptions.{name}: spec {spec}, code {value}");
        }
        let strategies: Vec<String> = schema["strategy"]["enum"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
        let names: Vec<String> = crate::fit::FitStrategy::ALL
            .iter()
            .map(|s| s.name().to_string())
            .collect();
        assert_eq!(
            strategies.iter().collect::<BTreeSet<_>>(),
            names.iter().collect::<BTreeSet<_>>()
        );
        let mesh = &doc["components"]["schemas"]["MeshOptions"]["properties"];
        let options = serde_json::to_value(crate::pipeline::MeshOptions::default()).unwrap();
        for name in options.as_object().unwrap().keys() {
            assert!(
                mesh[name.as_str()].is_object(),
                "MeshOptions.{name} documented"
            );
        }
    }

    #[test]
    fn the_openapi_document_lists_exactly_the_served_routes() {
        let doc = openapi();
        assert_eq!(
            doc["openapi"].as_str().map(|v| v.starts_with("3.1")),
            Some(true),
            "OpenAPI 3.1"
        );
        let mut documented = BTreeSet::new();
        for (path, item) in doc["paths"].as_object().expect("paths") {
            let path = path.to_string();
            for (method, operation) in item.as_object().expect("path item") {
                let method = method.to_ascii_uppercase();
                if ["GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"]
                    .contains(&method.as_str())
                {
                    assert!(
                        operation["responses"].is_object(),
                        "{method} {path} documents its responses"
                    );
                    assert!(
                        operation["operationId"].is_string(),
                        "{method} {path} has an operationId"
                    );
                    documented.insert((method, path.clone()));
                }
            }
        }
        let served: BTreeSet<(String, String)> = route_list()
            .into_iter()
            .map(|(m, p)| (m.as_str().to_string(), p.to_string()))
            .collect();
        let undocumented: Vec<_> = served.difference(&documented).collect();
        let unserved: Vec<_> = documented.difference(&served).collect();
        assert!(
            undocumented.is_empty(),
            "served but not in api/openapi.yaml: {undocumented:?}"
        );
        assert!(
            unserved.is_empty(),
            "in api/openapi.yaml but not served: {unserved:?}"
        );
        // Every problem code the handlers use is listed in the spec's enum.
        let codes: BTreeSet<String> = doc["components"]["schemas"]["Problem"]["properties"]["code"]
            ["enum"]
            .as_array()
            .expect("Problem.code enum")
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
        for code in [
            "not_found",
            "job_not_succeeded",
            "payload_too_large",
            "queue_full",
            "unauthorized",
            "invalid_surface",
            "node_budget_out_of_range",
            "roi_outside_domain",
            "timeout",
            "internal_error",
        ] {
            assert!(codes.contains(code), "code {code} is documented");
        }
    }

    #[test]
    fn the_format_parameter_wins_then_the_best_accept_match() {
        assert_eq!(
            negotiate(Some("msh"), Some("application/vnd.abaqus.inp")).unwrap(),
            VolumeFormat::Msh
        );
        assert_eq!(negotiate(None, None).unwrap(), VolumeFormat::Vtu);
        assert_eq!(negotiate(None, Some("*/*")).unwrap(), VolumeFormat::Vtu);
        assert_eq!(
            negotiate(
                None,
                Some("application/vnd.vtk.legacy;q=0.5, application/vnd.gmsh.msh")
            )
            .unwrap(),
            VolumeFormat::Msh
        );
        assert_eq!(
            negotiate(None, Some("text/html")).unwrap_err().status,
            StatusCode::NOT_ACCEPTABLE
        );
        assert_eq!(
            negotiate(Some("stl"), None).unwrap_err().code,
            "unknown_format"
        );
    }

    #[test]
    fn the_openapi_download_lists_every_format_and_media_type() {
        let doc = openapi();
        let get = &doc["paths"]["/v1/jobs/{id}/mesh"]["get"];
        let listed: Vec<&str> = get["parameters"][0]["schema"]["enum"]
            .as_array()
            .expect("the format enum")
            .iter()
            .filter_map(|v| v.as_str())
            .collect();
        let ours: Vec<&str> = VolumeFormat::ALL.iter().map(|f| f.name()).collect();
        assert_eq!(listed, ours);
        let media = get["responses"]["200"]["content"]
            .as_object()
            .expect("the download's media types");
        for format in VolumeFormat::ALL {
            assert!(
                media.contains_key(format.media_type()),
                "{}",
                format.media_type()
            );
        }
    }
}

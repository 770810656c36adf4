//! The pages a browser opens (issue 20): the front page (`GET /`: the
//! tenant's recent jobs and a form to submit one), the job page
//! (`GET /v1/jobs/{id}/view`: live status, the summary, the scaled
//! Jacobian's histogram, downloads and a 3D view) and the compact preview
//! the 3D view draws (`GET /v1/jobs/{id}/preview`, [`crate::io::preview`]).
//!
//! Everything is served from the binary: hospital networks are often
//! closed, so no CDN; the script is plain JavaScript and WebGL, no library.
//! The pages hold no data themselves: they fetch it from the API with the
//! caller's token (front page) or the job link's capability (job page, see
//! [`super::view`]), so the HTML is the same for every job and tenant.

use super::auth::Tenant;
use super::error::ApiError;
use super::routes::{load_job, not_succeeded, parse_id, run_blocking, AppState};
use super::store::JobStatus;
use crate::io::preview::{cell_quality, preview_from, Clip, PreviewBase};
use crate::io::VolumeFormat;
use crate::mesh::VolumeMesh;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use serde::Deserialize;
use std::sync::{Arc, Mutex};
use uuid::Uuid;

const INDEX_HTML: &str = include_str!("index.html");
const JOB_HTML: &str = include_str!("job.html");

/// (file name, media type, contents) of every script and style sheet.
const ASSETS: &[(&str, &str, &str)] = &[
    (
        "app.css",
        "text/css; charset=utf-8",
        include_str!("app.css"),
    ),
    (
        "index.js",
        "text/javascript; charset=utf-8",
        include_str!("index.js"),
    ),
    (
        "job.js",
        "text/javascript; charset=utf-8",
        include_str!("job.js"),
    ),
    (
        "viewer.js",
        "text/javascript; charset=utf-8",
        include_str!("viewer.js"),
    ),
];

/// Scripts and styles from this server only, nothing inline, no framing,
/// and no Referer: a job page's URL carries its capability.
const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'";

fn page(html: &'static str) -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/html; charset=utf-8"),
            ),
            (
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(CONTENT_SECURITY_POLICY),
            ),
            (
                header::REFERRER_POLICY,
                HeaderValue::from_static("no-referrer"),
            ),
            (
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            ),
            (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        ],
        html,
    )
        .into_response()
}

/// `GET /`: the front page. It needs no auth to load (it holds no data);
/// its script asks for a token when the API answers 401.
pub async fn index() -> Response {
    page(INDEX_HTML)
}

/// `GET /assets/{file}`.
pub async fn asset(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|(file, _, _)| *file == name) {
        Some((_, media_type, body)) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static(media_type)),
                // Revalidated each time: a new release's script is never mixed with an old page.
                (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
                (
                    header::X_CONTENT_TYPE_OPTIONS,
                    HeaderValue::from_static("nosniff"),
                ),
            ],
            *body,
        )
            .into_response(),
        None => ApiError::not_found("asset").into_response(),
    }
}

/// `GET /v1/jobs/{id}/view`: the job page, for the job's tenant only (another
/// tenant's job, like a missing one, is 404).
pub async fn job_page(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    load_job(&state, &tenant, parse_id(&id)?).await?;
    Ok(page(JOB_HTML))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreviewParams {
    clip: Option<String>,
}

/// A stored mesh as the preview cuts it, and what every preview of it shares.
type PreviewMesh = Arc<(VolumeMesh, PreviewBase)>;

/// The last mesh a preview was made from, with its cells' quality and
/// boundary: moving the clip plane asks for the same mesh again and again,
/// and reading a 1M-cell VTU and finding its boundary cost far more than
/// cutting it.
///
/// One preview is built at a time (`building`): a second request for the
/// same mesh waits and finds it cached, and requests for many meshes at once
/// cost one mesh's memory at a time, not one each.
#[derive(Default)]
pub struct PreviewCache {
    last: Mutex<Option<(Uuid, PreviewMesh)>>,
    building: tokio::sync::Mutex<()>,
}

impl PreviewCache {
    /// Lets a deleted job's mesh go.
    pub fn forget(&self, id: Uuid) {
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        if last.as_ref().is_some_and(|(cached, _)| *cached == id) {
            *last = None;
        }
    }

    fn get(&self, id: Uuid) -> Option<PreviewMesh> {
        let last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        last.as_ref()
            .filter(|(cached, _)| *cached == id)
            .map(|(_, mesh)| mesh.clone())
    }

    fn put(&self, id: Uuid, mesh: PreviewMesh) {
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some((id, mesh));
    }
}

/// `GET /v1/jobs/{id}/preview[?clip=x:0.5]`: see [`crate::io::preview`].
pub async fn job_preview(
    State(state): State<AppState>,
    Extension(tenant): Extension<Tenant>,
    Path(id): Path<String>,
    params: Result<Query<PreviewParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(params) =
        params.map_err(|e| ApiError::bad_request("invalid_query", e.body_text()))?;
    let clip = params
        .clip
        .as_deref()
        .map(Clip::parse)
        .transpose()
        .map_err(|e| ApiError::bad_request("invalid_query", e))?;
    let id = parse_id(&id)?;
    let record = load_job(&state, &tenant, id).await?;
    if record.status != JobStatus::Succeeded {
        return Err(not_succeeded(&record, "preview"));
    }
    let path = state
        .data
        .result_of(&record)
        .join(format!("mesh.{}", VolumeFormat::Vtu.extension()));
    let _one_at_a_time = match state.previews.get(id) {
        Some(_) => None,
        None => Some(state.previews.building.lock().await),
    };
    let shared = state.clone();
    let bytes = run_blocking(move || -> Result<Vec<u8>, ApiError> {
        let mesh = match shared.previews.get(id) {
            Some(mesh) => mesh,
            None => {
                let bytes = std::fs::read(&path).map_err(|e| {
                    ApiError::internal(format!("cannot read {}: {e}", path.display()))
                })?;
                let mesh = crate::io::read_volume(&bytes, VolumeFormat::Vtu).map_err(|e| {
                    ApiError::internal(format!(
                        "the stored mesh {} does not read: {e}",
                        path.display()
                    ))
                })?;
                let base = PreviewBase::new(&mesh, cell_quality(&mesh));
                let mesh = Arc::new((mesh, base));
                shared.previews.put(id, mesh.clone());
                mesh
            }
        };
        Ok(preview_from(&mesh.1, &mesh.0, clip))
    })
    .await??;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/octet-stream"),
        )],
        bytes,
    )
        .into_response())
}

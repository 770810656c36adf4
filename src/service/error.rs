//! Errors as RFC 9457 problem details (`application/problem+json`).
//!
//! Every error a client sees carries a stable machine-readable `code` (the
//! last segment of `type` as well) and a human `detail`. Codes are listed in
//! `api/openapi.yaml` and the README; clients may branch on them.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::borrow::Cow;

pub const PROBLEM_JSON: &str = "application/problem+json";

/// An error answer: status, stable code, message, and optional extras.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: Cow<'static, str>,
    pub detail: String,
    /// The rare parts, boxed to keep `Result<_, ApiError>` small.
    pub extras: Option<Box<Extras>>,
}

#[derive(Debug, Clone, Default)]
pub struct Extras {
    /// Seconds for a `Retry-After` header (429, 503).
    pub retry_after: Option<u64>,
    /// The id under which a 500 was logged.
    pub error_id: Option<String>,
    /// An extra header such as `WWW-Authenticate`.
    pub header: Option<(header::HeaderName, HeaderValue)>,
}

#[derive(Serialize)]
struct ProblemBody<'a> {
    #[serde(rename = "type")]
    kind: String,
    title: &'a str,
    status: u16,
    detail: &'a str,
    code: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    error_id: Option<&'a str>,
}

impl ApiError {
    pub fn new(
        status: StatusCode,
        code: impl Into<Cow<'static, str>>,
        detail: impl Into<String>,
    ) -> ApiError {
        ApiError {
            status,
            code: code.into(),
            detail: detail.into(),
            extras: None,
        }
    }

    /// 422 with the validator's message.
    pub fn unprocessable(
        code: impl Into<Cow<'static, str>>,
        detail: impl Into<String>,
    ) -> ApiError {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, code, detail)
    }

    pub fn bad_request(code: impl Into<Cow<'static, str>>, detail: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, code, detail)
    }

    pub fn not_found(what: &str) -> ApiError {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no {what} with this id"),
        )
    }

    pub fn too_large(limit: usize) -> ApiError {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!("the request body exceeds the limit of {limit} bytes (--max-upload-bytes)"),
        )
    }

    /// A 500 whose cause is logged under a fresh id that the client gets.
    pub fn internal(cause: impl std::fmt::Display) -> ApiError {
        let error_id = uuid::Uuid::new_v4().to_string();
        tracing::error!(error_id = %error_id, "internal error: {cause}");
        let mut error = ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal_error",
            format!("an internal error occurred; it was logged with error id {error_id}"),
        );
        error.extras_mut().error_id = Some(error_id);
        error
    }

    fn extras_mut(&mut self) -> &mut Extras {
        self.extras.get_or_insert_with(Default::default)
    }

    pub fn with_retry_after(mut self, seconds: u64) -> ApiError {
        self.extras_mut().retry_after = Some(seconds);
        self
    }

    pub fn with_header(mut self, name: header::HeaderName, value: HeaderValue) -> ApiError {
        self.extras_mut().header = Some((name, value));
        self
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}: {}", self.status.as_u16(), self.code, self.detail)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let extras = self.extras.map(|e| *e).unwrap_or_default();
        let body = ProblemBody {
            kind: format!("urn:roimesh:problem:{}", self.code),
            title: self.status.canonical_reason().unwrap_or("Error"),
            status: self.status.as_u16(),
            detail: &self.detail,
            code: &self.code,
            error_id: extras.error_id.as_deref(),
        };
        let json = serde_json::to_vec(&body).unwrap_or_else(|_| b"{}".to_vec());
        let mut response = (self.status, json).into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if let Some(seconds) = extras.retry_after {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(seconds));
        }
        if let Some((name, value)) = extras.header {
            headers.insert(name, value);
        }
        response
    }
}

/// What the panic-catching layer answers: a 500 problem whose id is in the log.
pub fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let message = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("(no message)");
    ApiError::internal(format_args!("a request handler panicked: {message}")).into_response()
}

impl ApiError {
    /// An I/O error of the data directory as the client should see it: no
    /// room is a 507 `storage_full`, a read-only disk a 503
    /// `storage_read_only` (both with `Retry-After`: nothing was lost, the
    /// same request can succeed later); anything else an internal error.
    pub fn storage(what: &str, e: &std::io::Error) -> ApiError {
        if super::files::is_storage_full(e) {
            tracing::error!("{what}: {e}");
            ApiError::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "storage_full",
                "the server's disk is full; nothing was stored, retry later",
            )
            .with_retry_after(30)
        } else if super::files::is_read_only(e) {
            tracing::error!("{what}: {e}");
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "storage_read_only",
                "the server's disk is read-only; nothing was stored, retry later",
            )
            .with_retry_after(30)
        } else {
            ApiError::internal(format_args!("{what}: {e}"))
        }
    }
}

impl ApiError {
    /// A store error as the client sees it: a full disk under the database
    /// is a 507 `storage_full` like a full data directory.
    pub fn from_store(e: super::store::StoreError) -> ApiError {
        if e.is_unavailable() {
            // Nothing was accepted or changed: the client may simply retry.
            tracing::warn!("{e}");
            return ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "store_unavailable",
                "the job database cannot be reached; nothing was changed, retry later",
            )
            .with_retry_after(2);
        }
        if let super::store::StoreError::Sqlite(rusqlite::Error::SqliteFailure(failure, _)) = &e {
            if failure.code == rusqlite::ErrorCode::DiskFull {
                return ApiError::storage(
                    "the job database cannot grow",
                    &std::io::Error::from_raw_os_error(libc::ENOSPC),
                );
            }
        }
        ApiError::internal(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    #[tokio::test]
    async fn a_panicking_handler_becomes_a_500_problem_with_an_error_id() {
        async fn boom() -> &'static str {
            panic!("the handler fell over")
        }
        let app = axum::Router::new()
            .route("/boom", axum::routing::get(boom))
            .layer(tower_http::catch_panic::CatchPanicLayer::custom(
                panic_response,
            ));
        let response = app
            .oneshot(Request::get("/boom").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(response.headers()[header::CONTENT_TYPE], PROBLEM_JSON);
        let body = axum::body::to_bytes(response.into_body(), 4096)
            .await
            .unwrap();
        let problem: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(problem["code"], "internal_error");
        let id = problem["error_id"].as_str().unwrap();
        assert!(uuid::Uuid::parse_str(id).is_ok());
        assert!(problem["detail"].as_str().unwrap().contains(id));
        assert!(
            !problem["detail"].as_str().unwrap().contains("fell over"),
            "the cause stays in the log"
        );
    }
}

//! Optional bearer-token authentication. Each token names a tenant; a tenant
//! sees only its own jobs. Without tokens configured every request is the
//! tenant [`ANONYMOUS_TENANT`].

use super::error::ApiError;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use std::path::Path;

pub const ANONYMOUS_TENANT: &str = "default";

/// The tenant a request acts for (an extension set by the auth middleware).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tenant(pub String);

/// Token → tenant. Empty means authentication is off.
#[derive(Clone, Debug, Default)]
pub struct Tokens {
    entries: Vec<(Vec<u8>, String)>,
}

impl Tokens {
    /// Parses `token:tenant` entries separated by commas or new lines; `#` starts a comment.
    pub fn parse(text: &str, origin: &str) -> Result<Tokens, String> {
        let mut entries = Vec::new();
        for (line_no, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("");
            for entry in line.split(',').map(str::trim).filter(|e| !e.is_empty()) {
                let (token, tenant) = entry.split_once(':').ok_or_else(|| {
                    format!(
                        "{origin} line {}: `{entry}` is not `token:tenant`",
                        line_no + 1
                    )
                })?;
                let (token, tenant) = (token.trim(), tenant.trim());
                if token.len() < 8 || tenant.is_empty() {
                    return Err(format!(
                        "{origin} line {}: a token needs at least 8 characters and a tenant name",
                        line_no + 1
                    ));
                }
                entries.push((token.as_bytes().to_vec(), tenant.to_string()));
            }
        }
        Ok(Tokens { entries })
    }

    /// The tokens of the config file and of ROIMESH_TOKENS together.
    pub fn load(file: Option<&Path>, env: Option<&str>) -> Result<Tokens, String> {
        let mut tokens = Tokens::default();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("cannot read the tokens file {}: {e}", path.display()))?;
            tokens
                .entries
                .extend(Tokens::parse(&text, &path.display().to_string())?.entries);
        }
        if let Some(text) = env {
            let parsed = Tokens::parse(text, "ROIMESH_TOKENS")?;
            // Set but empty is a mistake (a template left unfilled), not "no
            // auth": starting open would expose every tenant's jobs.
            if parsed.entries.is_empty() {
                return Err("ROIMESH_TOKENS is set but holds no `token:tenant` entry; unset it to run without authentication".to_string());
            }
            tokens.entries.extend(parsed.entries);
        }
        if let Some(path) = file {
            if tokens.entries.is_empty() {
                return Err(format!(
                    "the tokens file {} holds no `token:tenant` entry",
                    path.display()
                ));
            }
        }
        // One token naming two tenants would let the first listed win
        // silently: the other tenant's client would act as the first.
        let mut seen: std::collections::HashMap<&[u8], &str> = Default::default();
        for (token, tenant) in &tokens.entries {
            if let Some(first) = seen.insert(token, tenant) {
                if first != tenant {
                    return Err(format!(
                        "a token is listed for two tenants, `{first}` and `{tenant}`; each token must name one tenant"
                    ));
                }
            }
        }
        Ok(tokens)
    }

    pub fn enabled(&self) -> bool {
        !self.entries.is_empty()
    }

    /// How many distinct tenants the tokens name.
    pub fn tenant_count(&self) -> usize {
        let tenants: std::collections::HashSet<&str> =
            self.entries.iter().map(|(_, t)| t.as_str()).collect();
        tenants.len()
    }

    /// The tenant of a request, or 401.
    pub fn authenticate(&self, headers: &HeaderMap) -> Result<Tenant, ApiError> {
        if !self.enabled() {
            return Ok(Tenant(ANONYMOUS_TENANT.to_string()));
        }
        let unauthorized = |detail: &str| {
            ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", detail).with_header(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"roimesh\""),
            )
        };
        let value = headers
            .get(header::AUTHORIZATION)
            .ok_or_else(|| unauthorized("this service needs `Authorization: Bearer <token>`"))?;
        let token = value
            .to_str()
            .ok()
            .and_then(|v| {
                // RFC 9110 §11.1: the scheme is case-insensitive.
                let (scheme, rest) = v.split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then_some(rest)
            })
            .map(str::trim)
            .ok_or_else(|| unauthorized("the Authorization header must be `Bearer <token>`"))?;
        // Compare against every token in constant time so timing tells nothing.
        let mut found = None;
        for (known, tenant) in &self.entries {
            if constant_time_eq(known, token.as_bytes()) && found.is_none() {
                found = Some(tenant);
            }
        }
        found
            .map(|t| Tenant(t.clone()))
            .ok_or_else(|| unauthorized("the bearer token is not valid"))
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_map_to_tenants_and_anything_else_is_refused() {
        let tokens = Tokens::parse(
            "# staff\nsecret-aaaa:radiology\nsecret-bbbb:surgery, secret-cccc:radiology",
            "test",
        )
        .unwrap();
        let mut headers = HeaderMap::new();
        assert_eq!(
            tokens.authenticate(&headers).unwrap_err().status,
            StatusCode::UNAUTHORIZED
        );
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer secret-bbbb"),
        );
        assert_eq!(
            tokens.authenticate(&headers).unwrap(),
            Tenant("surgery".into())
        );
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer secret-bbbc"),
        );
        assert_eq!(
            tokens.authenticate(&headers).unwrap_err().code,
            "unauthorized"
        );
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Basic secret-bbbb"),
        );
        assert!(tokens.authenticate(&headers).is_err());
        assert!(Tokens::parse("short:x", "t").is_err());
        assert!(Tokens::parse("no-colon-here", "t").is_err());
        assert!(!Tokens::default().enabled());
        assert_eq!(
            Tokens::default().authenticate(&HeaderMap::new()).unwrap().0,
            ANONYMOUS_TENANT
        );
    }

    #[test]
    fn the_scheme_is_case_insensitive_and_the_token_is_not() {
        let tokens = Tokens::parse("secret-aaaa:radiology", "test").unwrap();
        for scheme in ["Bearer", "bearer", "BEARER", "bEaReR"] {
            let mut headers = HeaderMap::new();
            headers.insert(
                header::AUTHORIZATION,
                HeaderValue::from_str(&format!("{scheme} secret-aaaa")).unwrap(),
            );
            assert_eq!(tokens.authenticate(&headers).unwrap().0, "radiology");
        }
        let mut headers = HeaderMap::new();
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer SECRET-AAAA"),
        );
        assert!(tokens.authenticate(&headers).is_err());
    }

    #[test]
    fn an_ambiguous_or_empty_token_list_stops_the_start_up() {
        let twice =
            Tokens::load(None, Some("secret-aaaa:radiology,secret-aaaa:surgery")).unwrap_err();
        assert!(
            twice.contains("two tenants")
                && twice.contains("radiology")
                && twice.contains("surgery"),
            "{twice}"
        );
        // The same token twice for one tenant is only redundant.
        assert!(Tokens::load(None, Some("secret-aaaa:radiology\nsecret-aaaa:radiology")).is_ok());
        for empty in ["", "  ", "# nothing yet"] {
            let e = Tokens::load(None, Some(empty)).unwrap_err();
            assert!(e.contains("ROIMESH_TOKENS is set but holds no"), "{e}");
        }
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("tokens");
        std::fs::write(&file, "# to be filled\n").unwrap();
        let e = Tokens::load(Some(&file), None).unwrap_err();
        assert!(e.contains("holds no"), "{e}");
    }
}

//! Signed job-page links (issue 20). A browser following a link cannot send
//! `Authorization: Bearer`, and a token in a URL would end in histories,
//! proxies' logs and Referer headers, where it would open every job of its
//! tenant for as long as it lives. So the job's JSON carries instead a
//! capability for that one job: `exp.tenant.signature`, where the signature
//! is HMAC-SHA-256 (RFC 2104) over the job id, the tenant and the expiry
//! under a server key. It opens the job's read-only routes (the page, its
//! event stream, report, preview and mesh downloads) until it expires, and
//! nothing else: not another job, not a list, not a submission or a delete.

use super::auth::Tenant;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use base64::Engine;
use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};
use std::time::Duration;
use uuid::Uuid;

/// The query parameter that carries a job link's capability.
pub const ACCESS_PARAM: &str = "access";

/// Marks a request that came in by a job link (a request extension), with
/// the capability it presented: what it answers links to is that same
/// capability, never a fresh one, so a link cannot renew itself.
#[derive(Clone, Debug)]
pub struct ViaLink(pub String);

/// Why a capability does not open a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AccessError {
    /// Not a capability of this server for this job (forged, altered, for
    /// another job, or signed under another key): answered as the job not
    /// existing, so a guess learns nothing.
    Invalid,
    /// Genuine but past its expiry: the client should fetch a fresh link.
    Expired,
}

/// The key job links are signed with, and how long a link lives.
#[derive(Clone)]
pub struct ViewKeys {
    key: [u8; 32],
    ttl: Duration,
}

impl std::fmt::Debug for ViewKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewKeys")
            .field("ttl", &self.ttl)
            .finish_non_exhaustive()
    }
}

impl ViewKeys {
    /// Keys from a configured secret (any length; replicas that share it
    /// accept each other's links), else a random key for this process: its
    /// links then stop opening when it restarts.
    pub fn new(secret: Option<&str>, ttl: Duration) -> ViewKeys {
        let key = match secret {
            Some(secret) => Sha256::digest(secret.as_bytes()).into(),
            None => {
                let mut key = [0u8; 32];
                key[..16].copy_from_slice(Uuid::new_v4().as_bytes());
                key[16..].copy_from_slice(Uuid::new_v4().as_bytes());
                key
            }
        };
        ViewKeys { key, ttl }
    }

    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    fn mac(&self, id: Uuid, tenant: &str, expires_ms: i64) -> Hmac<Sha256> {
        let mut mac =
            Hmac::<Sha256>::new_from_slice(&self.key).expect("HMAC takes a key of any length");
        // Length-prefixed fields: no two (tenant, expiry) pairs sign the same bytes.
        mac.update(b"roimesh job link v1\0");
        mac.update(id.as_bytes());
        mac.update(&(tenant.len() as u64).to_be_bytes());
        mac.update(tenant.as_bytes());
        mac.update(&expires_ms.to_be_bytes());
        mac
    }

    /// A capability for job `id` of `tenant`, valid for the TTL from `now_ms`.
    pub fn sign(&self, id: Uuid, tenant: &str, now_ms: i64) -> String {
        let expires_ms = now_ms.saturating_add(self.ttl.as_millis() as i64);
        let signature = self.mac(id, tenant, expires_ms).finalize().into_bytes();
        format!(
            "{expires_ms}.{}.{}",
            URL_SAFE_NO_PAD.encode(tenant.as_bytes()),
            URL_SAFE_NO_PAD.encode(signature)
        )
    }

    /// The tenant a capability opens job `id` for.
    pub fn verify(&self, capability: &str, id: Uuid, now_ms: i64) -> Result<Tenant, AccessError> {
        let mut parts = capability.splitn(3, '.');
        let (Some(expires), Some(tenant), Some(signature)) =
            (parts.next(), parts.next(), parts.next())
        else {
            return Err(AccessError::Invalid);
        };
        let expires_ms: i64 = expires.parse().map_err(|_| AccessError::Invalid)?;
        let tenant = URL_SAFE_NO_PAD
            .decode(tenant)
            .ok()
            .and_then(|t| String::from_utf8(t).ok())
            .ok_or(AccessError::Invalid)?;
        let signature = URL_SAFE_NO_PAD
            .decode(signature)
            .map_err(|_| AccessError::Invalid)?;
        // verify_slice compares in constant time.
        self.mac(id, &tenant, expires_ms)
            .verify_slice(&signature)
            .map_err(|_| AccessError::Invalid)?;
        if now_ms > expires_ms {
            return Err(AccessError::Expired);
        }
        Ok(Tenant(tenant))
    }
}

/// Whether a capability may open this request: a GET (or HEAD) of one of
/// the job's read-only routes; returns the job id of the path.
pub fn opens(method: &axum::http::Method, path: &str) -> Option<Uuid> {
    if method != axum::http::Method::GET && method != axum::http::Method::HEAD {
        return None;
    }
    let rest = path.strip_prefix("/v1/jobs/")?;
    let (id, tail) = rest.split_once('/').unwrap_or((rest, ""));
    if !matches!(tail, "" | "view" | "events" | "report" | "mesh" | "preview") {
        return None;
    }
    Uuid::parse_str(id).ok()
}

/// The query string without the capability (the routes' own query
/// parsers refuse parameters they do not know).
pub fn strip_access(query: &str) -> (Option<String>, String) {
    let mut access = None;
    let kept: Vec<&str> = query
        .split('&')
        .filter(|pair| {
            let (name, value) = pair.split_once('=').unwrap_or((pair, ""));
            if name == ACCESS_PARAM {
                // Percent-decoding is not needed: the capability's alphabet
                // (digits, `.`, base64url) is unreserved.
                access = Some(value.to_string());
                false
            } else {
                !pair.is_empty()
            }
        })
        .collect();
    (access, kept.join("&"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::Method;

    #[test]
    fn a_link_opens_its_job_for_its_tenant_until_it_expires() {
        let keys = ViewKeys::new(Some("a secret"), Duration::from_secs(3600));
        let (id, other) = (Uuid::new_v4(), Uuid::new_v4());
        let link = keys.sign(id, "radiology", 1_000);
        assert_eq!(
            keys.verify(&link, id, 1_000 + 3_600_000).unwrap(),
            Tenant("radiology".into())
        );
        assert_eq!(
            keys.verify(&link, id, 1_001 + 3_600_000),
            Err(AccessError::Expired)
        );
        assert_eq!(keys.verify(&link, other, 2_000), Err(AccessError::Invalid));
        // Another server's key, or the same key from another secret.
        let stranger = ViewKeys::new(Some("another secret"), Duration::from_secs(3600));
        assert_eq!(stranger.verify(&link, id, 2_000), Err(AccessError::Invalid));
        assert_eq!(
            ViewKeys::new(None, Duration::from_secs(3600)).verify(&link, id, 2_000),
            Err(AccessError::Invalid)
        );
        // A replica with the same secret accepts it.
        let replica = ViewKeys::new(Some("a secret"), Duration::from_secs(60));
        assert!(replica.verify(&link, id, 2_000).is_ok());
    }

    #[test]
    fn an_altered_link_opens_nothing() {
        let keys = ViewKeys::new(Some("a secret"), Duration::from_secs(3600));
        let id = Uuid::new_v4();
        let link = keys.sign(id, "radiology", 1_000);
        let parts: Vec<&str> = link.split('.').collect();
        let surgery = URL_SAFE_NO_PAD.encode("surgery");
        let later = (parts[0].parse::<i64>().unwrap() + 86_400_000).to_string();
        for altered in [
            format!("{}.{surgery}.{}", parts[0], parts[2]),
            format!("{later}.{}.{}", parts[1], parts[2]),
            format!("{}.{}.{}A", parts[0], parts[1], parts[2]),
            format!("{}.{}", parts[0], parts[1]),
            String::new(),
            "1.2.3".into(),
            "x.y.z".into(),
        ] {
            assert_eq!(
                keys.verify(&altered, id, 2_000),
                Err(AccessError::Invalid),
                "{altered}"
            );
        }
    }

    #[test]
    fn only_the_jobs_read_routes_take_a_link() {
        let id = Uuid::new_v4();
        for tail in ["", "/view", "/events", "/report", "/mesh", "/preview"] {
            assert_eq!(
                opens(&Method::GET, &format!("/v1/jobs/{id}{tail}")),
                Some(id)
            );
        }
        assert_eq!(opens(&Method::DELETE, &format!("/v1/jobs/{id}")), None);
        assert_eq!(opens(&Method::POST, &format!("/v1/jobs/{id}/cancel")), None);
        assert_eq!(opens(&Method::GET, &format!("/v1/jobs/{id}/cancel")), None);
        assert_eq!(opens(&Method::GET, "/v1/jobs"), None);
        assert_eq!(opens(&Method::GET, "/v1/jobs/not-a-uuid/view"), None);
        assert_eq!(
            strip_access("format=vtu&access=1.abc.def"),
            (Some("1.abc.def".into()), "format=vtu".into())
        );
        assert_eq!(strip_access("clip=x:0.5"), (None, "clip=x:0.5".into()));
    }
}

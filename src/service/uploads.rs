//! Uploads: streamed to disk as they arrive, under one budget of the bytes
//! held in memory.
//!
//! A request body is never buffered whole: each file field of a multipart
//! form is written chunk by chunk to `data-dir/incoming/*.part` (a chunk
//! holds its size from the [`MemoryBudget`] while it is in memory), and its
//! SHA-256 is computed on the way for the idempotency fingerprint. Reading
//! a spooled file back — to check a submission, or in a job to parse its
//! inputs — holds the file's size from the same budget, so the upload bytes
//! in memory stay under `--upload-memory` however many clients send at
//! once; a sender waits (TCP back-pressure) rather than the server growing.

use super::error::ApiError;
use axum::body::Bytes;
use axum::extract::multipart::{Field, MultipartError};
use axum::http::StatusCode;
use sha2::{Digest, Sha256};
use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use uuid::Uuid;

/// A text field of a form (`options`, `node_budget`, a RoI as JSON) larger
/// than this is refused: text is parsed in memory, files are spooled.
pub const MAX_TEXT_FIELD: usize = 16 << 20;

/// The bytes of uploads that may be in memory at once, counted in KiB (a
/// semaphore's permits are `u32`; KiB reach 4 TiB).
#[derive(Clone, Debug)]
pub struct MemoryBudget {
    permits: Arc<Semaphore>,
    total_kib: u32,
}

fn kib(bytes: u64) -> u64 {
    bytes.div_ceil(1024)
}

impl MemoryBudget {
    pub fn new(bytes: usize) -> MemoryBudget {
        let total_kib = kib(bytes as u64).clamp(1, u32::MAX as u64) as u32;
        MemoryBudget {
            permits: Arc::new(Semaphore::new(total_kib as usize)),
            total_kib,
        }
    }

    /// Waits until `bytes` may be held (a request larger than the whole
    /// budget holds all of it, so it runs alone rather than never).
    pub async fn hold(&self, bytes: u64) -> OwnedSemaphorePermit {
        let want = kib(bytes).clamp(1, self.total_kib as u64) as u32;
        self.permits
            .clone()
            .acquire_many_owned(want)
            .await
            .expect("the upload budget's semaphore is never closed")
    }

    /// Bytes held now (for the metrics and the tests).
    pub fn held_bytes(&self) -> u64 {
        (self.total_kib as u64 - self.permits.available_permits() as u64) * 1024
    }
}

/// An upload on disk: removed when dropped unless it was moved into a job.
#[derive(Debug)]
pub struct Spooled {
    path: PathBuf,
    len: u64,
    sha256: [u8; 32],
}

impl Spooled {
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn sha256(&self) -> [u8; 32] {
        self.sha256
    }

    /// The file's bytes (the caller holds their size from the budget).
    pub fn read(&self) -> io::Result<Vec<u8>> {
        fs::read(&self.path)
    }

    /// Makes the upload `target` durably: synced, renamed (same
    /// filesystem), the directory synced. Drop then finds nothing to remove.
    pub fn persist(&self, target: &Path) -> io::Result<()> {
        let dir = target.parent().ok_or_else(|| {
            io::Error::new(io::ErrorKind::InvalidInput, "a file path needs a directory")
        })?;
        fs::create_dir_all(dir)?;
        fs::File::open(&self.path)?.sync_all()?;
        fs::rename(&self.path, target)?;
        super::files::sync_dir(dir)
    }
}

impl Drop for Spooled {
    fn drop(&mut self) {
        match fs::remove_file(&self.path) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => {
                tracing::warn!("cannot remove the upload {}: {e}", self.path.display())
            }
            _ => {}
        }
    }
}

/// A form that cannot be read: 413 past the body limit, else 400.
pub fn multipart_error(e: MultipartError, limit: usize) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(limit)
    } else {
        ApiError::bad_request(
            "invalid_multipart",
            format!("malformed multipart body: {}", e.body_text()),
        )
    }
}

/// Streams a form's file field to `dir`, each chunk held from `budget`
/// until it is written. `limit` is the body limit (for the 413's text).
pub async fn spool(
    mut field: Field<'_>,
    dir: &Path,
    budget: &MemoryBudget,
    limit: usize,
) -> Result<Spooled, ApiError> {
    let path = dir.join(format!("{}.part", Uuid::new_v4().simple()));
    let stored = |e: io::Error| ApiError::storage("cannot store an upload", &e);
    let mut file = tokio::fs::File::create(&path).await.map_err(stored)?;
    // From here on the file is removed if anything fails.
    let mut spooled = Spooled {
        path,
        len: 0,
        sha256: [0; 32],
    };
    let mut hasher = Sha256::new();
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
        let _held = budget.hold(chunk.len() as u64).await;
        hasher.update(&chunk);
        file.write_all(&chunk).await.map_err(stored)?;
        // The write is complete (and its error known) only once flushed;
        // until then tokio's buffer holds the chunk.
        file.flush().await.map_err(stored)?;
        spooled.len += chunk.len() as u64;
    }
    spooled.sha256 = hasher.finalize().into();
    Ok(spooled)
}

/// A text field as UTF-8, refused past [`MAX_TEXT_FIELD`] bytes.
pub async fn text(field: Field<'_>, name: &str, limit: usize) -> Result<String, ApiError> {
    String::from_utf8(text_bytes(field, name, limit).await?).map_err(|_| {
        ApiError::bad_request(
            "invalid_multipart",
            format!("the form field `{name}` is not UTF-8 text"),
        )
    })
}

/// A text field's bytes, refused past [`MAX_TEXT_FIELD`] bytes without reading on.
pub async fn text_bytes(
    mut field: Field<'_>,
    name: &str,
    limit: usize,
) -> Result<Vec<u8>, ApiError> {
    let mut bytes = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
        if bytes.len() + chunk.len() > MAX_TEXT_FIELD {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "field_too_large",
                format!("the form field `{name}` is larger than {MAX_TEXT_FIELD} bytes; send data as a file part"),
            ));
        }
        bytes.extend_from_slice(&chunk);
    }
    Ok(bytes)
}

/// An uploaded file's content: in memory (JSON bodies and inline arrays)
/// or spooled to disk as it arrived (file parts of a form).
#[derive(Debug)]
pub enum Content {
    Memory(Bytes),
    Spooled(Spooled),
}

impl Content {
    pub fn len(&self) -> u64 {
        match self {
            Content::Memory(bytes) => bytes.len() as u64,
            Content::Spooled(file) => file.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes that must be read from disk to use this content.
    pub fn spooled_len(&self) -> u64 {
        match self {
            Content::Memory(_) => 0,
            Content::Spooled(file) => file.len(),
        }
    }

    pub fn sha256(&self) -> [u8; 32] {
        match self {
            Content::Memory(bytes) => Sha256::digest(bytes).into(),
            Content::Spooled(file) => file.sha256(),
        }
    }

    /// The bytes, read from disk if spooled (hold [`Content::spooled_len`]
    /// from the budget while they live).
    pub fn load(&self) -> io::Result<Bytes> {
        match self {
            Content::Memory(bytes) => Ok(bytes.clone()),
            Content::Spooled(file) => file.read().map(Bytes::from),
        }
    }

    /// Writes the content to `target` atomically.
    pub fn persist(&self, target: &Path) -> io::Result<()> {
        match self {
            Content::Memory(bytes) => {
                super::files::write_atomically(target, |w| w.write_all(bytes))
            }
            Content::Spooled(file) => file.persist(target),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_budget_makes_a_large_hold_wait_for_the_held_bytes() {
        let budget = MemoryBudget::new(1 << 20);
        let first = budget.hold(600 << 10).await;
        assert_eq!(budget.held_bytes(), 600 << 10);
        let waiting = {
            let budget = budget.clone();
            tokio::spawn(async move { budget.hold(600 << 10).await })
        };
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        assert!(!waiting.is_finished(), "600 KiB more do not fit in 1 MiB");
        drop(first);
        let second = waiting.await.unwrap();
        assert_eq!(budget.held_bytes(), 600 << 10);
        // More than the whole budget holds all of it instead of never running.
        drop(second);
        let all = budget.hold(10 << 20).await;
        assert_eq!(budget.held_bytes(), 1 << 20);
        drop(all);
        assert_eq!(budget.held_bytes(), 0);
    }

    #[test]
    fn a_spooled_file_is_removed_unless_persisted() {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str| {
            let path = dir.path().join(name);
            fs::write(&path, b"upload").unwrap();
            Spooled {
                path,
                len: 6,
                sha256: Sha256::digest(b"upload").into(),
            }
        };
        let dropped = make("a.part");
        drop(dropped);
        assert!(!dir.path().join("a.part").exists());
        let kept = make("b.part");
        let target = dir.path().join("job/input/surface.off");
        kept.persist(&target).unwrap();
        drop(kept);
        assert_eq!(fs::read(&target).unwrap(), b"upload");
        assert!(!dir.path().join("b.part").exists());
        assert_eq!(
            Content::Memory(Bytes::from_static(b"upload")).sha256(),
            make("c.part").sha256(),
            "one digest whatever the transport"
        );
    }
}

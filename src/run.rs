//! Progress reporting and cancellation shared by every long-running stage.
//!
//! A stage calls [`Progress::report`] with its name and the fraction done and
//! [`Progress::checkpoint`] inside its loops; once a job is cancelled the next
//! checkpoint returns [`Cancelled`] and the stage unwinds with it. Checks are a
//! relaxed atomic load, cheap enough for inner loops.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The error a stage returns when its job was cancelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the job was cancelled")]
pub struct Cancelled;

type Callback = dyn Fn(&str, f64) + Send + Sync;

/// A handle the caller keeps to cancel a running pipeline.
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> CancelToken {
        CancelToken::default()
    }
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// What a stage receives: where to report progress and whether to stop.
#[derive(Clone)]
pub struct Progress {
    callback: Option<Arc<Callback>>,
    cancel: CancelToken,
}

impl Default for Progress {
    fn default() -> Self {
        Progress::silent()
    }
}

impl std::fmt::Debug for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Progress")
            .field("cancelled", &self.cancel.is_cancelled())
            .finish()
    }
}

impl Progress {
    /// No reporting, never cancelled (CLI runs and tests).
    pub fn silent() -> Progress {
        Progress {
            callback: None,
            cancel: CancelToken::new(),
        }
    }

    pub fn new(
        callback: impl Fn(&str, f64) + Send + Sync + 'static,
        cancel: CancelToken,
    ) -> Progress {
        Progress {
            callback: Some(Arc::new(callback)),
            cancel,
        }
    }

    /// Reports that `stage` is `fraction` (0..=1) done, then checks for cancellation.
    pub fn report(&self, stage: &str, fraction: f64) -> Result<(), Cancelled> {
        if let Some(cb) = &self.callback {
            // NaN (a 0/0 of an empty stage) would serialise as null.
            let fraction = if fraction.is_nan() { 0.0 } else { fraction };
            cb(stage, fraction.clamp(0.0, 1.0));
        }
        self.checkpoint()
    }

    /// Returns `Err(Cancelled)` once the job has been cancelled.
    #[inline]
    pub fn checkpoint(&self) -> Result<(), Cancelled> {
        if self.cancel.is_cancelled() {
            Err(Cancelled)
        } else {
            Ok(())
        }
    }

    /// The same cancellation without the reports: for a stage run again
    /// (another octree of a budget search), whose fractions would otherwise
    /// go back to 0 under a name already reported done.
    pub fn unreported(&self) -> Progress {
        Progress {
            callback: None,
            cancel: self.cancel.clone(),
        }
    }

    pub fn cancel_token(&self) -> &CancelToken {
        &self.cancel
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn reports_reach_the_callback_and_cancellation_stops_the_next_checkpoint() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let sink = seen.clone();
        let token = CancelToken::new();
        let progress = Progress::new(
            move |s, f| sink.lock().unwrap().push((s.to_string(), f)),
            token.clone(),
        );
        assert_eq!(progress.report("octree", 0.5), Ok(()));
        token.cancel();
        assert_eq!(progress.report("octree", 2.0), Err(Cancelled));
        assert_eq!(
            *seen.lock().unwrap(),
            vec![("octree".to_string(), 0.5), ("octree".to_string(), 1.0)]
        );
    }
}

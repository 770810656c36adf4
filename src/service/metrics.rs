//! Prometheus text exposition (format 0.0.4) of the service's own counters:
//! jobs by state, queue depth, stage and job durations, HTTP answers.
//! Hand-written because the handful of series needed here does not justify a
//! metrics crate and its registry.

use super::store::JobStatus;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds (seconds) of the duration histogram buckets.
const BUCKETS: [f64; 12] = [
    0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 120.0, 600.0,
];

#[derive(Clone, Debug, Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, seconds: f64) {
        for (slot, bound) in self.counts.iter_mut().zip(BUCKETS) {
            if seconds <= bound {
                *slot += 1;
            }
        }
        self.count += 1;
        self.sum += seconds;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        for (count, bound) in self.counts.iter().zip(BUCKETS) {
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{bound}\"}} {count}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

#[derive(Default)]
struct Inner {
    /// (job kind, stage) → durations.
    stages: BTreeMap<(String, String), Histogram>,
    /// (job kind, final status) → run durations.
    jobs: BTreeMap<(String, String), Histogram>,
    /// HTTP status code → answers.
    http: BTreeMap<u16, u64>,
}

/// The in-process metrics; the job counts come from the store at scrape time.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

/// Values sampled at scrape time.
pub struct Snapshot {
    pub jobs_by_status: Vec<(JobStatus, u64)>,
    pub queue_depth: usize,
    pub queue_capacity: usize,
    pub running: usize,
    pub workers: usize,
}

fn escape(label: &str) -> String {
    label
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn observe_stage(&self, kind: &str, stage: &str, elapsed: Duration) {
        self.lock()
            .stages
            .entry((kind.to_string(), stage.to_string()))
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    pub fn observe_job(&self, kind: &str, status: &str, elapsed: Duration) {
        self.lock()
            .jobs
            .entry((kind.to_string(), status.to_string()))
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    pub fn count_http(&self, status: u16) {
        *self.lock().http.entry(status).or_default() += 1;
    }

    pub fn render(&self, snapshot: &Snapshot) -> String {
        let mut out = String::new();
        out.push_str(
            "# HELP roimesh_jobs Jobs in the store by state.\n# TYPE roimesh_jobs gauge\n",
        );
        for (status, n) in &snapshot.jobs_by_status {
            let _ = writeln!(out, "roimesh_jobs{{state=\"{}\"}} {n}", status.as_str());
        }
        out.push_str("# HELP roimesh_queue_depth Jobs waiting for a worker.\n# TYPE roimesh_queue_depth gauge\n");
        let _ = writeln!(out, "roimesh_queue_depth {}", snapshot.queue_depth);
        out.push_str("# HELP roimesh_queue_capacity Queued jobs beyond which submissions are refused.\n# TYPE roimesh_queue_capacity gauge\n");
        let _ = writeln!(out, "roimesh_queue_capacity {}", snapshot.queue_capacity);
        out.push_str("# HELP roimesh_jobs_running Jobs a worker is running now.\n# TYPE roimesh_jobs_running gauge\n");
        let _ = writeln!(out, "roimesh_jobs_running {}", snapshot.running);
        out.push_str(
            "# HELP roimesh_workers Size of the worker pool.\n# TYPE roimesh_workers gauge\n",
        );
        let _ = writeln!(out, "roimesh_workers {}", snapshot.workers);
        let inner = self.lock();
        out.push_str("# HELP roimesh_stage_duration_seconds Time spent in each pipeline stage.\n# TYPE roimesh_stage_duration_seconds histogram\n");
        for ((kind, stage), h) in &inner.stages {
            h.render(
                &mut out,
                "roimesh_stage_duration_seconds",
                &format!("kind=\"{}\",stage=\"{}\"", escape(kind), escape(stage)),
            );
        }
        out.push_str("# HELP roimesh_job_duration_seconds Run time of finished jobs.\n# TYPE roimesh_job_duration_seconds histogram\n");
        for ((kind, status), h) in &inner.jobs {
            h.render(
                &mut out,
                "roimesh_job_duration_seconds",
                &format!("kind=\"{}\",status=\"{}\"", escape(kind), escape(status)),
            );
        }
        out.push_str("# HELP roimesh_http_responses_total HTTP responses by status code.\n# TYPE roimesh_http_responses_total counter\n");
        for (status, n) in &inner.http {
            let _ = writeln!(out, "roimesh_http_responses_total{{code=\"{status}\"}} {n}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_labelled() {
        let metrics = Metrics::default();
        metrics.observe_stage("mesh", "octree", Duration::from_millis(20));
        metrics.observe_stage("mesh", "octree", Duration::from_millis(700));
        let text = metrics.render(&Snapshot {
            jobs_by_status: vec![(JobStatus::Queued, 3)],
            queue_depth: 3,
            queue_capacity: 8,
            running: 1,
            workers: 2,
        });
        assert!(text.contains("roimesh_jobs{state=\"queued\"} 3\n"));
        assert!(text.contains("roimesh_queue_depth 3\n"));
        assert!(text.contains(
            "roimesh_stage_duration_seconds_bucket{kind=\"mesh\",stage=\"octree\",le=\"0.01\"} 0\n"
        ));
        assert!(text.contains(
            "roimesh_stage_duration_seconds_bucket{kind=\"mesh\",stage=\"octree\",le=\"0.05\"} 1\n"
        ));
        assert!(text.contains(
            "roimesh_stage_duration_seconds_bucket{kind=\"mesh\",stage=\"octree\",le=\"1\"} 2\n"
        ));
        assert!(text
            .contains("roimesh_stage_duration_seconds_count{kind=\"mesh\",stage=\"octree\"} 2\n"));
    }
}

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
    /// (method, route template) → request durations.
    http_durations: BTreeMap<(String, String), Histogram>,
    /// Job kind → accepted submissions.
    submitted: BTreeMap<String, u64>,
    /// Error code → refused submissions.
    rejected: BTreeMap<String, u64>,
    /// (job kind, final state) → finished jobs.
    finished: BTreeMap<(String, String), u64>,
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
    /// (resident, peak resident) bytes of this process, where known.
    pub resident_memory: Option<(u64, u64)>,
}

/// This process' resident and peak resident memory (Linux `VmRSS`, `VmHWM`).
pub fn resident_memory() -> Option<(u64, u64)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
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

    pub fn observe_job(&self, kind: &str, state: &str, elapsed: Duration) {
        let mut inner = self.lock();
        inner
            .jobs
            .entry((kind.to_string(), state.to_string()))
            .or_default()
            .observe(elapsed.as_secs_f64());
        *inner
            .finished
            .entry((kind.to_string(), state.to_string()))
            .or_default() += 1;
    }

    pub fn observe_http(&self, method: &str, route: &str, elapsed: Duration) {
        self.lock()
            .http_durations
            .entry((method.to_string(), route.to_string()))
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    pub fn count_submitted(&self, kind: &str) {
        *self.lock().submitted.entry(kind.to_string()).or_default() += 1;
    }

    pub fn count_rejected(&self, code: &str) {
        *self.lock().rejected.entry(code.to_string()).or_default() += 1;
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
        for ((kind, state), h) in &inner.jobs {
            h.render(
                &mut out,
                "roimesh_job_duration_seconds",
                &format!("kind=\"{}\",state=\"{}\"", escape(kind), escape(state)),
            );
        }
        out.push_str("# HELP roimesh_jobs_submitted_total Submissions accepted (202).\n# TYPE roimesh_jobs_submitted_total counter\n");
        for (kind, n) in &inner.submitted {
            let _ = writeln!(
                out,
                "roimesh_jobs_submitted_total{{kind=\"{}\"}} {n}",
                escape(kind)
            );
        }
        out.push_str("# HELP roimesh_jobs_rejected_total Submissions refused, by error code.\n# TYPE roimesh_jobs_rejected_total counter\n");
        for (reason, n) in &inner.rejected {
            let _ = writeln!(
                out,
                "roimesh_jobs_rejected_total{{reason=\"{}\"}} {n}",
                escape(reason)
            );
        }
        out.push_str("# HELP roimesh_jobs_finished_total Jobs that ended, by final state.\n# TYPE roimesh_jobs_finished_total counter\n");
        for ((kind, state), n) in &inner.finished {
            let _ = writeln!(
                out,
                "roimesh_jobs_finished_total{{kind=\"{}\",state=\"{}\"}} {n}",
                escape(kind),
                escape(state)
            );
        }
        out.push_str("# HELP roimesh_http_request_duration_seconds Time to answer a request (to its headers), by route.\n# TYPE roimesh_http_request_duration_seconds histogram\n");
        for ((method, route), h) in &inner.http_durations {
            h.render(
                &mut out,
                "roimesh_http_request_duration_seconds",
                &format!("method=\"{}\",route=\"{}\"", escape(method), escape(route)),
            );
        }
        out.push_str("# HELP roimesh_http_responses_total HTTP responses by status code.\n# TYPE roimesh_http_responses_total counter\n");
        for (status, n) in &inner.http {
            let _ = writeln!(out, "roimesh_http_responses_total{{code=\"{status}\"}} {n}");
        }
        if let Some((resident, peak)) = snapshot.resident_memory {
            out.push_str("# HELP process_resident_memory_bytes Resident memory of the server.\n# TYPE process_resident_memory_bytes gauge\n");
            let _ = writeln!(out, "process_resident_memory_bytes {resident}");
            out.push_str("# HELP roimesh_process_peak_resident_memory_bytes The largest resident memory since start.\n# TYPE roimesh_process_peak_resident_memory_bytes gauge\n");
            let _ = writeln!(out, "roimesh_process_peak_resident_memory_bytes {peak}");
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
            resident_memory: Some((10 << 20, 12 << 20)),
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
        assert!(text.contains("process_resident_memory_bytes 10485760\n"));
    }

    #[test]
    fn job_series_share_the_state_label_and_counters_end_in_total() {
        let metrics = Metrics::default();
        metrics.count_submitted("mesh");
        metrics.count_submitted("mesh");
        metrics.count_rejected("invalid_surface");
        metrics.observe_job("mesh", "succeeded", Duration::from_secs(2));
        metrics.observe_http("GET", "/v1/jobs/{id}", Duration::from_millis(3));
        let text = metrics.render(&Snapshot {
            jobs_by_status: vec![(JobStatus::Succeeded, 1)],
            queue_depth: 0,
            queue_capacity: 8,
            running: 0,
            workers: 1,
            resident_memory: None,
        });
        assert!(text.contains("roimesh_jobs_submitted_total{kind=\"mesh\"} 2\n"));
        assert!(text.contains("roimesh_jobs_rejected_total{reason=\"invalid_surface\"} 1\n"));
        assert!(text.contains("roimesh_jobs_finished_total{kind=\"mesh\",state=\"succeeded\"} 1\n"));
        assert!(text
            .contains("roimesh_job_duration_seconds_count{kind=\"mesh\",state=\"succeeded\"} 1\n"));
        assert!(text.contains(
            "roimesh_http_request_duration_seconds_bucket{method=\"GET\",route=\"/v1/jobs/{id}\",le=\"0.005\"} 1\n"
        ));
        // No series labels a job's state `status`.
        assert!(!text.contains("status=\""), "{text}");
        // Every counter's name ends in _total.
        for line in text
            .lines()
            .filter(|l| l.starts_with("# TYPE") && l.ends_with("counter"))
        {
            assert!(
                line.split(' ').nth(2).unwrap().ends_with("_total"),
                "{line}"
            );
        }
    }
}

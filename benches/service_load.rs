//! Load benchmark of the service: 100 concurrent clients poll job status
//! (`GET /v1/jobs/{id}`) over HTTP while meshing jobs run on every worker;
//! prints the latency percentiles.
//!
//! `cargo bench --bench service_load -- --clients 100 --seconds 10
//! --interval-ms 20` (also `--budget 60000`, `--jobs 0`; with
//! `ROIMESH_DATABASE_URL` set, on the PostgreSQL store). A positive interval
//! is a poller that waits that long between polls; the clients' phases are
//! spread evenly over one interval, as independent pollers are (started in
//! step they would arrive as one burst of 100 requests per interval). With
//! `--interval-ms 0` every client polls in a tight loop: a saturation test,
//! where by Little's law the mean latency is clients / throughput, so it
//! measures throughput more than responsiveness.
//!
//! Intended setup: the real app (`service::build_app`, the production store
//! and pipeline, info-level logging formatted as `roimesh serve` does and
//! discarded) on 127.0.0.1:0 in this process, on a runtime of its own as in
//! `roimesh serve`; the clients run on a second runtime. So clients, server
//! and jobs share the same cores, and the clients' own work counts against
//! the figures. A monitor keeps every worker busy for the whole run (it submits
//! a job whenever the queue runs dry) and reports how much of the run they
//! were; the figures are only "while jobs run" if that is near 100 %. It
//! also reports the share of the cores other programs took meanwhile (from
//! /proc/stat): the figures are only as quiet as the machine was.

use roimesh::service::{build_app, ServiceConfig};
use roimesh::shapes::icosphere;
use roimesh::Point;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// (CPU time of the whole machine, CPU time of this process, wall time), in
/// clock ticks, to tell how much of the cores other programs took during the
/// run (the figures are only as quiet as the machine was). Zeros off Linux.
fn cpu_ticks() -> (u64, u64, u64) {
    let machine = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let fields: Vec<u64> = machine
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .skip(1)
        .filter_map(|f| f.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal
    let busy = [0, 1, 2, 5, 6, 7]
        .iter()
        .filter_map(|&i| fields.get(i))
        .sum();
    let total = fields.iter().take(8).sum();
    let own = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields 14 and 15 of the line (utime, stime); the 3rd is the first after the name.
    let after_name: Vec<&str> = own
        .rsplit_once(')')
        .map_or("", |(_, rest)| rest)
        .split_whitespace()
        .collect();
    let field = |n: usize| {
        after_name
            .get(n - 3)
            .and_then(|f| f.parse::<u64>().ok())
            .unwrap_or(0)
    };
    let own_ticks = field(14) + field(15);
    (busy, own_ticks, total)
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let clients = arg("--clients", 100) as usize;
    let seconds = arg("--seconds", 10);
    let budget = arg("--budget", 60_000) as usize;
    let interval = Duration::from_millis(arg("--interval-ms", 0));
    // `--jobs 0` measures the polls alone, for comparison.
    let jobs = arg("--jobs", 8) as usize;
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new("info"))
        .with_writer(std::io::sink)
        .init();
    let data = tempfile::tempdir().expect("temp dir");
    let mut config = ServiceConfig::new(data.path());
    config.queue_capacity = 1000;
    // `ROIMESH_DATABASE_URL=postgres://…` measures a replica on the shared
    // PostgreSQL store (every poll a database read), the default SQLite.
    config.database_url = std::env::var("ROIMESH_DATABASE_URL").ok();
    eprintln!(
        "store: {}",
        if config.database_url.is_some() {
            "PostgreSQL (--database-url)"
        } else {
            "SQLite"
        }
    );
    let workers = config.worker_count();
    // The server gets a runtime of its own, as `roimesh serve` has: sharing
    // the clients' runtime would queue its tasks behind theirs.
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("roimesh-server")
        .build()
        .expect("server runtime");
    // The connection layer of `roimesh serve`, with its limits in place.
    let limits = config.connection_limits();
    let (router, handle) = server_runtime
        .spawn(build_app(config))
        .await
        .unwrap()
        .expect("service starts");
    let listener = server_runtime
        .spawn(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .await
        .unwrap()
        .unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    server_runtime.spawn(async move {
        roimesh::service::server::serve_connections(
            listener,
            router,
            limits,
            std::future::pending(),
        )
        .await
        .unwrap()
    });

    let sphere = icosphere(Point::origin(), 10.0, 4);
    let job_body = json!({
        "surface": {
            "vertices": sphere.vertices.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>(),
            "triangles": sphere.triangles,
        },
        "rois": [{"type": "sphere", "centre": [4.0, 0.0, 0.0], "radius": 3.0}],
        "node_budget": budget,
    });
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(clients + 4)
        .build()
        .unwrap();
    let submit = {
        let client = client.clone();
        let base = base.clone();
        move || {
            let client = client.clone();
            let url = format!("{base}/v1/jobs");
            let body = job_body.clone();
            async move {
                let r = client.post(url).json(&body).send().await.unwrap();
                assert_eq!(r.status(), 202, "{}", r.text().await.unwrap_or_default());
                r.json::<Value>().await.unwrap()["id"]
                    .as_str()
                    .unwrap()
                    .to_string()
            }
        }
    };
    let mut ids = Vec::new();
    for _ in 0..jobs.max(1) {
        ids.push(submit().await);
    }

    if jobs == 0 {
        // One job to poll, finished before the clients start.
        while client
            .get(format!("{base}/v1/jobs/{}", ids[0]))
            .send()
            .await
            .unwrap()
            .json::<Value>()
            .await
            .unwrap()["status"]
            != "succeeded"
        {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let ticks_before = cpu_ticks();
    let start = Instant::now();
    let deadline = start + Duration::from_secs(seconds);

    // Keeps the workers busy and samples whether they are.
    let monitor = (jobs > 0).then(|| {
        let client = client.clone();
        let url = format!("{base}/readyz");
        tokio::spawn(async move {
            let (mut busy, mut samples, mut submitted) = (0usize, 0usize, 0usize);
            while Instant::now() < deadline {
                let ready: Value = client.get(&url).send().await.unwrap().json().await.unwrap();
                samples += 1;
                if ready["running"].as_u64() == Some(workers as u64) {
                    busy += 1;
                }
                if ready["queue_depth"].as_u64().unwrap_or(0) < workers as u64 {
                    submit().await;
                    submitted += 1;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            (busy, samples, submitted)
        })
    });

    let mut tasks = Vec::new();
    for c in 0..clients {
        let client = client.clone();
        let url = reqwest::Url::parse(&format!("{base}/v1/jobs/{}", ids[c % ids.len()])).unwrap();
        let phase = interval.mul_f64(c as f64 / clients as f64);
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(phase).await;
            let mut latencies = Vec::new();
            let mut errors = 0usize;
            while Instant::now() < deadline {
                let t = Instant::now();
                match client.get(url.clone()).send().await {
                    Ok(r) if r.status() == 200 => match r.bytes().await {
                        Ok(_) => latencies.push(t.elapsed()),
                        Err(_) => errors += 1,
                    },
                    _ => errors += 1,
                }
                if !interval.is_zero() {
                    tokio::time::sleep(interval).await;
                }
            }
            (latencies, errors)
        }));
    }
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        let (l, e) = t.await.unwrap();
        all.extend(l);
        errors += e;
    }
    let elapsed = start.elapsed().as_secs_f64();
    all.sort();
    let busy = match monitor {
        Some(m) => {
            let (busy, samples, submitted) = m.await.unwrap();
            format!(
                "all {workers} workers meshing in {busy} of {samples} samples ({:.0} %), {submitted} jobs submitted during the run",
                100.0 * busy as f64 / samples.max(1) as f64
            )
        }
        None => "no job running".to_string(),
    };
    let ticks_after = cpu_ticks();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load: Vec<&str> = load.split_whitespace().take(3).collect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let machine_total = ticks_after.2.saturating_sub(ticks_before.2).max(1) as f64;
    let others = ticks_after.0.saturating_sub(ticks_before.0) as f64
        - ticks_after.1.saturating_sub(ticks_before.1) as f64;
    println!(
        "service_load: {clients} clients polling every {} ms for {seconds} s (budget {budget}); {busy}; \
         other programs took {:.0} % of the {cores} cores; load average {}",
        interval.as_millis(),
        100.0 * others.max(0.0) / machine_total,
        load.join(" ")
    );
    let mean = all.iter().sum::<Duration>().as_secs_f64() / all.len().max(1) as f64;
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!(
        "GET /v1/jobs/{{id}}: {} requests ({:.0}/s), {errors} errors, mean {:.2} ms, p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, p99.9 {:.2} ms, max {:.2} ms",
        all.len(),
        all.len() as f64 / elapsed,
        mean * 1e3,
        ms(percentile(&all, 0.50)),
        ms(percentile(&all, 0.90)),
        ms(percentile(&all, 0.99)),
        ms(percentile(&all, 0.999)),
        ms(all.last().copied().unwrap_or_default()),
    );
    server_runtime.spawn(handle.shutdown()).await.unwrap();
    server_runtime.shutdown_background();
}

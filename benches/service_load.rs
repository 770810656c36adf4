//! Load benchmark of the service: 100 concurrent clients poll job status over
//! HTTP while meshing jobs run on the workers; prints p50/p99/max latency.
//!
//! `cargo bench --bench service_load` (options: `-- --clients 100 --seconds 10
//! --interval-ms 0 --budget 60000`). With `--interval-ms 0` every client polls
//! in a tight loop (a saturation test: by Little's law the mean latency is then
//! clients / throughput); a positive interval is a poller that waits between polls.
//! The server is the real app (`service::build_app`) on 127.0.0.1:0 in this
//! process, with the real pipeline, so clients, server and jobs share the cores.

use roimesh::service::{build_app, ServiceConfig};
use roimesh::surface::shapes::icosphere;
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
    let data = tempfile::tempdir().expect("temp dir");
    let mut config = ServiceConfig::new(data.path());
    config.queue_capacity = 1000;
    let workers = config.worker_count();
    let (router, handle) = build_app(config).await.expect("service starts");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let server = tokio::spawn(async move { axum::serve(listener, router).await.unwrap() });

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
        .pool_max_idle_per_host(clients)
        .build()
        .unwrap();
    // Enough jobs to keep every worker busy for the whole run.
    let mut ids = Vec::new();
    for _ in 0..(workers * 4).max(4) {
        let r = client
            .post(format!("{base}/v1/jobs"))
            .json(&job_body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{}", r.text().await.unwrap_or_default());
        ids.push(
            r.json::<Value>().await.unwrap()["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }

    let deadline = Instant::now() + Duration::from_secs(seconds);
    let mut tasks = Vec::new();
    for c in 0..clients {
        let client = client.clone();
        let url = format!("{base}/v1/jobs/{}", ids[c % ids.len()]);
        tasks.push(tokio::spawn(async move {
            let mut latencies = Vec::new();
            let mut errors = 0usize;
            while Instant::now() < deadline {
                let t = Instant::now();
                match client.get(&url).send().await {
                    Ok(r) if r.status() == 200 => {
                        let _ = r.bytes().await;
                        latencies.push(t.elapsed());
                    }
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
    all.sort();
    let mut states = std::collections::BTreeMap::<String, usize>::new();
    for id in &ids {
        let job: Value = client
            .get(format!("{base}/v1/jobs/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        *states
            .entry(job["status"].as_str().unwrap_or("?").to_string())
            .or_default() += 1;
    }
    println!(
        "service_load: {clients} clients polling every {} ms, {seconds} s, {workers} workers meshing (budget {budget}); jobs now {states:?}",
        interval.as_millis()
    );
    println!(
        "GET /v1/jobs/{{id}}: {} requests ({:.0}/s), {errors} errors, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        all.len(),
        all.len() as f64 / seconds as f64,
        percentile(&all, 0.50).as_secs_f64() * 1e3,
        percentile(&all, 0.99).as_secs_f64() * 1e3,
        all.last().copied().unwrap_or_default().as_secs_f64() * 1e3,
    );
    handle.shutdown().await;
    server.abort();
}

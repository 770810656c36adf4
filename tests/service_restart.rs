//! Durability: the `roimesh serve` binary is killed with SIGKILL while a job
//! runs and started again on the same data directory; the acknowledged jobs
//! complete and the mesh is valid.

mod common;

use common::*;
use serde_json::Value;
use std::time::{Duration, Instant};
use tokio::process::Child;

/// Starts `roimesh serve` on a free port with one worker.
async fn start_server(data_dir: &std::path::Path) -> (Child, String) {
    start_server_with(data_dir, &["--workers", "1"]).await
}

async fn submit(client: &reqwest::Client, base: &str, surface: String, budget: usize) -> String {
    let (content_type, body) = curl_form(&[
        ("surface", file("sphere.off", surface)),
        ("roi", text(ROI_SPHERE)),
        ("node_budget", text(budget.to_string())),
    ]);
    let r = client
        .post(format!("{base}/v1/jobs"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_killed_mid_run_completes_after_a_restart() {
    let data = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let (mut server, base) = start_server(data.path()).await;

    // One worker: the long job runs, the small one waits in the queue.
    let long = submit(&client, &base, big_sphere_off(), LONG_BUDGET).await;
    let queued = submit(&client, &base, sphere_off(), SMALL_BUDGET).await;
    let start = Instant::now();
    loop {
        let state = get_job(&client, &base, &long).await;
        if state["status"] == "running" {
            break;
        }
        assert_eq!(state["status"], "queued", "{state}");
        assert!(start.elapsed() < Duration::from_secs(60));
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    server.kill().await.expect("SIGKILL");
    let _ = server.wait().await;

    // On disk: the long job was mid-run and has no complete result.
    let result_dir = data.path().join("jobs").join(&long).join("result");
    assert!(!result_dir.join("report.json").exists());

    let (mut server, base) = start_server(data.path()).await;
    for id in [&long, &queued] {
        let start = Instant::now();
        let done = loop {
            let state = get_job(&client, &base, id).await;
            if ["succeeded", "failed", "cancelled"].contains(&state["status"].as_str().unwrap()) {
                break state;
            }
            assert!(start.elapsed() < Duration::from_secs(300), "{state}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!(done["status"], "succeeded", "{done}");
    }
    let long_job = get_job(&client, &base, &long).await;
    assert_eq!(
        long_job["attempts"], 2,
        "the interrupted run was re-run: {long_job}"
    );
    println!("the re-run job: {}", long_job["summary"]);
    assert_eq!(get_job(&client, &base, &queued).await["attempts"], 1);

    let bytes = client
        .get(format!("{base}/v1/jobs/{long}/mesh?format=vtu"))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let mesh = roimesh::io::read_volume(&bytes, roimesh::io::VolumeFormat::Vtu)
        .expect("the mesh after the restart reads back");
    mesh.check_topology().expect("a valid mesh");
    assert_eq!(
        mesh.points.len() as u64,
        long_job["summary"]["nodes"].as_u64().unwrap()
    );
    assert!(mesh.points.len() <= LONG_BUDGET);
    // No temporary file survived either run.
    let leftovers: Vec<_> = std::fs::read_dir(&result_dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    server.kill().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_puts_the_running_job_back_and_healthcheck_follows_the_server() {
    let data = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let (mut server, base) = start_server(data.path()).await;
    let addr = base.trim_start_matches("http://").to_string();
    let healthcheck = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_roimesh"))
            .args(["healthcheck", "--bind", &addr])
            .env_remove("ROIMESH_BIND")
            .status()
            .expect("roimesh healthcheck runs")
    };
    assert!(healthcheck().success());

    let long = submit(&client, &base, big_sphere_off(), LONG_BUDGET).await;
    // Someone follows the job: the stream must not hold the shutdown up.
    let events = client
        .get(format!("{base}/v1/jobs/{long}/events"))
        .send()
        .await
        .unwrap();
    let start = Instant::now();
    while get_job(&client, &base, &long).await["status"] != "running" {
        assert!(start.elapsed() < Duration::from_secs(60));
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let pid = server.id().expect("pid").to_string();
    let sent = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(sent.success());
    let exit = tokio::time::timeout(Duration::from_secs(60), server.wait())
        .await
        .expect("the server stops after SIGTERM")
        .unwrap();
    assert!(exit.success(), "{exit:?}");
    let stream = tokio::time::timeout(Duration::from_secs(10), events.text())
        .await
        .expect("the event stream ended");
    let stream = stream.unwrap_or_default();
    let running = stream
        .find("\"status\":\"running\"")
        .expect("a running event");
    let requeued = stream
        .rfind("\"status\":\"queued\"")
        .expect("a queued event");
    assert!(
        requeued > running,
        "the stream ends with the job back in the queue: {stream}"
    );
    assert!(!healthcheck().success(), "nothing answers on {addr} now");

    let (mut server, base) = start_server(data.path()).await;
    let start = Instant::now();
    let done = loop {
        let state = get_job(&client, &base, &long).await;
        if state["status"] != "queued" && state["status"] != "running" {
            break state;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "{state}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(done["status"], "succeeded", "{done}");
    // A graceful stop does not count as a failed attempt.
    assert_eq!(done["attempts"], 1, "{done}");
    server.kill().await.unwrap();
}

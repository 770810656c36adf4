//! Several replicas of `roimesh serve` (child processes on their own ports)
//! sharing one PostgreSQL job store and one data directory: a job is
//! followed on a replica other than the one that took it; 300 jobs run
//! exactly once; a replica killed with SIGKILL loses its jobs to another
//! after the lease; a cancel crosses replicas within 2 s; the replicas ride
//! out a database outage. Runs against the server `ROIMESH_TEST_DATABASE_URL`
//! names (`.ci/run` sets it); without it, says it was skipped.

mod common;

use common::*;
use futures_util::StreamExt;
use roimesh::service::pg_store::ScratchDatabase;
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// Short, so that the takeover tests wait seconds, not the default 30 s.
const LEASE: &str = "2s";

/// A job on [`big_sphere_off`] that runs for seconds (about 6 s on the
/// 2-core machine): still running when a replica is killed or a cancel or
/// an outage comes.
const RUNNING_BUDGET: usize = 400_000;

struct Replica {
    name: String,
    child: tokio::process::Child,
    base: String,
    log: PathBuf,
}

impl Replica {
    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }
}

/// Starts a replica over the shared data directory and database, one
/// worker, its JSON log (info level) in `logs/{name}.log`.
async fn start_replica(data: &Path, database: &str, name: &str, extra: &[&str]) -> Replica {
    let log = data.parent().unwrap().join(format!("{name}.log"));
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .unwrap();
    let mut args = vec!["--replica-id", name, "--workers", "1"];
    if !extra.contains(&"--lease") {
        args.extend_from_slice(&["--lease", LEASE]);
    }
    args.extend_from_slice(extra);
    let mut child = server_command(data, &args)
        .env("ROIMESH_DATABASE_URL", database)
        .env("ROIMESH_LOG", "info")
        .env("ROIMESH_LOG_FORMAT", "json")
        .stderr(file)
        .spawn()
        .expect("the roimesh binary starts");
    let base = listening_on(&mut child).await;
    Replica {
        name: name.to_string(),
        child,
        base,
        log,
    }
}

/// The runs a replica's log records: (job, "job started" | "job ended", status).
fn runs(replica: &Replica) -> Vec<(String, String, Option<String>)> {
    std::fs::read_to_string(&replica.log)
        .unwrap_or_default()
        .lines()
        .filter_map(|line| serde_json::from_str::<Value>(line).ok())
        .filter_map(|entry| {
            let fields = &entry["fields"];
            let message = fields["message"].as_str()?;
            matches!(message, "job started" | "job ended").then(|| {
                (
                    fields["job"].as_str().unwrap_or("").to_string(),
                    message.to_string(),
                    fields["status"].as_str().map(str::to_string),
                )
            })
        })
        .collect()
}

/// Whether the replica's log says it started the job.
fn started_on(replica: &Replica, id: &str) -> bool {
    runs(replica)
        .iter()
        .any(|(job, message, _)| job == id && message == "job started")
}

async fn submit(
    client: &reqwest::Client,
    replica: &Replica,
    surface: &str,
    budget: usize,
) -> String {
    let parts = [
        ("surface", file("sphere.off", surface.to_string())),
        ("roi", text(ROI_SPHERE)),
        ("node_budget", text(budget.to_string())),
    ];
    submit_form(client, &replica.base, &parts).await
}

/// Submits a job of a few seconds to `replica` and waits until it runs.
async fn running_job(client: &reqwest::Client, replica: &Replica) -> String {
    let id = submit(client, replica, &big_sphere_off(), RUNNING_BUDGET).await;
    wait_for(
        client,
        &replica.base,
        &id,
        Duration::from_secs(60),
        status_is("running"),
    )
    .await;
    id
}

/// A scratch database and a data directory for the replicas of one test
/// (`None`: skipped).
fn cluster(test: &str) -> Option<(ScratchDatabase, tempfile::TempDir, PathBuf)> {
    let db = ScratchDatabase::for_test(test)?;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    Some((db, dir, data))
}

fn status_is(status: &'static str) -> impl Fn(&Value) -> bool {
    move |job| job["status"] == status
}

/// A VTU is whole when it ends with its closing tag.
fn whole_vtu(bytes: &[u8]) -> bool {
    String::from_utf8_lossy(bytes)
        .trim_end()
        .ends_with("</VTKFile>")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_submitted_on_one_replica_is_followed_and_downloaded_on_another() {
    let Some((db, _dir, data)) = cluster("replicas: followed on another") else {
        return;
    };
    let a = start_replica(&data, &db.url, "a", &[]).await;
    let b = start_replica(&data, &db.url, "b", &[]).await;
    let client = reqwest::Client::new();
    let id = submit(&client, &a, &big_sphere_off(), RUNNING_BUDGET).await;
    // Followed on b from its start: the stream carries the run's progress,
    // whichever replica runs it, and ends with its status.
    let r = client
        .get(b.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut body = String::new();
    let mut stream = r.bytes_stream();
    let read = tokio::time::timeout(Duration::from_secs(180), async {
        while let Some(chunk) = stream.next().await {
            body.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
        }
    })
    .await;
    assert!(read.is_ok(), "the stream on b did not end: {body}");
    assert!(body.contains("event: progress"), "{body}");
    let last = body
        .split("\n\n")
        .filter(|block| block.contains("event: status"))
        .last()
        .unwrap_or("");
    assert!(last.contains(r#""status":"succeeded""#), "{body}");
    let ran_on: Vec<&str> = [&a, &b]
        .iter()
        .filter(|r| started_on(r, &id))
        .map(|r| r.name.as_str())
        .collect();
    assert_eq!(ran_on.len(), 1, "{ran_on:?}");
    eprintln!("the job ran on {ran_on:?}, followed on b");
    // Its results are in its run's own directory on the shared volume.
    let run = data.join(format!("jobs/{id}/runs/1-{}", ran_on[0]));
    assert!(run.join("mesh.vtu").is_file() && run.join("report.json").is_file());
    assert!(!data.join(format!("jobs/{id}/result")).exists());
    // Polled and downloaded on both: the same state, the same bytes.
    let on_b = get_job(&client, &b.base, &id).await;
    assert_eq!(on_b["status"], "succeeded");
    assert_eq!(
        on_b["summary"],
        get_job(&client, &a.base, &id).await["summary"]
    );
    let mut meshes = Vec::new();
    for replica in [&a, &b] {
        let r = client
            .get(replica.url(&format!("/v1/jobs/{id}/mesh?format=vtu")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        meshes.push(r.bytes().await.unwrap());
    }
    assert!(whole_vtu(&meshes[0]));
    assert_eq!(meshes[0], meshes[1]);
    let listed: Value = client
        .get(b.url("/v1/jobs"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed["jobs"][0]["id"], id.as_str());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_hundred_jobs_across_three_replicas_each_run_once() {
    let Some((db, _dir, data)) = cluster("replicas: 300 jobs") else {
        return;
    };
    let mut replicas = Vec::new();
    for name in ["a", "b", "c"] {
        replicas.push(start_replica(&data, &db.url, name, &["--queue-capacity", "400"]).await);
    }
    let client = reqwest::Client::new();
    let surface = sphere_off();
    let started = Instant::now();
    // Submitted round-robin, eight at a time.
    let replicas = Arc::new(replicas);
    let ids: Vec<String> = futures_util::stream::iter(0..300)
        .map(|i| {
            let (client, replicas, surface) = (client.clone(), replicas.clone(), surface.clone());
            async move { submit(&client, &replicas[i % 3], &surface, SMALL_BUDGET).await }
        })
        .buffer_unordered(8)
        .collect()
        .await;
    for (i, id) in ids.iter().enumerate() {
        let replica = &replicas[(i + 1) % 3];
        wait_for(
            &client,
            &replica.base,
            id,
            Duration::from_secs(300),
            |job| job["status"] != "queued" && job["status"] != "running",
        )
        .await;
    }
    let seconds = started.elapsed().as_secs_f64();
    // Counted from the replicas' own logs: every job started exactly once,
    // on one replica, and ended there succeeded.
    let mut starts: HashMap<String, Vec<String>> = HashMap::new();
    let mut ends: HashMap<String, Vec<Option<String>>> = HashMap::new();
    let mut per_replica = Vec::new();
    for replica in replicas.iter() {
        let mut n = 0;
        for (job, message, status) in runs(replica) {
            if message == "job started" {
                starts.entry(job).or_default().push(replica.name.clone());
                n += 1;
            } else {
                ends.entry(job).or_default().push(status);
            }
        }
        per_replica.push((replica.name.clone(), n));
    }
    eprintln!("300 jobs over 3 replicas in {seconds:.1} s, runs per replica {per_replica:?}");
    for id in &ids {
        assert_eq!(
            starts.get(id).map(Vec::len),
            Some(1),
            "job {id}: {:?}",
            starts.get(id)
        );
        assert_eq!(
            ends.get(id),
            Some(&vec![Some("succeeded".to_string())]),
            "job {id}"
        );
    }
    assert_eq!(starts.len(), 300);
    assert!(per_replica.iter().all(|(_, n)| *n > 0), "{per_replica:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_killed_mid_run_loses_its_jobs_to_another_after_the_lease() {
    let Some((db, _dir, data)) = cluster("replicas: SIGKILL") else {
        return;
    };
    let mut a = start_replica(&data, &db.url, "a", &[]).await;
    let client = reqwest::Client::new();
    let first = running_job(&client, &a).await;
    let second = submit(&client, &a, &big_sphere_off(), RUNNING_BUDGET).await;
    // b starts while a runs the first job: its start-up leaves a's lease alone.
    let b = start_replica(&data, &db.url, "b", &[]).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(started_on(&a, &first));
    let running = get_job(&client, &b.base, &first).await;
    assert_eq!(
        (running["status"].as_str(), running["attempts"].as_u64()),
        (Some("running"), Some(1))
    );
    a.child.start_kill().unwrap();
    a.child.wait().await.unwrap();
    let killed = Instant::now();
    // Until it succeeds on b, no partial result is served.
    let mut polls = 0;
    let done = loop {
        let job = get_job(&client, &b.base, &first).await;
        if job["status"] == "succeeded" {
            break job;
        }
        assert!(killed.elapsed() < Duration::from_secs(180), "{job}");
        let r = client
            .get(b.url(&format!("/v1/jobs/{first}/mesh?format=vtu")))
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.status(),
            409,
            "a result was served before the job succeeded"
        );
        polls += 1;
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(done["attempts"], 2, "{done}");
    assert!(started_on(&b, &first));
    assert!(polls > 0);
    let r = client
        .get(b.url(&format!("/v1/jobs/{first}/mesh?format=vtu")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(whole_vtu(&r.bytes().await.unwrap()));
    // The job a had queued but not started runs too.
    let other = wait_for(&client, &b.base, &second, Duration::from_secs(180), |job| {
        job["status"] != "queued" && job["status"] != "running"
    })
    .await;
    assert_eq!(other["status"], "succeeded");
    eprintln!(
        "the killed replica's job succeeded on b {:.1} s after the kill (lease {LEASE})",
        killed.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_sent_to_one_replica_stops_the_job_on_another_within_two_seconds() {
    let Some((db, _dir, data)) = cluster("replicas: cancel") else {
        return;
    };
    let a = start_replica(&data, &db.url, "a", &[]).await;
    let client = reqwest::Client::new();
    let id = running_job(&client, &a).await;
    let b = start_replica(&data, &db.url, "b", &[]).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(started_on(&a, &id) && !started_on(&b, &id));
    let sent = Instant::now();
    let r = client
        .post(b.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert!(matches!(r.status().as_u16(), 200 | 202), "{}", r.status());
    wait_for(
        &client,
        &b.base,
        &id,
        Duration::from_secs(2),
        status_is("cancelled"),
    )
    .await;
    let latency = sent.elapsed();
    // a's own log says its run ended cancelled.
    let deadline = Instant::now() + Duration::from_secs(2);
    while !runs(&a)
        .iter()
        .any(|(job, m, s)| job == &id && m == "job ended" && s.as_deref() == Some("cancelled"))
    {
        assert!(Instant::now() < deadline, "a did not stop the run");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    eprintln!(
        "cancel sent to b, job on a cancelled after {:.0} ms",
        latency.as_secs_f64() * 1e3
    );
    assert!(latency < Duration::from_secs(2));
}

/// A TCP relay to PostgreSQL that can play a database restart: every
/// connection dropped, connections refused for a while, then served again.
struct Relay {
    port: u16,
    target: String,
    accept: Option<JoinHandle<()>>,
    connections: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

impl Relay {
    async fn start(target: String) -> Relay {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let mut relay = Relay {
            port,
            target,
            accept: None,
            connections: Arc::default(),
        };
        relay.serve(listener);
        relay
    }

    fn serve(&mut self, listener: TcpListener) {
        let (target, connections) = (self.target.clone(), self.connections.clone());
        self.accept = Some(tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                let target = target.clone();
                let connection = tokio::spawn(async move {
                    if let Ok(mut outbound) = tokio::net::TcpStream::connect(&target).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
                connections.lock().unwrap().push(connection);
            }
        }));
    }

    /// Drops every connection and refuses new ones for `down`.
    async fn outage(&mut self, down: Duration) {
        if let Some(accept) = self.accept.take() {
            accept.abort();
            let _ = accept.await;
        }
        for connection in self.connections.lock().unwrap().drain(..) {
            connection.abort();
        }
        tokio::time::sleep(down).await;
        let listener = TcpListener::bind(("127.0.0.1", self.port)).await.unwrap();
        self.serve(listener);
    }
}

/// `url` with its host and port replaced by 127.0.0.1:`port`.
fn through(url: &str, port: u16) -> String {
    let (scheme, rest) = url.split_once("://").unwrap();
    let (authority, path) = rest.split_once('/').unwrap();
    let user = authority.rsplit_once('@').map(|(u, _)| format!("{u}@"));
    format!(
        "{scheme}://{}127.0.0.1:{port}/{path}",
        user.unwrap_or_default()
    )
}

/// `host:port` of a postgres URL.
fn server_of(url: &str) -> String {
    let rest = url.split_once("://").unwrap().1;
    let authority = rest.split('/').next().unwrap();
    let host_port = authority.rsplit('@').next().unwrap();
    if host_port.contains(':') {
        host_port.to_string()
    } else {
        format!("{host_port}:5432")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_replicas_ride_out_a_database_outage_without_losing_a_job() {
    let Some(db) = ScratchDatabase::for_test("replicas: database outage") else {
        return;
    };
    let mut relay = Relay::start(server_of(&db.url)).await;
    let url = through(&db.url, relay.port);
    // The database goes away for 6 s (a call waits 3 s for a connection).
    let outage = async move {
        relay.outage(Duration::from_secs(6)).await;
    };
    ride_out(&url, outage, true).await;
}

/// With `ROIMESH_TEST_PG_RESTART` set to a command that restarts the
/// server the tests use (`pg_ctlcluster 15 main restart`), the same as
/// above through a real restart. Opt-in: it stops every other test's
/// database too, so run it alone (`--test replicas real_server -- --test-threads 1`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_replicas_ride_out_a_real_server_restart() {
    let Ok(command) = std::env::var("ROIMESH_TEST_PG_RESTART") else {
        eprintln!("real server restart: skipped: set ROIMESH_TEST_PG_RESTART to a restart command");
        return;
    };
    let Some(db) = ScratchDatabase::for_test("replicas: real server restart") else {
        return;
    };
    let restart = async move {
        let started = Instant::now();
        let status = tokio::process::Command::new("sh")
            .args(["-c", &command])
            .status()
            .await
            .unwrap();
        assert!(status.success(), "`{command}`: {status}");
        eprintln!("`{command}` took {:.1} s", started.elapsed().as_secs_f64());
    };
    ride_out(&db.url, restart, false).await;
}

/// Two replicas on `url` running a long job and four short ones while
/// `outage` takes the database away; with `refused_meanwhile`, checks that
/// half a second into it `/readyz` and a submission answer 503. Then both
/// replicas must be ready again by themselves, and every accepted job must
/// succeed exactly once.
async fn ride_out(
    url: &str,
    outage: impl std::future::Future<Output = ()> + Send + 'static,
    refused_meanwhile: bool,
) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // Leases longer than the outage: no replica has to stop its runs, and
    // none may be taken over.
    let a = start_replica(&data, url, "a", &["--lease", "20s"]).await;
    let b = start_replica(&data, url, "b", &["--lease", "20s"]).await;
    let client = reqwest::Client::new();
    let mut ids = vec![submit(&client, &a, &big_sphere_off(), RUNNING_BUDGET).await];
    for i in 0..4 {
        ids.push(submit(&client, [&a, &b][i % 2], &sphere_off(), SMALL_BUDGET).await);
    }
    wait_for(
        &client,
        &a.base,
        &ids[0],
        Duration::from_secs(60),
        status_is("running"),
    )
    .await;
    let outage = tokio::spawn(outage);
    if refused_meanwhile {
        // Not ready, and a submission refused with 503 and Retry-After
        // (nothing accepted).
        tokio::time::sleep(Duration::from_millis(500)).await;
        let (content_type, body) = curl_form(&[
            ("surface", file("sphere.off", sphere_off())),
            ("roi", text(ROI_SPHERE)),
            ("node_budget", text(SMALL_BUDGET.to_string())),
        ]);
        let (ready, refused) = tokio::join!(
            client.get(a.url("/readyz")).send(),
            client
                .post(b.url("/v1/jobs"))
                .header("content-type", content_type)
                .body(body)
                .send()
        );
        assert_eq!(ready.unwrap().status(), 503);
        let refused = refused.unwrap();
        assert_eq!(refused.status(), 503);
        assert!(refused.headers().contains_key("retry-after"));
        let problem: Value = refused.json().await.unwrap();
        assert_eq!(problem["code"], "store_unavailable", "{problem}");
    }
    outage.await.unwrap();
    // Back without a restart of their own.
    let back = Instant::now();
    for replica in [&a, &b] {
        loop {
            let r = client.get(replica.url("/readyz")).send().await.unwrap();
            if r.status() == 200 {
                break;
            }
            assert!(
                back.elapsed() < Duration::from_secs(20),
                "{} not ready again",
                replica.name
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    eprintln!(
        "ready again {:.1} s after the database came back",
        back.elapsed().as_secs_f64()
    );
    ids.push(submit(&client, &b, &sphere_off(), SMALL_BUDGET).await);
    // Every accepted job succeeds, exactly once.
    for id in &ids {
        let job = wait_for(&client, &b.base, id, Duration::from_secs(180), |job| {
            job["status"] != "queued" && job["status"] != "running"
        })
        .await;
        assert_eq!(job["status"], "succeeded", "{job}");
        // Started once and ended once: the outage made no job run twice.
        let all: Vec<_> = [&a, &b]
            .iter()
            .flat_map(|r| runs(r))
            .filter(|(job, ..)| job == id)
            .collect();
        let started = all.iter().filter(|(_, m, _)| m == "job started").count();
        let ended: Vec<_> = all.iter().filter(|(_, m, _)| m == "job ended").collect();
        assert_eq!(started, 1, "job {id}: {all:?}");
        assert_eq!(ended.len(), 1, "job {id}: {all:?}");
        assert_eq!(ended[0].2.as_deref(), Some("succeeded"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_and_idempotency_keys_hold_across_replicas() {
    let Some((db, dir, data)) = cluster("replicas: tenants and keys") else {
        return;
    };
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, "token-one:one\ntoken-two:two\n").unwrap();
    let tokens = tokens.to_str().unwrap();
    let a = start_replica(&data, &db.url, "a", &["--auth-tokens-file", tokens]).await;
    let b = start_replica(&data, &db.url, "b", &["--auth-tokens-file", tokens]).await;
    let client = reqwest::Client::new();
    let send = |replica: &Replica, token: &str, key: &str| {
        let (content_type, body) = curl_form(&[
            ("surface", file("sphere.off", sphere_off())),
            ("roi", text(ROI_SPHERE)),
            ("node_budget", text(SMALL_BUDGET.to_string())),
        ]);
        client
            .post(replica.url("/v1/jobs"))
            .bearer_auth(token)
            .header("idempotency-key", key)
            .header("content-type", content_type)
            .body(body)
            .send()
    };
    let first = send(&a, "token-one", "k-1").await.unwrap();
    assert_eq!(first.status(), 202);
    let id = first.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // The same key on the other replica names the same job.
    let again = send(&b, "token-one", "k-1").await.unwrap();
    assert_eq!(again.status(), 200);
    assert_eq!(again.json::<Value>().await.unwrap()["id"], id.as_str());
    // Another tenant neither sees the job nor shares the key.
    let foreign = client
        .get(b.url(&format!("/v1/jobs/{id}")))
        .bearer_auth("token-two")
        .send()
        .await
        .unwrap();
    assert_eq!(foreign.status(), 404);
    let theirs = send(&b, "token-two", "k-1").await.unwrap();
    assert_eq!(theirs.status(), 202);
    assert_ne!(theirs.json::<Value>().await.unwrap()["id"], id.as_str());
    let mine = client
        .get(b.url(&format!("/v1/jobs/{id}")))
        .bearer_auth("token-one")
        .send()
        .await
        .unwrap();
    assert_eq!(mine.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_stopped_with_sigterm_exits_cleanly_and_its_job_runs_on_another() {
    let Some((db, _dir, data)) = cluster("replicas: SIGTERM") else {
        return;
    };
    let mut a = start_replica(&data, &db.url, "a", &[]).await;
    let client = reqwest::Client::new();
    let id = running_job(&client, &a).await;
    let b = start_replica(&data, &db.url, "b", &[]).await;
    // An event stream on a about the job: the stop must not wait for it.
    let events = client
        .get(a.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap();
    let pid = a.child.id().expect("pid").to_string();
    let sent = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(sent.success());
    let exit = tokio::time::timeout(Duration::from_secs(30), a.child.wait())
        .await
        .expect("the replica stops after SIGTERM")
        .unwrap();
    assert!(exit.success(), "{exit:?}");
    drop(events);
    // Back in the queue at once (not after a lease): b runs it.
    let done = wait_for(&client, &b.base, &id, Duration::from_secs(180), |job| {
        job["status"] != "queued" && job["status"] != "running"
    })
    .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert!(started_on(&b, &id));
}

//! Shared by the service tests: the one helper that starts the real app on an
//! ephemeral port, and inputs built in code (no files from outside).
#![allow(dead_code)] // each test binary uses a different part of this module

use roimesh::service::{build_app, ServiceConfig, ServiceHandle};
use serde_json::Value;
use std::time::{Duration, Instant};
use tempfile::TempDir;

/// A running service: its base URL, a client, and the data directory it owns.
pub struct TestApp {
    pub base: String,
    pub client: reqwest::Client,
    pub data: TempDir,
    pub handle: Option<ServiceHandle>,
    server: tokio::task::JoinHandle<()>,
}

/// Starts the real service (real store, real pipeline) on 127.0.0.1:0 with a
/// fresh data directory; `configure` adjusts the defaults.
pub async fn spawn_app(configure: impl FnOnce(&mut ServiceConfig)) -> TestApp {
    let data = tempfile::tempdir().expect("temp dir");
    let mut config = ServiceConfig::new(data.path());
    config.workers = Some(2);
    configure(&mut config);
    let limits = config.connection_limits();
    let (router, handle) = build_app(config).await.expect("service starts");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("address");
    // The connection layer `roimesh serve` runs (timeouts, connection limit).
    let server = tokio::spawn(async move {
        roimesh::service::server::serve_connections(
            listener,
            router,
            limits,
            std::future::pending(),
        )
        .await
        .expect("server runs");
    });
    TestApp {
        base: format!("http://{addr}"),
        client: reqwest::Client::new(),
        data,
        handle: Some(handle),
        server,
    }
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn get_json(&self, path: &str) -> (u16, Value) {
        let r = self
            .client
            .get(self.url(path))
            .send()
            .await
            .expect("request");
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    /// Polls a job until it has ended (or panics after `within`).
    pub async fn wait_until_done(&self, id: &str, within: Duration) -> Value {
        let start = Instant::now();
        loop {
            let (status, job) = self.get_json(&format!("/v1/jobs/{id}")).await;
            assert_eq!(status, 200, "{job}");
            if ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or(""))
            {
                return job;
            }
            assert!(
                start.elapsed() < within,
                "job {id} did not end within {within:?}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Polls a job until it runs.
    pub async fn wait_until_running(&self, id: &str, within: Duration) -> Value {
        let start = Instant::now();
        loop {
            let (_, job) = self.get_json(&format!("/v1/jobs/{id}")).await;
            if job["status"] != "queued" {
                return job;
            }
            assert!(
                start.elapsed() < within,
                "job {id} did not start within {within:?}"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    pub async fn stop(mut self) {
        if let Some(handle) = self.handle.take() {
            handle.shutdown().await;
        }
        self.server.abort();
    }
}

/// The `roimesh serve` command on a free port over `data_dir` with `args`
/// besides, stdout piped (its first line names the address), killed when dropped.
pub fn server_command(data_dir: &std::path::Path, args: &[&str]) -> tokio::process::Command {
    let mut command = tokio::process::Command::new(env!("CARGO_BIN_EXE_roimesh"));
    command
        .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
        .arg(data_dir)
        .args(args)
        .env_remove("ROIMESH_TOKENS")
        .env_remove("ROIMESH_AUTH_TOKENS_FILE")
        .env("ROIMESH_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true);
    command
}

/// The base URL a started server prints on its first line.
pub async fn listening_on(child: &mut tokio::process::Child) -> String {
    use tokio::io::AsyncBufReadExt;
    let stdout = child.stdout.take().expect("stdout");
    let mut lines = tokio::io::BufReader::new(stdout).lines();
    let first = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
        .await
        .expect("the server prints its address")
        .expect("stdout readable")
        .expect("a first line");
    first
        .strip_prefix("roimesh: listening on ")
        .unwrap_or_else(|| panic!("unexpected first line `{first}`"))
        .to_string()
}

/// Starts the `roimesh serve` binary on a free port over `data_dir` with
/// `args` besides; returns the child (killed when dropped) and its base URL.
pub async fn start_server_with(
    data_dir: &std::path::Path,
    args: &[&str],
) -> (tokio::process::Child, String) {
    let mut child = server_command(data_dir, args)
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("the roimesh binary starts");
    let base = listening_on(&mut child).await;
    (child, base)
}

/// A job's JSON as `GET /v1/jobs/{id}` gives it.
pub async fn get_job(client: &reqwest::Client, base: &str, id: &str) -> serde_json::Value {
    client
        .get(format!("{base}/v1/jobs/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// The peak resident memory of a process (Linux `VmHWM`), in bytes.
pub fn peak_memory(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    let line = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .expect("VmHWM line");
    let kib: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib * 1024
}

/// A multipart body byte for byte as `curl -F` (7.88) sends it: file parts
/// with `filename` and `application/octet-stream`, text parts bare.
pub fn curl_form(parts: &[(&str, Part)]) -> (String, Vec<u8>) {
    let boundary = "------------------------7054f7e034e81de7";
    let mut body = Vec::new();
    for (name, part) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        match part {
            Part::File { file_name, bytes } => {
                body.extend_from_slice(
                    format!(
                        "Content-Disposition: form-data; name=\"{name}\"; filename=\"{file_name}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
                    )
                    .as_bytes(),
                );
                body.extend_from_slice(bytes);
            }
            Part::Text(text) => {
                body.extend_from_slice(
                    format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
                );
                body.extend_from_slice(text.as_bytes());
            }
        }
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

pub enum Part {
    File { file_name: String, bytes: Vec<u8> },
    Text(String),
}

pub fn file(name: &str, bytes: impl Into<Vec<u8>>) -> Part {
    Part::File {
        file_name: name.to_string(),
        bytes: bytes.into(),
    }
}

pub fn text(value: impl Into<String>) -> Part {
    Part::Text(value.into())
}

/// An icosphere: the icosahedron subdivided `levels` times, projected on the
/// sphere; closed, manifold, triangles counter-clockwise seen from outside.
pub fn icosphere(centre: [f64; 3], radius: f64, levels: u32) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let surface = roimesh::shapes::icosphere(
        roimesh::Point::new(centre[0], centre[1], centre[2]),
        radius,
        levels,
    );
    let vertices = surface.vertices.iter().map(|p| [p.x, p.y, p.z]).collect();
    (vertices, surface.triangles)
}

/// A surface as OFF text.
pub fn off_text(vertices: &[[f64; 3]], triangles: &[[u32; 3]]) -> String {
    let mut out = format!("OFF\n{} {} 0\n", vertices.len(), triangles.len());
    for v in vertices {
        out.push_str(&format!("{} {} {}\n", v[0], v[1], v[2]));
    }
    for t in triangles {
        out.push_str(&format!("3 {} {} {}\n", t[0], t[1], t[2]));
    }
    out
}

/// The organ of the tests: a sphere of radius 10 around the origin (320 triangles).
pub fn sphere_off() -> String {
    let (v, t) = icosphere([0.0; 3], 10.0, 2);
    off_text(&v, &t)
}

/// The same sphere with one triangle removed: an open surface.
pub fn open_sphere_off() -> String {
    let (v, mut t) = icosphere([0.0; 3], 10.0, 2);
    t.pop();
    off_text(&v, &t)
}

/// A RoI inside the sphere, as JSON.
pub const ROI_SPHERE: &str = r#"{"type":"sphere","centre":[4,0,0],"radius":3}"#;

/// A small meshing job that finishes quickly.
pub const SMALL_BUDGET: usize = 3000;

/// A 2×2×2 block of unit hexahedra as legacy VTK text (a repair input), with
/// the centre node moved by `shift` (a registration that folded it).
pub fn hex_block_vtk(shift: [f64; 3]) -> String {
    hex_block_vtk_moving((1, 1, 1), shift)
}

/// The same block with the lattice node `moved` (i, j, k in 0..3) shifted.
pub fn hex_block_vtk_moving(moved: (usize, usize, usize), shift: [f64; 3]) -> String {
    let n = 3usize;
    let id = |i: usize, j: usize, k: usize| i + n * (j + n * k);
    let mut points = Vec::new();
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let mut p = [i as f64, j as f64, k as f64];
                if (i, j, k) == moved {
                    for a in 0..3 {
                        p[a] += shift[a];
                    }
                }
                points.push(p);
            }
        }
    }
    let mut cells = Vec::new();
    for k in 0..n - 1 {
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                cells.push([
                    id(i, j, k),
                    id(i + 1, j, k),
                    id(i + 1, j + 1, k),
                    id(i, j + 1, k),
                    id(i, j, k + 1),
                    id(i + 1, j, k + 1),
                    id(i + 1, j + 1, k + 1),
                    id(i, j + 1, k + 1),
                ]);
            }
        }
    }
    let mut out = format!("# vtk DataFile Version 3.0\nhex block\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS {} double\n", points.len());
    for p in &points {
        out.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
    }
    out.push_str(&format!("CELLS {} {}\n", cells.len(), cells.len() * 9));
    for c in &cells {
        out.push_str(&format!("8 {}\n", c.map(|x| x.to_string()).join(" ")));
    }
    out.push_str(&format!("CELL_TYPES {}\n", cells.len()));
    for _ in &cells {
        out.push_str("12\n");
    }
    out
}

/// A finer sphere for jobs that must still be running a moment later (cancel, full queue, restart).
pub fn big_sphere_off() -> String {
    let (v, t) = icosphere([0.0; 3], 10.0, 4);
    off_text(&v, &t)
}

/// A budget large enough that a job on [`big_sphere_off`] runs for a while.
pub const LONG_BUDGET: usize = 40_000;

/// POSTs a multipart form to `url`.
pub async fn post_form(
    client: &reqwest::Client,
    url: String,
    parts: &[(&str, Part)],
) -> reqwest::Response {
    let (content_type, body) = curl_form(parts);
    client
        .post(url)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("the server answers")
}

/// Submits a meshing job as a multipart form; asserts the 202 and returns its id.
pub async fn submit_form(client: &reqwest::Client, base: &str, parts: &[(&str, Part)]) -> String {
    let r = post_form(client, format!("{base}/v1/jobs"), parts).await;
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap_or_default());
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Polls a job until `done` says so of its JSON; panics after `within`.
pub async fn wait_for(
    client: &reqwest::Client,
    base: &str,
    id: &str,
    within: Duration,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let job = get_job(client, base, id).await;
        if done(&job) {
            return job;
        }
        assert!(start.elapsed() < within, "job {id} on {base}: {job}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Submits a multipart meshing job as the tenant of `token`; returns its id.
pub async fn submit_as(app: &TestApp, token: &str, parts: &[(&str, Part)]) -> String {
    let (content_type, body) = curl_form(parts);
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .bearer_auth(token)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("request");
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap_or_default());
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Polls a job as the tenant of `token` until it has ended (or panics after `within`).
pub async fn wait_until_done_as(app: &TestApp, token: &str, id: &str, within: Duration) -> Value {
    let start = Instant::now();
    loop {
        let job: Value = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}")))
            .bearer_auth(token)
            .send()
            .await
            .expect("request")
            .json()
            .await
            .unwrap_or(Value::Null);
        if ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or("")) {
            return job;
        }
        assert!(
            start.elapsed() < within,
            "job {id} did not end within {within:?}: {job}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

//! The service against hostile or careless clients (issue 16): every request
//! is bounded before it costs memory, a wrong result is never a success, and
//! the server keeps answering `/healthz`. Memory is measured as the server
//! process' peak resident set (`VmHWM`), so those tests run the real binary.

mod common;

use common::*;
use serde_json::{json, Value};
use std::io::Write;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const DONE: Duration = Duration::from_secs(120);
const ROI: &str = r#"{"type": "sphere", "centre": [0, 0, 0], "radius": 4}"#;
/// The most a server may hold at its peak in these tests.
const MEMORY_CEILING: u64 = 1 << 30;

async fn healthy(client: &reqwest::Client, base: &str) {
    let r = tokio::time::timeout(
        Duration::from_secs(5),
        client.get(format!("{base}/healthz")).send(),
    )
    .await
    .expect("/healthz answers within 5 s")
    .expect("/healthz answers");
    assert_eq!(r.status(), 200);
}

async fn problem(r: reqwest::Response, status: u16, code: &str) -> String {
    assert_eq!(r.status().as_u16(), status);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["code"], code, "{body}");
    body["detail"].as_str().unwrap_or("").to_string()
}

async fn wait_done(client: &reqwest::Client, base: &str, id: &str) -> Value {
    wait_for(client, base, id, DONE, |job| {
        ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or(""))
    })
    .await
}

fn mesh_parts(budget: usize, options: Value) -> Vec<(&'static str, Part)> {
    vec![
        ("surface", file("sphere.off", sphere_off())),
        ("roi", text(ROI)),
        ("node_budget", text(budget.to_string())),
        ("options", text(options.to_string())),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn poison_options_are_bounded_before_they_cost_memory() {
    let data = tempfile::tempdir().unwrap();
    let (server, base) = start_server_with(
        data.path(),
        &[
            "--workers",
            "1",
            "--max-node-budget",
            "1000000",
            "--max-job-memory",
            "400MB",
        ],
    )
    .await;
    let pid = server.id().unwrap();
    let client = reqwest::Client::new();
    let jobs = format!("{base}/v1/jobs");

    // The background level: 8 is the limit, 9 and 2^32 - 1 are refused at once.
    for level in [9u64, 4_294_967_295] {
        let r = post_form(
            &client,
            jobs.clone(),
            &mesh_parts(3000, json!({"background_level": level})),
        )
        .await;
        let detail = problem(r, 422, "invalid_options").await;
        assert!(detail.contains("at most 8"), "{detail}");
        healthy(&client, &base).await;
    }
    // Level 8 is accepted and fails fast: 8 times the sphere's inside cells at
    // the first level past the budget exceed it long before 8^8 leaves exist.
    let r = post_form(
        &client,
        jobs.clone(),
        &mesh_parts(3000, json!({"background_level": 8})),
    )
    .await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let start = Instant::now();
    let job = wait_done(&client, &base, &id).await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "budget_too_small", "{job}");
    assert!(
        start.elapsed() < Duration::from_secs(10),
        "{:?}",
        start.elapsed()
    );
    healthy(&client, &base).await;

    // The node budget: the server's maximum is accepted, one more is not.
    let r = post_form(&client, jobs.clone(), &mesh_parts(1_000_001, json!({}))).await;
    problem(r, 422, "node_budget_out_of_range").await;
    // A budget within the maximum but past the job memory: refused, naming
    // the largest budget that fits; that one is accepted, one more is not.
    let r = post_form(&client, jobs.clone(), &mesh_parts(1_000_000, json!({}))).await;
    let detail = problem(r, 422, "exceeds_memory_limit").await;
    let fits: usize = detail
        .rsplit(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("the largest budget that fits ends the message: {detail}"));
    assert!((300_000..400_000).contains(&fits), "{detail}");
    let r = post_form(&client, jobs.clone(), &mesh_parts(fits + 1, json!({}))).await;
    problem(r, 422, "exceeds_memory_limit").await;
    let r = post_form(&client, jobs.clone(), &mesh_parts(fits, json!({}))).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = client
        .post(format!("{base}/v1/jobs/{id}/cancel"))
        .send()
        .await
        .unwrap();
    assert!([200, 202].contains(&r.status().as_u16()));
    wait_done(&client, &base, &id).await;

    // The other bounded options, at and past their limits.
    for (options, ok) in [
        (json!({"surface_share": 1.0}), true),
        (json!({"surface_share": 1.000001}), false),
        (json!({"surface_tolerance": 0.0}), false),
        (json!({"fit": {"max_quality_sweeps": 10000}}), true),
        (json!({"fit": {"max_quality_sweeps": 10001}}), false),
        (json!({"fit": {"relaxation_rings": 1001}}), false),
        (json!({"fit": {"max_steps": 1001}}), false),
    ] {
        let r = post_form(&client, jobs.clone(), &mesh_parts(3000, options.clone())).await;
        if ok {
            assert_eq!(r.status(), 202, "{options}");
            let id = r.json::<Value>().await.unwrap()["id"]
                .as_str()
                .unwrap()
                .to_string();
            wait_done(&client, &base, &id).await;
        } else {
            problem(r, 422, "invalid_options").await;
        }
        healthy(&client, &base).await;
    }
    let peak = peak_memory(pid);
    println!("server peak memory {} MB", peak >> 20);
    assert!(peak < MEMORY_CEILING, "{} MB", peak >> 20);
}

/// A compressed VTU of `points` points, all at the origin, in one zlib block
/// (a few hundred kilobytes for tens of millions of points).
fn zero_points_vtu(points: u64, claimed_points: u64) -> Vec<u8> {
    let raw = points * 24;
    let mut encoder = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
    let chunk = vec![0u8; 1 << 20];
    let mut left = raw;
    while left > 0 {
        let n = left.min(chunk.len() as u64) as usize;
        encoder.write_all(&chunk[..n]).unwrap();
        left -= n as u64;
    }
    let block = encoder.finish().unwrap();
    let mut out = format!(
        r#"<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64" compressor="vtkZLibDataCompressor"><UnstructuredGrid><Piece NumberOfPoints="{claimed_points}" NumberOfCells="0"><Points><DataArray type="Float64" NumberOfComponents="3" format="appended" offset="0"/></Points></Piece></UnstructuredGrid><AppendedData encoding="raw">_"#
    )
    .into_bytes();
    for word in [1u64, raw, raw, block.len() as u64] {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out.extend_from_slice(&block);
    out.extend_from_slice(b"</AppendedData></VTKFile>");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decompression_bomb_is_refused_before_it_inflates() {
    let data = tempfile::tempdir().unwrap();
    let (server, base) = start_server_with(data.path(), &["--workers", "1"]).await;
    let pid = server.id().unwrap();
    let client = reqwest::Client::new();
    // 1 GB of coordinates in ~1 MB: once behind a piece of 8 points, once
    // behind honest counts (then the file's inflation allowance stops it).
    let points = 41_666_667;
    for (claimed, expect) in [
        (8u64, "more than the piece's NumberOfPoints"),
        (points, "decompression bomb"),
    ] {
        let bomb = zero_points_vtu(points, claimed);
        assert!(bomb.len() < 2 << 20, "{} bytes", bomb.len());
        let r = post_form(
            &client,
            format!("{base}/v1/repair-jobs"),
            &[("mesh", file("bomb.vtu", bomb))],
        )
        .await;
        let detail = problem(r, 422, "invalid_mesh").await;
        assert!(detail.contains(expect), "{detail}");
        healthy(&client, &base).await;
    }
    let peak = peak_memory(pid);
    println!("server peak memory {} MB", peak >> 20);
    assert!(peak < 256 << 20, "{} MB", peak >> 20);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn self_intersecting_surfaces_are_refused_naming_two_triangles() {
    let app = spawn_app(|_| {}).await;
    // Two spheres overlapping, written as one surface.
    let (mut vertices, mut triangles) = icosphere([0.0; 3], 10.0, 2);
    let (v2, t2) = icosphere([8.0, 0.0, 0.0], 10.0, 2);
    let offset = vertices.len() as u32;
    let first_count = triangles.len();
    vertices.extend(v2);
    triangles.extend(t2.iter().map(|t| t.map(|i| i + offset)));
    let overlapping = off_text(&vertices, &triangles);
    // One sphere with a vertex pulled through the opposite side (a spike).
    let (mut spiked, sphere_triangles) = icosphere([0.0; 3], 10.0, 2);
    spiked[0] = [
        -spiked[0][0] * 1.5,
        -spiked[0][1] * 1.5,
        -spiked[0][2] * 1.5,
    ];
    let spike = off_text(&spiked, &sphere_triangles);
    for (name, surface) in [("overlapping", overlapping), ("spike", spike)] {
        let r = post_form(
            &app.client,
            app.url("/v1/jobs"),
            &[
                ("surface", file("s.off", surface)),
                ("roi", text(ROI)),
                ("node_budget", text("3000")),
            ],
        )
        .await;
        assert_eq!(r.status(), 422, "{name}");
        let body: Value = r.json().await.unwrap();
        let detail = body["detail"].as_str().unwrap();
        assert!(detail.contains("intersect"), "{name}: {body}");
        if name == "overlapping" {
            // One triangle of each sphere is named.
            let numbers: Vec<usize> = detail
                .split(|c: char| !c.is_ascii_digit())
                .filter_map(|n| n.parse().ok())
                .collect();
            assert!(
                numbers.iter().any(|&n| n < first_count)
                    && numbers
                        .iter()
                        .any(|&n| (first_count..2 * first_count).contains(&n)),
                "{detail}"
            );
        }
    }
    healthy(&app.client, &app.base).await;
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repair_that_leaves_invalid_cells_fails_and_keeps_its_report() {
    let app = spawn_app(|_| {}).await;
    // A corner of the block pulled through its cell: with the boundary
    // fixed, nothing may move it back.
    let folded = hex_block_vtk_moving((0, 0, 0), [1.6, 1.6, 1.6]);
    let r = post_form(
        &app.client,
        app.url("/v1/repair-jobs"),
        &[
            ("mesh", file("folded.vtk", folded.clone())),
            ("options", text(r#"{"boundary": "fixed"}"#)),
        ],
    )
    .await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.wait_until_done(&id, DONE).await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "unrepaired_cells", "{job}");
    let message = job["error"]["message"].as_str().unwrap();
    assert!(message.contains("still invalid"), "{message}");
    let report = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/report")))
        .send()
        .await
        .unwrap();
    assert_eq!(report.status(), 200, "the report of a refused run is kept");
    let report: Value = report.json().await.unwrap();
    let left = report["after"]["invalid_cells"].as_u64().unwrap();
    assert!(left > 0, "{report}");
    assert!(
        message.starts_with(&format!("{left} of 8 cells")),
        "{message}"
    );
    let mesh = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/mesh")))
        .send()
        .await
        .unwrap();
    assert_eq!(mesh.status(), 409, "no mesh of a failed job is served");

    // The command line exits non-zero in the same case, after writing both.
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("folded.vtk");
    std::fs::write(&input, &folded).unwrap();
    let output = dir.path().join("out.vtu");
    let report_path = dir.path().join("report.json");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_roimesh"))
        .args(["repair", "--input"])
        .arg(&input)
        .arg("--output")
        .arg(&output)
        .arg("--report")
        .arg(&report_path)
        .arg("--fix-boundary")
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("still invalid"), "{stderr}");
    assert!(output.exists() && report_path.exists());
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_inward_surface_and_merged_vertices_are_reported() {
    let app = spawn_app(|_| {}).await;
    let (vertices, triangles) = icosphere([0.0; 3], 10.0, 2);
    // Every triangle reversed, and each triangle's corners as copies of their own (as STL does).
    let mut soup = Vec::new();
    let mut soup_triangles = Vec::new();
    for t in &triangles {
        let base = soup.len() as u32;
        for &v in &[t[0], t[2], t[1]] {
            soup.push(vertices[v as usize]);
        }
        soup_triangles.push([base, base + 1, base + 2]);
    }
    let r = post_form(
        &app.client,
        app.url("/v1/jobs"),
        &[
            (
                "surface",
                file("inward.off", off_text(&soup, &soup_triangles)),
            ),
            ("roi", text(ROI)),
            ("node_budget", text("3000")),
        ],
    )
    .await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.wait_until_done(&id, DONE).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let report: Value = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/report")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let surface = &report["surface"];
    assert_eq!(surface["flipped"], true, "{surface}");
    assert_eq!(surface["flipped_components"], 1);
    // 320 triangles × 3 corners, 162 distinct vertices.
    assert_eq!(surface["merged_vertices"], 960 - 162, "{surface}");
    assert_eq!(surface["vertices"], 162);
    let warnings = report["warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.as_str().unwrap().contains("faced inwards")),
        "{warnings:?}"
    );
    app.stop().await;
}

/// Whether the server closed `stream` (EOF or reset) within `within`.
async fn closed_within(stream: &mut tokio::net::TcpStream, within: Duration) -> bool {
    let mut buf = [0u8; 1024];
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            // A 408 or similar answer before the close: keep reading.
            Ok(Ok(_)) => continue,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_slow_connections_are_closed_while_healthz_answers() {
    let app = spawn_app(|c| {
        c.header_read_timeout = Duration::from_secs(1);
        c.idle_timeout = Duration::from_secs(2);
        c.max_connections = Some(64);
    })
    .await;
    let addr = app.base.trim_start_matches("http://").to_string();
    // Idle connections that never send a byte.
    let mut idle = Vec::new();
    for _ in 0..40 {
        idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    // A slow-header client: a byte every 200 ms, never the end of the headers.
    let mut slow = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let trickle = tokio::spawn(async move {
        let start = Instant::now();
        for byte in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaa" {
            if slow.write_all(&[*byte]).await.is_err() {
                return (start.elapsed(), true);
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let closed = closed_within(&mut slow, Duration::from_secs(5)).await;
        (start.elapsed(), closed)
    });
    // A body that stops halfway: headers done, 10 of 1000 bytes sent.
    let mut stalled = tokio::net::TcpStream::connect(&addr).await.unwrap();
    stalled
        .write_all(b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"surface\"")
        .await
        .unwrap();
    // Meanwhile the server answers.
    let start = Instant::now();
    healthy(&app.client, &app.base).await;
    assert!(
        start.elapsed() < Duration::from_millis(500),
        "{:?}",
        start.elapsed()
    );
    // Every idle connection is closed after the header-read timeout.
    for stream in &mut idle {
        assert!(closed_within(stream, Duration::from_secs(3)).await);
    }
    let idle_closed = start.elapsed();
    assert!(idle_closed < Duration::from_secs(4), "{idle_closed:?}");
    let (slow_elapsed, slow_closed) = trickle.await.unwrap();
    assert!(slow_closed, "the slow-header connection is closed");
    assert!(slow_elapsed < Duration::from_secs(3), "{slow_elapsed:?}");
    assert!(closed_within(&mut stalled, Duration::from_secs(5)).await);
    healthy(&app.client, &app.base).await;
    println!(
        "idle closed after {idle_closed:?}, slow header after {slow_elapsed:?}, stalled body after {:?}",
        start.elapsed()
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_connection_limit_queues_connections_instead_of_failing() {
    let app = spawn_app(|c| {
        c.header_read_timeout = Duration::from_secs(1);
        c.max_connections = Some(8);
    })
    .await;
    let addr = app.base.trim_start_matches("http://").to_string();
    let mut idle = Vec::new();
    for _ in 0..8 {
        idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    // The ninth waits in the backlog until the idle ones time out, then is served.
    let start = Instant::now();
    let client = reqwest::Client::new();
    healthy(&client, &app.base).await;
    let waited = start.elapsed();
    assert!(
        waited > Duration::from_millis(500) && waited < Duration::from_secs(4),
        "{waited:?}"
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repeated_field_is_refused_and_the_bearer_scheme_is_case_insensitive() {
    let app = spawn_app(|c| c.tokens = Some("token-alice-1:alice".into())).await;
    let (content_type, body) = curl_form(&[
        ("surface", file("sphere.off", sphere_off())),
        ("roi", text(ROI)),
        ("node_budget", text("3000")),
        ("node_budget", text("5")),
    ]);
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let r = app
            .client
            .post(app.url("/v1/jobs"))
            .header("authorization", format!("{scheme} token-alice-1"))
            .header("content-type", content_type.clone())
            .body(body.clone())
            .send()
            .await
            .unwrap();
        let detail = problem(r, 422, "repeated_field").await;
        assert!(detail.contains("`node_budget`"), "{detail}");
    }
    app.stop().await;
}

#[tokio::test]
async fn start_up_refuses_ambiguous_tokens_and_an_open_public_bind() {
    let data = tempfile::tempdir().unwrap();
    let start = |configure: &dyn Fn(&mut roimesh::service::ServiceConfig)| {
        let mut config = roimesh::service::ServiceConfig::new(data.path());
        config.workers = Some(1);
        configure(&mut config);
        roimesh::service::build_app(config)
    };
    let err = |r: Result<_, roimesh::service::ServiceError>| match r {
        Ok(_) => panic!("the start-up must fail"),
        Err(e) => e.to_string(),
    };
    let e = err(start(&|c| c.tokens = Some("token-aaaa:alice,token-aaaa:bob".into())).await);
    assert!(e.contains("two tenants"), "{e}");
    let e = err(start(&|c| c.tokens = Some(String::new())).await);
    assert!(e.contains("ROIMESH_TOKENS is set but holds no"), "{e}");
    let e = err(start(&|c| c.bind = "0.0.0.0:8080".parse().unwrap()).await);
    assert!(e.contains("--no-auth"), "{e}");
    // With tokens, or the explicit choice, it starts.
    type Configure = fn(&mut roimesh::service::ServiceConfig);
    let open: Configure = |c| {
        c.bind = "0.0.0.0:8080".parse().unwrap();
        c.no_auth = true;
    };
    let with_tokens: Configure = |c| {
        c.bind = "0.0.0.0:8080".parse().unwrap();
        c.tokens = Some("token-aaaa:alice".into());
    };
    for configure in [open, with_tokens] {
        let configure = &configure;
        let (_, handle) = start(&|c| configure(c)).await.expect("starts");
        handle.shutdown().await;
    }
}

async fn submit_small_job(app: &TestApp) -> String {
    let r = post_form(
        &app.client,
        app.url("/v1/jobs"),
        &mesh_parts(3000, json!({})),
    )
    .await;
    assert_eq!(r.status(), 202);
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn downloads_resume_by_range_revalidate_by_etag_and_nothing_is_cached() {
    let app = spawn_app(|_| {}).await;
    let id = submit_small_job(&app).await;
    assert_eq!(app.wait_until_done(&id, DONE).await["status"], "succeeded");
    let get = |path: String, headers: Vec<(&'static str, String)>| {
        let mut request = app.client.get(app.url(&path));
        for (name, value) in headers {
            request = request.header(name, value);
        }
        async move { request.send().await.unwrap() }
    };
    let mesh_path = format!("/v1/jobs/{id}/mesh?format=vtk");
    let whole = get(mesh_path.clone(), vec![]).await;
    assert_eq!(whole.status(), 200);
    assert_eq!(whole.headers()["cache-control"], "no-store");
    assert_eq!(
        whole.headers()["content-type"],
        "application/vnd.vtk.legacy"
    );
    let etag = whole.headers()["etag"].to_str().unwrap().to_string();
    let bytes = whole.bytes().await.unwrap();
    assert!(bytes.len() > 1000);
    // The same tag: 304 and no body.
    let again = get(mesh_path.clone(), vec![("if-none-match", etag.clone())]).await;
    assert_eq!(again.status(), 304);
    // A range: exactly those bytes.
    let part = get(mesh_path.clone(), vec![("range", "bytes=100-199".into())]).await;
    assert_eq!(part.status(), 206);
    assert_eq!(
        part.headers()["content-range"],
        format!("bytes 100-199/{}", bytes.len()).as_str()
    );
    assert_eq!(&part.bytes().await.unwrap()[..], &bytes[100..200]);
    let past = get(
        mesh_path.clone(),
        vec![("range", format!("bytes={}-", bytes.len() + 10))],
    )
    .await;
    assert_eq!(past.status(), 416);
    // Job views, reports and errors are not cached either.
    for path in [
        format!("/v1/jobs/{id}"),
        format!("/v1/jobs/{id}/report"),
        "/v1/jobs".to_string(),
        format!("/v1/jobs/{}", uuid_like()),
    ] {
        let r = get(path.clone(), vec![]).await;
        assert_eq!(r.headers()["cache-control"], "no-store", "{path}");
    }
    // The API's description is served.
    let spec = get("/v1/openapi.yaml".into(), vec![]).await;
    assert_eq!(spec.status(), 200);
    assert_eq!(
        spec.text().await.unwrap(),
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/api/openapi.yaml")).unwrap()
    );
    app.stop().await;
}

fn uuid_like() -> &'static str {
    "00000000-0000-4000-8000-000000000000"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_jobs_and_their_files_expire_after_the_retention() {
    let app = spawn_app(|c| c.retention = Duration::from_secs(2)).await;
    let id = submit_small_job(&app).await;
    assert_eq!(app.wait_until_done(&id, DONE).await["status"], "succeeded");
    let dir = app.data.path().join("jobs").join(&id);
    assert!(dir.join("result/mesh.vtu").exists());
    let start = Instant::now();
    loop {
        let (status, _) = app.get_json(&format!("/v1/jobs/{id}")).await;
        if status == 404 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "not removed");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The row goes first (never served again), the files right after.
    let start = Instant::now();
    while dir.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "its files are removed with it"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;
}

/// The same form as [`curl_form`] under another boundary (a retrying
/// client library draws a new one for each attempt).
fn reboundary(content_type: &str, body: &[u8]) -> (String, Vec<u8>) {
    let old = content_type.split("boundary=").nth(1).unwrap();
    let new = "----retry-boundary-9f86d081884c7d65";
    let text = body.to_vec();
    let mut out = Vec::with_capacity(text.len());
    let mut i = 0;
    while i < text.len() {
        if text[i..].starts_with(old.as_bytes()) {
            out.extend_from_slice(new.as_bytes());
            i += old.len();
        } else {
            out.push(text[i]);
            i += 1;
        }
    }
    (format!("multipart/form-data; boundary={new}"), out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_submission_returns_the_original_job_even_after_a_restart() {
    let data = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let (server, base) = start_server_with(data.path(), &["--workers", "1"]).await;
    let (content_type, body) = curl_form(&mesh_parts(3000, json!({})));
    let send = |base: String, content_type: String, body: Vec<u8>, key: &'static str| {
        let request = client
            .post(format!("{base}/v1/jobs"))
            .header("content-type", content_type)
            .header("idempotency-key", key)
            .body(body);
        async move { request.send().await.unwrap() }
    };
    let first = send(
        base.clone(),
        content_type.clone(),
        body.clone(),
        "order-4711",
    )
    .await;
    assert_eq!(first.status(), 202);
    let id = first.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // The server dies and comes back on the same data directory.
    drop(server);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (_server, base) = start_server_with(data.path(), &["--workers", "1"]).await;
    let (retry_type, retry_body) = reboundary(&content_type, &body);
    assert_ne!(retry_body, body);
    let retry = send(
        base.clone(),
        retry_type.clone(),
        retry_body.clone(),
        "order-4711",
    )
    .await;
    assert_eq!(retry.status(), 200);
    assert_eq!(
        retry.headers()["location"],
        format!("/v1/jobs/{id}").as_str()
    );
    assert_eq!(retry.headers()["idempotent-replayed"], "true");
    assert_eq!(retry.json::<Value>().await.unwrap()["id"], id.as_str());
    // The same key with another request is refused, naming the job.
    let (other_type, other_body) = curl_form(&mesh_parts(2500, json!({})));
    let r = send(
        base.clone(),
        other_type.clone(),
        other_body.clone(),
        "order-4711",
    )
    .await;
    let detail = problem(r, 422, "idempotency_key_reused").await;
    assert!(detail.contains(&id), "{detail}");
    // Another key is another job; the list holds exactly two.
    let r = send(base.clone(), other_type, other_body, "order-4712").await;
    assert_eq!(r.status(), 202);
    let list: Value = client
        .get(format!("{base}/v1/jobs"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 2, "{list}");
    // A malformed key is a 400.
    let r = client
        .post(format!("{base}/v1/jobs"))
        .header("content-type", retry_type)
        .header("idempotency-key", "")
        .body(retry_body)
        .send()
        .await
        .unwrap();
    problem(r, 400, "invalid_idempotency_key").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_belong_to_their_tenant() {
    let app = spawn_app(|c| c.tokens = Some("token-alice-1:alice,token-bob-22:bob".into())).await;
    let (content_type, body) = curl_form(&mesh_parts(3000, json!({})));
    let mut ids = Vec::new();
    for token in ["token-alice-1", "token-bob-22", "token-alice-1"] {
        let r = app
            .client
            .post(app.url("/v1/jobs"))
            .bearer_auth(token)
            .header("content-type", content_type.clone())
            .header("idempotency-key", "same-key-1")
            .body(body.clone())
            .send()
            .await
            .unwrap();
        ids.push((
            r.status().as_u16(),
            r.json::<Value>().await.unwrap()["id"].clone(),
        ));
    }
    assert_eq!(ids[0].0, 202);
    assert_eq!(ids[1].0, 202, "bob's key is his own");
    assert_ne!(ids[0].1, ids[1].1);
    assert_eq!(ids[2], (200, ids[0].1.clone()), "alice's retry");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_share_a_full_queue_and_are_served_in_turn() {
    let app = spawn_app(|c| {
        c.workers = Some(1);
        c.queue_capacity = 4;
        c.tenant_queue_share = 0.5;
        c.tokens = Some("token-alice-1:alice,token-bob-22:bob".into());
    })
    .await;
    let long = || {
        curl_form(&[
            ("surface", file("sphere.off", big_sphere_off())),
            ("roi", text(ROI)),
            ("node_budget", text(LONG_BUDGET.to_string())),
        ])
    };
    let submit = |token: &'static str| {
        let (content_type, body) = long();
        let request = app
            .client
            .post(app.url("/v1/jobs"))
            .bearer_auth(token)
            .header("content-type", content_type)
            .body(body);
        async move { request.send().await.unwrap() }
    };
    let id = |r: reqwest::Response| async move {
        r.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string()
    };
    // Alice: one running, two queued (her share of a queue of 4), the next refused.
    let get = |job: String, token: &'static str| {
        let request = app
            .client
            .get(app.url(&format!("/v1/jobs/{job}")))
            .bearer_auth(token);
        async move { request.send().await.unwrap().json::<Value>().await.unwrap() }
    };
    let running = id(submit("token-alice-1").await).await;
    let start = Instant::now();
    while get(running.clone(), "token-alice-1").await["status"] == "queued" {
        assert!(start.elapsed() < DONE);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut alice_queued = Vec::new();
    for _ in 0..2 {
        let r = submit("token-alice-1").await;
        assert_eq!(r.status(), 202);
        alice_queued.push(id(r).await);
    }
    let refused = submit("token-alice-1").await;
    assert!(refused.headers().contains_key("retry-after"));
    problem(refused, 429, "tenant_queue_full").await;
    // Bob still gets in, though Alice's jobs came first.
    let r = submit("token-bob-22").await;
    assert_eq!(r.status(), 202);
    let bob = id(r).await;
    // When Alice's run ends, Bob's job is the next to run.
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{running}/cancel")))
        .bearer_auth("token-alice-1")
        .send()
        .await
        .unwrap();
    assert!([200, 202].contains(&r.status().as_u16()));
    let start = Instant::now();
    loop {
        let state = get(bob.clone(), "token-bob-22").await;
        if state["status"] != "queued" {
            break;
        }
        assert!(start.elapsed() < DONE, "{state}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    for queued in &alice_queued {
        assert_eq!(
            get(queued.clone(), "token-alice-1").await["status"],
            "queued"
        );
    }
    // Clean up quickly.
    for (job, token) in alice_queued
        .iter()
        .map(|j| (j, "token-alice-1"))
        .chain([(&bob, "token-bob-22")])
    {
        let _ = app
            .client
            .post(app.url(&format!("/v1/jobs/{job}/cancel")))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
    }
    app.stop().await;
}

/// Sets the file-size limit (soft) of a running process, keeping its hard limit.
fn set_file_size_limit(pid: u32, bytes: u64) {
    let mut old = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: prlimit reads and writes only the structs given.
    let got = unsafe {
        libc::prlimit(
            pid as libc::pid_t,
            libc::RLIMIT_FSIZE,
            std::ptr::null(),
            &mut old,
        )
    };
    assert_eq!(got, 0, "prlimit: {}", std::io::Error::last_os_error());
    let new = libc::rlimit {
        rlim_cur: bytes.min(old.rlim_max),
        rlim_max: old.rlim_max,
    };
    let set = unsafe {
        libc::prlimit(
            pid as libc::pid_t,
            libc::RLIMIT_FSIZE,
            &new,
            std::ptr::null_mut(),
        )
    };
    assert_eq!(set, 0, "prlimit: {}", std::io::Error::last_os_error());
}

fn waiting_for_storage(job: &Value) -> bool {
    job["status"] == "queued" && job["error"]["code"] == "storage_full"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_is_a_clear_error_and_the_server_recovers_when_there_is_room() {
    // The disk is "full" for any file past 1 MiB: the server's file-size
    // limit (no mount needed); SIGXFSZ is ignored as a server must, so the
    // write fails with EFBIG instead of killing the process.
    let data = tempfile::tempdir().unwrap();
    let (server, base) = start_server_with(data.path(), &["--workers", "1"]).await;
    let pid = server.id().unwrap();
    set_file_size_limit(pid, 1 << 20);
    let client = reqwest::Client::new();
    // An upload larger than the limit: nothing is stored, 507 with Retry-After.
    let (v, t) = icosphere([0.0; 3], 10.0, 6);
    let big = off_text(&v, &t);
    assert!(big.len() > 2 << 20);
    let r = post_form(
        &client,
        format!("{base}/v1/jobs"),
        &[
            ("surface", file("big.off", big)),
            ("roi", text(ROI)),
            ("node_budget", text("3000")),
        ],
    )
    .await;
    assert!(r.headers().contains_key("retry-after"));
    let detail = problem(r, 507, "storage_full").await;
    assert!(detail.contains("nothing was stored"), "{detail}");
    let listed: Value = client
        .get(format!("{base}/v1/jobs"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        listed["jobs"].as_array().unwrap().len(),
        0,
        "no job was created"
    );
    assert_eq!(
        std::fs::read_dir(data.path().join("incoming"))
            .unwrap()
            .count(),
        0,
        "the refused upload's spool file is gone"
    );
    healthy(&client, &base).await;
    // A job whose results outgrow the limit waits in the queue with the
    // reason, runs again after a backoff, and after its third attempt fails
    // with that code, not as an internal error.
    let id = submit_form(&client, &base, &mesh_parts(12_000, json!({}))).await;
    let waiting = wait_for(&client, &base, &id, DONE, waiting_for_storage).await;
    assert_eq!(waiting["attempts"], 1, "{waiting}");
    assert!(
        waiting["error"]["message"]
            .as_str()
            .unwrap()
            .contains("runs again once there is room"),
        "{waiting}"
    );
    healthy(&client, &base).await;
    let job = wait_done(&client, &base, &id).await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "storage_full", "{job}");
    assert_eq!(job["attempts"], 3, "{job}");
    healthy(&client, &base).await;
    // Room comes back while a job waits: it runs again by itself and succeeds.
    let id = submit_form(&client, &base, &mesh_parts(12_000, json!({}))).await;
    wait_for(&client, &base, &id, DONE, waiting_for_storage).await;
    set_file_size_limit(pid, u64::MAX);
    let job = wait_done(&client, &base, &id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    assert!(job["error"].is_null(), "{job}");
    drop(server);
}

/// A tmpfs mounted for one test, unmounted when dropped.
struct SmallFilesystem {
    dir: tempfile::TempDir,
}

impl SmallFilesystem {
    /// `None` where mounting is not permitted (not root, or a container
    /// without CAP_SYS_ADMIN).
    fn mount(size: &str) -> Option<SmallFilesystem> {
        let dir = tempfile::tempdir().unwrap();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        mounted.then_some(SmallFilesystem { dir })
    }

    fn path(&self) -> &std::path::Path {
        self.dir.path()
    }

    fn free(&self) -> u64 {
        let out = std::process::Command::new("df")
            .args(["--output=avail", "-B1"])
            .arg(self.path())
            .output()
            .unwrap();
        let text = String::from_utf8(out.stdout).unwrap();
        text.lines().nth(1).unwrap().trim().parse().unwrap()
    }

    /// Grows `filler` until `leave` bytes are free.
    fn fill_to(&self, leave: u64) {
        let free = self.free();
        let filler = self.path().join("filler");
        let len = std::fs::metadata(&filler).map_or(0, |m| m.len());
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&filler)
            .unwrap();
        let more = free.saturating_sub(leave);
        let block = vec![1u8; 64 << 10];
        let mut written = 0;
        while written < more {
            let n = block.len().min((more - written) as usize);
            file.write_all(&block[..n]).unwrap();
            written += n as u64;
        }
        file.sync_all().unwrap();
        assert!(std::fs::metadata(&filler).unwrap().len() >= len);
    }
}

impl Drop for SmallFilesystem {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(self.dir.path())
            .status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_a_full_filesystem_jobs_wait_and_run_again_once_there_is_room() {
    let Some(disk) = SmallFilesystem::mount("32m") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN)");
        return;
    };
    let data = disk.path().join("data");
    let (mut server, base) =
        start_server_with(&data, &["--workers", "1", "--min-free-space", "1MiB"]).await;
    let client = reqwest::Client::new();
    // Room for the inputs and the database, not for the results.
    disk.fill_to(1_500_000);
    let id = submit_form(&client, &base, &mesh_parts(12_000, json!({}))).await;
    let waiting = wait_for(&client, &base, &id, DONE, waiting_for_storage).await;
    assert_eq!(waiting["attempts"], 1, "{waiting}");
    // Fuller still: not ready, and the job stays queued past its backoff.
    disk.fill_to(200_000);
    let (status, ready): (u16, Value) = {
        let r = client.get(format!("{base}/readyz")).send().await.unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    };
    assert_eq!(status, 503, "{ready}");
    tokio::time::sleep(Duration::from_secs(4)).await;
    let still = get_job(&client, &base, id.as_str()).await;
    assert!(waiting_for_storage(&still), "{still}");
    assert_eq!(
        still["attempts"], 1,
        "no attempt while there is no room: {still}"
    );
    healthy(&client, &base).await;
    // Space comes back: the job runs again by itself and succeeds.
    std::fs::remove_file(disk.path().join("filler")).unwrap();
    let job = wait_done(&client, &base, &id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    let r = client
        .get(format!("{base}/v1/jobs/{id}/mesh"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        server.try_wait().unwrap().is_none(),
        "the server lived through the full disk"
    );
    drop(server);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readiness_fails_while_the_data_directory_is_nearly_full() {
    let app = spawn_app(|c| c.min_free_space = usize::MAX / 2).await;
    let (status, body) = app.get_json("/readyz").await;
    assert_eq!(status, 503, "{body}");
    assert_eq!(body["code"], "not_ready");
    assert!(body["detail"].as_str().unwrap().contains("free"), "{body}");
    healthy(&app.client, &app.base).await;
    app.stop().await;
    // Ready once its workers have started (on a loaded machine, a moment
    // after the app is built).
    let app = spawn_app(|_| {}).await;
    let start = std::time::Instant::now();
    loop {
        let (status, body) = app.get_json("/readyz").await;
        if status == 200 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{body}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;
}

/// A form as a stream of chunks: the sphere's OFF padded with comment lines
/// to `padding` bytes, the RoI and the budget; sent chunked (no length), as
/// the 256 MB uploads that once took 1.25 GB of the server's memory were.
fn padded_upload(padding: usize) -> (String, reqwest::Body) {
    use futures_util::stream;
    let boundary = "roimesh-padded-upload-7c1d";
    let head = format!(
        "--{boundary}\r\ncontent-disposition: form-data; name=\"surface\"; filename=\"padded.off\"\r\ncontent-type: application/octet-stream\r\n\r\n{}",
        sphere_off()
    );
    let tail = format!(
        "\r\n--{boundary}\r\ncontent-disposition: form-data; name=\"roi\"\r\n\r\n{ROI}\r\n--{boundary}\r\ncontent-disposition: form-data; name=\"node_budget\"\r\n\r\n2000\r\n--{boundary}--\r\n"
    );
    let line = format!("# {}\n", "x".repeat(125));
    let block: axum::body::Bytes = line.repeat((256 << 10) / line.len()).into();
    let blocks = padding.div_ceil(block.len());
    let chunks = std::iter::once(axum::body::Bytes::from(head))
        .chain(std::iter::repeat_n(block, blocks))
        .chain(std::iter::once(axum::body::Bytes::from(tail)))
        .map(Ok::<_, std::io::Error>);
    (
        format!("multipart/form-data; boundary={boundary}"),
        reqwest::Body::wrap_stream(stream::iter(chunks)),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn six_concurrent_200_mb_uploads_stream_to_disk_in_bounded_memory() {
    const UPLOAD: usize = 200_000_000;
    let data = tempfile::tempdir().unwrap();
    let (server, base) = start_server_with(data.path(), &["--workers", "2"]).await;
    let pid = server.id().unwrap();
    let client = reqwest::Client::new();
    let uploads = (0..6).map(|_| {
        let (content_type, body) = padded_upload(UPLOAD);
        let request = client
            .post(format!("{base}/v1/jobs"))
            .header("content-type", content_type)
            .body(body)
            .send();
        async move {
            let r = request.await.expect("the server answers");
            let status = r.status().as_u16();
            let body: Value = r.json().await.unwrap();
            assert_eq!(status, 202, "{body}");
            body["id"].as_str().unwrap().to_string()
        }
    });
    let started = Instant::now();
    let ids = futures_util::future::join_all(uploads).await;
    let uploaded = started.elapsed();
    healthy(&client, &base).await;
    for id in &ids {
        let job = wait_done(&client, &base, id).await;
        assert_eq!(job["status"], "succeeded", "{job}");
        let input = data.path().join(format!("jobs/{id}/input/surface.off"));
        assert!(std::fs::metadata(&input).unwrap().len() as usize > UPLOAD);
    }
    let peak = peak_memory(pid);
    eprintln!(
        "6 x {} MB uploads: all accepted in {:.1} s, every job succeeded, server peak resident memory {} MB",
        UPLOAD / 1_000_000,
        uploaded.as_secs_f64(),
        peak / 1_000_000
    );
    assert!(peak < 300_000_000, "peak {peak} bytes");
    assert_eq!(
        std::fs::read_dir(data.path().join("incoming"))
            .unwrap()
            .count(),
        0,
        "every spooled upload was moved into its job"
    );
    drop(server);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bus_error_ends_the_server_with_a_line_saying_why() {
    use std::os::unix::process::ExitStatusExt;
    let data = tempfile::tempdir().unwrap();
    let mut child = server_command(data.path(), &[])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let base = listening_on(&mut child).await;
    healthy(&reqwest::Client::new(), &base).await;
    // What the kernel sends when a mapped page of a full filesystem is touched.
    // SAFETY: kill only signals the child this test started.
    assert_eq!(
        unsafe { libc::kill(child.id().unwrap() as i32, libc::SIGBUS) },
        0
    );
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .await
        .unwrap();
    let status = child.wait().await.unwrap();
    assert_eq!(status.signal(), Some(libc::SIGBUS), "{status:?}");
    assert!(
        stderr.contains("roimesh: fatal: SIGBUS") && stderr.contains("filesystem is full"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_bodies_hold_the_upload_budget_without_deadlock_and_unsized_ones_are_bounded() {
    // A budget of 1 MiB and a JSON body larger than it, so it holds all of
    // it: the submission must still be checked and answered (it asks for
    // nothing more while holding it; an earlier version asked for 1 KiB more
    // and waited for ever).
    let app = spawn_app(|c| c.upload_memory = 1 << 20).await;
    let (v, t) = icosphere([0.0; 3], 10.0, 2);
    let mut body = json!({
        "surface": {"vertices": v, "triangles": t},
        "rois": [serde_json::from_str::<Value>(ROI).unwrap()],
        "node_budget": 2000,
    })
    .to_string();
    body.push_str(&" ".repeat((1 << 20) + 4096 - body.len()));
    let r = tokio::time::timeout(
        Duration::from_secs(20),
        app.client
            .post(app.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(body)
            .send(),
    )
    .await
    .expect("answered, not stuck on the budget")
    .unwrap();
    assert_eq!(r.status(), 202);
    // Without Content-Length a JSON body may be at most 16 MiB. The server
    // answers 413 and closes while the client may still be writing the rest:
    // then the client sees a broken pipe instead of the answer (a race of
    // the client, not of the server), and the request is made again.
    let mut answered = None;
    for _ in 0..5 {
        let chunk = axum::body::Bytes::from(vec![b' '; 1 << 20]);
        let chunks = std::iter::once(axum::body::Bytes::from_static(b"{"))
            .chain(std::iter::repeat_n(chunk, 17))
            .map(Ok::<_, std::io::Error>);
        match app
            .client
            .post(app.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
                chunks,
            )))
            .send()
            .await
        {
            Ok(r) => {
                answered = Some(r);
                break;
            }
            Err(e) if e.is_request() => continue,
            Err(e) => panic!("{e}"),
        }
    }
    let r = answered.expect("an answer within five tries");
    let detail = problem(r, 413, "payload_too_large").await;
    assert!(detail.contains("Content-Length"), "{detail}");
    healthy(&app.client, &app.base).await;
    app.stop().await;
}

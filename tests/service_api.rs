//! The service over real HTTP: the real server on an ephemeral port, the real
//! pipeline, a real client.

mod common;

use common::*;
use futures_util::StreamExt;
use serde_json::{json, Value};
use std::time::Duration;

const DONE: Duration = Duration::from_secs(120);

fn problem_code(body: &Value) -> &str {
    body["code"].as_str().unwrap_or("")
}

async fn submit_curl(app: &TestApp, parts: &[(&str, Part)]) -> reqwest::Response {
    let (content_type, body) = curl_form(parts);
    app.client
        .post(app.url("/v1/jobs"))
        .header("content-type", content_type)
        .header("user-agent", "curl/7.88.1")
        .header("accept", "*/*")
        .body(body)
        .send()
        .await
        .expect("request")
}

async fn submit_small(app: &TestApp) -> String {
    let r = submit_curl(
        app,
        &[
            ("surface", file("sphere.off", sphere_off())),
            ("roi", text(ROI_SPHERE)),
            ("node_budget", text(SMALL_BUDGET.to_string())),
        ],
    )
    .await;
    assert_eq!(r.status(), 202);
    let job: Value = r.json().await.unwrap();
    job["id"].as_str().unwrap().to_string()
}

/// Asserts a problem+json answer and returns its body.
async fn expect_problem(r: reqwest::Response, status: u16, code: &str) -> Value {
    assert_eq!(r.status().as_u16(), status);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let body: Value = r.json().await.unwrap();
    assert_eq!(problem_code(&body), code, "{body}");
    assert_eq!(body["status"], status);
    assert_eq!(body["type"], format!("urn:roimesh:problem:{code}"));
    assert!(!body["detail"].as_str().unwrap_or("").is_empty());
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_curl_upload_runs_to_success_and_every_format_downloads() {
    let app = spawn_app(|_| {}).await;
    let r = submit_curl(
        &app,
        &[
            ("surface", file("sphere.off", sphere_off())),
            ("roi", text(ROI_SPHERE)),
            ("node_budget", text(SMALL_BUDGET.to_string())),
            ("options", text(r#"{"cube_root": true, "units": "mm"}"#)),
        ],
    )
    .await;
    assert_eq!(r.status(), 202);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let accepted: Value = r.json().await.unwrap();
    let id = accepted["id"].as_str().unwrap().to_string();
    assert_eq!(accepted["status"], "queued");
    assert_eq!(accepted["kind"], "mesh");
    assert_eq!(location, format!("/v1/jobs/{id}"));
    let parsed = uuid::Uuid::parse_str(&id).unwrap();
    assert_eq!(parsed.get_version_num(), 4);

    let job = app.wait_until_done(&id, DONE).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["progress"]["fraction"], 1.0);
    assert!(job["started_at"].is_string() && job["finished_at"].is_string());
    let nodes = job["summary"]["nodes"].as_u64().unwrap();
    let cells = job["summary"]["cells"].as_u64().unwrap();
    assert!(nodes > 8 && nodes <= SMALL_BUDGET as u64, "{job}");
    assert!(cells > 0);

    // Every format, by ?format= and by Accept; the VTU parses back to the same mesh.
    for (format, media, marker) in [
        ("vtu", "application/vnd.vtk.vtu+xml", "<VTKFile"),
        ("vtk", "application/vnd.vtk.legacy", "# vtk DataFile"),
        ("msh", "application/vnd.gmsh.msh", "$MeshFormat"),
        ("inp", "application/vnd.abaqus.inp", "*NODE"),
        (
            "feb",
            "application/vnd.febio.feb+xml",
            "<febio_spec version=\"4.0\">",
        ),
    ] {
        let by_query = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}/mesh?format={format}")))
            .send()
            .await
            .unwrap();
        assert_eq!(by_query.status(), 200);
        assert_eq!(by_query.headers()["content-type"], media);
        let bytes = by_query.bytes().await.unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(
            text.to_ascii_uppercase()
                .contains(&marker.to_ascii_uppercase()),
            "{format}: {}",
            &text[..text.len().min(200)]
        );
        let by_accept = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}/mesh")))
            .header("accept", media)
            .send()
            .await
            .unwrap();
        assert_eq!(by_accept.headers()["content-type"], media);
        assert_eq!(
            by_accept.bytes().await.unwrap(),
            bytes,
            "{format}: the same file either way"
        );
        // Every file names its units, the release and the job in its header.
        let head: String = text.lines().take(12).collect::<Vec<_>>().join("\n");
        assert!(
            head.contains("mm")
                && head.contains(&id)
                && head.contains(roimesh::io::ROIMESH_VERSION),
            "{format}: {head}"
        );
        let volume_format = roimesh::io::VolumeFormat::from_extension(format).unwrap();
        let mesh = roimesh::io::read_volume(&bytes, volume_format)
            .unwrap_or_else(|e| panic!("the {format} file reads back: {e}"));
        assert_eq!(mesh.points.len() as u64, nodes, "{format}");
        assert_eq!(mesh.cells.len() as u64, cells, "{format}");
        assert!(mesh.check_topology().is_ok());
    }
    let default = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/mesh")))
        .send()
        .await
        .unwrap();
    assert_eq!(
        default.headers()["content-type"],
        "application/vnd.vtk.vtu+xml"
    );
    let unacceptable = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/mesh")))
        .header("accept", "image/png")
        .send()
        .await
        .unwrap();
    expect_problem(unacceptable, 406, "not_acceptable").await;

    let report = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/report")))
        .send()
        .await
        .unwrap();
    assert_eq!(report.status(), 200);
    assert_eq!(report.headers()["content-type"], "application/json");
    let report: Value = report.json().await.unwrap();
    assert!(
        report.as_object().is_some_and(|o| !o.is_empty()),
        "{report}"
    );
    assert_eq!(report["provenance"]["units"], "mm", "{report}");
    assert_eq!(report["provenance"]["job_id"], id.as_str());
    assert_eq!(
        report["provenance"]["roimesh_version"],
        roimesh::io::ROIMESH_VERSION
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_submissions_take_arrays_or_file_content() {
    let app = spawn_app(|_| {}).await;
    let (vertices, triangles) = icosphere([0.0; 3], 10.0, 2);
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&json!({
            "surface": {"vertices": vertices, "triangles": triangles},
            "rois": [{"type": "box", "min": [-2, -2, -2], "max": [2, 2, 2]}],
            "node_budget": SMALL_BUDGET,
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let arrays: Value = r.json().await.unwrap();
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&json!({
            "surface": {"format": "off", "content": sphere_off()},
            "roi": {"type": "capsule", "a": [-5, 0, 0], "b": [5, 0, 0], "radius": 1.5},
            "node_budget": SMALL_BUDGET,
            "options": {"cube_root": false},
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let content: Value = r.json().await.unwrap();
    for job in [arrays, content] {
        let done = app.wait_until_done(job["id"].as_str().unwrap(), DONE).await;
        assert_eq!(done["status"], "succeeded", "{done}");
    }
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_event_stream_follows_the_job_to_its_end() {
    let app = spawn_app(|_| {}).await;
    let id = submit_small(&app).await;
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let mut body = String::new();
    let mut stream = r.bytes_stream();
    // The stream closes by itself after the terminal status.
    let read = tokio::time::timeout(DONE, async {
        while let Some(chunk) = stream.next().await {
            body.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
        }
    })
    .await;
    assert!(read.is_ok(), "the stream ended: {body}");
    let events: Vec<(String, Value)> = body
        .split("\n\n")
        .filter_map(|block| {
            let name = block.lines().find_map(|l| l.strip_prefix("event: "))?;
            let data = block.lines().find_map(|l| l.strip_prefix("data: "))?;
            Some((name.to_string(), serde_json::from_str(data).ok()?))
        })
        .collect();
    let (last_name, last) = events.last().expect("events");
    assert_eq!(last_name, "status");
    assert_eq!(last["status"], "succeeded", "{body}");
    assert!(events.iter().all(|(_, d)| d["id"] == id.as_str()));
    // Progress fractions of a stage never go backwards.
    let mut seen: std::collections::HashMap<String, f64> = Default::default();
    for (name, data) in &events {
        if name == "progress" {
            let stage = data["stage"].as_str().unwrap().to_string();
            let f = data["fraction"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&f));
            let previous = seen.insert(stage.clone(), f).unwrap_or(0.0);
            assert!(f >= previous, "stage {stage} went from {previous} to {f}");
        }
    }
    assert!(seen.contains_key("writing"), "{body}");
    // A finished job's stream is its final status only.
    let again = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(again.matches("event: status").count(), 1, "{again}");
    assert!(again.contains("\"succeeded\""));
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_cancel_while_queued_or_running_and_finished_ones_delete() {
    let app = spawn_app(|c| c.workers = Some(1)).await;
    // Long jobs keep the only worker busy, so the last one waits in the queue.
    let long: Vec<String> = {
        let mut ids = Vec::new();
        for _ in 0..2 {
            let r = submit_curl(
                &app,
                &[
                    ("surface", file("sphere.off", big_sphere_off())),
                    ("roi", text(ROI_SPHERE)),
                    ("node_budget", text(LONG_BUDGET.to_string())),
                ],
            )
            .await;
            assert_eq!(r.status(), 202);
            ids.push(
                r.json::<Value>().await.unwrap()["id"]
                    .as_str()
                    .unwrap()
                    .to_string(),
            );
        }
        ids
    };
    let queued = &long[1];
    let (_, before) = app.get_json(&format!("/v1/jobs/{queued}")).await;
    assert_eq!(before["status"], "queued");
    // Deleting is not cancelling: a job not finished is a 409 and stays.
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{queued}")))
        .send()
        .await
        .unwrap();
    expect_problem(r, 409, "job_not_finished").await;
    let (_, still) = app.get_json(&format!("/v1/jobs/{queued}")).await;
    assert_eq!(still["status"], "queued");
    let cancel = |id: String| {
        let request = app.client.post(app.url(&format!("/v1/jobs/{id}/cancel")));
        async move { request.send().await.unwrap() }
    };
    let r = cancel(queued.clone()).await;
    assert_eq!(r.status(), 200);
    let cancelled: Value = r.json().await.unwrap();
    assert_eq!(cancelled["status"], "cancelled");
    assert_eq!(cancelled["error"]["code"], "cancelled");
    // A retried cancel answers the same, and the job is still there...
    let r = cancel(queued.clone()).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "cancelled");
    // ... until it is deleted; a retried delete is then a 404.
    let delete = |id: String| {
        let request = app.client.delete(app.url(&format!("/v1/jobs/{id}")));
        async move { request.send().await.unwrap() }
    };
    assert_eq!(delete(queued.clone()).await.status(), 204);
    expect_problem(delete(queued.clone()).await, 404, "not_found").await;

    let running = &long[0];
    let job = app.wait_until_running(running, DONE).await;
    assert_eq!(
        job["status"], "running",
        "the long job is still running: {job}"
    );
    let r = cancel(running.clone()).await;
    assert!([200, 202].contains(&r.status().as_u16()));
    let done = app.wait_until_done(running, DONE).await;
    assert_eq!(done["status"], "cancelled", "{done}");
    let mesh = app
        .client
        .get(app.url(&format!("/v1/jobs/{running}/mesh")))
        .send()
        .await
        .unwrap();
    expect_problem(mesh, 409, "job_not_succeeded").await;

    // A finished job deletes with its files; then it is gone.
    let small = submit_small(&app).await;
    assert_eq!(
        app.wait_until_done(&small, DONE).await["status"],
        "succeeded"
    );
    let dir = app.data.path().join("jobs").join(&small);
    assert!(dir.join("result/mesh.vtu").exists());
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{small}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(!dir.exists());
    // A finished job cannot be cancelled.
    let r = cancel(long[0].clone()).await;
    assert_eq!(r.status(), 200, "cancelled already: idempotent");
    let other = submit_small(&app).await;
    app.wait_until_done(&other, DONE).await;
    expect_problem(cancel(other.clone()).await, 409, "job_finished").await;
    let gone = app
        .client
        .get(app.url(&format!("/v1/jobs/{small}")))
        .send()
        .await
        .unwrap();
    expect_problem(gone, 404, "not_found").await;
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_list_is_newest_first_paginated_and_filtered() {
    let app = spawn_app(|_| {}).await;
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(submit_small(&app).await);
    }
    for id in &ids {
        app.wait_until_done(id, DONE).await;
    }
    let newest_first: Vec<String> = ids.iter().rev().cloned().collect();
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let path = match &cursor {
            Some(c) => format!("/v1/jobs?limit=2&cursor={c}"),
            None => "/v1/jobs?limit=2".to_string(),
        };
        let (status, page) = app.get_json(&path).await;
        assert_eq!(status, 200);
        pages += 1;
        for job in page["jobs"].as_array().unwrap() {
            seen.push(job["id"].as_str().unwrap().to_string());
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    assert_eq!(seen, newest_first);
    let (_, succeeded) = app.get_json("/v1/jobs?status=succeeded&limit=100").await;
    assert_eq!(succeeded["jobs"].as_array().unwrap().len(), 5);
    let (_, queued) = app.get_json("/v1/jobs?status=queued").await;
    assert_eq!(queued["jobs"].as_array().unwrap().len(), 0);
    for bad in [
        "/v1/jobs?status=done",
        "/v1/jobs?limit=0",
        "/v1/jobs?limit=101",
        "/v1/jobs?cursor=xyz",
        "/v1/jobs?colour=red",
    ] {
        let r = app.client.get(app.url(bad)).send().await.unwrap();
        expect_problem(r, 400, "invalid_query").await;
    }
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_jobs_early_downloads_and_large_bodies_get_their_status() {
    let app = spawn_app(|c| {
        c.max_upload_bytes = 64 * 1024;
        c.job_timeout = Duration::from_millis(1);
    })
    .await;
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{}", uuid::Uuid::new_v4())))
        .send()
        .await
        .unwrap();
    expect_problem(r, 404, "not_found").await;
    let r = app
        .client
        .get(app.url("/v1/jobs/not-a-uuid/report"))
        .send()
        .await
        .unwrap();
    expect_problem(r, 404, "not_found").await;
    let r = app
        .client
        .get(app.url("/v2/anything"))
        .send()
        .await
        .unwrap();
    expect_problem(r, 404, "not_found").await;
    let r = app.client.put(app.url("/v1/jobs")).send().await.unwrap();
    expect_problem(r, 405, "method_not_allowed").await;

    // Over the time limit: failed with code `timeout`, and nothing to download (409).
    let id = submit_small(&app).await;
    let job = app.wait_until_done(&id, DONE).await;
    assert_eq!(job["status"], "failed");
    assert_eq!(job["error"]["code"], "timeout", "{job}");
    for what in ["mesh", "report"] {
        let r = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}/{what}")))
            .send()
            .await
            .unwrap();
        let body = expect_problem(r, 409, "job_not_succeeded").await;
        assert!(
            body["detail"].as_str().unwrap().contains("time limit"),
            "{body}"
        );
    }

    // 413 for a body over --max-upload-bytes, declared or streamed.
    let big = "x".repeat(100 * 1024);
    let r = submit_curl(
        &app,
        &[
            ("surface", file("sphere.off", big.clone())),
            ("node_budget", text("100")),
        ],
    )
    .await;
    expect_problem(r, 413, "payload_too_large").await;
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            vec![Ok::<_, std::io::Error>(big.into_bytes())],
        )))
        .send()
        .await
        .unwrap();
    expect_problem(r, 413, "payload_too_large").await;
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .header("content-type", "text/plain")
        .body("hello")
        .send()
        .await
        .unwrap();
    expect_problem(r, 415, "unsupported_media_type").await;
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_429_with_retry_after() {
    let app = spawn_app(|c| {
        c.workers = Some(1);
        c.queue_capacity = 1;
    })
    .await;
    let parts = || {
        [
            ("surface", file("sphere.off", big_sphere_off())),
            ("roi", text(ROI_SPHERE)),
            ("node_budget", text(LONG_BUDGET.to_string())),
        ]
    };
    let first = submit_curl(&app, &parts()).await;
    assert_eq!(first.status(), 202);
    let first = first.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_until_running(&first, DONE).await;
    let second = submit_curl(&app, &parts()).await;
    assert_eq!(second.status(), 202, "one slot in the queue");
    let third = submit_curl(&app, &parts()).await;
    assert_eq!(third.headers()["retry-after"], "5");
    // Answered without reading the upload: the connection is not reused.
    assert_eq!(third.headers()["connection"], "close");
    expect_problem(third, 429, "queue_full").await;
    let metrics = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("roimesh_queue_depth 1\n"), "{metrics}");
    assert!(
        metrics.contains("roimesh_jobs{state=\"running\"} 1\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("roimesh_http_responses_total{code=\"429\"} 1\n"),
        "{metrics}"
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_the_validators_message_and_the_server_keeps_serving() {
    let app = spawn_app(|c| c.max_node_budget = 1_000_000).await;
    let sphere = sphere_off();
    let truncated = sphere[..sphere.len() / 2].to_string();
    type Case<'a> = (&'a str, Vec<(&'a str, Part)>, &'a str);
    let cases: Vec<Case> = vec![
        (
            "open surface",
            vec![
                ("surface", file("open.off", open_sphere_off())),
                ("node_budget", text("2000")),
            ],
            "invalid_surface",
        ),
        (
            "garbage bytes",
            vec![
                (
                    "surface",
                    file("brain.stl", vec![0xde, 0xad, 0xbe, 0xef, 0x00, 0x13, 0x37]),
                ),
                ("node_budget", text("2000")),
            ],
            "invalid_surface",
        ),
        (
            "truncated file",
            vec![
                ("surface", file("sphere.off", truncated)),
                ("node_budget", text("2000")),
            ],
            "invalid_surface",
        ),
        (
            "absurd budget",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("node_budget", text("1000000000000000")),
            ],
            "node_budget_out_of_range",
        ),
        (
            "zero budget",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("node_budget", text("0")),
            ],
            "node_budget_out_of_range",
        ),
        (
            "RoI outside",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                (
                    "roi",
                    text(r#"{"type":"sphere","centre":[500,0,0],"radius":1}"#),
                ),
                ("node_budget", text("2000")),
            ],
            "roi_outside_domain",
        ),
        (
            "inside-out box",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("roi", text(r#"{"type":"box","min":[1,1,1],"max":[0,2,2]}"#)),
                ("node_budget", text("2000")),
            ],
            "invalid_roi",
        ),
        (
            "unknown RoI",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("roi", text(r#"{"type":"cube"}"#)),
                ("node_budget", text("2000")),
            ],
            "invalid_roi",
        ),
        (
            "open RoI surface",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("roi", file("roi.off", open_sphere_off())),
                ("node_budget", text("2000")),
            ],
            "invalid_roi",
        ),
        (
            "no extension",
            vec![
                ("surface", file("surface", sphere.clone())),
                ("node_budget", text("2000")),
            ],
            "unknown_format",
        ),
        (
            "missing budget",
            vec![("surface", file("sphere.off", sphere.clone()))],
            "missing_field",
        ),
        (
            "unknown option",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("node_budget", text("2000")),
                ("options", text(r#"{"colour": 1}"#)),
            ],
            "invalid_options",
        ),
        (
            "units with markup",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("node_budget", text("2000")),
                ("options", text(r#"{"units": "<mm>"}"#)),
            ],
            "invalid_options",
        ),
        (
            "typo field",
            vec![
                ("surface", file("sphere.off", sphere.clone())),
                ("node_budgt", text("2000")),
            ],
            "unknown_field",
        ),
    ];
    for (what, parts, code) in cases {
        let r = submit_curl(&app, &parts).await;
        let body = expect_problem(r, 422, code).await;
        println!("{what}: {}", body["detail"]);
        let (status, _) = app.get_json("/healthz").await;
        assert_eq!(status, 200, "still serving after {what}");
    }
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    expect_problem(r, 400, "invalid_json").await;
    // No job was created by any of them, and a good job still runs.
    let (_, list) = app.get_json("/v1/jobs").await;
    assert_eq!(list["jobs"].as_array().unwrap().len(), 0);
    let id = submit_small(&app).await;
    assert_eq!(app.wait_until_done(&id, DONE).await["status"], "succeeded");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_separate_tenants_and_open_endpoints_stay_open() {
    let app = spawn_app(|c| c.tokens = Some("token-alice-1:alice,token-bob-22:bob".into())).await;
    let (content_type, body) = curl_form(&[
        ("surface", file("sphere.off", sphere_off())),
        ("roi", text(ROI_SPHERE)),
        ("node_budget", text(SMALL_BUDGET.to_string())),
    ]);
    let post = |token: Option<&str>| {
        let mut r = app
            .client
            .post(app.url("/v1/jobs"))
            .header("content-type", content_type.clone())
            .body(body.clone());
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    let r = post(None).await.unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer realm=\"roimesh\"");
    expect_problem(r, 401, "unauthorized").await;
    expect_problem(
        post(Some("token-mallory")).await.unwrap(),
        401,
        "unauthorized",
    )
    .await;
    let r = post(Some("token-alice-1")).await.unwrap();
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    let get = |path: String, token: &'static str| {
        app.client.get(app.url(&path)).bearer_auth(token).send()
    };
    assert_eq!(
        get(format!("/v1/jobs/{id}"), "token-alice-1")
            .await
            .unwrap()
            .status(),
        200
    );
    for path in [
        format!("/v1/jobs/{id}"),
        format!("/v1/jobs/{id}/report"),
        format!("/v1/jobs/{id}/mesh"),
        format!("/v1/jobs/{id}/events"),
    ] {
        expect_problem(get(path, "token-bob-22").await.unwrap(), 404, "not_found").await;
    }
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{id}")))
        .bearer_auth("token-bob-22")
        .send()
        .await
        .unwrap();
    expect_problem(r, 404, "not_found").await;
    let bobs: Value = get("/v1/jobs".into(), "token-bob-22")
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(bobs["jobs"].as_array().unwrap().len(), 0);
    let alices: Value = get("/v1/jobs".into(), "token-alice-1")
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(alices["jobs"][0]["id"], id.as_str());
    for open in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(
            app.client.get(app.url(open)).send().await.unwrap().status(),
            200,
            "{open}"
        );
    }
    app.stop().await;

    // Without tokens nothing asks for one.
    let open = spawn_app(|_| {}).await;
    let (status, _) = open.get_json("/v1/jobs").await;
    assert_eq!(status, 200);
    open.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operations_endpoints_report_health_readiness_and_metrics() {
    let app = spawn_app(|c| c.workers = Some(2)).await;
    let (status, health) = app.get_json("/healthz").await;
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let (status, ready) = app.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready}");
    assert_eq!(ready["workers"], 2);
    let id = submit_small(&app).await;
    assert_eq!(app.wait_until_done(&id, DONE).await["status"], "succeeded");
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain; version=0.0.4"));
    let text = r.text().await.unwrap();
    assert!(
        text.contains("roimesh_jobs{state=\"succeeded\"} 1\n"),
        "{text}"
    );
    assert!(text.contains("roimesh_queue_depth 0\n"));
    assert!(
        text.contains("roimesh_stage_duration_seconds_count{kind=\"mesh\",stage=\"writing\"} 1\n"),
        "{text}"
    );
    assert!(
        text.contains("roimesh_job_duration_seconds_count{kind=\"mesh\",state=\"succeeded\"} 1\n")
    );
    assert!(
        text.contains("roimesh_jobs_submitted_total{kind=\"mesh\"} 1\n"),
        "{text}"
    );
    assert!(text.contains("roimesh_jobs_finished_total{kind=\"mesh\",state=\"succeeded\"} 1\n"));
    assert!(
        text.contains(
            "roimesh_http_request_duration_seconds_count{method=\"POST\",route=\"/v1/jobs\"} 1\n"
        ),
        "{text}"
    );
    let resident: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("process_resident_memory_bytes "))
        .expect("resident memory")
        .parse()
        .unwrap();
    assert!(resident > 1e6, "{resident}");
    let r = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert!(r.headers().contains_key("x-request-id"));
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repair_job_untangles_a_registered_mesh_and_reports_before_and_after() {
    let app = spawn_app(|_| {}).await;
    let folded = hex_block_vtk([0.7, 0.7, 0.7]);
    let (content_type, body) = curl_form(&[
        ("mesh", file("registered.vtk", folded.clone())),
        ("options", text(r#"{"threshold": 30, "boundary": "fixed"}"#)),
    ]);
    let r = app
        .client
        .post(app.url("/v1/repair-jobs"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let accepted: Value = r.json().await.unwrap();
    assert_eq!(accepted["kind"], "repair");
    let id = accepted["id"].as_str().unwrap();
    let job = app.wait_until_done(id, DONE).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["summary"]["nodes"], 27);
    assert_eq!(job["summary"]["cells"], 8);
    let report: Value = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/report")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(
        report["before"]["invalid_cells"].as_u64().unwrap() > 0,
        "{report}"
    );
    assert_eq!(report["after"]["invalid_cells"], 0, "{report}");
    let bytes = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/mesh?format=vtu")))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let repaired = roimesh::io::read_volume(&bytes, roimesh::io::VolumeFormat::Vtu).unwrap();
    let table = roimesh::repair::JacobianTable::of(&repaired, 30.0);
    assert_eq!(table.invalid_cells, 0);
    assert!(
        String::from_utf8_lossy(&bytes).contains(r#"Name="displacement" NumberOfComponents="3""#)
    );
    // Each node's displacement, repaired − input, as the legacy file's vectors.
    let legacy = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/mesh?format=vtk")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let input =
        roimesh::io::read_volume(folded.as_bytes(), roimesh::io::VolumeFormat::Vtk).unwrap();
    let vectors: Vec<f64> = legacy
        .split("VECTORS displacement double\n")
        .nth(1)
        .expect("a displacement vector per node")
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(vectors.len(), 3 * input.points.len());
    for (i, (a, b)) in input.points.iter().zip(&repaired.points).enumerate() {
        let d = b - a;
        for k in 0..3 {
            assert!((vectors[3 * i + k] - d[k]).abs() < 1e-12, "node {i}");
        }
    }
    assert!(vectors.iter().any(|&v| v != 0.0), "the repair moved nodes");

    // JSON with the file content; a broken mesh is refused with the reader's message.
    let r = app
        .client
        .post(app.url("/v1/repair-jobs"))
        .json(&json!({"mesh": {"format": "vtk", "content": folded}}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let r = app
        .client
        .post(app.url("/v1/repair-jobs"))
        .json(&json!({"mesh": {"format": "vtk", "content": "# vtk DataFile Version 3.0\nbroken\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 99999999 double\n0 0 0\n"}}))
        .send()
        .await
        .unwrap();
    let body = expect_problem(r, 422, "invalid_mesh").await;
    println!("broken mesh: {}", body["detail"]);
    let r = app
        .client
        .post(app.url("/v1/repair-jobs"))
        .json(&json!({"mesh": {"format": "stl", "content": "solid x"}}))
        .send()
        .await
        .unwrap();
    expect_problem(r, 422, "unknown_format").await;
    app.stop().await;
}

//! The job page, its signed links and the preview it draws (issue 20), over
//! HTTP against the real app: a link opens its own job's read-only routes
//! and nothing else, another tenant's job is 404, an expired link 401; the
//! preview is the mesh's surface with its cells' quality, and a clip plane
//! adds the cells it cuts.

mod common;

use common::*;
use roimesh::io::preview::read_preview;
use serde_json::Value;
use std::time::Duration;

const TOKENS: &str = "token-radiology:radiology,token-surgery-1:surgery";
/// A RoI that reaches the sphere's surface (radius 10), so that some boundary faces are in it.
const ROI_AT_SURFACE: &str = r#"{"type":"sphere","centre":[8,0,0],"radius":4}"#;

/// A small meshing job of the tenant of `token`; its id.
async fn submit_sphere(app: &TestApp, token: &str) -> String {
    let parts = [
        ("surface", file("sphere.off", sphere_off())),
        ("roi", text(ROI_SPHERE)),
        ("node_budget", text("1500")),
    ];
    submit_as(app, token, &parts).await
}

async fn job_as(app: &TestApp, token: &str, id: &str) -> Value {
    wait_until_done_as(app, token, id, Duration::from_secs(60)).await
}

/// A GET without `Authorization`.
async fn plain_get(app: &TestApp, path: &str) -> reqwest::Response {
    app.client.get(app.url(path)).send().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_link_opens_its_job_and_nothing_else() {
    let app = spawn_app(|c| c.tokens = Some(TOKENS.into())).await;
    let ours = submit_sphere(&app, "token-radiology").await;
    let theirs = submit_sphere(&app, "token-surgery-1").await;
    let job = job_as(&app, "token-radiology", &ours).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let view = job["links"]["view"].as_str().unwrap().to_string();
    let access = view.split_once("access=").unwrap().1.to_string();
    assert!(view.starts_with(&format!("/v1/jobs/{ours}/view?access=")));
    assert!(
        !view.contains("token-radiology"),
        "the token never goes in a URL"
    );
    assert_eq!(job["links"]["preview"], format!("/v1/jobs/{ours}/preview"));

    // The page, with the headers that keep the link's capability in it.
    let page = plain_get(&app, &view).await;
    assert_eq!(page.status(), 200);
    let headers = page.headers().clone();
    assert_eq!(headers["content-type"], "text/html; charset=utf-8");
    assert_eq!(headers["referrer-policy"], "no-referrer");
    assert!(headers["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("default-src 'self'"));
    assert_eq!(headers["cache-control"], "no-store");
    let html = page.text().await.unwrap();
    assert!(html.contains("/assets/job.js"), "{html}");

    // Every read-only route of the job opens with the link alone.
    for path in [
        format!("/v1/jobs/{ours}?access={access}"),
        format!("/v1/jobs/{ours}/report?access={access}"),
        format!("/v1/jobs/{ours}/mesh?format=vtu&access={access}"),
        format!("/v1/jobs/{ours}/mesh?access={access}&format=msh"),
        format!("/v1/jobs/{ours}/preview?access={access}"),
        format!("/v1/jobs/{ours}/preview?clip=z:0.5&access={access}"),
        format!("/v1/jobs/{ours}/events?access={access}"),
    ] {
        let r = plain_get(&app, &path).await;
        assert_eq!(r.status(), 200, "{path}: {}", r.text().await.unwrap());
    }
    // A link does not renew itself: the job's JSON by link gives the same link back.
    let (_, by_link) = {
        let r = plain_get(&app, &format!("/v1/jobs/{ours}?access={access}")).await;
        (r.status(), r.json::<Value>().await.unwrap())
    };
    assert_eq!(by_link["links"]["view"], view.as_str());
    // With a token as well as the link, the token decides (and the link is taken out of the query).
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{ours}/report?access={access}")))
        .bearer_auth("token-surgery-1")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    // Nothing else: not a write, not the list, not another job.
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{ours}?access={access}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{ours}/cancel?access={access}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(
        plain_get(&app, &format!("/v1/jobs?access={access}"))
            .await
            .status(),
        401
    );
    for path in [
        format!("/v1/jobs/{theirs}/view?access={access}"),
        format!("/v1/jobs/{theirs}/report?access={access}"),
        format!("/v1/jobs/{ours}/view?access={}x", &access),
        format!("/v1/jobs/{ours}/view?access=1.2.3"),
    ] {
        let r = plain_get(&app, &path).await;
        assert_eq!(r.status(), 404, "{path}");
    }
    // Without a link the page needs a token, and the other tenant's token finds no job.
    assert_eq!(
        plain_get(&app, &format!("/v1/jobs/{ours}/view"))
            .await
            .status(),
        401
    );
    for (token, status) in [("token-surgery-1", 404), ("token-radiology", 200)] {
        let r = app
            .client
            .get(app.url(&format!("/v1/jobs/{ours}/view")))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), status, "{token}");
    }
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_expired_link_is_refused_and_says_where_a_fresh_one_is() {
    let app = spawn_app(|c| {
        c.tokens = Some(TOKENS.into());
        c.view_link_ttl = Duration::from_millis(1);
    })
    .await;
    let id = submit_sphere(&app, "token-radiology").await;
    let job = job_as(&app, "token-radiology", &id).await;
    tokio::time::sleep(Duration::from_millis(20)).await;
    let r = plain_get(&app, job["links"]["view"].as_str().unwrap()).await;
    assert_eq!(r.status(), 401);
    let problem: Value = r.json().await.unwrap();
    assert_eq!(problem["code"], "link_expired");
    assert!(problem["detail"].as_str().unwrap().contains("links.view"));
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_preview_is_the_meshs_surface_with_its_quality() {
    let app = spawn_app(|_| {}).await;
    let id = submit_form(
        &app.client,
        &app.base,
        &[
            ("surface", file("sphere.off", sphere_off())),
            ("roi", text(ROI_AT_SURFACE)),
            ("node_budget", text("1500")),
        ],
    )
    .await;
    let job = app.wait_until_done(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let (_, report) = app.get_json(&format!("/v1/jobs/{id}/report")).await;
    let get = |path: String| {
        let app = &app;
        async move {
            let r = plain_get(app, &path).await;
            assert_eq!(r.status(), 200, "{path}");
            assert_eq!(r.headers()["content-type"], "application/octet-stream");
            read_preview(&r.bytes().await.unwrap()).expect("a preview")
        }
    };
    let whole = get(format!("/v1/jobs/{id}/preview")).await;
    let header = &whole.header;
    assert_eq!(header["cells"], report["elements"]);
    assert_eq!(header["clip_triangles"], 0);
    let boundary = header["boundary_triangles"].as_u64().unwrap() as usize;
    let worst = header["worst_triangles"].as_u64().unwrap() as usize;
    assert!(boundary > 500, "{header}");
    assert_eq!(header["worst_cells"], 100);
    assert!((4 * 100..=12 * 100).contains(&worst), "{header}");
    // Only the nodes the triangles use; every index in range.
    let points = whole.positions.len();
    assert!(points < report["nodes"].as_u64().unwrap() as usize);
    assert!(whole
        .triangles
        .iter()
        .all(|t| t.iter().all(|&i| (i as usize) < points)));
    // The worst cell's quality is the report's minimum scaled Jacobian.
    let min = report["fit"]["after"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["min_scaled_jacobian"].as_f64().unwrap())
        .fold(f64::INFINITY, f64::min);
    assert!(
        (whole.quality[boundary] as f64 - min).abs() < 1e-5,
        "{} vs {min}",
        whole.quality[boundary]
    );
    assert!(whole.quality.iter().all(|&q| q as f64 >= min - 1e-5));
    // Some boundary faces are in the RoI (the sphere RoI reaches the surface), not all.
    let in_roi = whole.region[..boundary].iter().filter(|&&r| r == 1).count();
    assert!(in_roi > 0 && in_roi < boundary, "{in_roi} of {boundary}");
    // The histogram per type adds up to the type's count.
    for (kind, stats) in report["by_type"].as_object().unwrap() {
        let bins = stats["scaled_jacobian"]["histogram"].as_array().unwrap();
        assert_eq!(bins.len(), 12, "{kind}");
        let total: u64 = bins.iter().map(|b| b["count"].as_u64().unwrap()).sum();
        assert_eq!(total, stats["count"].as_u64().unwrap(), "{kind}");
    }

    // A clip through the middle adds the cells it cuts, and only those.
    let clipped = get(format!("/v1/jobs/{id}/preview?clip=x:0.5")).await;
    let cut = clipped.header["clip_triangles"].as_u64().unwrap() as usize;
    assert!(cut > 100, "{}", clipped.header);
    let at = clipped.header["clip"]["at"].as_f64().unwrap();
    let bounds = &header["bounds"];
    let mid = 0.5 * (bounds[0][0].as_f64().unwrap() + bounds[1][0].as_f64().unwrap());
    assert!((at - mid).abs() < 1e-9);
    assert_eq!(clipped.header["boundary_triangles"], boundary);
    // Each cut triangle's cell spans the plane: its triangle lies within one cell's
    // reach of it (the cells here are at most a tenth of the sphere across).
    let start = boundary + worst;
    for t in &clipped.triangles[start..] {
        for &i in t {
            assert!((clipped.positions[i as usize][0] as f64 - at).abs() < 12.0);
        }
    }
    for bad in ["x", "w:0.5", "x:2", "x:0.5&extra=1"] {
        let r = plain_get(&app, &format!("/v1/jobs/{id}/preview?clip={bad}")).await;
        assert_eq!(r.status(), 400, "{bad}");
    }
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_front_page_and_its_assets_are_served_from_the_binary() {
    let app = spawn_app(|c| c.tokens = Some(TOKENS.into())).await;
    let r = plain_get(&app, "/").await;
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("script-src 'self'"));
    let html = r.text().await.unwrap();
    assert!(html.contains("/assets/index.js"), "{html}");
    for (file, media) in [
        ("app.css", "text/css; charset=utf-8"),
        ("index.js", "text/javascript; charset=utf-8"),
        ("job.js", "text/javascript; charset=utf-8"),
        ("viewer.js", "text/javascript; charset=utf-8"),
    ] {
        let r = plain_get(&app, &format!("/assets/{file}")).await;
        assert_eq!(r.status(), 200, "{file}");
        assert_eq!(r.headers()["content-type"], media);
        assert!(!r.text().await.unwrap().is_empty());
    }
    assert_eq!(plain_get(&app, "/assets/secrets.txt").await.status(), 404);
    assert_eq!(plain_get(&app, "/assets/..%2Fmod.rs").await.status(), 404);
    app.stop().await;
}

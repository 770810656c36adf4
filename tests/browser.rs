//! The pages in a real browser (issue 20): headless Chromium driven through
//! chromedriver (WebDriver, the fantoccini crate) against the real app with
//! tokens on. The front page asks for the token, submits a surface through
//! its form and lands on the job page, which follows the job to succeeded
//! and draws the histogram and the mesh; its download links work; the page
//! of another tenant's job is 404.
//!
//! Needs `chromium` and `chromedriver` (Debian's chromium and
//! chromium-driver, installed by `.ci/run`): without them the test says so
//! and passes, except under CI (`CI=true`), where it fails.

mod common;

use common::*;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};
use std::process::Stdio;
use std::time::{Duration, Instant};

const TOKENS: &str = "token-radiology:radiology,token-surgery-1:surgery";

fn found(program: &str) -> Option<std::path::PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|dir| dir.join(program))
            .find(|p| p.is_file())
    })
}

/// chromedriver on a free port, killed when dropped.
struct Driver {
    child: std::process::Child,
    url: String,
}

impl Drop for Driver {
    /// The whole process group: chromedriver and the browsers it started,
    /// even when the test failed before closing its session.
    fn drop(&mut self) {
        // SAFETY: kill(2) on the group this test created; no memory is involved.
        unsafe {
            libc::kill(-(self.child.id() as i32), libc::SIGKILL);
        }
        let _ = self.child.wait();
    }
}

async fn start_driver(program: &std::path::Path) -> Driver {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    use std::os::unix::process::CommandExt;
    let child = std::process::Command::new(program)
        .arg(format!("--port={port}"))
        .process_group(0)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let url = format!("http://127.0.0.1:{port}");
    let start = Instant::now();
    while tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
    {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "chromedriver does not listen"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Driver { child, url }
}

async fn browser(driver: &Driver, chromium: &std::path::Path) -> Client {
    let mut capabilities = serde_json::Map::new();
    capabilities.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": chromium,
            "args": [
                "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--window-size=1400,1100", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
            ],
        }),
    );
    ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(capabilities)
        .connect(&driver.url)
        .await
        .expect("a browser session")
}

/// Polls `script` (a JavaScript expression's body returning a value) until
/// `ready` accepts its result.
async fn until(
    client: &Client,
    what: &str,
    script: &str,
    within: Duration,
    ready: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let value = client.execute(script, vec![]).await.unwrap_or(Value::Null);
        if ready(&value) {
            return value;
        }
        assert!(
            start.elapsed() < within,
            "{what}: still {value} after {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pages_submit_follow_and_draw_a_job_in_chromium() {
    let (Some(chromium), Some(chromedriver)) = (
        found("chromium").or_else(|| found("chromium-browser")),
        found("chromedriver"),
    ) else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI needs chromium and chromedriver (.ci/run installs Debian's chromium and chromium-driver)"
        );
        eprintln!("skipped: chromium or chromedriver is not installed (apt install chromium chromium-driver)");
        return;
    };
    let app = spawn_app(|c| c.tokens = Some(TOKENS.into())).await;
    let other = submit_other_tenant(&app).await;
    let driver = start_driver(&chromedriver).await;
    let client = browser(&driver, &chromium).await;
    let work = tempfile::tempdir().unwrap();
    let surface = work.path().join("organ.off");
    std::fs::write(&surface, sphere_off()).unwrap();

    // The front page asks for the token (the API answered 401), then shows the form.
    client.goto(&app.url("/")).await.unwrap();
    let token = client
        .wait()
        .at_most(Duration::from_secs(20))
        .for_element(Locator::Css("#token-form:not([hidden]) #token"))
        .await
        .expect("the page asks for a token");
    token.send_keys("token-radiology").await.unwrap();
    click(&client, "token-save").await;
    until(
        &client,
        "the job list with the token",
        "return document.getElementById('token-form').hidden
            && !document.getElementById('token-state').hidden
            && !document.getElementById('jobs-state').textContent.includes('Loading')",
        Duration::from_secs(20),
        |v| v == true,
    )
    .await;

    // Submit through the form.
    let file = client.find(Locator::Id("surface")).await.unwrap();
    file.send_keys(surface.to_str().unwrap()).await.unwrap();
    client
        .execute(
            "document.getElementById('roi').value = arguments[0];
             document.getElementById('node_budget').value = '1500';",
            vec![json!(
                r#"{"type": "sphere", "centre": [8, 0, 0], "radius": 4}"#
            )],
        )
        .await
        .unwrap();
    click(&client, "submit").await;
    until(
        &client,
        "the job page",
        "return location.pathname",
        Duration::from_secs(30),
        |v| v.as_str().is_some_and(|p| p.ends_with("/view")),
    )
    .await;
    let page = client.current_url().await.unwrap();
    assert!(page.query().unwrap_or("").starts_with("access="), "{page}");
    let id = page.path().split('/').nth(3).unwrap().to_string();

    // The status follows the job to succeeded, then the histogram and the 3D view draw.
    until(
        &client,
        "the status",
        "return document.getElementById('status').textContent.trim()",
        Duration::from_secs(120),
        |v| v == "succeeded",
    )
    .await;
    let bars = until(
        &client,
        "the histogram",
        "return document.querySelectorAll('#sj-histogram svg rect.h-bar').length",
        Duration::from_secs(30),
        |v| v.as_u64().is_some_and(|n| n > 0),
    )
    .await;
    assert!(bars.as_u64().unwrap() >= 4, "{bars}");
    until(
        &client,
        "the 3D view",
        "return document.getElementById('viewer').dataset.rendered || ''",
        Duration::from_secs(60),
        |v| v == "1",
    )
    .await;
    // The canvas holds a coloured mesh: pixels neither blank nor grey.
    let pixels = client
        .execute(
            "const c = document.getElementById('viewer');
             const copy = document.createElement('canvas');
             copy.width = c.width; copy.height = c.height;
             const g = copy.getContext('2d');
             g.drawImage(c, 0, 0);
             const d = g.getImageData(0, 0, c.width, c.height).data;
             let coloured = 0, total = d.length / 4;
             const colours = new Set();
             for (let i = 0; i < d.length; i += 4) {
               const [r, gr, b] = [d[i], d[i + 1], d[i + 2]];
               if (Math.max(r, gr, b) - Math.min(r, gr, b) > 40) coloured++;
               colours.add((r >> 4) << 8 | (gr >> 4) << 4 | (b >> 4));
             }
             return {coloured, total, colours: colours.size};",
            vec![],
        )
        .await
        .unwrap();
    let coloured = pixels["coloured"].as_f64().unwrap() / pixels["total"].as_f64().unwrap();
    assert!(
        coloured > 0.02 && pixels["colours"].as_u64().unwrap() > 20,
        "{pixels}"
    );
    // The screenshot is not blank: many distinct colours over the page.
    let screenshot = client.screenshot().await.unwrap();
    let decoder = png::Decoder::new(std::io::Cursor::new(&screenshot));
    let mut reader = decoder.read_info().unwrap();
    let mut buffer = vec![0; reader.output_buffer_size().unwrap()];
    let frame = reader.next_frame(&mut buffer).unwrap();
    let bytes = &buffer[..frame.buffer_size()];
    let channels = frame.color_type.samples();
    let distinct: std::collections::HashSet<[u8; 3]> = bytes
        .chunks_exact(channels)
        .map(|p| [p[0] >> 3, p[1] >> 3, p[2] >> 3])
        .collect();
    assert!(distinct.len() > 50, "{} colours", distinct.len());
    if let Ok(dir) = std::env::var("ROIMESH_SCREENSHOT_DIR") {
        std::fs::write(std::path::Path::new(&dir).join("job-page.png"), &screenshot).unwrap();
    }

    // Every download link works with the page's link alone (no token).
    let links: Vec<String> = serde_json::from_value(
        client
            .execute(
                "return [...document.querySelectorAll('#downloads a')].map(a => a.href)",
                vec![],
            )
            .await
            .unwrap(),
    )
    .unwrap();
    assert!(links.len() >= 6, "{links:?}");
    for link in &links {
        let r = app.client.get(link).send().await.unwrap();
        assert_eq!(r.status(), 200, "{link}");
        assert!(!r.bytes().await.unwrap().is_empty(), "{link}");
    }
    for format in ["vtu", "vtk", "msh", "inp", "feb"] {
        assert!(
            links
                .iter()
                .any(|l| l.contains(&format!("format={format}"))),
            "{format}: {links:?}"
        );
    }

    // Another tenant's job page, with this page's link or this tenant's token: 404.
    let access = page
        .query()
        .unwrap()
        .trim_start_matches("access=")
        .to_string();
    let foreign = app.url(&format!("/v1/jobs/{other}/view?access={access}"));
    assert_eq!(app.client.get(&foreign).send().await.unwrap().status(), 404);
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{other}/view")))
        .bearer_auth("token-radiology")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    client.goto(&foreign).await.unwrap();
    let body = client
        .find(Locator::Css("body"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(body.contains("not_found"), "{body}");
    assert_ne!(id, other);

    client.close().await.unwrap();
    app.stop().await;
}

/// A job of the other tenant (its id for the 404 checks).
async fn submit_other_tenant(app: &TestApp) -> String {
    let parts = [
        ("surface", file("sphere.off", sphere_off())),
        ("roi", text(ROI_SPHERE)),
        ("node_budget", text("1000")),
    ];
    submit_as(app, "token-surgery-1", &parts).await
}

async fn click(client: &Client, id: &str) {
    client
        .find(Locator::Id(id))
        .await
        .unwrap_or_else(|e| panic!("#{id}: {e}"))
        .click()
        .await
        .unwrap();
}

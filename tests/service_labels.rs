//! Label images through the service (issue 21, point 4): a NIfTI upload by
//! curl with a label RoI runs to success and reports the image; NRRD inline
//! in JSON; bad label images and label RoIs get a 422 naming the problem and
//! the server keeps serving.

mod common;

use base64::Engine;
use common::*;
use nalgebra::{Matrix3, Vector3};
use roimesh::labels::{write_nifti1, write_nrrd, Coordinates, LabelImage};
use serde_json::{json, Value};
use std::time::Duration;

/// A ball of label 1 (radius 10 mm) holding a tumour of label 2 (radius 3.5 mm), 1 mm voxels.
fn brain_phantom() -> LabelImage {
    let centre = Vector3::new(14.0, 14.0, 14.0);
    let tumour = Vector3::new(18.0, 14.0, 14.0);
    LabelImage::sampled(
        [28, 28, 28],
        Matrix3::identity(),
        Vector3::new(0.5, 0.5, 0.5),
        |p| {
            if (p - tumour).norm() <= 3.5 {
                2
            } else {
                i32::from((p - centre).norm() <= 10.0)
            }
        },
    )
}

async fn submit(app: &TestApp, parts: &[(&str, Part)]) -> reqwest::Response {
    let (content_type, body) = curl_form(parts);
    app.client
        .post(app.url("/v1/jobs"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("request")
}

async fn problem(r: reqwest::Response, code: &str) -> String {
    assert_eq!(r.status().as_u16(), 422);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["code"], code, "{body}");
    body["detail"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nifti_upload_with_a_label_roi_runs_to_success() {
    let app = spawn_app(|_| {}).await;
    let r = submit(
        &app,
        &[
            (
                "surface",
                file("brain.nii.gz", write_nifti1(&brain_phantom(), true)),
            ),
            ("roi", text(r#"{"type": "label", "value": 2}"#)),
            ("labels", text("1,2")),
            ("node_budget", text("3000")),
        ],
    )
    .await;
    assert_eq!(r.status(), 202);
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap();
    let done = app.wait_until_done(id, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let (status, report) = app.get_json(&format!("/v1/jobs/{id}/report")).await;
    assert_eq!(status, 200);
    let image = &report["label_image"];
    assert_eq!(image["format"], "NIfTI-1", "{report}");
    assert_eq!(image["coordinates"], "RAS");
    assert_eq!(image["organ"]["labels"], json!([1, 2]));
    assert_eq!(image["rois"][0]["labels"], json!([2]));
    assert_eq!(
        report["provenance"]["units"], "mm",
        "{}",
        report["provenance"]
    );
    assert!(report["nodes"].as_u64().unwrap() <= 3000);
    assert!(report["fit"]["hausdorff_relative"].as_f64().unwrap() < 0.05);
    app.stop().await;
}

/// A checkerboard of `n`³ 1 mm voxels: every voxel a speck of its own, the
/// most triangles a label image can make, in a file of a few hundred bytes.
fn checkerboard(n: usize) -> LabelImage {
    LabelImage::sampled([n; 3], Matrix3::identity(), Vector3::zeros(), |p| {
        ((p.x + p.y + p.z).round() as i32 + 1) % 2
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_label_image_past_the_job_memory_is_refused_before_it_is_made() {
    use roimesh::service::jobs::{estimated_job_memory, BYTES_PER_TRIANGLE};
    // Room for 20k surface triangles beside a budget of 2000 nodes (and so
    // for 197k voxels: half of it at 13 bytes each).
    let limit = estimated_job_memory(2000, 0) + 20_000 * BYTES_PER_TRIANGLE;
    let app = spawn_app(|c| c.max_job_memory = Some(limit)).await;
    let send = |name: &'static str, image: LabelImage| {
        let bytes = write_nifti1(&image, true);
        let app = &app;
        async move {
            submit(
                app,
                &[
                    ("surface", file(name, bytes)),
                    (
                        "roi",
                        text(r#"{"type": "sphere", "centre": [14, 14, 14], "radius": 3}"#),
                    ),
                    ("node_budget", text("2000")),
                ],
            )
            .await
        }
    };
    // 216k voxels: refused on the header.
    let detail = problem(
        send("big.nii.gz", checkerboard(60)).await,
        "exceeds_memory_limit",
    )
    .await;
    assert!(
        detail.contains("216000 voxels") && detail.contains("--max-job-memory"),
        "{detail}"
    );
    // 64k voxels, but hundreds of thousands of triangles: stopped while made.
    let detail = problem(
        send("noise.nii.gz", checkerboard(40)).await,
        "exceeds_memory_limit",
    )
    .await;
    assert!(detail.contains("more than 20000 triangles"), "{detail}");
    // The same server takes a real organ of this size.
    let r = send("brain.nii.gz", brain_phantom()).await;
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn label_images_inline_in_json_and_bad_ones_get_a_422() {
    let app = spawn_app(|_| {}).await;
    let b64 = |bytes: &[u8]| base64::engine::general_purpose::STANDARD.encode(bytes);
    let nrrd = write_nrrd(&brain_phantom(), Coordinates::Lps, true);
    let post = |body: Value| app.client.post(app.url("/v1/jobs")).json(&body).send();
    let r = post(json!({
        "surface": {"format": "nrrd", "content_base64": b64(&nrrd)},
        "rois": [{"type": "label", "values": [2]}],
        "label_options": {"coordinates": "LPS"},
        "node_budget": 2000
    }))
    .await
    .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());

    // A header claiming 10^12 voxels: refused on the header.
    let mut huge = write_nifti1(&brain_phantom(), false);
    for n in 0..3 {
        huge[42 + 2 * n..44 + 2 * n].copy_from_slice(&10000i16.to_le_bytes());
    }
    let detail = problem(
        submit(
            &app,
            &[
                ("surface", file("huge.nii", huge)),
                ("roi", text(r#"{"type": "label", "value": 2}"#)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_label_image",
    )
    .await;
    assert!(detail.contains("1000000000000 voxels"), "{detail}");
    // Truncated voxels.
    let whole = write_nifti1(&brain_phantom(), false);
    let detail = problem(
        submit(
            &app,
            &[
                ("surface", file("cut.nii", whole[..1000].to_vec())),
                ("roi", text(r#"{"type": "label", "value": 2}"#)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_label_image",
    )
    .await;
    assert!(detail.contains("the voxels"), "{detail}");
    // A label the image does not hold, as the organ and as a RoI.
    let nii = write_nifti1(&brain_phantom(), true);
    let detail = problem(
        submit(
            &app,
            &[
                ("surface", file("b.nii.gz", nii.clone())),
                ("labels", text("7")),
                (
                    "roi",
                    text(r#"{"type": "sphere", "centre": [14, 14, 14], "radius": 2}"#),
                ),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_label_image",
    )
    .await;
    assert!(
        detail.contains("label 7 is not in the image: it holds 1, 2"),
        "{detail}"
    );
    let detail = problem(
        submit(
            &app,
            &[
                ("surface", file("b.nii.gz", nii)),
                ("roi", text(r#"{"type": "label", "value": 9}"#)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_roi",
    )
    .await;
    assert!(detail.contains("region of interest 0"), "{detail}");
    // A label RoI, or labels, with a triangle surface.
    let detail = problem(
        submit(
            &app,
            &[
                ("surface", file("s.off", sphere_off())),
                ("roi", text(r#"{"type": "label", "value": 2}"#)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_roi",
    )
    .await;
    assert!(detail.contains("needs a label image"), "{detail}");
    problem(
        submit(
            &app,
            &[
                ("surface", file("s.off", sphere_off())),
                ("labels", text("1")),
                ("roi", text(ROI_SPHERE)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_labels",
    )
    .await;
    // Not an image at all.
    problem(
        submit(
            &app,
            &[
                (
                    "surface",
                    file("x.nrrd", b"NRRD0004\ntype: float\n".to_vec()),
                ),
                ("roi", text(ROI_SPHERE)),
                ("node_budget", text("2000")),
            ],
        )
        .await,
        "invalid_label_image",
    )
    .await;
    let (status, _) = app.get_json("/v1/jobs").await;
    assert_eq!(status, 200, "the server keeps serving");
    app.stop().await;
}

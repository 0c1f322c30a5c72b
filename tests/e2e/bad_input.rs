//! Bad requests get the right status, a stable code and a message a person can act on,
//! and leave no rows, objects or spool files behind.

use std::io::Write;

use reqwest::StatusCode;
use serde_json::Value;

use crate::common::{Service, count_rows, files_under, make_video};

async fn expect_error(
    response: reqwest::Response,
    status: StatusCode,
    code: &str,
    words: &str,
) -> String {
    let got = response.status();
    let body: Value = response.json().await.expect("json error body");
    assert_eq!(got, status, "{body}");
    assert_eq!(body["error"]["code"], code, "{body}");
    let message = body["error"]["message"].as_str().unwrap().to_string();
    assert!(
        message.to_lowercase().contains(words),
        "message {message:?} should mention {words:?}"
    );
    assert!(
        message.chars().next().is_some_and(|c| !c.is_uppercase()),
        "message {message:?} starts in lowercase"
    );
    assert!(!message.ends_with('.'));
    message
}

fn zip_with(path: &std::path::Path, entries: &[(&str, &[u8])]) {
    let file = std::fs::File::create(path).unwrap();
    let mut zip = zip::ZipWriter::new(file);
    for (name, bytes) in entries {
        zip.start_file(*name, zip::write::SimpleFileOptions::default())
            .unwrap();
        zip.write_all(bytes).unwrap();
    }
    zip.finish().unwrap();
}

#[tokio::test]
async fn bad_uploads_are_refused_and_leave_nothing_behind() {
    let service = Service::start("server", &[("AUTORECON_MAX_UPLOAD_BYTES", "3000000")]);
    let dir = service.data().to_path_buf();
    let good = make_video(&dir, "good.mp4", "160x120", 1);

    // No body at all, and a body that is not multipart.
    let empty = service
        .client
        .post(service.url("/v1/jobs"))
        .bearer_auth(&service.key)
        .header("content-type", "multipart/form-data; boundary=x")
        .send()
        .await
        .unwrap();
    expect_error(empty, StatusCode::BAD_REQUEST, "invalid_input", "multipart").await;
    let json = service
        .client
        .post(service.url("/v1/jobs"))
        .bearer_auth(&service.key)
        .json(&serde_json::json!({"video": "x"}))
        .send()
        .await
        .unwrap();
    expect_error(
        json,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        "multipart/form-data",
    )
    .await;

    // An empty file part, and no file part.
    let empty_file = dir.join("empty.mp4");
    std::fs::write(&empty_file, b"").unwrap();
    expect_error(
        service.upload("video", &empty_file, None).await,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        "empty",
    )
    .await;
    let form = reqwest::multipart::Form::new().text("options", "{}");
    let no_file = service.post_form(form).await;
    expect_error(no_file, StatusCode::BAD_REQUEST, "invalid_input", "video").await;

    // Random bytes named .mp4, and a truncated mp4.
    let random = dir.join("random.mp4");
    std::fs::write(
        &random,
        (0..200_000u32)
            .map(|i| (i * 7919 % 251) as u8)
            .collect::<Vec<_>>(),
    )
    .unwrap();
    expect_error(
        service.upload("video", &random, None).await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "video",
    )
    .await;
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.join("truncated.mp4");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 5]).unwrap();
    expect_error(
        service.upload("video", &truncated, None).await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "",
    )
    .await;

    // A zip that climbs out of its folder.
    let evil = dir.join("evil.zip");
    zip_with(
        &evil,
        &[("frames/000.png", b"x"), ("../../etc/passwd.png", b"x")],
    );
    expect_error(
        service.upload("images", &evil, None).await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "..",
    )
    .await;

    // A body over the limit.
    let big = dir.join("big.mp4");
    std::fs::write(&big, vec![0u8; 3_500_000]).unwrap();
    expect_error(
        service.upload("video", &big, None).await,
        StatusCode::PAYLOAD_TOO_LARGE,
        "payload_too_large",
        "limit",
    )
    .await;

    // Options: malformed JSON, an unknown preset, a webhook to loopback, an unknown part.
    expect_error(
        service.upload("video", &good, Some("{preset: fast")).await,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        "options",
    )
    .await;
    expect_error(
        service
            .upload("video", &good, Some(r#"{"preset":"ultra"}"#))
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "preset",
    )
    .await;
    expect_error(
        service
            .upload("video", &good, Some(r#"{"max_frames":2}"#))
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "max_frames",
    )
    .await;
    expect_error(
        service
            .upload("video", &good, Some(r#"{"iterations":0}"#))
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "iterations",
    )
    .await;
    for (options, field) in [
        (r#"{"target_faces":10}"#, "target_faces"),
        (r#"{"texture_format":"webp"}"#, "texture_format"),
        (r#"{"scale":{"height_m":0}}"#, "scale.height_m"),
        (r#"{"scale":{"height_m":-0.3}}"#, "scale.height_m"),
        (
            r#"{"scale":{"longest_side_m":1e6}}"#,
            "scale.longest_side_m",
        ),
        (
            r#"{"scale":{"height_m":0.3,"longest_side_m":0.5}}"#,
            "exactly one",
        ),
        (r#"{"scale":{"depth_m":0.3}}"#, "depth_m"),
        (
            r#"{"webhook_events":["job.stage_completed"]}"#,
            "webhook_url",
        ),
        (
            r#"{"webhook_url":"https://example.com/h","webhook_events":["job.started"]}"#,
            "webhook_events",
        ),
    ] {
        expect_error(
            service.upload("video", &good, Some(options)).await,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_input",
            field,
        )
        .await;
    }
    expect_error(
        service
            .upload(
                "video",
                &good,
                Some(r#"{"webhook_url":"http://127.0.0.1:9/hook"}"#),
            )
            .await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_input",
        "loopback",
    )
    .await;
    expect_error(
        service.upload("movie", &good, None).await,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        "unknown part",
    )
    .await;

    // No key, a wrong key, a revoked key.
    let anonymous = service
        .client
        .get(service.url("/v1/jobs"))
        .send()
        .await
        .unwrap();
    assert_eq!(anonymous.headers()["www-authenticate"], "Bearer");
    expect_error(
        anonymous,
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        "api key",
    )
    .await;
    expect_error(
        service
            .upload_with("video", &good, None, "ark_not-a-real-key", None)
            .await,
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        "api key",
    )
    .await;

    // Unknown job and route.
    expect_error(
        service
            .get("/v1/jobs/01a27636-d86c-70e9-b17a-439aa3d965f1")
            .await,
        StatusCode::NOT_FOUND,
        "not_found",
        "job",
    )
    .await;
    expect_error(
        service.get("/v1/jobs/not-a-job").await,
        StatusCode::NOT_FOUND,
        "not_found",
        "job",
    )
    .await;
    expect_error(
        service.get("/v1/jobs?cursor=%%%").await,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        "cursor",
    )
    .await;

    // Nothing was kept.
    assert_eq!(count_rows(&dir, "jobs").await, 0);
    assert_eq!(count_rows(&dir, "idempotency").await, 0);
    assert!(files_under(&dir.join("artifacts/jobs")).is_empty());
    assert!(
        files_under(&dir.join("spool")).is_empty(),
        "spool files left: {:?}",
        files_under(&dir.join("spool"))
    );

    // And a good upload still works.
    let response = service.upload("video", &good, None).await;
    assert_eq!(response.status(), StatusCode::CREATED);
}

#[tokio::test]
async fn auth_can_only_be_turned_off_on_loopback() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().display().to_string();
    let output = std::process::Command::new(crate::common::BIN)
        .args([
            "serve",
            "--no-auth",
            "--bind",
            "0.0.0.0:0",
            "--data-dir",
            &data,
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("loopback"), "{stderr}");

    let mut process = crate::common::Process::spawn(
        "serve",
        &[
            "serve",
            "--no-auth",
            "--bind",
            "127.0.0.1:0",
            "--data-dir",
            &data,
        ],
        dir.path(),
        &crate::common::fast_env(),
    );
    let base = process.wait_listening();
    let response = reqwest::get(format!("{base}/v1/jobs")).await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
}

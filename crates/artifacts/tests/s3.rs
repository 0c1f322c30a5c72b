//! Round trip against a real S3-compatible server.
//!
//! Needs `AUTORECON_TEST_S3_ENDPOINT` (for example `http://127.0.0.1:9000`, moto's
//! `moto_server -H 127.0.0.1 -p 9000`; `scripts/test.sh` starts one) and fails without it.
//! The test creates a fresh bucket with an unsigned `PUT /<bucket>` (moto accepts it) and
//! uses the credentials of
//! `AUTORECON_TEST_S3_ACCESS_KEY` / `AUTORECON_TEST_S3_SECRET_KEY` (default `test` / `test`).

use autorecon_artifacts::{ArtifactStore, MULTIPART_THRESHOLD, PART_SIZE, S3Settings};
use bytes::Bytes;
use futures::TryStreamExt;

fn pattern(len: usize, seed: u64) -> Vec<u8> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
        .collect()
}

#[tokio::test]
async fn s3_round_trip() {
    let Ok(endpoint) = std::env::var("AUTORECON_TEST_S3_ENDPOINT") else {
        panic!(
            "s3_round_trip needs an S3-compatible server and AUTORECON_TEST_S3_ENDPOINT is not \
             set: run the tests with scripts/test.sh, which starts moto_server, or point the \
             variable at a server"
        );
    };
    let endpoint = endpoint.trim_end_matches('/').to_owned();
    let bucket = format!("autorecon-test-{}", uuid::Uuid::new_v4().simple());
    let response = reqwest::Client::new()
        .put(format!("{endpoint}/{bucket}"))
        .send()
        .await
        .expect("the s3 endpoint answers");
    assert!(
        response.status().is_success(),
        "creating bucket {bucket}: {}",
        response.status()
    );

    let settings = S3Settings {
        endpoint: Some(endpoint.clone()),
        region: Some("us-east-1".into()),
        access_key: Some(
            std::env::var("AUTORECON_TEST_S3_ACCESS_KEY").unwrap_or_else(|_| "test".into()),
        ),
        secret_key: Some(
            std::env::var("AUTORECON_TEST_S3_SECRET_KEY").unwrap_or_else(|_| "test".into()),
        ),
        session_token: None,
        allow_http: true,
    };
    let store = ArtifactStore::s3(&bucket, "deploy/artifacts", settings.clone()).unwrap();
    assert_eq!(
        store.describe(),
        format!("s3://{bucket}/deploy/artifacts (endpoint {endpoint})")
    );
    assert!(!format!("{settings:?}").contains("secret_key: Some(\"test\")"));

    // Small objects.
    store
        .put_bytes("jobs/j/report.json", Bytes::from_static(b"{\"ok\":true}"))
        .await
        .unwrap();
    assert_eq!(
        store.get_bytes("jobs/j/report.json").await.unwrap(),
        &b"{\"ok\":true}"[..]
    );
    assert_eq!(store.head("jobs/j/none").await.unwrap(), None);
    assert!(
        store
            .get_bytes("jobs/j/none")
            .await
            .unwrap_err()
            .is_not_found()
    );

    // A multipart object of several parts.
    let dir = tempfile::tempdir().unwrap();
    let large = dir.path().join("video.mp4");
    let data = pattern(MULTIPART_THRESHOLD as usize + PART_SIZE + 12_345, 1);
    assert!(data.len() > 2 * PART_SIZE);
    std::fs::write(&large, &data).unwrap();
    let size = store
        .put_file("jobs/j/input/video.mp4", &large)
        .await
        .unwrap();
    assert_eq!(size, data.len() as u64);
    let info = store.head("jobs/j/input/video.mp4").await.unwrap().unwrap();
    assert_eq!(info.size, data.len() as u64);
    assert!(store.get_bytes("jobs/j/input/video.mp4").await.unwrap() == data);

    // Range reads report the whole size and yield only the range.
    let n = data.len() as u64;
    for range in [0..10, 5_000_000..9_000_001, n - 100..n] {
        let (info, stream) = store
            .get_stream("jobs/j/input/video.mp4", Some(range.clone()))
            .await
            .unwrap();
        assert_eq!(info.size, n);
        let got: Vec<Bytes> = stream.try_collect().await.unwrap();
        assert_eq!(
            got.concat(),
            &data[range.start as usize..range.end as usize]
        );
    }
    let (_, past_end) = store
        .get_stream("jobs/j/input/video.mp4", Some(n + 1..n + 10))
        .await
        .unwrap();
    assert!(
        past_end
            .try_collect::<Vec<Bytes>>()
            .await
            .unwrap()
            .is_empty()
    );

    // A presigned URL reads the object without credentials, with the answer's headers signed in.
    let url = store
        .presigned_get(
            "jobs/j/report.json",
            std::time::Duration::from_secs(60),
            "application/json",
            "attachment; filename=\"report.json\"",
        )
        .await
        .unwrap()
        .expect("s3 presigns");
    assert!(
        url.as_str().starts_with(&format!(
            "{endpoint}/{bucket}/deploy/artifacts/jobs/j/report.json?"
        )),
        "{url}"
    );
    // S3 answers with these; moto, the test server, ignores them, so they are checked as sent.
    let query: Vec<(String, String)> = url.query_pairs().into_owned().collect();
    for (name, value) in [
        ("response-content-type", "application/json"),
        (
            "response-content-disposition",
            "attachment; filename=\"report.json\"",
        ),
    ] {
        assert!(
            query.iter().any(|(n, v)| n == name && v == value),
            "{name} in {url}"
        );
    }
    assert!(query.iter().any(|(n, _)| n == "X-Amz-Signature"), "{url}");
    let fetched = reqwest::get(url.clone()).await.unwrap();
    assert_eq!(fetched.status(), reqwest::StatusCode::OK);
    assert_eq!(fetched.bytes().await.unwrap(), &b"{\"ok\":true}"[..]);
    assert!(store.can_presign());
    assert!(
        store
            .presigned_get("../x", std::time::Duration::from_secs(60), "a/b", "inline")
            .await
            .is_err(),
        "keys are checked as for every other call"
    );

    // Directories, listing relative to the prefix, downloads.
    let stage = dir.path().join("stage");
    std::fs::create_dir_all(stage.join("images")).unwrap();
    std::fs::write(stage.join("cameras.json"), b"[]").unwrap();
    std::fs::write(stage.join("images/000.png"), pattern(1000, 2)).unwrap();
    let written = store.put_dir("jobs/j/stages/sfm", &stage).await.unwrap();
    assert_eq!(written.len(), 2);
    let listed: Vec<String> = store
        .list("jobs/j")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(
        listed,
        [
            "jobs/j/input/video.mp4",
            "jobs/j/report.json",
            "jobs/j/stages/sfm/cameras.json",
            "jobs/j/stages/sfm/images/000.png",
        ]
    );
    let out = dir.path().join("out");
    assert_eq!(
        store.download_prefix("jobs/j/stages", &out).await.unwrap(),
        2
    );
    assert_eq!(
        std::fs::read(out.join("sfm/images/000.png")).unwrap(),
        pattern(1000, 2)
    );
    let download = dir.path().join("video-copy.mp4");
    assert_eq!(
        store
            .download_to("jobs/j/input/video.mp4", &download)
            .await
            .unwrap(),
        n
    );
    assert!(std::fs::read(&download).unwrap() == data);

    // The prefix of the url is really applied: the bucket root sees it.
    let root = ArtifactStore::s3(&bucket, "", settings).unwrap();
    assert_eq!(
        root.list("deploy").await.unwrap().len(),
        4,
        "objects live under deploy/artifacts/"
    );

    // adopt_file uploads and removes the local file.
    let upload = dir.path().join("upload.bin");
    std::fs::write(&upload, b"adopted").unwrap();
    store
        .adopt_file("jobs/j/adopted.bin", &upload)
        .await
        .unwrap();
    assert!(!upload.exists());

    assert_eq!(store.delete_prefix("jobs/j").await.unwrap(), 5);
    assert!(store.list("").await.unwrap().is_empty());
    store.delete("jobs/j/report.json").await.unwrap();
}

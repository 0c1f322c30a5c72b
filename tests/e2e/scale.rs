//! The scale deployment: `autorecon server` and two `autorecon worker` processes on
//! PostgreSQL and an S3-compatible store, named by `AUTORECON_TEST_POSTGRES_URL` and
//! `AUTORECON_TEST_S3_ENDPOINT` (`scripts/test.sh` starts both); fails without them.

use std::time::Duration;

use reqwest::StatusCode;

use crate::common::{Process, Service, make_blank_video, make_scene_video};
use autorecon_artifacts::{ArtifactStore, S3Settings};

#[tokio::test]
async fn server_and_workers_on_postgres_and_s3() {
    let database_url =
        autorecon_jobs::testing::fresh_postgres_url("server_and_workers_on_postgres_and_s3").await;
    let Ok(endpoint) = std::env::var("AUTORECON_TEST_S3_ENDPOINT") else {
        panic!(
            "server_and_workers_on_postgres_and_s3 needs an S3-compatible server and \
             AUTORECON_TEST_S3_ENDPOINT is not set: run the tests with scripts/test.sh, which \
             starts moto_server, or point the variable at a server"
        );
    };
    let bucket = format!("autorecon-e2e-{}", uuid::Uuid::new_v4().simple());
    let created = reqwest::Client::new()
        .put(format!("{endpoint}/{bucket}"))
        .send()
        .await
        .expect("create bucket");
    assert!(
        created.status().is_success(),
        "bucket: {}",
        created.status()
    );

    let dir = tempfile::tempdir().unwrap();
    let mut env = crate::common::fast_env();
    for (k, v) in [
        ("AUTORECON_DATABASE_URL", database_url.clone()),
        ("AUTORECON_STORE_URL", format!("s3://{bucket}/artifacts")),
        ("AWS_ENDPOINT_URL", endpoint.clone()),
        ("AWS_ACCESS_KEY_ID", "test".into()),
        ("AWS_SECRET_ACCESS_KEY", "test".into()),
        ("AWS_REGION", "us-east-1".into()),
        ("AWS_ALLOW_HTTP", "true".into()),
    ] {
        env.push((k.to_string(), v));
    }
    let service = Service::start_in(dir, env, "server");
    let workers: Vec<Process> = (0..2)
        .map(|i| service.spawn_worker(&format!("worker-{i}")))
        .collect();

    // One capture that reconstructs and one that cannot, on two workers.
    let scene = make_scene_video(service.data(), 7, 24);
    let blank = make_blank_video(service.data());
    let ids = [
        service
            .submit(&scene, r#"{"preset":"preview","iterations":40}"#)
            .await,
        service.submit(&blank, "{}").await,
    ];
    let good = service
        .wait_state(&ids[0], "succeeded", Duration::from_secs(540))
        .await;
    let bad = service
        .wait_state(&ids[1], "failed", Duration::from_secs(540))
        .await;
    assert_eq!(bad["error"]["code"], "sfm_failed");
    for (id, artifact) in [
        (&ids[0], "cameras.json"),
        (&ids[0], "frames/005.png"),
        (&ids[1], "frames/005.png"),
    ] {
        let response = service
            .get(&format!("/v1/jobs/{id}/artifacts/{artifact}"))
            .await;
        assert_eq!(response.status(), StatusCode::OK, "{artifact} of {good}");
        assert!(!response.bytes().await.unwrap().is_empty());
    }

    let store = ArtifactStore::s3(
        &bucket,
        "artifacts",
        S3Settings {
            endpoint: Some(endpoint.clone()),
            region: Some("us-east-1".into()),
            access_key: Some("test".into()),
            secret_key: Some("test".into()),
            session_token: None,
            allow_http: true,
        },
    )
    .unwrap();
    let prefix = format!("jobs/{}/", ids[0]);
    assert!(!store.list(&prefix).await.unwrap().is_empty());
    let deleted = service
        .client
        .delete(service.url(&format!("/v1/jobs/{}", ids[0])))
        .bearer_auth(&service.key)
        .send()
        .await
        .unwrap();
    assert_eq!(deleted.status(), StatusCode::NO_CONTENT);
    assert!(
        store.list(&prefix).await.unwrap().is_empty(),
        "objects removed from s3"
    );
    drop(workers);
}

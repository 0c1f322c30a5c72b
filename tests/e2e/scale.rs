//! The scale deployment: `autorecon server` and two `autorecon worker` processes on
//! PostgreSQL and an S3-compatible store, named by `AUTORECON_TEST_POSTGRES_URL` and
//! `AUTORECON_TEST_S3_ENDPOINT` (`scripts/test.sh` starts both); fails without them.

use std::collections::HashSet;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::Value;

use crate::common::{
    Process, Service, child_processes, make_blank_video, make_scene_video, process_gone,
};
use autorecon_artifacts::{ArtifactStore, S3Settings};

/// A fresh PostgreSQL database and S3 bucket for `test`, and the settings that point a
/// service at them.
struct ScaleStores {
    endpoint: String,
    bucket: String,
    env: Vec<(String, String)>,
}

impl ScaleStores {
    async fn new(test: &str) -> ScaleStores {
        let database_url = autorecon_jobs::testing::fresh_postgres_url(test).await;
        let Ok(endpoint) = std::env::var("AUTORECON_TEST_S3_ENDPOINT") else {
            panic!(
                "{test} needs an S3-compatible server and AUTORECON_TEST_S3_ENDPOINT is not \
                 set: run the tests with scripts/test.sh, which starts moto_server, or point the \
                 variable at a server"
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
        let mut env = crate::common::fast_env();
        for (k, v) in [
            ("AUTORECON_DATABASE_URL", database_url),
            ("AUTORECON_STORE_URL", format!("s3://{bucket}/artifacts")),
            ("AWS_ENDPOINT_URL", endpoint.clone()),
            ("AWS_ACCESS_KEY_ID", "test".into()),
            ("AWS_SECRET_ACCESS_KEY", "test".into()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ALLOW_HTTP", "true".into()),
        ] {
            env.push((k.to_string(), v));
        }
        ScaleStores {
            endpoint,
            bucket,
            env,
        }
    }

    fn store(&self) -> ArtifactStore {
        ArtifactStore::s3(
            &self.bucket,
            "artifacts",
            S3Settings {
                endpoint: Some(self.endpoint.clone()),
                region: Some("us-east-1".into()),
                access_key: Some("test".into()),
                secret_key: Some("test".into()),
                session_token: None,
                allow_http: true,
            },
        )
        .unwrap()
    }
}

#[tokio::test]
async fn server_and_workers_on_postgres_and_s3() {
    let stores = ScaleStores::new("server_and_workers_on_postgres_and_s3").await;
    let dir = tempfile::tempdir().unwrap();
    let mut env = stores.env.clone();
    env.push(("AUTORECON_PRESIGNED_LINKS".into(), "true".into()));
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
    // The server follows a job that another process runs, through the job store.
    let events = service
        .client
        .get(service.url(&format!("/v1/jobs/{}/events", ids[0])))
        .bearer_auth(&service.key)
        .send()
        .await
        .unwrap();
    let events = tokio::spawn(crate::browser::read_events(events));
    let good = service
        .wait_state(&ids[0], "succeeded", Duration::from_secs(540))
        .await;
    let events = events.await.unwrap();
    let (last, _, ended) = events.last().unwrap();
    assert_eq!(
        (last.as_str(), &ended["state"]),
        ("end", &Value::from("succeeded"))
    );
    let stages: HashSet<&str> = events
        .iter()
        .filter_map(|(_, _, job)| job["stage"].as_str())
        .collect();
    assert!(
        stages.len() >= 4,
        "the stream saw the stages go by: {stages:?}"
    );
    // Every step of the job's history, in order, from a replay after its end; the live
    // stream's steps are the same ones.
    let replayed = service
        .client
        .get(service.url(&format!("/v1/jobs/{}/events", ids[0])))
        .bearer_auth(&service.key)
        .header("last-event-id", "0")
        .send()
        .await
        .unwrap();
    let replayed = crate::browser::read_events(replayed).await;
    let steps = |events: &[(String, String, Value)]| -> Vec<Value> {
        events
            .iter()
            .filter(|(e, ..)| e == "transition")
            .map(|(_, _, step)| step.clone())
            .collect()
    };
    let history = steps(&replayed);
    let started: Vec<&str> = history
        .iter()
        .filter(|step| step["message"] == "stage started")
        .map(|step| step["stage"].as_str().unwrap())
        .collect();
    assert_eq!(started, crate::common::STAGES, "{history:?}");
    let live = steps(&events);
    assert!(
        live.len() >= 7 && live[..] == history[history.len() - live.len()..],
        "the live stream's steps are the history's: {live:?}"
    );
    let preview = good["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["name"] == "preview.png")
        .unwrap_or_else(|| panic!("no preview: {good}"));
    // A presigned URL: straight from the store, without the server or a header.
    let url = preview["url"].as_str().unwrap();
    assert!(
        url.starts_with(&format!(
            "{}/{}/artifacts/jobs/",
            stores.endpoint, stores.bucket
        )) && url.contains("X-Amz-Signature="),
        "{url}"
    );
    let image = reqwest::get(url).await.unwrap();
    assert_eq!(image.status(), StatusCode::OK, "a presigned URL of S3");
    assert!(
        url.contains("response-content-disposition=inline"),
        "signed with the disposition the server gives: {url}"
    );
    assert_eq!(
        image.bytes().await.unwrap().len() as u64,
        preview["size"].as_u64().unwrap()
    );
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

    let store = stores.store();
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

/// A setting of the soak from the environment, `default` otherwise.
fn soak_setting(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Wall seconds a job of the soak takes on two workers of this 2-core machine (20 jobs in
/// about 1,100 s), for spreading the kills.
const SOAK_SECONDS_PER_JOB: u64 = 28;

/// The codes a job of the soak may fail with: what the capture or the attempts explain.
const SOAK_FAILURE_CODES: &[&str] = &[
    "sfm_failed",
    "too_few_frames",
    "no_object_found",
    "reconstruction_diverged",
    "internal",
];

/// Jobs of one small capture on two workers while workers are SIGKILLed at random moments.
/// `AUTORECON_SOAK_JOBS` and `AUTORECON_SOAK_KILLS` size it (3 and 3 here; the issue's soak
/// is 20 and 20); `AUTORECON_SOAK_SEED` picks the moments.
#[tokio::test]
async fn soak_on_postgres_and_s3_with_workers_killed_at_random_loses_no_job() {
    let jobs = soak_setting("AUTORECON_SOAK_JOBS", 3);
    let kills = soak_setting("AUTORECON_SOAK_KILLS", 3);
    let mut seed = soak_setting("AUTORECON_SOAK_SEED", 24) as u64;
    let mut next_random = move |below: u64| {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (seed >> 33) % below.max(1)
    };
    let stores = ScaleStores::new("soak_with_workers_killed_at_random").await;
    let mut env = stores.env.clone();
    env.push(("AUTORECON_MAX_ATTEMPTS".into(), "10".into()));
    let mut service = Service::start_in(tempfile::tempdir().unwrap(), env.clone(), "server");
    (service.key, _) = crate::common::create_key(
        service.data(),
        &env,
        "soak",
        &["--max-active-jobs", "0", "--rate", "0"],
    );
    let scene = make_scene_video(service.data(), 11, 16);
    let started = std::time::Instant::now();
    let mut ids = Vec::new();
    for _ in 0..jobs {
        ids.push(
            service
                .submit(&scene, r#"{"preset":"preview","iterations":30}"#)
                .await,
        );
    }
    let mut spawned = 0;
    let mut spawn = |service: &Service| {
        spawned += 1;
        service.spawn_worker(&format!("worker-{spawned}"))
    };
    let mut workers = vec![spawn(&service), spawn(&service)];
    let mut killed = 0;
    let share_ms = |unfinished: usize, kills_left: usize| {
        unfinished as u64 * SOAK_SECONDS_PER_JOB * 1000 / kills_left.max(1) as u64
    };
    let mut next_kill = started + Duration::from_millis(next_random(share_ms(jobs, kills)));
    let mut orphans = Vec::new();
    let deadline = started + Duration::from_secs(240 * jobs as u64 + 120);
    let finished = loop {
        let mut done = Vec::new();
        for id in &ids {
            let job = service.get_json(&format!("/v1/jobs/{id}")).await;
            if matches!(
                job["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                done.push(job);
            }
        }
        if done.len() == ids.len() {
            break done;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{} of {} jobs finished in time",
            done.len(),
            ids.len()
        );
        // The kills left share the time the unfinished jobs should still take (about 28 s
        // each on two workers), each at a random moment early in its share, so that they
        // fall over the first half of the run and all are made before the jobs end.
        if killed < kills && std::time::Instant::now() >= next_kill {
            let victim = next_random(2) as usize;
            let pid = workers[victim].child.id();
            orphans.extend(child_processes(pid, "run-stage"));
            workers[victim].kill();
            killed += 1;
            workers[victim] = spawn(&service);
            let share = share_ms(ids.len() - done.len(), kills - killed);
            next_kill = std::time::Instant::now() + Duration::from_millis(next_random(share));
        }
        tokio::time::sleep(Duration::from_millis(500 + next_random(2500))).await;
    };
    let seconds = started.elapsed().as_secs_f64();
    for mut worker in workers {
        worker.wait_logged("worker started", Duration::from_secs(30));
        let status = worker.terminate();
        assert!(status.success(), "{status}: {}", worker.log_text());
    }

    let mut succeeded = 0;
    let mut attempts = Vec::new();
    let store = stores.store();
    for job in &finished {
        attempts.push(job["attempts"].as_u64().unwrap());
        match job["state"].as_str().unwrap() {
            "succeeded" => succeeded += 1,
            "failed" => {
                let code = job["error"]["code"].as_str().unwrap();
                assert!(SOAK_FAILURE_CODES.contains(&code), "{job}");
            }
            other => panic!("job ended {other}: {job}"),
        }
        for artifact in job["artifacts"].as_array().unwrap() {
            let response = service.get(artifact["url"].as_str().unwrap()).await;
            assert_eq!(response.status(), StatusCode::OK, "{artifact}");
            let bytes = response.bytes().await.unwrap();
            assert_eq!(
                bytes.len() as u64,
                artifact["size"].as_u64().unwrap(),
                "{artifact}"
            );
        }
        let id = job["id"].as_str().unwrap();
        let left = store
            .list(&format!("jobs/{id}/checkpoints/"))
            .await
            .unwrap();
        assert!(left.is_empty(), "checkpoints left for {id}: {left:?}");
    }
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while !orphans.iter().all(|pid| process_gone(*pid)) && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let running: Vec<&u32> = orphans.iter().filter(|pid| !process_gone(**pid)).collect();
    assert!(
        running.is_empty(),
        "stage processes outlived their killed worker: {running:?}"
    );

    // A worker starting on the shared scratch folder clears what killed ones left.
    let mut last = spawn(&service);
    last.wait_logged("worker started", Duration::from_secs(30));
    let scratch = service.data().join("work");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while scratch_dirs(&scratch) > 0 && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let status = last.terminate();
    assert!(status.success(), "{status}: {}", last.log_text());
    assert_eq!(scratch_dirs(&scratch), 0, "scratch folders left");
    assert!(
        crate::common::files_under(&service.data().join("spool")).is_empty(),
        "spool files left"
    );
    attempts.sort_unstable();
    println!(
        "soak: {} jobs, {killed} workers killed, {succeeded} succeeded, {} failed, attempts {attempts:?}, {seconds:.0} s",
        finished.len(),
        finished.len() - succeeded
    );
    assert_eq!(killed, kills, "the jobs ended before every kill was made");
}

/// Job folders in a worker scratch directory.
fn scratch_dirs(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .filter(|e| uuid::Uuid::parse_str(&e.file_name().to_string_lossy()).is_ok())
                .count()
        })
        .unwrap_or(0)
}

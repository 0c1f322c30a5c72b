use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use autorecon_api as api;
use autorecon_jobs::testing::{fresh_postgres_url, sqlite_url};
use autorecon_jobs::{
    CancelOutcome, DeliveryAttempt, DeliveryResult, Finish, HeartbeatOutcome, JobStore, KeyLimits,
    NewArtifact, NewJob, hash_secret,
};

async fn sqlite_store() -> (JobStore, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let store = JobStore::connect(&sqlite_url(dir.path())).await.unwrap();
    (store, dir)
}

fn new_job(key_id: &str, webhook: Option<&str>) -> NewJob {
    let id = uuid::Uuid::now_v7().to_string();
    NewJob {
        input_key: format!("jobs/{id}/input/video.mp4"),
        id,
        key_id: key_id.to_string(),
        input_kind: api::InputKind::Video,
        options: api::JobOptions {
            webhook_url: webhook.map(str::to_string),
            ..Default::default()
        },
        max_attempts: 3,
        idempotency_key: None,
        fingerprint: None,
    }
}

const LEASE: Duration = Duration::from_secs(30);

/// Runs a test body on SQLite and on PostgreSQL (`AUTORECON_TEST_POSTGRES_URL`).
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[tokio::test]
            async fn sqlite() {
                let (store, _dir) = super::sqlite_store().await;
                super::$name(store).await;
            }

            #[tokio::test]
            async fn postgres() {
                let url = autorecon_jobs::testing::fresh_postgres_url(concat!(stringify!($name), "::postgres")).await;
                let store = autorecon_jobs::JobStore::connect(&url).await.unwrap();
                super::$name(store).await;
            }
        }
    )*};
}

on_both_backends!(
    keys_are_stored_hashed_and_revocable,
    idempotency_key_returns_the_first_job,
    claim_run_and_finish_with_webhook_outbox,
    expired_lease_is_taken_over_and_attempts_are_bounded,
    cancel_queued_running_and_finished,
    listing_is_newest_first_with_a_cursor_and_per_key,
    deleted_jobs_disappear_and_are_purged,
    delivery_attempts_are_recorded_and_rescheduled,
    workers_are_listed_with_their_devices_while_they_are_seen,
);

async fn workers_are_listed_with_their_devices_while_they_are_seen(store: JobStore) {
    use autorecon_jobs::WorkerDevice;
    let gpu = WorkerDevice {
        worker: "gpu-1".into(),
        device: "gpu".into(),
        adapter: Some("NVIDIA H100 80GB HBM3".into()),
        backend: Some("vulkan".into()),
        device_type: Some("discrete".into()),
    };
    let cpu = WorkerDevice {
        worker: "cpu-1".into(),
        device: "cpu".into(),
        adapter: None,
        backend: None,
        device_type: None,
    };
    let before = autorecon_jobs::now_ms();
    store.register_worker(&gpu).await.unwrap();
    store.register_worker(&cpu).await.unwrap();
    assert_eq!(
        store.workers_seen_since(before).await.unwrap(),
        vec![cpu.clone(), gpu.clone()]
    );
    // A restart under the same name replaces its device; nothing is listed twice.
    let moved = WorkerDevice {
        device: "cpu".into(),
        adapter: None,
        backend: None,
        device_type: None,
        ..gpu.clone()
    };
    store.register_worker(&moved).await.unwrap();
    assert_eq!(
        store.workers_seen_since(before).await.unwrap(),
        vec![cpu.clone(), moved.clone()]
    );
    tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    let later = autorecon_jobs::now_ms();
    store.worker_seen("cpu-1").await.unwrap();
    assert_eq!(store.workers_seen_since(later).await.unwrap(), vec![cpu]);
}

async fn keys_are_stored_hashed_and_revocable(store: JobStore) {
    let created = store
        .create_key("tools", KeyLimits::default())
        .await
        .unwrap();
    assert!(created.secret.starts_with("ark_"));
    assert!(created.key.webhook_secret.starts_with("whsec_"));
    assert_ne!(created.key.key_hash, created.secret);
    let found = store
        .find_key_by_hash(&hash_secret(&created.secret))
        .await
        .unwrap()
        .expect("key found by hash");
    assert_eq!(found.id, created.key.id);
    assert!(
        store
            .create_key("tools", KeyLimits::default())
            .await
            .is_err()
    );

    let rotated = store.rotate_webhook_secret("tools").await.unwrap();
    assert_ne!(rotated.webhook_secret, created.key.webhook_secret);
    let now = autorecon_jobs::now_ms();
    assert_eq!(
        rotated.signing_secrets(now),
        vec![
            rotated.webhook_secret.as_str(),
            created.key.webhook_secret.as_str()
        ]
    );
    let overlap = autorecon_jobs::SECRET_OVERLAP.as_millis() as i64;
    assert_eq!(
        rotated.signing_secrets(now + overlap + 1000),
        vec![rotated.webhook_secret.as_str()]
    );
    assert_eq!(
        created.key.signing_secrets(now),
        vec![created.key.webhook_secret.as_str()]
    );
    let secret = store.server_secret("links").await.unwrap();
    assert_eq!(store.server_secret("links").await.unwrap(), secret);
    assert_ne!(store.server_secret("other").await.unwrap(), secret);

    store.revoke_key("tools").await.unwrap();
    assert!(
        store
            .find_key_by_hash(&hash_secret(&created.secret))
            .await
            .unwrap()
            .is_none()
    );
}

async fn idempotency_key_returns_the_first_job(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let mut first = new_job(&key.id, None);
    first.idempotency_key = Some("upload-1".into());
    let mut second = new_job(&key.id, None);
    second.idempotency_key = Some("upload-1".into());
    let a = store.create_job(first).await.unwrap();
    let b = store.create_job(second).await.unwrap();
    assert!(!a.existing);
    assert!(b.existing);
    assert_eq!(a.job.id, b.job.id);
    assert_eq!(store.count_active_jobs(&key.id).await.unwrap(), 1);

    // The job is deleted but not yet purged: the key is neither a replay nor free.
    store
        .mark_deleted(&key.id, &a.job.id)
        .await
        .unwrap()
        .unwrap();
    let mut third = new_job(&key.id, None);
    third.idempotency_key = Some("upload-1".into());
    let err = store.create_job(third).await.unwrap_err();
    assert!(
        matches!(&err, autorecon_jobs::StoreError::Conflict(m) if m.contains("deleted")),
        "{err}"
    );
}

async fn claim_run_and_finish_with_webhook_outbox(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let created = store
        .create_job(new_job(&key.id, Some("https://hooks.example.com/x")))
        .await
        .unwrap();
    let claimed = store.claim("w1", LEASE).await.unwrap().expect("a job");
    assert_eq!(claimed.job.id, created.job.id);
    assert_eq!(claimed.attempt, 1);
    assert!(store.claim("w2", LEASE).await.unwrap().is_none());

    let id = &claimed.job.id;
    store
        .begin_stage(id, "w1", 1, api::Stage::Ingest, 0.0)
        .await
        .unwrap();
    store
        .set_progress(id, "w1", api::Stage::Ingest, 0.5, "ingest: 10/20 frames")
        .await
        .unwrap();
    assert!(
        store
            .set_progress(id, "w2", api::Stage::Ingest, 0.5, "x")
            .await
            .is_err()
    );
    store
        .complete_stage(
            id,
            "w1",
            1,
            api::Stage::Ingest,
            &[NewArtifact {
                name: "frames/000.png".into(),
                object_key: format!("jobs/{id}/stages/ingest/images/000.png"),
                size: 42,
                content_type: "image/png".into(),
            }],
        )
        .await
        .unwrap();
    assert_eq!(
        store.completed_stages(id).await.unwrap(),
        vec![api::Stage::Ingest]
    );
    let job = store
        .finish_job(
            id,
            "w1",
            Finish::Succeeded {
                message: "done".into(),
            },
        )
        .await
        .unwrap();
    assert_eq!(job.state, api::JobState::Succeeded);
    assert_eq!(job.progress, 1.0);
    let durations = store.stage_durations().await.unwrap();
    assert_eq!(durations.len(), 1);
    assert_eq!(durations[0].stage, "ingest");
    assert_eq!(durations[0].count, 1);
    assert_eq!(durations[0].buckets.last(), Some(&1));
    let counts = store.count_by_state().await.unwrap();
    assert!(counts.contains(&(api::JobState::Succeeded, 1)));
    assert_eq!(store.stage_timings(id).await.unwrap().len(), 1);
    let grouped = store
        .artifacts_of_jobs(&[id.clone(), "none".to_string()])
        .await
        .unwrap();
    assert_eq!(grouped.len(), 1);
    assert_eq!(grouped[id.as_str()], store.artifacts(id).await.unwrap());

    let deliveries = store.deliveries_for_job(id).await.unwrap();
    assert_eq!(deliveries.len(), 1);
    let event: api::WebhookEvent = serde_json::from_str(&deliveries[0].payload).unwrap();
    assert_eq!(event.event_type, api::EventType::JobSucceeded);
    assert_eq!(event.data.artifacts.len(), 1);
    assert_eq!(
        event.data.artifacts[0].url,
        format!("/v1/jobs/{id}/artifacts/frames/000.png")
    );

    let events = store.events(id).await.unwrap();
    let states: Vec<_> = events.iter().map(|e| e.state).collect();
    assert_eq!(states.first(), Some(&api::JobState::Queued));
    assert_eq!(states.last(), Some(&api::JobState::Succeeded));
    assert!(
        events
            .windows(2)
            .all(|w| w[0].id < w[1].id && w[0].at <= w[1].at)
    );
    let later = store.events_after(id, events[1].id).await.unwrap();
    let later_ids: Vec<i64> = later.iter().map(|e| e.id).collect();
    let expected: Vec<i64> = events[2..].iter().map(|e| e.id).collect();
    assert_eq!(later_ids, expected, "what came after the second entry");
}

async fn expired_lease_is_taken_over_and_attempts_are_bounded(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let mut job = new_job(&key.id, None);
    job.max_attempts = 2;
    store.create_job(job).await.unwrap();
    let short = Duration::from_millis(50);
    let first = store.claim("w1", short).await.unwrap().unwrap();
    store
        .begin_stage(&first.job.id, "w1", 1, api::Stage::Ingest, 0.0)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(80)).await;
    let second = store.claim("w2", LEASE).await.unwrap().expect("taken over");
    store
        .begin_stage(&second.job.id, "w2", 2, api::Stage::Ingest, 0.0)
        .await
        .unwrap();
    assert_eq!(
        store.stage_runs(&first.job.id).await.unwrap(),
        vec![
            (api::Stage::Ingest, 1, Some("interrupted".to_string())),
            (api::Stage::Ingest, 2, None),
        ],
        "the dead worker's run is closed when the job is taken over"
    );
    assert_eq!(second.job.id, first.job.id);
    assert_eq!(second.attempt, 2);
    assert_eq!(
        store.heartbeat(&first.job.id, "w1", LEASE).await.unwrap(),
        HeartbeatOutcome::Lost
    );
    assert!(
        store
            .finish_job(&first.job.id, "w1", Finish::Canceled)
            .await
            .is_err()
    );

    // The second worker dies too: no attempts are left, the sweeper fails the job.
    sqlx_expire(&store, &second.job.id, "w2").await;
    assert!(store.claim("w3", LEASE).await.unwrap().is_none());
    assert_eq!(store.sweep_expired().await.unwrap(), 1);
    let failed = store.get_job(&first.job.id).await.unwrap().unwrap();
    assert_eq!(failed.state, api::JobState::Failed);
    assert_eq!(failed.error.unwrap().code, api::ErrorCode::Internal);
    let runs = store.stage_runs(&first.job.id).await.unwrap();
    assert!(
        runs.iter()
            .all(|(_, _, outcome)| outcome.as_deref() == Some("interrupted")),
        "no stage run of a settled job is left without an outcome: {runs:?}"
    );
}

async fn sqlx_expire(store: &JobStore, id: &str, worker: &str) {
    // A heartbeat with a zero lease makes the lease expire right away.
    store.heartbeat(id, worker, Duration::ZERO).await.unwrap();
    tokio::time::sleep(Duration::from_millis(5)).await;
}

async fn cancel_queued_running_and_finished(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let other = store
        .create_key("other", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let queued = store
        .create_job(new_job(&key.id, Some("https://h.example.com/")))
        .await
        .unwrap()
        .job;
    assert_eq!(
        store.request_cancel(&other.id, &queued.id).await.unwrap(),
        CancelOutcome::NotFound
    );
    let CancelOutcome::Canceled(job) = store.request_cancel(&key.id, &queued.id).await.unwrap()
    else {
        panic!("queued job is canceled at once")
    };
    assert_eq!(job.state, api::JobState::Canceled);
    assert_eq!(store.deliveries_for_job(&queued.id).await.unwrap().len(), 1);
    assert!(matches!(
        store.request_cancel(&key.id, &queued.id).await.unwrap(),
        CancelOutcome::AlreadyFinished(_)
    ));

    let running = store.create_job(new_job(&key.id, None)).await.unwrap().job;
    store.claim("w1", LEASE).await.unwrap().unwrap();
    assert!(matches!(
        store.request_cancel(&key.id, &running.id).await.unwrap(),
        CancelOutcome::Requested(_)
    ));
    assert_eq!(
        store.heartbeat(&running.id, "w1", LEASE).await.unwrap(),
        HeartbeatOutcome::Held {
            cancel_requested: true
        }
    );
}

async fn listing_is_newest_first_with_a_cursor_and_per_key(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let other = store
        .create_key("other", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(
            store
                .create_job(new_job(&key.id, None))
                .await
                .unwrap()
                .job
                .id,
        );
    }
    store.create_job(new_job(&other.id, None)).await.unwrap();
    let page1 = store.list_jobs(&key.id, None, None, 2).await.unwrap();
    assert_eq!(
        page1.iter().map(|j| &j.id).collect::<Vec<_>>(),
        vec![&ids[4], &ids[3]]
    );
    let page2 = store
        .list_jobs(&key.id, None, Some(&page1[1].id), 10)
        .await
        .unwrap();
    assert_eq!(page2.len(), 3);
    assert_eq!(page2[0].id, ids[2]);
    let queued = store
        .list_jobs(&key.id, Some(api::JobState::Running), None, 10)
        .await
        .unwrap();
    assert!(queued.is_empty());
    assert!(
        store
            .get_job_for_key(&other.id, &ids[0])
            .await
            .unwrap()
            .is_none()
    );
}

async fn deleted_jobs_disappear_and_are_purged(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let job = store.create_job(new_job(&key.id, None)).await.unwrap().job;
    assert!(
        store
            .mark_deleted(&key.id, &job.id)
            .await
            .unwrap()
            .is_some()
    );
    assert!(store.get_job(&job.id).await.unwrap().is_none());
    assert!(store.claim("w", LEASE).await.unwrap().is_none());
    let purgeable = store.purgeable_jobs(0, 10).await.unwrap();
    assert_eq!(purgeable, vec![job.id.clone()]);
    store.purge_job(&job.id).await.unwrap();
    assert!(store.events(&job.id).await.unwrap().is_empty());
}

async fn delivery_attempts_are_recorded_and_rescheduled(store: JobStore) {
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let job = store
        .create_job(new_job(&key.id, Some("https://h.example.com/")))
        .await
        .unwrap()
        .job;
    store.request_cancel(&key.id, &job.id).await.unwrap();
    let delivery = store
        .claim_delivery("d1", LEASE)
        .await
        .unwrap()
        .expect("due delivery");
    assert!(store.claim_delivery("d2", LEASE).await.unwrap().is_none());
    let attempt = DeliveryAttempt {
        at: autorecon_jobs::now_ms(),
        status_code: Some(500),
        error: None,
        duration: Duration::from_millis(3),
    };
    let later = autorecon_jobs::now_ms() + 60_000;
    store
        .record_attempt(&delivery.id, "d1", &attempt, DeliveryResult::RetryAt(later))
        .await
        .unwrap();
    assert!(store.claim_delivery("d1", LEASE).await.unwrap().is_none());
    let stored = &store.deliveries_for_job(&job.id).await.unwrap()[0];
    assert_eq!(stored.attempts, 1);
    assert_eq!(stored.next_attempt_at, later);
    assert_eq!(
        store.delivery_attempts(&delivery.id).await.unwrap().len(),
        1
    );
}

#[tokio::test]
async fn postgres_four_workers_claim_each_of_200_jobs_once() {
    let url = fresh_postgres_url("postgres_four_workers_claim_each_of_200_jobs_once").await;
    let store = JobStore::connect(&url).await.unwrap();
    let key = store
        .create_key("k", KeyLimits::default())
        .await
        .unwrap()
        .key;
    let mut all = HashSet::new();
    for _ in 0..200 {
        all.insert(
            store
                .create_job(new_job(&key.id, None))
                .await
                .unwrap()
                .job
                .id,
        );
    }
    let claimed = Arc::new(tokio::sync::Mutex::new(Vec::new()));
    let mut workers = Vec::new();
    for w in 0..4 {
        let store = store.clone();
        let claimed = claimed.clone();
        workers.push(tokio::spawn(async move {
            let name = format!("w{w}");
            while let Some(job) = store.claim(&name, LEASE).await.unwrap() {
                claimed.lock().await.push(job.job.id.clone());
                store
                    .finish_job(
                        &job.job.id,
                        &name,
                        Finish::Succeeded {
                            message: "ok".into(),
                        },
                    )
                    .await
                    .unwrap();
            }
        }));
    }
    for w in workers {
        w.await.unwrap();
    }
    let claimed = claimed.lock().await;
    assert_eq!(claimed.len(), 200, "every job claimed exactly once");
    let unique: HashSet<_> = claimed.iter().cloned().collect();
    assert_eq!(unique, all);
}

#[tokio::test]
async fn sqlite_two_pools_claim_each_job_once() {
    let dir = tempfile::tempdir().unwrap();
    let url = sqlite_url(dir.path());
    let a = JobStore::connect(&url).await.unwrap();
    let b = JobStore::connect(&url).await.unwrap();
    let key = a.create_key("k", KeyLimits::default()).await.unwrap().key;
    for _ in 0..60 {
        a.create_job(new_job(&key.id, None)).await.unwrap();
    }
    let mut tasks = Vec::new();
    for (w, store) in [a.clone(), b.clone(), a, b].into_iter().enumerate() {
        tasks.push(tokio::spawn(async move {
            let mut mine = Vec::new();
            let name = format!("w{w}");
            while let Some(job) = store.claim(&name, LEASE).await.unwrap() {
                mine.push(job.job.id);
            }
            mine
        }));
    }
    let mut seen = Vec::new();
    for t in tasks {
        seen.extend(t.await.unwrap());
    }
    let unique: HashSet<_> = seen.iter().collect();
    assert_eq!(seen.len(), 60);
    assert_eq!(unique.len(), 60);
}

#[tokio::test]
async fn a_full_database_disk_is_told_apart_from_other_faults() {
    use sqlx::Connection;

    let dir = tempfile::tempdir().unwrap();
    sqlx::any::install_default_drivers();
    let url = format!(
        "sqlite://{}?mode=rwc",
        dir.path().join("small.db").display()
    );
    let mut conn = sqlx::AnyConnection::connect(&url).await.unwrap();
    sqlx::query("PRAGMA max_page_count = 8")
        .execute(&mut conn)
        .await
        .unwrap();
    sqlx::query("CREATE TABLE blobs (data BLOB)")
        .execute(&mut conn)
        .await
        .unwrap();
    let mut full = None;
    for _ in 0..64 {
        let written = sqlx::query("INSERT INTO blobs (data) VALUES (zeroblob(4096))")
            .execute(&mut conn)
            .await;
        if let Err(err) = written {
            full = Some(err);
            break;
        }
    }
    let err = autorecon_jobs::StoreError::Database(full.expect("the database filled up"));
    assert!(err.is_storage_full(), "{err}");
    let other = sqlx::query("SELECT * FROM no_such_table")
        .execute(&mut conn)
        .await
        .unwrap_err();
    assert!(!autorecon_jobs::StoreError::Database(other).is_storage_full());
}

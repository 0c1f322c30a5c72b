//! A job's life through the real binary: upload, ingest, artifacts, webhooks, cancel,
//! takeover after a crash, restart, delete and retention.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::Value;

use crate::common::{
    Receiver, Service, child_processes, count_rows, files_under, make_blank_video, make_long_video,
    make_scene_video, make_video, process_gone, verify_signature,
};
use crate::webdriver::{Browser, share_not_background};

fn artifact_names(job: &Value) -> Vec<String> {
    job["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn a_capture_goes_through_ingest_and_sfm_and_the_signed_webhook_arrives() {
    let receiver = Receiver::start(&[200]).await;
    // `gpu` takes the software adapter here (lavapipe): the worker opens it, registers it
    // and the job's report names it.
    let service = Service::start(
        "serve",
        &[
            ("AUTORECON_WEBHOOK_ALLOW", "127.0.0.1"),
            ("AUTORECON_DEVICE", "gpu"),
        ],
    );
    let clip = make_scene_video(service.data(), 3, 30);
    let options = format!(
        r#"{{"webhook_url":"{}","max_frames":24,"preset":"preview","iterations":60}}"#,
        receiver.url
    );
    let response = service.upload("video", &clip, Some(&options)).await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let location = response.headers()["location"].to_str().unwrap().to_string();
    let created: Value = response.json().await.unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(location, format!("/v1/jobs/{id}"));
    assert_eq!(created["state"], "queued");

    let job = service
        .wait_state(&id, "succeeded", Duration::from_secs(540))
        .await;
    assert_eq!(job["progress"], 1.0);
    assert!(job["finished_at"].is_string());
    let names = artifact_names(&job);
    let frames: Vec<_> = names.iter().filter(|n| n.starts_with("frames/")).collect();
    assert_eq!(frames.len(), 24, "24 of 30 frames kept: {names:?}");
    assert!(names.contains(&"report.json".to_string()));
    assert!(names.contains(&"cameras.json".to_string()));
    assert!(names.contains(&"points.ply".to_string()));
    assert!(names.contains(&"box.json".to_string()));
    assert!(names.contains(&"region.json".to_string()));
    let cameras: Value = service
        .get(&format!("/v1/jobs/{id}/artifacts/cameras.json"))
        .await
        .json()
        .await
        .unwrap();
    let registered = cameras["frames"].as_array().unwrap().len();
    assert!(registered >= 22, "{registered} of 24 frames registered");
    assert!(names.contains(&"ingest.json".to_string()));
    let masks = names.iter().filter(|n| n.starts_with("masks/")).count();
    assert_eq!(masks, registered, "a mask per registered frame: {names:?}");
    for mesh in ["mesh.ply", "mesh.glb", "mesh.obj"] {
        assert!(
            names.contains(&mesh.to_string()),
            "{mesh} missing: {names:?}"
        );
    }

    // A frame downloads whole and in part.
    let frame = job["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["name"] == "frames/000.png")
        .unwrap()
        .clone();
    let url = frame["url"].as_str().unwrap();
    let whole = service.get(url).await;
    assert_eq!(whole.status(), StatusCode::OK);
    assert_eq!(whole.headers()["content-type"], "image/png");
    let bytes = whole.bytes().await.unwrap();
    assert_eq!(bytes.len() as u64, frame["size"].as_u64().unwrap());
    assert_eq!(&bytes[1..4], b"PNG");
    let part = service
        .client
        .get(service.url(url))
        .bearer_auth(&service.key)
        .header("range", "bytes=1-3")
        .send()
        .await
        .unwrap();
    assert_eq!(part.status(), StatusCode::PARTIAL_CONTENT);
    assert_eq!(
        part.headers()["content-range"],
        format!("bytes 1-3/{}", bytes.len()).as_str()
    );
    assert_eq!(&part.bytes().await.unwrap()[..], b"PNG");

    let report: Value = service
        .get(&format!("/v1/jobs/{id}/artifacts/report.json"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(
        report["stages_run"],
        serde_json::json!(crate::common::STAGES)
    );
    assert_eq!(report["reconstruct"]["preset"], "preview");
    assert_eq!(report["reconstruct"]["iterations"], 60);
    let device = &report["reconstruct"]["device"];
    assert_eq!(device["requested"], "gpu", "{device}");
    assert_eq!(device["device"], "gpu", "{device}");
    assert_eq!(device["adapter"]["backend"], "vulkan", "{device}");
    assert!(!device["adapter"]["name"].as_str().unwrap().is_empty());
    assert_eq!(report["reconstruct"]["trained_on"], "cpu");
    assert_eq!(report["reconstruct"]["sdf_grid_on"], "gpu");
    assert_eq!(report["reconstruct"]["masks_on"], "gpu");
    assert_eq!(report["reconstruct"]["masks"], registered);
    assert_eq!(report["decompose"]["backend"], "color");
    assert_eq!(report["decompose"]["method"], "transformer");
    assert!(report["decompose"]["points_foreground"].as_u64().unwrap() > 20);
    assert_eq!(report["sfm"]["frames_registered"], registered);
    assert_eq!(report["ingest"]["frames"].as_array().unwrap().len(), 24);

    let hooks = receiver.wait_for(1, Duration::from_secs(20)).await;
    verify_signature(&service.webhook_secret, &hooks[0]);
    let event: Value = serde_json::from_slice(&hooks[0].body).unwrap();
    assert_eq!(event["type"], "job.succeeded");
    assert_eq!(event["data"]["id"], id.as_str());
    assert_eq!(
        event["data"]["artifacts"].as_array().unwrap().len(),
        names.len()
    );

    // The listing shows it, another key does not see it.
    let list = service.get_json("/v1/jobs?state=succeeded").await;
    assert_eq!(list["jobs"][0]["id"], id.as_str());
    let (other, _) = crate::common::create_key(service.data(), &service.env, "other", &[]);
    let foreign = service
        .client
        .get(service.url(&format!("/v1/jobs/{id}")))
        .bearer_auth(&other)
        .send()
        .await
        .unwrap();
    assert_eq!(foreign.status(), StatusCode::NOT_FOUND);

    let metrics = service.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("autorecon_jobs{state=\"succeeded\"} 1"),
        "{metrics}"
    );
    assert!(metrics.contains("autorecon_stage_duration_seconds_count{stage=\"sfm\"} 1"));
    assert!(metrics.contains("autorecon_upload_bytes_total"));
    let workers: Vec<&str> = metrics
        .lines()
        .filter(|l| l.starts_with("autorecon_worker_device{"))
        .collect();
    assert_eq!(workers.len(), 1, "{metrics}");
    let adapter = device["adapter"]["name"].as_str().unwrap();
    for label in [
        "device=\"gpu\"".to_string(),
        "backend=\"vulkan\"".to_string(),
        format!("adapter=\"{adapter}\""),
    ] {
        assert!(workers[0].contains(&label), "{label} in {}", workers[0]);
    }
    let openapi: Value = service.get_json("/v1/openapi.json").await;
    assert!(openapi["paths"]["/v1/jobs"]["post"].is_object());
    assert_eq!(service.get("/readyz").await.status(), StatusCode::OK);
}

#[tokio::test]
async fn cancel_stops_a_running_stage_within_seconds() {
    let receiver = Receiver::start(&[204]).await;
    let service = Service::start("serve", &[("AUTORECON_WEBHOOK_ALLOW", "127.0.0.1")]);
    let clip = make_long_video(service.data());
    let id = service
        .submit(&clip, &format!(r#"{{"webhook_url":"{}"}}"#, receiver.url))
        .await;
    service
        .wait_for(&id, Duration::from_secs(60), |job| {
            job["state"] == "running" && job["stage"] == "ingest"
        })
        .await;
    let asked = Instant::now();
    let response = service.cancel(&id).await;
    assert_eq!(response.status(), StatusCode::ACCEPTED);
    let job = service
        .wait_state(&id, "canceled", Duration::from_secs(10))
        .await;
    let took = asked.elapsed();
    assert!(took < Duration::from_secs(5), "cancel took {took:?}");
    assert!(
        artifact_names(&job).is_empty(),
        "a canceled ingest publishes nothing"
    );
    let hooks = receiver.wait_for(1, Duration::from_secs(20)).await;
    let event: Value = serde_json::from_slice(&hooks[0].body).unwrap();
    assert_eq!(event["type"], "job.canceled");
    verify_signature(&service.webhook_secret, &hooks[0]);

    let again = service.cancel(&id).await;
    assert_eq!(again.status(), StatusCode::CONFLICT);
}

#[tokio::test]
async fn shutdown_and_cancel_stop_a_training_stage_within_seconds() {
    let service = Service::start("server", &[]);
    let clip = make_scene_video(service.data(), 5, 20);
    let id = service
        .submit(&clip, r#"{"preset":"preview","iterations":200000}"#)
        .await;
    let training = |job: &Value| {
        job["state"] == "running"
            && job["stage"] == "reconstruct"
            && job["message"].as_str().is_some_and(|m| m.contains("step"))
    };
    let mut first = service.spawn_worker("worker-1");
    service
        .wait_for(&id, Duration::from_secs(300), training)
        .await;
    let stages = child_processes(first.child.id(), "run-stage");
    assert_eq!(stages.len(), 1, "one stage process: {stages:?}");
    let asked = Instant::now();
    let status = first.terminate();
    let took = asked.elapsed();
    assert!(status.success(), "{status}: {}", first.log_text());
    assert!(
        took < Duration::from_secs(10),
        "the worker took {took:?} to stop"
    );
    assert!(
        process_gone(stages[0]),
        "the stage process outlived its worker"
    );
    service
        .wait_for(&id, Duration::from_secs(5), |job| job["state"] == "queued")
        .await;

    let second = service.spawn_worker("worker-2");
    service
        .wait_for(&id, Duration::from_secs(120), training)
        .await;
    let stages = child_processes(second.child.id(), "run-stage");
    assert_eq!(stages.len(), 1, "one stage process: {stages:?}");
    let asked = Instant::now();
    let response = service.cancel(&id).await;
    assert_eq!(response.status(), StatusCode::ACCEPTED);
    service
        .wait_state(&id, "canceled", Duration::from_secs(10))
        .await;
    let took = asked.elapsed();
    assert!(took < Duration::from_secs(5), "cancel took {took:?}");
    let deadline = Instant::now() + Duration::from_secs(2);
    while !process_gone(stages[0]) && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        process_gone(stages[0]),
        "the canceled stage is still running"
    );
}

#[tokio::test]
async fn a_stage_past_its_time_limit_fails_the_job_with_timed_out() {
    let service = Service::start("serve", &[("AUTORECON_STAGE_TIMEOUT_SECONDS", "3")]);
    let clip = make_scene_video(service.data(), 5, 20);
    let id = service
        .submit(&clip, r#"{"preset":"preview","iterations":200000}"#)
        .await;
    let job = service
        .wait_state(&id, "failed", Duration::from_secs(300))
        .await;
    assert_eq!(job["error"]["code"], "timed_out", "{job}");
    let message = job["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("time limit") && message.contains("stage"),
        "{message}"
    );
    let pid = service.process.child.id();
    assert!(
        child_processes(pid, "run-stage").is_empty(),
        "a stage process is left"
    );
}

#[tokio::test]
async fn a_killed_worker_is_taken_over_and_resumes_at_the_unfinished_stage() {
    let mut service = Service::start("server", &[]);
    let clip = make_scene_video(service.data(), 5, 20);
    let id = service
        .submit(&clip, r#"{"preset":"preview","iterations":40}"#)
        .await;
    let mut first = service.spawn_worker("worker-1");
    service
        .wait_for(&id, Duration::from_secs(300), |job| {
            job["state"] == "running" && job["stage"] == "sfm"
        })
        .await;
    first.kill();
    let _second = service.spawn_worker("worker-2");
    let job = service
        .wait_state(&id, "succeeded", Duration::from_secs(540))
        .await;
    assert_eq!(job["attempts"], 2, "the second worker took the job over");
    let names = artifact_names(&job);
    let unique: HashSet<_> = names.iter().collect();
    assert_eq!(unique.len(), names.len(), "duplicate artifacts: {names:?}");
    assert_eq!(
        names.iter().filter(|n| n.starts_with("frames/")).count(),
        20
    );
    assert!(names.contains(&"cameras.json".to_string()));
    for artifact in job["artifacts"].as_array().unwrap().iter().step_by(5) {
        let bytes = service
            .get(artifact["url"].as_str().unwrap())
            .await
            .bytes()
            .await
            .unwrap();
        assert_eq!(bytes.len() as u64, artifact["size"].as_u64().unwrap());
    }
    // Ingest was stored before the crash, so only sfm ran again.
    let runs = stage_runs(service.data(), &id).await;
    assert_eq!(
        runs.iter().filter(|(s, _)| s == "ingest").count(),
        1,
        "{runs:?}"
    );
    let sfm: Vec<_> = runs.iter().filter(|(s, _)| s == "sfm").collect();
    assert_eq!(sfm.len(), 2, "{runs:?}");
    assert!(
        sfm.iter()
            .any(|(_, outcome)| outcome.as_deref() == Some("succeeded"))
    );
    let stored = files_under(&service.data().join("artifacts/jobs").join(&id));
    assert!(
        stored.iter().all(|f| !f.contains('#')),
        "partial objects left: {stored:?}"
    );
    service.process.terminate();
}

/// Every artifact of a job, downloaded into `dir` under its name.
async fn download_all(service: &Service, job: &Value, dir: &std::path::Path) {
    for artifact in job["artifacts"].as_array().unwrap() {
        let name = artifact["name"].as_str().unwrap();
        let response = service.get(artifact["url"].as_str().unwrap()).await;
        assert_eq!(response.status(), StatusCode::OK, "{name}");
        let bytes = response.bytes().await.unwrap();
        assert_eq!(
            bytes.len() as u64,
            artifact["size"].as_u64().unwrap(),
            "{name}"
        );
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }
}

#[tokio::test]
async fn an_uploaded_capture_comes_back_as_every_artifact_and_scores_against_its_ground_truth() {
    let receiver = Receiver::start(&[200]).await;
    let service = Service::start("serve", &[("AUTORECON_WEBHOOK_ALLOW", "127.0.0.1")]);
    let scene = service.data().join("scene-7");
    let spec = autorecon_synth::SceneSpec {
        seed: 7,
        frames: 24,
        width: 320,
        height: 240,
        video: true,
        ..Default::default()
    };
    autorecon_synth::generate(&spec, &scene).unwrap();
    let options = format!(r#"{{"webhook_url":"{}","iterations":400}}"#, receiver.url);
    let shots = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer");
    std::fs::create_dir_all(&shots).unwrap();
    let browser = Browser::start().await;
    let id = upload_from_the_viewer_page(
        &browser,
        &service,
        &scene.join("video.mp4"),
        &options,
        &shots,
    )
    .await;
    // Over the API as on the page, from the upload on.
    let (api, ()) = tokio::join!(
        follow_over_the_api(&service, &id),
        the_viewer_page_follows_the_job_live(&browser, &shots)
    );
    let (job, seen) = api;
    assert_eq!(job["state"], "succeeded", "{job}");
    let backwards: Vec<_> = seen.windows(2).filter(|w| w[1].1 < w[0].1 - 1e-9).collect();
    assert!(backwards.is_empty(), "progress went back: {backwards:?}");
    let unnamed: Vec<_> = seen
        .iter()
        .filter(|(stage, _, m)| !m.starts_with(&format!("{stage}: ")))
        .collect();
    assert!(unnamed.is_empty(), "messages name their stage: {unnamed:?}");
    let stages: HashSet<&str> = seen.iter().map(|(s, _, _)| s.as_str()).collect();
    assert!(
        stages.len() >= 5,
        "the stages showed their progress: {stages:?}"
    );
    assert!(
        seen.iter()
            .any(|(_, _, m)| m.starts_with("reconstruct: step")),
        "training shows its steps"
    );

    let names = artifact_names(&job);
    for name in [
        "mesh.ply",
        "mesh.glb",
        "mesh.obj",
        "mesh.mtl",
        "mesh.png",
        "mesh.obj.zip",
        "mesh.usdz",
        "box.json",
        "masks.zip",
        "cameras.json",
        "points.ply",
        "report.json",
        "preview.png",
    ] {
        assert!(
            names.contains(&name.to_string()),
            "{name} missing: {names:?}"
        );
    }
    let result = service.data().join("result");
    download_all(&service, &job, &result).await;
    let cameras: Value =
        serde_json::from_slice(&std::fs::read(result.join("cameras.json")).unwrap()).unwrap();
    let frames = cameras["frames"].as_array().unwrap();
    assert!(frames.len() >= 20, "{} frames registered", frames.len());
    let mut masks: Vec<String> = frames
        .iter()
        .map(|f| {
            f["mask"]
                .as_str()
                .expect("every frame has a mask")
                .to_string()
        })
        .collect();
    masks.sort();
    for mask in &masks {
        assert!(result.join(mask).is_file(), "{mask} was not published");
    }
    let zip = std::fs::File::open(result.join("masks.zip")).unwrap();
    let mut zip = zip::ZipArchive::new(zip).unwrap();
    let mut zipped: Vec<String> = zip.file_names().map(|n| n.unwrap().into_owned()).collect();
    zipped.sort();
    assert_eq!(
        zipped, masks,
        "masks.zip holds masks/NNN.png of every frame"
    );
    let mut entry = zip.by_name(&masks[0]).unwrap();
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut entry, &mut bytes).unwrap();
    assert_eq!(bytes, std::fs::read(result.join(&masks[0])).unwrap());
    let preview = std::fs::read(result.join("preview.png")).unwrap();
    assert_eq!(&preview[1..4], b"PNG");
    let report: Value =
        serde_json::from_slice(&std::fs::read(result.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["feature_backend"], "color");
    let timed: Vec<&str> = report["timings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["stage"].as_str().unwrap())
        .collect();
    assert_eq!(
        timed,
        [
            "ingest",
            "sfm",
            "features",
            "decompose",
            "reconstruct",
            "extract"
        ],
        "every stage before package is timed"
    );
    assert!(report["preview_adapter"].is_string(), "{report}");
    assert_eq!(report["warnings"], serde_json::json!([]), "{report}");

    let scores = crate::common::eval_scores(&scene, &result, &service.data().join("scores.json"));
    let mask_iou = scores["mask_iou"].as_f64().unwrap();
    let box_iou = scores["box_iou"].as_f64().unwrap();
    println!("mask IoU {mask_iou:.3}, box IoU {box_iou:.3}");
    assert!(mask_iou >= 0.8, "mask IoU {mask_iou}");
    assert!(box_iou >= 0.5, "box IoU {box_iou}");

    let hooks = receiver.wait_for(1, Duration::from_secs(20)).await;
    let event: Value = serde_json::from_slice(&hooks[0].body).unwrap();
    assert_eq!(event["type"], "job.succeeded");
    let listed: Vec<&str> = event["data"]["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    for name in [
        "mesh.glb",
        "mesh.usdz",
        "mesh.obj.zip",
        "mesh.png",
        "masks.zip",
        "preview.png",
        "box.json",
    ] {
        assert!(
            listed.contains(&name),
            "the webhook lists {name}: {listed:?}"
        );
    }

    the_viewer_page_shows_the_finished_job(&browser, &shots).await;
    browser.close().await;
}

/// The job polled until it has finished, and every (stage, progress, message) seen on the way.
async fn follow_over_the_api(service: &Service, id: &str) -> (Value, Vec<(String, f64, String)>) {
    let mut seen = Vec::<(String, f64, String)>::new();
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let job = service.get_json(&format!("/v1/jobs/{id}")).await;
        if job["state"] == "succeeded" || job["state"] == "failed" {
            return (job, seen);
        }
        if let (Some(stage), Some(p), Some(m)) = (
            job["stage"].as_str(),
            job["progress"].as_f64(),
            job["message"].as_str(),
        ) {
            seen.push((stage.to_string(), p, m.to_string()));
        }
        assert!(Instant::now() < deadline, "the job did not finish: {job}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

/// The page at `/` in headless Chromium, as a person uses it: the key pasted, the video
/// chosen with the `preview` preset and `options` as more options, the upload's progress
/// bar (on a throttled connection, so that it is seen between its ends), and the new job
/// opened. Screenshot `viewer-uploading.png`.
async fn upload_from_the_viewer_page(
    browser: &Browser,
    service: &Service,
    video: &std::path::Path,
    options: &str,
    shots: &std::path::Path,
) -> String {
    browser
        .client
        .goto(&format!("{}/", service.base))
        .await
        .unwrap();
    assert_eq!(
        browser.text("#key-state").await,
        "paste an API key to start"
    );
    browser
        .find("#key")
        .await
        .send_keys(&service.key)
        .await
        .unwrap();
    browser.click("#key-form button").await;
    browser
        .wait_until(
            "the key to list its jobs",
            Duration::from_secs(20),
            "return document.getElementById('key-state').textContent.startsWith('key in use')",
        )
        .await;
    let kept = browser
        .eval(
            "return [sessionStorage.getItem('autorecon.key') !== null, document.getElementById('key').value]",
            vec![],
        )
        .await;
    assert_eq!(
        kept,
        serde_json::json!([true, ""]),
        "the key is kept and the field cleared"
    );

    browser
        .find("#video")
        .await
        .send_keys(video.to_str().unwrap())
        .await
        .unwrap();
    browser
        .find("#preset")
        .await
        .select_by_value("preview")
        .await
        .unwrap();
    browser
        .find("#extra-options")
        .await
        .send_keys(options)
        .await
        .unwrap();
    let size = std::fs::metadata(video).unwrap().len();
    browser
        .throttle_upload(Some((size / 4).max(16 * 1024)))
        .await;
    browser.click("#upload").await;
    let seen = browser
        .wait_until(
            "the upload's progress bar between its ends",
            Duration::from_secs(30),
            "const bar = document.getElementById('upload-progress'); \
             return !bar.hidden && bar.value > 0 && bar.value < 1 ? bar.value : null",
        )
        .await;
    std::fs::write(
        shots.join("viewer-uploading.png"),
        browser.client.screenshot().await.unwrap(),
    )
    .unwrap();
    println!("upload progress bar at {seen} in viewer-uploading.png");
    let state = browser
        .wait_until(
            "the upload to create a job",
            Duration::from_secs(60),
            "const t = document.getElementById('upload-state').textContent; \
             return t.endsWith(' created') ? t : null",
        )
        .await;
    browser.throttle_upload(None).await;
    let id = state
        .as_str()
        .unwrap()
        .trim_start_matches("job ")
        .trim_end_matches(" created")
        .to_string();
    uuid::Uuid::parse_str(&id).unwrap_or_else(|_| panic!("a job id in {state}"));
    let bar = browser
        .eval(
            "return document.getElementById('upload-progress').value",
            vec![],
        )
        .await;
    assert_eq!(bar, 1.0, "the progress bar ends full");
    browser
        .wait_until(
            "the new job opened",
            Duration::from_secs(20),
            &format!("return document.getElementById('job-title').textContent === 'Job {id}'"),
        )
        .await;
    id
}

/// The page following the job it opened, from the events stream: its stage and progress
/// shown and then moving on by themselves. Screenshot `viewer-progress.png`.
async fn the_viewer_page_follows_the_job_live(browser: &Browser, shots: &std::path::Path) {
    let live = browser
        .wait_until(
            "the job's live stage and progress",
            Duration::from_secs(120),
            "const p = Number(document.getElementById('job-progress').value); \
             const stage = document.getElementById('job-stage').textContent; \
             return p > 0 && stage ? [stage, p] : null",
        )
        .await;
    // It moves on by itself, from the events stream, to later stages.
    let later = browser
        .wait_until(
            "the job's progress to move on live",
            Duration::from_secs(300),
            &format!(
                "const p = Number(document.getElementById('job-progress').value); \
                 const stage = document.getElementById('job-stage').textContent; \
                 return p >= {} + 0.2 && stage !== {} ? [stage, p] : null",
                live[1], live[0]
            ),
        )
        .await;
    println!("the page shows {live}, then {later}, live");
    std::fs::write(
        shots.join("viewer-progress.png"),
        browser.client.screenshot().await.unwrap(),
    )
    .unwrap();
    let errors = browser.errors().await;
    assert!(
        errors.is_empty(),
        "browser errors while following the job: {errors:?}"
    );
}

/// The same page once the job it follows has succeeded: the model drawn in its canvas (a
/// screenshot of it mostly not background), the box and ground toggles changing the picture,
/// the mask strip scrubbed, signed download links, and no error in the browser's console.
/// Screenshot `viewer.png`.
async fn the_viewer_page_shows_the_finished_job(browser: &Browser, shots: &std::path::Path) {
    browser
        .wait_until(
            "the model in the viewer",
            Duration::from_secs(60),
            "return document.getElementById('viewport').dataset.loaded",
        )
        .await;
    let loaded = browser
        .eval(
            "const v = document.getElementById('viewport'); \
             return [v.dataset.loaded, Number(v.dataset.triangles || 0), \
                     document.getElementById('job-state').textContent]",
            vec![],
        )
        .await;
    assert_eq!(loaded[0], "true", "{loaded}");
    assert!(loaded[1].as_f64().unwrap() > 1000.0, "{loaded}");
    assert_eq!(loaded[2], "succeeded", "{loaded}");
    // The renderer draws continuously; a frame after the load is the model's.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let canvas = browser.find("#viewport canvas").await;
    let drawn = canvas.screenshot().await.unwrap();
    std::fs::write(shots.join("viewer-canvas.png"), &drawn).unwrap();
    let background = [0xdd, 0xe2, 0xe8];
    let shown = share_not_background(&drawn, background, 24);
    browser.click("#show-box").await;
    browser.click("#show-ground").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let bare = canvas.screenshot().await.unwrap();
    let bare_share = share_not_background(&bare, background, 24);
    println!("canvas not background: {shown:.3} with the box and ground, {bare_share:.3} without");
    assert!(shown > 0.05, "the model covers {shown:.3} of the canvas");
    assert!(bare_share > 0.02, "the model alone covers {bare_share:.3}");
    assert_ne!(drawn, bare, "the toggles change the picture");
    browser.click("#show-box").await;
    browser.click("#show-ground").await;

    let masks = browser
        .eval(
            "const s = document.getElementById('mask-scrub'); \
             s.value = String(Math.min(3, Number(s.max))); s.dispatchEvent(new Event('input')); \
             return Number(s.max) + 1",
            vec![],
        )
        .await;
    assert!(masks.as_u64().unwrap() >= 20, "{masks} masks in the strip");
    let label = browser
        .wait_until(
            "a mask over its frame",
            Duration::from_secs(20),
            "const m = document.getElementById('mask-image'); \
             const f = document.getElementById('frame-image'); \
             return m.complete && m.naturalWidth > 0 && f.complete && f.naturalWidth > 0 \
               ? document.getElementById('mask-label').textContent : null",
        )
        .await;
    assert!(label.as_str().unwrap().contains("4 of"), "{label}");

    let links = browser
        .eval(
            "return Array.from(document.querySelectorAll('#downloads a')).map((a) => [a.textContent, a.href])",
            vec![],
        )
        .await;
    let links: Vec<(String, String)> = serde_json::from_value(links).unwrap();
    let names: Vec<&str> = links.iter().map(|(n, _)| n.as_str()).collect();
    for name in ["mesh.glb", "mesh.usdz", "masks.zip", "box.json"] {
        assert!(names.contains(&name), "{name} in {names:?}");
    }
    assert!(
        links.iter().all(|(_, href)| href.contains("signature=")),
        "signed links: {links:?}"
    );
    std::fs::write(
        shots.join("viewer.png"),
        browser.client.screenshot().await.unwrap(),
    )
    .unwrap();
    let errors = browser.errors().await;
    assert!(errors.is_empty(), "browser errors: {errors:?}");
    println!("viewer screenshots in {}", shots.display());
}

#[tokio::test]
async fn a_worker_killed_mid_reconstruct_resumes_from_its_checkpoint_on_another_machine() {
    let mut service = Service::start("server", &[("AUTORECON_CHECKPOINT_SECONDS", "3")]);
    let clip = make_scene_video(service.data(), 5, 20);
    let id = service
        .submit(&clip, r#"{"preset":"preview","iterations":80}"#)
        .await;
    let stored_checkpoint = service
        .data()
        .join("artifacts/jobs")
        .join(&id)
        .join("checkpoints/reconstruct/reconstruct.json");
    let mut first = service.spawn_worker("worker-1");
    // The worker stores a checkpoint every 3 s of training; its step file is written last.
    service
        .wait_for(&id, Duration::from_secs(540), |job| {
            job["stage"] == "reconstruct" && stored_checkpoint.is_file()
        })
        .await;
    first.kill();
    let stored = files_under(&service.data().join("artifacts/jobs").join(&id));
    assert!(
        stored
            .iter()
            .any(|f| f.contains("checkpoints/reconstruct/")),
        "the checkpoint is in the store: {stored:?}"
    );
    // Another machine: its own scratch space, nothing of the first worker's on disk.
    let data = service.data().display().to_string();
    let scratch = service.data().join("other-machine");
    let _second = crate::common::Process::spawn(
        "worker-2",
        &[
            "worker",
            "--data-dir",
            &data,
            "--work-dir",
            scratch.to_str().unwrap(),
        ],
        service.data(),
        &service.env,
    );
    let job = service
        .wait_state(&id, "succeeded", Duration::from_secs(540))
        .await;
    assert_eq!(job["attempts"], 2, "the second worker took the job over");
    let report: Value = service
        .get(&format!("/v1/jobs/{id}/artifacts/report.json"))
        .await
        .json()
        .await
        .unwrap();
    let resumed = report["reconstruct"]["resumed_from_step"].as_u64().unwrap();
    assert!(
        resumed > 0 && resumed < 80,
        "training resumed from the checkpoint, not from the start: {resumed}"
    );
    assert_eq!(report["reconstruct"]["iterations"], 80);
    let runs = stage_runs(service.data(), &id).await;
    assert_eq!(
        runs.iter().filter(|(s, _)| s == "sfm").count(),
        1,
        "sfm ran once: {runs:?}"
    );
    let stored = files_under(&service.data().join("artifacts/jobs").join(&id));
    assert!(
        stored.iter().all(|f| !f.contains("checkpoints/")),
        "checkpoints are removed once the stage completed: {stored:?}"
    );
    service.process.terminate();
}

/// (stage, outcome) of every stage run of a job, in order.
async fn stage_runs(dir: &std::path::Path, id: &str) -> Vec<(String, Option<String>)> {
    use sqlx::Connection;
    let url = format!("sqlite://{}", dir.join("autorecon.db").display());
    let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
    sqlx::query_as("SELECT stage, outcome FROM stage_runs WHERE job_id = $1 ORDER BY started_at")
        .bind(id)
        .fetch_all(&mut conn)
        .await
        .unwrap()
}

#[tokio::test]
async fn queued_jobs_and_webhook_retries_survive_a_restart() {
    let receiver = Receiver::start(&[503]).await;
    let mut service = Service::start(
        "server",
        &[
            ("AUTORECON_WEBHOOK_ALLOW", "127.0.0.1"),
            ("AUTORECON_WEBHOOK_BACKOFF", "4s,1s"),
        ],
    );
    // A blank clip decodes but gives SfM nothing to match: the job fails fast with
    // sfm_failed, which is as good as success for what this test is about.
    let clip = make_blank_video(service.data());
    let options = format!(r#"{{"webhook_url":"{}"}}"#, receiver.url);

    // First job runs on a worker; its webhook fails and is scheduled for a retry.
    let mut worker = service.spawn_worker("worker-1");
    let first = service.submit(&clip, &options).await;
    let failed = service
        .wait_state(&first, "failed", Duration::from_secs(60))
        .await;
    assert_eq!(failed["error"]["code"], "sfm_failed", "{failed}");
    let message = failed["error"]["message"].as_str().unwrap();
    assert!(
        !message.contains(" | ") && !message.contains("0x"),
        "a tool's log in the error: {message}"
    );
    let logs: Vec<&Value> = failed["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["name"].as_str().unwrap().starts_with("logs/"))
        .collect();
    assert!(!logs.is_empty(), "the sfm logs are kept: {failed}");
    for log in logs {
        let response = service.get(log["url"].as_str().unwrap()).await;
        assert_eq!(response.status(), StatusCode::OK);
        assert!(
            response.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/plain")
        );
        let text = response.text().await.unwrap();
        assert_eq!(text.len() as u64, log["size"].as_u64().unwrap());
    }
    receiver.wait_for(1, Duration::from_secs(20)).await;
    assert!(
        worker.terminate().success(),
        "worker exits cleanly on SIGTERM"
    );

    // Second job stays queued: no worker runs.
    let second = service.submit(&clip, &options).await;
    assert!(
        service.process.terminate().success(),
        "server exits cleanly on SIGTERM"
    );
    receiver.set_status(200);
    let restarted = Instant::now();

    service.restart("serve");
    service
        .wait_state(&second, "failed", Duration::from_secs(60))
        .await;
    let deadline = Instant::now() + Duration::from_secs(30);
    let (first_hooks, second_hooks) = loop {
        let all = receiver.all();
        let of = |id: &str| {
            all.iter()
                .filter(|r| serde_json::from_slice::<Value>(&r.body).unwrap()["data"]["id"] == id)
                .cloned()
                .collect::<Vec<_>>()
        };
        let (a, b) = (of(&first), of(&second));
        if a.iter().any(|r| r.at > restarted) && !b.is_empty() {
            break (a, b);
        }
        assert!(
            Instant::now() < deadline,
            "retries did not arrive: {} requests",
            all.len()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // The retry is the same message, signed afresh.
    let ids: HashSet<_> = first_hooks
        .iter()
        .map(|r| r.headers["webhook-id"].to_str().unwrap().to_string())
        .collect();
    assert_eq!(ids.len(), 1, "one message id across attempts");
    for hook in first_hooks.iter().chain(&second_hooks) {
        verify_signature(&service.webhook_secret, hook);
    }
}

#[tokio::test]
async fn idempotency_key_returns_the_first_job() {
    let service = Service::start("server", &[]);
    let clip = make_video(service.data(), "clip.mp4", "160x120", 1);
    let first = service
        .upload_with("video", &clip, None, &service.key, Some("retry-42"))
        .await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let first: Value = first.json().await.unwrap();
    let again = service
        .upload_with("video", &clip, None, &service.key, Some("retry-42"))
        .await;
    assert_eq!(again.headers()["idempotent-replayed"], "true");
    let again: Value = again.json().await.unwrap();
    assert_eq!(first["id"], again["id"]);
    let list = service.get_json("/v1/jobs").await;
    assert_eq!(list["jobs"].as_array().unwrap().len(), 1);
    assert_eq!(count_rows(service.data(), "jobs").await, 1);
    let inputs = files_under(&service.data().join("artifacts/jobs"));
    assert_eq!(inputs.len(), 1, "one stored upload: {inputs:?}");

    // `{}` is no options: the same request again.
    let same_options = service
        .upload_with("video", &clip, Some("{}"), &service.key, Some("retry-42"))
        .await;
    assert_eq!(same_options.status(), StatusCode::CREATED);
    assert_eq!(same_options.headers()["idempotent-replayed"], "true");
    let replayed: Value = same_options.json().await.unwrap();
    assert_eq!(replayed["id"], first["id"]);

    // The same key with another request is refused, as the IETF draft has it.
    let other_clip = make_video(service.data(), "other.mp4", "160x120", 2);
    for (file, options) in [
        (&other_clip, None),
        (&clip, Some(r#"{"preset": "preview"}"#)),
    ] {
        let response = service
            .upload_with("video", file, options, &service.key, Some("retry-42"))
            .await;
        assert_eq!(response.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "idempotency_key_reused", "{body}");
    }

    let id = first["id"].as_str().unwrap();
    let deleted = service.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(deleted.status(), StatusCode::NO_CONTENT);
    // A queued job is removed at once, its key with it: the same key makes a new job.
    let after_delete = service
        .upload_with("video", &clip, None, &service.key, Some("retry-42"))
        .await;
    assert_eq!(after_delete.status(), StatusCode::CREATED);
    assert!(!after_delete.headers().contains_key("idempotent-replayed"));
    let fresh: Value = after_delete.json().await.unwrap();
    assert_ne!(fresh["id"], first["id"]);
}

#[tokio::test]
async fn rate_and_concurrent_job_limits_answer_429() {
    let service = Service::start("server", &[]);
    let (limited, _) = crate::common::create_key(
        service.data(),
        &service.env,
        "limited",
        &["--rate", "1", "--max-active-jobs", "1"],
    );
    let clip = make_video(service.data(), "clip.mp4", "160x120", 1);
    let first = service
        .upload_with("video", &clip, None, &limited, None)
        .await;
    assert_eq!(first.status(), StatusCode::CREATED);
    tokio::time::sleep(Duration::from_millis(1100)).await;
    let second = service
        .upload_with("video", &clip, None, &limited, None)
        .await;
    assert_eq!(second.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(second.headers().contains_key("retry-after"));
    let body: Value = second.json().await.unwrap();
    assert_eq!(body["error"]["code"], "rate_limited");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("limit is 1")
    );

    let mut throttled = 0;
    for _ in 0..6 {
        let response = service
            .client
            .get(service.url("/v1/jobs"))
            .bearer_auth(&limited)
            .send()
            .await
            .unwrap();
        if response.status() == StatusCode::TOO_MANY_REQUESTS {
            assert!(response.headers().contains_key("retry-after"));
            throttled += 1;
        }
    }
    assert!(throttled > 0, "a burst over the rate is refused");
}

#[tokio::test]
async fn delete_removes_the_job_and_its_objects() {
    let service = Service::start("serve", &[]);
    let clip = make_blank_video(service.data());
    let id = service.submit(&clip, "{}").await;
    service.wait_finished(&id, Duration::from_secs(60)).await;
    assert!(!files_under(&service.data().join("artifacts/jobs").join(&id)).is_empty());
    let response = service.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    assert_eq!(
        service.get(&format!("/v1/jobs/{id}")).await.status(),
        StatusCode::NOT_FOUND
    );
    assert!(files_under(&service.data().join("artifacts/jobs").join(&id)).is_empty());
    assert_eq!(count_rows(service.data(), "jobs").await, 0);
    assert_eq!(count_rows(service.data(), "artifacts").await, 0);
}

#[tokio::test]
async fn finished_jobs_expire_after_the_retention_period() {
    let service = Service::start("serve", &[("AUTORECON_RETENTION_HOURS", "0.0005")]);
    let clip = make_blank_video(service.data());
    let id = service.submit(&clip, "{}").await;
    service.wait_finished(&id, Duration::from_secs(60)).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while service.get(&format!("/v1/jobs/{id}")).await.status() != StatusCode::NOT_FOUND {
        assert!(Instant::now() < deadline, "the job was not removed");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(files_under(&service.data().join("artifacts/jobs").join(&id)).is_empty());
}

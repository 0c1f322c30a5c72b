//! Hostile stage folders for the CLI stages: every case exits non-zero within a time limit and
//! under an address-space limit, with a message naming the file and the field, and touches
//! nothing outside its output folder.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::common::{BIN, files_under};

/// Seconds a hostile case may take before it counts as a hang.
const LIMIT_SECONDS: u64 = 30;
/// The address-space limit of each case, in KiB (`ulimit -v`).
const ADDRESS_SPACE_KIB: u64 = 6 << 20;

fn sound_cameras() -> Value {
    let pose = |angle: f64| {
        let (s, c) = angle.sin_cos();
        json!([
            [c, s, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.5],
            [-s, c, 0.0, 3.0],
            [0.0, 0.0, 0.0, 1.0]
        ])
    };
    json!({
        "width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 12.0,
        "frames": [
            {"file": "images/000.png", "world_to_camera": pose(0.0)},
            {"file": "images/001.png", "world_to_camera": pose(1.0)},
        ]
    })
}

fn sound_box() -> Value {
    let corners: Vec<[f64; 3]> = (0..8)
        .map(|i| {
            let pick = |bit: usize, lo: f64, hi: f64| if i >> bit & 1 == 1 { hi } else { lo };
            [pick(0, -0.5, 0.5), pick(1, -0.5, 0.5), pick(2, 0.0, 1.0)]
        })
        .collect();
    json!({
        "center": [0.0, 0.0, 0.5],
        "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "half_extents": [0.5, 0.5, 0.5],
        "corners": corners,
        "ground_plane": [0.0, 0.0, 1.0, 0.0]
    })
}

const SOUND_POINTS: &str = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty int label\nend_header\n0 0 0.5 1\n";

/// A decompose folder as reconstruct reads it, with `edit` applied to its files.
fn decompose_folder(dir: &Path, edit: impl FnOnce(&Path, &mut Value, &mut Value)) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for name in ["000.png", "001.png"] {
        std::fs::write(dir.join("images").join(name), b"not decoded first").unwrap();
    }
    std::fs::write(dir.join("points.ply"), SOUND_POINTS).unwrap();
    let mut cameras = sound_cameras();
    let mut region = sound_box();
    edit(dir, &mut cameras, &mut region);
    if !dir.join("cameras.json").exists() {
        std::fs::write(dir.join("cameras.json"), cameras.to_string()).unwrap();
    }
    std::fs::write(dir.join("region.json"), region.to_string()).unwrap();
    std::fs::write(dir.join("box.json"), sound_box().to_string()).unwrap();
}

struct Outcome {
    code: Option<i32>,
    stderr: String,
    seconds: f64,
    peak_mib: f64,
}

/// The most memory a hostile case may take (the binary alone takes a few tens of MiB).
const PEAK_MIB: f64 = 512.0;

/// `autorecon ARGS` under the time and address-space limits.
fn run_limited(args: &[&str]) -> Outcome {
    let started = Instant::now();
    let output = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -v {ADDRESS_SPACE_KIB} && exec /usr/bin/time -f 'peak_kib=%M' timeout {LIMIT_SECONDS} \"$@\""
        ))
        .arg("sh")
        .arg(BIN)
        .args(args)
        .env("AUTORECON_MODELS_DIR", "/nonexistent-models")
        .output()
        .expect("run autorecon under sh and /usr/bin/time (Debian's time package)");
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    let peak_kib: f64 = stderr
        .lines()
        .rev()
        .find_map(|line| line.strip_prefix("peak_kib="))
        .and_then(|kib| kib.trim().parse().ok())
        .unwrap_or_else(|| {
            panic!("/usr/bin/time printed no peak (is Debian's time package installed?):\n{stderr}")
        });
    Outcome {
        code: output.status.code(),
        stderr,
        seconds: started.elapsed().as_secs_f64(),
        peak_mib: peak_kib / 1024.0,
    }
}

type Edit = fn(&Path, &mut Value, &mut Value);

#[test]
fn hostile_decompose_folders_fail_fast_naming_the_file_and_touch_nothing_outside() {
    let cases: Vec<(&str, Edit, &[&str])> = vec![
        (
            "absolute frame file",
            |dir, cameras, _| {
                let victim = dir.parent().unwrap().join("victim.png");
                cameras["frames"][0]["file"] = json!(victim.display().to_string());
            },
            &["cameras.json", "frames[0].file", "absolute"],
        ),
        (
            "frame file climbing out",
            |_, cameras, _| cameras["frames"][1]["file"] = json!("../../victim.png"),
            &["cameras.json", "frames[1].file", ".."],
        ),
        (
            "poses of 1e308",
            |_, cameras, _| {
                let huge = json!([
                    [1e308, 1e308, 1e308, 1e308],
                    [1e308, 1e308, 1e308, 1e308],
                    [1e308, 1e308, 1e308, 1e308],
                    [1e308, 1e308, 1e308, 1e308]
                ]);
                cameras["frames"][0]["world_to_camera"] = huge.clone();
                cameras["frames"][1]["world_to_camera"] = huge;
            },
            &["cameras.json", "frames[0].world_to_camera"],
        ),
        (
            "all-zero poses",
            |_, cameras, _| {
                cameras["frames"][1]["world_to_camera"] = json!([
                    [0.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0]
                ])
            },
            &["cameras.json", "frames[1].world_to_camera"],
        ),
        (
            "zero focal length",
            |_, cameras, _| cameras["fx"] = json!(0.0),
            &["cameras.json", "fx"],
        ),
        (
            "zero width",
            |_, cameras, _| cameras["width"] = json!(0),
            &["cameras.json", "width"],
        ),
        (
            "no frames",
            |_, cameras, _| cameras["frames"] = json!([]),
            &["cameras.json", "frames"],
        ),
        (
            "a cameras.json past the size limit",
            |dir, _, _| {
                let file = std::fs::File::create(dir.join("cameras.json")).unwrap();
                file.set_len(65 << 20).unwrap();
            },
            &["cameras.json", "larger than 64 mib"],
        ),
        (
            "a region that is not a box",
            |_, _, region| region["half_extents"] = json!([0.5, -1.0, 0.5]),
            &["region.json", "half_extents"],
        ),
        (
            "a point cloud claiming 10^12 vertices",
            |dir, _, _| {
                let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
                header.push_str("element vertex 1000000000000\n");
                for i in 0..9000 {
                    header.push_str(&format!("property float p{i}\n"));
                }
                header.push_str("end_header\n");
                std::fs::write(dir.join("points.ply"), header).unwrap();
            },
            &["points.ply", "need at least"],
        ),
        (
            "a frame that is not there",
            |_, cameras, _| cameras["frames"][1]["file"] = json!("images/002.png"),
            &["images/002.png", "not a file"],
        ),
        (
            "frames that are not images",
            |_, _, _| {},
            &["images/000.png", "not a readable image"],
        ),
    ];
    let mut table = Vec::new();
    for (name, edit, needles) in cases {
        let root = tempfile::tempdir().unwrap();
        let input = root.path().join("work").join("decompose");
        let out = root.path().join("work").join("out");
        std::fs::create_dir_all(&input).unwrap();
        std::fs::write(root.path().join("victim.png"), b"keep me").unwrap();
        decompose_folder(&input, edit);
        let before = files_under(root.path());
        let outcome = run_limited(&[
            "reconstruct",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--preset",
            "preview",
            "--iterations",
            "1",
        ]);
        table.push(format!(
            "| {name} | exit {} | {:.2} s | {:.0} MiB |",
            outcome.code.unwrap_or(-1),
            outcome.seconds,
            outcome.peak_mib
        ));
        assert!(
            outcome.peak_mib < PEAK_MIB,
            "{name}: peak {:.0} MiB",
            outcome.peak_mib
        );
        assert!(
            outcome.code.is_some_and(|c| c != 0 && c != 124),
            "{name}: exit {:?} (124 is the time limit):\n{}",
            outcome.code,
            outcome.stderr
        );
        let stderr = outcome.stderr.to_lowercase();
        for needle in needles {
            assert!(
                stderr.contains(needle),
                "{name}: stderr should name {needle:?}:\n{}",
                outcome.stderr
            );
        }
        assert!(!stderr.contains("panicked"), "{name}: {}", outcome.stderr);
        assert_eq!(
            std::fs::read(root.path().join("victim.png")).unwrap(),
            b"keep me",
            "{name}"
        );
        let outside: Vec<String> = files_under(root.path())
            .into_iter()
            .filter(|f| !f.starts_with("work/out/") && !before.contains(f))
            .collect();
        assert!(
            outside.is_empty(),
            "{name}: wrote {outside:?} outside --out"
        );
    }
    println!("{}", table.join("\n"));
}

#[test]
fn sfm_refuses_poisoned_known_cameras_before_any_work() {
    let root = tempfile::tempdir().unwrap();
    let images = root.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::write(images.join("000.png"), b"never read").unwrap();
    let mut cameras = sound_cameras();
    cameras["frames"][0]["world_to_camera"] = json!([
        [1e308, 1e308, 1e308, 1e308],
        [1e308, 1e308, 1e308, 1e308],
        [1e308, 1e308, 1e308, 1e308],
        [1e308, 1e308, 1e308, 1e308]
    ]);
    let path = root.path().join("cameras.json");
    std::fs::write(&path, cameras.to_string()).unwrap();
    let out = root.path().join("sfm");
    let started = Instant::now();
    let outcome = run_limited(&[
        "sfm",
        images.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--cameras",
        path.to_str().unwrap(),
    ]);
    assert!(started.elapsed() < Duration::from_secs(LIMIT_SECONDS));
    assert!(
        outcome.code.is_some_and(|c| c != 0 && c != 124),
        "{}",
        outcome.stderr
    );
    assert!(
        outcome.stderr.contains("frames[0].world_to_camera"),
        "{}",
        outcome.stderr
    );
    assert!(!out.exists(), "nothing is written for a refused input");
}

#[tokio::test]
async fn idle_and_excess_connections_cannot_starve_the_server() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    let service = crate::common::Service::start(
        "server",
        &[
            ("AUTORECON_HEADER_TIMEOUT_SECONDS", "2"),
            ("AUTORECON_MAX_CONNECTIONS", "4"),
        ],
    );
    let address = service.address();
    // Four connections that never finish their request head hold every slot.
    let mut idle = Vec::new();
    for _ in 0..4 {
        let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
        stream
            .write_all(b"GET /healthz HTTP/1.1\r\nHost: autorecon\r\n")
            .await
            .unwrap();
        idle.push(stream);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut extra = tokio::net::TcpStream::connect(&address).await.unwrap();
    extra
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: autorecon\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut answer = String::new();
    tokio::time::timeout(Duration::from_secs(5), extra.read_to_string(&mut answer))
        .await
        .expect("the refusal comes at once")
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(answer.contains("\"code\":\"unavailable\""), "{answer}");

    // The header timeout closes the idle ones, and the server answers again.
    let started = Instant::now();
    for mut stream in idle {
        let mut rest = Vec::new();
        // The end of the stream or a reset: either way the server closed it.
        let _closed = tokio::time::timeout(Duration::from_secs(10), stream.read_to_end(&mut rest))
            .await
            .expect("an idle connection is closed within its header timeout");
    }
    let waited = started.elapsed();
    assert!(waited < Duration::from_secs(8), "closed after {waited:?}");
    let health = service.get("/healthz").await;
    assert_eq!(health.status(), reqwest::StatusCode::OK);
}

#[tokio::test]
async fn a_body_trickled_just_inside_the_idle_timeout_is_cut_off() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    let service = crate::common::Service::start(
        "server",
        &[
            ("AUTORECON_BODY_IDLE_SECONDS", "1"),
            ("AUTORECON_MIN_BODY_BYTES_PER_SECOND", "1000"),
        ],
    );
    let address = service.address();
    let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nHost: autorecon\r\nAuthorization: Bearer {}\r\n\
         Content-Type: multipart/form-data; boundary=XX\r\nContent-Length: 100000\r\n\r\n\
         --XX\r\nContent-Disposition: form-data; name=\"video\"; filename=\"a.mp4\"\r\n\r\n",
        service.key
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    let started = Instant::now();
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    // Ten bytes every 0.6 s: never idle for the 1 s timeout, far below 1000 bytes a second.
    while started.elapsed() < Duration::from_secs(15) {
        if stream.write_all(&[b'x'; 10]).await.is_err() {
            break;
        }
        match tokio::time::timeout(Duration::from_millis(600), stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(n)) => answer.extend_from_slice(&buf[..n]),
            Err(_) => {}
        }
    }
    let took = started.elapsed();
    assert!(
        took < Duration::from_secs(8),
        "the trickle was held for {took:?}"
    );
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("slower than the minimum"), "{answer}");
    assert!(
        crate::common::files_under(&service.data().join("spool")).is_empty(),
        "the cut upload's spool file is left"
    );
}

#[tokio::test]
async fn a_database_removed_under_the_server_makes_it_unready_refuse_writes_and_not_restart() {
    let mut service = crate::common::Service::start("server", &[]);
    assert_eq!(
        service.get("/readyz").await.status(),
        reqwest::StatusCode::OK
    );
    let video = crate::common::make_video(service.data(), "clip.mp4", "160x120", 1);
    std::fs::remove_file(service.data().join("autorecon.db")).unwrap();
    let started = Instant::now();
    loop {
        let ready = service.get("/readyz").await;
        if ready.status() == reqwest::StatusCode::SERVICE_UNAVAILABLE {
            let body: Value = ready.json().await.unwrap();
            assert_eq!(body["error"]["code"], "unavailable", "{body}");
            let message = body["error"]["message"].as_str().unwrap();
            assert!(
                message.contains("autorecon.db") && message.contains("gone"),
                "{message}"
            );
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "/readyz still says ready"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let refused = service.upload("video", &video, None).await;
    assert_eq!(refused.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
    let body: Value = refused.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .starts_with("writes are refused"),
        "{body}"
    );

    // A restart does not create an empty database over the jobs the store still holds.
    assert!(service.process.terminate().success());
    for suffix in ["-wal", "-shm"] {
        let _ = std::fs::remove_file(service.data().join(format!("autorecon.db{suffix}")));
    }
    let output = Command::new("timeout")
        .arg("20")
        .arg(BIN)
        .args(crate::common::server_args("server", service.data()))
        .envs(service.env.iter().cloned())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.code().is_some_and(|c| c != 0 && c != 124),
        "{:?}: {stderr}",
        output.status
    );
    assert!(
        stderr.contains("autorecon.db does not exist") && stderr.contains("backup"),
        "{stderr}"
    );
    assert!(
        !service.data().join("autorecon.db").exists(),
        "an empty database was created"
    );
}

#[tokio::test]
async fn a_corrupt_database_stops_start_up_at_once_with_its_reason() {
    let mut service = crate::common::Service::start("server", &[]);
    let status = service.process.terminate();
    assert!(status.success(), "{status:?}");
    let db = service.data().join("autorecon.db");
    let mut bytes = std::fs::read(&db).unwrap();
    bytes[..100].fill(0x5a);
    std::fs::write(&db, bytes).unwrap();
    for suffix in ["-wal", "-shm"] {
        let _ = std::fs::remove_file(service.data().join(format!("autorecon.db{suffix}")));
    }
    let started = Instant::now();
    let output = Command::new("timeout")
        .arg("20")
        .arg(BIN)
        .args(crate::common::server_args("server", service.data()))
        .envs(service.env.iter().cloned())
        .output()
        .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.code().is_some_and(|c| c != 0 && c != 124),
        "{:?}: {stderr}",
        output.status
    );
    assert!(seconds < 10.0, "start-up took {seconds:.1} s to fail");
    assert!(
        stderr.contains("autorecon.db") && stderr.contains("restore it from a backup"),
        "{stderr}"
    );
}

#[tokio::test]
async fn scratch_and_spool_left_by_a_killed_process_are_removed_at_start_up() {
    let mut service = crate::common::Service::start("serve", &[]);
    service.process.kill();
    let orphan = service
        .data()
        .join("work")
        .join("0190a3c4-0000-7000-8000-000000000001");
    std::fs::create_dir_all(orphan.join("sfm")).unwrap();
    std::fs::write(orphan.join("sfm").join("points.ply"), b"left over").unwrap();
    let models = service.data().join("work").join("models");
    std::fs::create_dir_all(&models).unwrap();
    let spool = service.data().join("spool").join("upload-left.part");
    std::fs::create_dir_all(spool.parent().unwrap()).unwrap();
    let file = std::fs::File::create(&spool).unwrap();
    file.set_modified(std::time::SystemTime::now() - Duration::from_secs(7200))
        .unwrap();
    drop(file);
    service.restart("serve");
    let started = Instant::now();
    while orphan.exists() && started.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(!orphan.exists(), "the dead job's scratch is still there");
    assert!(
        !spool.exists(),
        "the cut-off upload's spool file is still there"
    );
    assert!(models.exists(), "a folder that is not a job's was removed");
}

#[tokio::test]
async fn axum_s_own_rejections_use_the_error_body_too() {
    let service = crate::common::Service::start("server", &[]);
    let bad_query = service
        .client
        .get(service.url("/v1/jobs?limit=many"))
        .bearer_auth(&service.key)
        .send()
        .await
        .unwrap();
    assert_eq!(bad_query.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: Value = bad_query.json().await.unwrap();
    assert_eq!(body["error"]["code"], "invalid_input", "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .starts_with("query string:"),
        "{body}"
    );
    let wrong_method = service
        .client
        .put(service.url("/v1/jobs"))
        .bearer_auth(&service.key)
        .send()
        .await
        .unwrap();
    assert_eq!(
        wrong_method.status(),
        reqwest::StatusCode::METHOD_NOT_ALLOWED
    );
    let body: Value = wrong_method.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("method PUT"),
        "{body}"
    );
}

#[tokio::test]
async fn an_upload_with_poisoned_poses_is_refused_naming_the_field_and_leaves_nothing() {
    let service = crate::common::Service::start("server", &[]);
    let video = crate::common::make_video(service.data(), "clip.mp4", "160x120", 1);
    let mut cameras = sound_cameras();
    let frame = cameras["frames"][0].clone();
    cameras["frames"] = json!([frame.clone(), frame.clone(), frame]);
    cameras["frames"][2]["world_to_camera"] = json!([
        [1e308, 1e308, 1e308, 1e308],
        [1e308, 1e308, 1e308, 1e308],
        [1e308, 1e308, 1e308, 1e308],
        [0.0, 0.0, 0.0, 1.0]
    ]);
    let form = reqwest::multipart::Form::new()
        .part(
            "video",
            reqwest::multipart::Part::bytes(std::fs::read(&video).unwrap()).file_name("clip.mp4"),
        )
        .part(
            "cameras",
            reqwest::multipart::Part::bytes(cameras.to_string().into_bytes())
                .file_name("cameras.json"),
        );
    let response = service.post_form(form).await;
    assert_eq!(response.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);
    let body: Value = response.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(
        message.starts_with("cameras: frames[2].world_to_camera"),
        "{message}"
    );
    assert_eq!(crate::common::count_rows(service.data(), "jobs").await, 0);
    let spool: Vec<String> = files_under(&service.data().join("spool"));
    assert!(spool.is_empty(), "{spool:?}");
}

#[tokio::test]
async fn metrics_need_the_metrics_token_when_one_is_set() {
    let service =
        crate::common::Service::start("server", &[("AUTORECON_METRICS_TOKEN", "scrape-me")]);
    let scrape = async |token: Option<&str>| {
        let mut request = service.client.get(service.url("/metrics"));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        request.send().await.unwrap()
    };
    assert_eq!(
        scrape(None).await.status(),
        reqwest::StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        scrape(Some("guess")).await.status(),
        reqwest::StatusCode::UNAUTHORIZED
    );
    let scrape = scrape(Some("scrape-me")).await;
    assert_eq!(scrape.status(), reqwest::StatusCode::OK);
    assert!(
        scrape
            .text()
            .await
            .unwrap()
            .contains("autorecon_queue_depth")
    );
}

/// A small tmpfs mounted for one test, unmounted when dropped.
struct SmallDisk {
    point: tempfile::TempDir,
}

impl SmallDisk {
    fn mount(size: &str) -> SmallDisk {
        let point = tempfile::tempdir().unwrap();
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(point.path())
            .status()
            .expect("mount");
        assert!(
            status.success(),
            "this test fills a small tmpfs and needs to mount one: run it as root (CI does)"
        );
        SmallDisk { point }
    }

    fn free_bytes(&self) -> u64 {
        let output = Command::new("df")
            .args(["--output=avail", "-B1"])
            .arg(self.point.path())
            .output()
            .unwrap();
        String::from_utf8_lossy(&output.stdout)
            .lines()
            .nth(1)
            .and_then(|l| l.trim().parse().ok())
            .unwrap()
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount")
            .arg("-l")
            .arg(self.point.path())
            .status();
    }
}

#[tokio::test]
async fn a_full_disk_answers_507_keeps_nothing_and_recovers() {
    let disk = SmallDisk::mount("16m");
    let data = tempfile::tempdir_in(disk.point.path()).unwrap();
    let service = crate::common::Service::start_in(data, crate::common::fast_env(), "server");
    let clips = tempfile::tempdir().unwrap();
    let video = crate::common::make_video(clips.path(), "clip.mp4", "640x480", 2);
    let size = std::fs::metadata(&video).unwrap().len();

    let filler = disk.point.path().join("filler");
    let keep_free = size / 2;
    let fill = disk.free_bytes().saturating_sub(keep_free);
    std::fs::write(&filler, vec![0u8; fill as usize]).unwrap();
    let refused = service.upload("video", &video, None).await;
    assert_eq!(refused.status(), reqwest::StatusCode::INSUFFICIENT_STORAGE);
    let body: Value = refused.json().await.unwrap();
    assert_eq!(body["error"]["code"], "insufficient_storage", "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("disk is full"),
        "{body}"
    );
    assert!(
        files_under(&service.data().join("spool")).is_empty(),
        "a spool file was left"
    );
    assert!(files_under(&service.data().join("artifacts/jobs")).is_empty());
    assert_eq!(crate::common::count_rows(service.data(), "jobs").await, 0);

    std::fs::remove_file(&filler).unwrap();
    let accepted = service.upload("video", &video, None).await;
    assert_eq!(accepted.status(), reqwest::StatusCode::CREATED);
}

#[tokio::test]
async fn a_worker_asked_for_a_device_it_cannot_have_stops_at_start_with_the_reason() {
    let service = crate::common::Service::start("server", &[]);
    let data = service.data().display().to_string();
    // A Vulkan loader pointed at a driver list that does not exist finds no adapter.
    let no_driver = "/nonexistent/vulkan-icd.json";
    for (device, icd, reason) in [
        ("cuda", None, "`auto`, `cpu`, `gpu`"),
        ("gpu", Some(no_driver), "no gpu adapter was found"),
    ] {
        let mut command = Command::new("timeout");
        command
            .arg("60")
            .arg(BIN)
            .args(["worker", "--data-dir", &data])
            .envs(service.env.iter().cloned())
            .env("AUTORECON_DEVICE", device);
        if let Some(icd) = icd {
            command
                .env("VK_ICD_FILENAMES", icd)
                .env("VK_DRIVER_FILES", icd);
        }
        let output = command.output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            output.status.code().is_some_and(|c| c != 0 && c != 124),
            "AUTORECON_DEVICE={device}: {:?}: {stderr}",
            output.status
        );
        assert!(
            stderr.contains(reason),
            "AUTORECON_DEVICE={device}: {stderr}"
        );
    }
    // `auto` without an adapter is the CPU: the worker starts, and /metrics lists it so.
    let mut env = service.env.clone();
    env.extend([
        ("AUTORECON_DEVICE".to_string(), "auto".to_string()),
        ("VK_ICD_FILENAMES".to_string(), no_driver.to_string()),
        ("VK_DRIVER_FILES".to_string(), no_driver.to_string()),
    ]);
    let _worker = crate::common::Process::spawn(
        "worker-auto",
        &["worker", "--data-dir", &data],
        service.data(),
        &env,
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let metrics = service.get("/metrics").await.text().await.unwrap();
        let line = metrics
            .lines()
            .find(|l| l.starts_with("autorecon_worker_device{"))
            .map(str::to_owned);
        if let Some(line) = line {
            assert!(
                line.contains("device=\"cpu\"") && line.contains("adapter=\"\""),
                "{line}"
            );
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the worker never registered: {metrics}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

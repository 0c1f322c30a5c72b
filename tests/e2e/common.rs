//! Test harness: the real `autorecon` binary on port 0 with its own data directory,
//! generated clips, and a webhook receiver on loopback.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::http::{HeaderMap, StatusCode};
use serde_json::Value;

pub const BIN: &str = env!("CARGO_BIN_EXE_autorecon");

/// The pipeline's stages in the order a job runs them.
pub const STAGES: [&str; 7] = [
    "ingest",
    "sfm",
    "features",
    "decompose",
    "reconstruct",
    "extract",
    "package",
];

/// A one-shot `autorecon` command, with no model weights folder (the built-in checkpoint and
/// the colour backend are what runs).
pub fn autorecon(args: &[&str]) -> std::process::Output {
    Command::new(BIN)
        .args(args)
        .env("AUTORECON_MODELS_DIR", "/nonexistent-models")
        .output()
        .expect("run autorecon")
}

/// [`autorecon`] that must succeed; its stdout.
pub fn autorecon_ok(args: &[&str]) -> String {
    let output = autorecon(args);
    assert!(
        output.status.success(),
        "autorecon {args:?} failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

/// `autorecon eval` of `result` against `scene`: prints the table, returns the JSON scores.
pub fn eval_scores(scene: &Path, result: &Path, json: &Path) -> Value {
    let table = autorecon_ok(&[
        "eval",
        "--scene",
        scene.to_str().unwrap(),
        "--result",
        result.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    println!("{table}");
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

/// Settings that make leases, polling and retries take seconds instead of minutes.
pub fn fast_env() -> Vec<(String, String)> {
    [
        ("AUTORECON_LEASE_SECONDS", "2"),
        ("AUTORECON_HEARTBEAT_SECONDS", "0.3"),
        ("AUTORECON_POLL_SECONDS", "0.2"),
        ("AUTORECON_WEBHOOK_BACKOFF", "1s,1s,1s"),
        ("AUTORECON_WEBHOOK_TIMEOUT_SECONDS", "5"),
        ("AUTORECON_KEY_CACHE_SECONDS", "0.2"),
        ("AUTORECON_LOG", "info,sqlx=warn,autorecon=debug"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

/// One `autorecon` process.
pub struct Process {
    pub child: Child,
    pub name: String,
    pub log: PathBuf,
}

impl Process {
    pub fn spawn(name: &str, args: &[&str], dir: &Path, env: &[(String, String)]) -> Process {
        let log = dir.join(format!("{name}.log"));
        let stderr = std::fs::File::create(&log).expect("log file");
        let mut command = Command::new(BIN);
        command
            .args(args)
            .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr);
        let child = command.spawn().expect("start autorecon");
        Process {
            child,
            name: name.to_string(),
            log,
        }
    }

    /// Waits for the `listening on http://ADDR` line and returns the base url.
    pub fn wait_listening(&mut self) -> String {
        let stdout = self.child.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Some(url) = line.strip_prefix("listening on ") {
                    let _ = tx.send(url.to_string());
                }
            }
        });
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(url) => url,
            Err(_) => panic!(
                "{} did not start listening; its log:\n{}",
                self.name,
                std::fs::read_to_string(&self.log).unwrap_or_default()
            ),
        }
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then waits for a clean exit.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let pid = self.child.id().to_string();
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .expect("kill -TERM");
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            if Instant::now() > deadline {
                self.kill();
                panic!("{} did not stop within 30 s of SIGTERM", self.name);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the process has logged `line` (a SIGTERM before it listens for one ends
    /// it the default way).
    pub fn wait_logged(&self, line: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while !self.log_text().contains(line) {
            assert!(
                Instant::now() < deadline,
                "{} did not log {line:?} within {timeout:?}:\n{}",
                self.name,
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.kill();
        }
    }
}

/// A data directory with a running `autorecon serve` and an API key.
pub struct Service {
    pub dir: tempfile::TempDir,
    pub env: Vec<(String, String)>,
    pub process: Process,
    pub base: String,
    pub key: String,
    pub webhook_secret: String,
    pub client: reqwest::Client,
}

impl Service {
    /// `role` is `serve` (API and worker) or `server` (API only).
    pub fn start(role: &str, extra_env: &[(&str, &str)]) -> Service {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut env = fast_env();
        env.extend(
            extra_env
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string())),
        );
        Self::start_in(dir, env, role)
    }

    pub fn start_in(dir: tempfile::TempDir, env: Vec<(String, String)>, role: &str) -> Service {
        let (key, webhook_secret) = create_key(dir.path(), &env, "test", &[]);
        let mut process = Process::spawn(role, &server_args(role, dir.path()), dir.path(), &env);
        let base = process.wait_listening();
        Service {
            dir,
            env,
            process,
            base,
            key,
            webhook_secret,
            client: reqwest::Client::new(),
        }
    }

    /// Starts `role` again on the same data directory.
    pub fn restart(&mut self, role: &str) {
        let mut process = Process::spawn(
            &format!("{role}-again"),
            &server_args(role, self.dir.path()),
            self.dir.path(),
            &self.env,
        );
        self.base = process.wait_listening();
        self.process = process;
    }

    pub fn data(&self) -> &Path {
        self.dir.path()
    }

    pub fn spawn_worker(&self, name: &str) -> Process {
        let data = self.data().display().to_string();
        Process::spawn(
            name,
            &["worker", "--data-dir", &data],
            self.data(),
            &self.env,
        )
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// `method path` without a body, under the service's key.
    async fn request(&self, method: reqwest::Method, path: &str) -> reqwest::Response {
        self.client
            .request(method, self.url(path))
            .bearer_auth(&self.key)
            .send()
            .await
            .expect("request")
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.request(reqwest::Method::GET, path).await
    }

    pub async fn post(&self, path: &str) -> reqwest::Response {
        self.request(reqwest::Method::POST, path).await
    }

    pub async fn delete(&self, path: &str) -> reqwest::Response {
        self.request(reqwest::Method::DELETE, path).await
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let response = self.get(path).await;
        assert_eq!(response.status(), StatusCode::OK, "GET {path}");
        response.json().await.expect("json")
    }

    pub async fn upload(
        &self,
        part: &str,
        file: &Path,
        options: Option<&str>,
    ) -> reqwest::Response {
        self.upload_with(part, file, options, &self.key, None).await
    }

    pub async fn upload_with(
        &self,
        part: &str,
        file: &Path,
        options: Option<&str>,
        key: &str,
        idempotency_key: Option<&str>,
    ) -> reqwest::Response {
        let bytes = std::fs::read(file).expect("read upload");
        let name = file.file_name().unwrap().to_string_lossy().to_string();
        let mut form = reqwest::multipart::Form::new();
        if let Some(options) = options {
            form = form.text("options", options.to_string());
        }
        form = form.part(
            part.to_string(),
            reqwest::multipart::Part::bytes(bytes).file_name(name),
        );
        let mut request = self
            .client
            .post(self.url("/v1/jobs"))
            .bearer_auth(key)
            .multipart(form);
        if let Some(idem) = idempotency_key {
            request = request.header("idempotency-key", idem);
        }
        request.send().await.expect("upload")
    }

    pub async fn cancel(&self, id: &str) -> reqwest::Response {
        self.post(&format!("/v1/jobs/{id}/cancel")).await
    }

    /// `host:port` of the API, for tests that speak raw TCP.
    pub fn address(&self) -> String {
        self.base
            .trim_start_matches("http://")
            .trim_end_matches('/')
            .to_string()
    }

    /// `POST /v1/jobs` with `form` as it is, under the service's key.
    pub async fn post_form(&self, form: reqwest::multipart::Form) -> reqwest::Response {
        self.client
            .post(self.url("/v1/jobs"))
            .bearer_auth(&self.key)
            .multipart(form)
            .send()
            .await
            .expect("upload")
    }

    /// Uploads and returns the new job's id.
    pub async fn submit(&self, file: &Path, options: &str) -> String {
        let response = self.upload("video", file, Some(options)).await;
        let status = response.status();
        let body: Value = response.json().await.expect("json");
        assert_eq!(status, StatusCode::CREATED, "upload answered {body}");
        body["id"].as_str().unwrap().to_string()
    }

    /// Polls the job until `done` holds or the timeout passes.
    pub async fn wait_for(
        &self,
        id: &str,
        timeout: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let job = self.get_json(&format!("/v1/jobs/{id}")).await;
            if done(&job) {
                return job;
            }
            if Instant::now() > deadline {
                panic!(
                    "job {id} did not reach the expected state within {timeout:?}: {job}\nlog:\n{}",
                    self.process.log_text()
                );
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    pub async fn wait_state(&self, id: &str, state: &str, timeout: Duration) -> Value {
        self.wait_for(id, timeout, |job| job["state"] == state)
            .await
    }

    pub async fn wait_finished(&self, id: &str, timeout: Duration) -> Value {
        self.wait_for(id, timeout, |job| {
            matches!(
                job["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            )
        })
        .await
    }
}

pub fn server_args(role: &str, dir: &Path) -> Vec<&'static str> {
    let data: &'static str = Box::leak(dir.display().to_string().into_boxed_str());
    vec![
        Box::leak(role.to_string().into_boxed_str()),
        "--data-dir",
        data,
        "--bind",
        "127.0.0.1:0",
    ]
}

/// Runs `autorecon keys create`; returns (api key, webhook secret).
pub fn create_key(
    dir: &Path,
    env: &[(String, String)],
    name: &str,
    extra: &[&str],
) -> (String, String) {
    let data = dir.display().to_string();
    let output = Command::new(BIN)
        .args(["keys", "create", "--name", name, "--data-dir", &data])
        .args(extra)
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .output()
        .expect("keys create");
    assert!(
        output.status.success(),
        "keys create failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    let secret = lines
        .iter()
        .find_map(|l| l.strip_prefix("webhook_secret: "))
        .expect("webhook secret line")
        .to_string();
    (lines.last().unwrap().to_string(), secret)
}

/// An H.264 clip of ffmpeg's test pattern.
pub fn make_video(dir: &Path, name: &str, size: &str, seconds: u32) -> PathBuf {
    let path = dir.join(name);
    let status = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!("testsrc2=size={size}:rate=30"))
        .args(["-t", &seconds.to_string()])
        .args([
            "-c:v",
            "libx264",
            "-preset",
            "ultrafast",
            "-pix_fmt",
            "yuv420p",
        ])
        .arg(&path)
        .status()
        .expect("ffmpeg");
    assert!(status.success(), "ffmpeg could not make the test clip");
    path
}

/// A generated capture (an object on textured ground, orbited by the camera) encoded as a
/// video, small enough for SfM to take seconds.
pub fn make_scene_video(dir: &Path, seed: u64, frames: usize) -> PathBuf {
    let out = dir.join(format!("scene-{seed}"));
    let spec = autorecon_synth::SceneSpec {
        seed,
        frames,
        width: 320,
        height: 240,
        video: true,
        ..Default::default()
    };
    autorecon_synth::generate(&spec, &out).expect("generate a scene");
    out.join("video.mp4")
}

/// A clip of one flat colour: it decodes, but SfM finds nothing to match in it.
pub fn make_blank_video(dir: &Path) -> PathBuf {
    let path = dir.join("blank.mp4");
    let status = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            "color=c=gray:size=160x120:rate=10",
        ])
        .args(["-t", "1", "-c:v", "libx264", "-pix_fmt", "yuv420p"])
        .arg(&path)
        .status()
        .expect("ffmpeg");
    assert!(status.success(), "ffmpeg could not make the blank clip");
    path
}

/// A clip whose ingest takes several seconds, to act on a running job.
pub fn make_long_video(dir: &Path) -> PathBuf {
    make_video(dir, "long.mp4", "1280x720", 30)
}

#[derive(Debug, Clone)]
pub struct Received {
    pub headers: HeaderMap,
    pub body: Vec<u8>,
    pub at: Instant,
}

/// A webhook receiver on 127.0.0.1 that records every request and answers with the next
/// status of its script (the last one repeats).
pub struct Receiver {
    pub url: String,
    pub received: Arc<Mutex<Vec<Received>>>,
    pub statuses: Arc<Mutex<Vec<u16>>>,
}

impl Receiver {
    pub async fn start(statuses: &[u16]) -> Receiver {
        let received = Arc::new(Mutex::new(Vec::new()));
        let script = Arc::new(Mutex::new(statuses.to_vec()));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr: SocketAddr = listener.local_addr().unwrap();
        let app = {
            let received = received.clone();
            let script = script.clone();
            axum::Router::new().route(
                "/hook",
                axum::routing::post(move |headers: HeaderMap, body: axum::body::Bytes| {
                    let received = received.clone();
                    let script = script.clone();
                    async move {
                        received.lock().unwrap().push(Received {
                            headers,
                            body: body.to_vec(),
                            at: Instant::now(),
                        });
                        let mut script = script.lock().unwrap();
                        let status = if script.len() > 1 {
                            script.remove(0)
                        } else {
                            script[0]
                        };
                        StatusCode::from_u16(status).unwrap()
                    }
                }),
            )
        };
        tokio::spawn(async move {
            axum::serve(listener, app).await.unwrap();
        });
        Receiver {
            url: format!("http://{addr}/hook"),
            received,
            statuses: script,
        }
    }

    pub fn set_status(&self, status: u16) {
        *self.statuses.lock().unwrap() = vec![status];
    }

    pub fn all(&self) -> Vec<Received> {
        self.received.lock().unwrap().clone()
    }

    /// Waits until `n` requests arrived.
    pub async fn wait_for(&self, n: usize, timeout: Duration) -> Vec<Received> {
        let deadline = Instant::now() + timeout;
        loop {
            let all = self.all();
            if all.len() >= n {
                return all;
            }
            if Instant::now() > deadline {
                panic!("webhook receiver got {} of {n} requests", all.len());
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// Checks a Standard Webhooks signature with HMAC computed here, not by the server's code.
pub fn verify_signature(secret: &str, received: &Received) {
    use base64::Engine;
    use hmac::{Hmac, Mac};
    let header = |name: &str| {
        received
            .headers
            .get(name)
            .unwrap_or_else(|| panic!("missing {name} header"))
            .to_str()
            .unwrap()
            .to_string()
    };
    let id = header("webhook-id");
    let timestamp = header("webhook-timestamp");
    let signature = header("webhook-signature");
    let key = base64::engine::general_purpose::STANDARD
        .decode(secret.strip_prefix("whsec_").expect("whsec_ prefix"))
        .unwrap();
    let mut mac = Hmac::<sha2::Sha256>::new_from_slice(&key).unwrap();
    mac.update(format!("{id}.{timestamp}.").as_bytes());
    mac.update(&received.body);
    let expected = format!(
        "v1,{}",
        base64::engine::general_purpose::STANDARD.encode(mac.finalize().into_bytes())
    );
    assert!(
        signature.split(' ').any(|s| s == expected),
        "signature {signature} does not match {expected}"
    );
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64;
    let ts: i64 = timestamp.parse().unwrap();
    assert!((now - ts).abs() < 300, "timestamp {ts} is not current");
    let length: usize = header("content-length").parse().unwrap();
    assert_eq!(length, received.body.len());
}

/// Rows in a table of the service's SQLite database.
pub async fn count_rows(dir: &Path, table: &str) -> i64 {
    use sqlx::Connection;
    let url = format!("sqlite://{}", dir.join("autorecon.db").display());
    let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
    let sql = format!("SELECT COUNT(*) FROM {table}");
    let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
        .fetch_one(&mut conn)
        .await
        .unwrap();
    n
}

/// Every file under `dir`, relative, sorted.
pub fn files_under(dir: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                out.push(path.strip_prefix(root).unwrap().display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Processes whose parent is `parent` and whose command line holds `needle`.
pub fn child_processes(parent: u32, needle: &str) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
                return false;
            };
            let mut fields = stat.rsplit(')').next().unwrap_or("").split_whitespace();
            let state = fields.next();
            let ppid = fields.next().and_then(|p| p.parse::<u32>().ok());
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            ppid == Some(parent)
                && state != Some("Z")
                && String::from_utf8_lossy(&cmdline).contains(needle)
        })
        .collect()
}

/// True once no process `pid` runs (gone, or a zombie not yet reaped).
pub fn process_gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

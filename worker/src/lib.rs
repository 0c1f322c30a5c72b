//! The job runner: claims jobs from the job store with a lease, keeps the lease alive,
//! runs the pipeline's stages off the async runtime, stores each stage's outputs in the
//! artifact store before the next starts, and ends the job.
//!
//! A job taken over after a crash resumes at the first stage that has not completed: a
//! stage counts as completed only once its outputs are stored and listed, in one
//! transaction, so nothing half-written is ever published.
//!
//! A stage runs in a child process ([`StageRunner::Child`], see [`isolation`]) so that cancel,
//! shutdown and the per-stage time limit stop it wherever it is, and a crash in a stage ends
//! only that stage.

pub mod isolation;

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::io::{AsyncBufReadExt, AsyncWrite, AsyncWriteExt, BufReader};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use autorecon_api::{ErrorCode, Stage};
use autorecon_artifacts::ArtifactStore;
use autorecon_jobs::layout::{checkpoint_prefix, known_cameras_key, stage_prefix};
use autorecon_jobs::{
    ClaimedJob, Finish, HeartbeatOutcome, JobRecord, JobStore, NewArtifact, WORKER_SEEN_INTERVAL,
    WorkerDevice,
};
use autorecon_pipeline::{self as pipeline, StageError, StageOutput, StageProgress, StageTiming};

use isolation::{ChildMessage, ParentMessage, StageRequest};

/// Settings of a worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Name of this worker in leases and job history.
    pub id: String,
    /// Local scratch space: one folder per job while it runs.
    pub work_dir: PathBuf,
    /// Model weights the stages may load (a missing folder means none).
    pub models_dir: PathBuf,
    /// How long a claim holds without a heartbeat.
    pub lease: Duration,
    pub heartbeat: Duration,
    /// How long to wait before looking for work again when the queue is empty.
    pub poll_interval: Duration,
    /// How often a long stage saves a checkpoint to the store.
    pub checkpoint_interval: Duration,
    pub limits: pipeline::Limits,
    pub runner: StageRunner,
    /// Wall time one stage may take; a stage past it fails the job with `timed_out`.
    pub stage_timeout: Duration,
    /// How long a stage process asked to stop may take before it is killed.
    pub stop_grace: Duration,
    /// The device its stages train on, as the worker opened it at start.
    pub device: pipeline::DeviceReport,
}

/// Where a stage runs.
#[derive(Debug, Clone)]
pub enum StageRunner {
    /// On a blocking thread of this process: a stop is seen at the stage's next check only.
    InProcess,
    /// In `program args...`, which serves [`isolation::serve_stage`] on its stdin and stdout.
    Child { program: PathBuf, args: Vec<String> },
}

impl WorkerConfig {
    pub fn new(work_dir: PathBuf) -> Self {
        Self {
            id: default_worker_id(),
            models_dir: work_dir.join("models"),
            work_dir,
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(2),
            poll_interval: Duration::from_secs(1),
            checkpoint_interval: pipeline::DEFAULT_CHECKPOINT_INTERVAL,
            limits: pipeline::Limits::default(),
            runner: StageRunner::InProcess,
            stage_timeout: Duration::from_secs(6 * 3600),
            stop_grace: Duration::from_secs(2),
            device: pipeline::DeviceReport::cpu(),
        }
    }
}

/// `hostname-pid-random`, unique per process.
pub fn default_worker_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "worker".into());
    format!(
        "{host}-{}-{}",
        std::process::id(),
        &uuid::Uuid::new_v4().simple().to_string()[..6]
    )
}

#[derive(Clone)]
pub struct Worker {
    store: JobStore,
    artifacts: ArtifactStore,
    config: Arc<WorkerConfig>,
}

/// Why a job run stopped early.
#[derive(Debug, Default)]
struct StopFlags {
    cancel: AtomicBool,
    lost: AtomicBool,
    shutdown: AtomicBool,
    timed_out: AtomicBool,
}

impl StopFlags {
    fn any(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
            || self.lost.load(Ordering::Relaxed)
            || self.shutdown.load(Ordering::Relaxed)
            || self.timed_out.load(Ordering::Relaxed)
    }
}

/// Where a stage's checkpoints are kept for a takeover.
#[derive(Clone)]
struct CheckpointStore {
    stage: Stage,
    artifacts: ArtifactStore,
    prefix: String,
    /// Set once a checkpoint was stored, so that it is removed when the stage completes.
    stored: Arc<AtomicBool>,
}

impl CheckpointStore {
    /// Uploads the checkpoint before training goes on, so that what the store holds is
    /// always a complete checkpoint a takeover can resume from.
    async fn store(&self, files: &[&Path]) -> Result<(), StageError> {
        for file in files {
            let Some(name) = file.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            let key = format!("{}/{name}", self.prefix);
            self.artifacts
                .put_file(&key, file)
                .await
                .map_err(|e| StageError::internal(format!("storing the checkpoint {key}"), e))?;
        }
        self.stored.store(true, Ordering::Relaxed);
        tracing::debug!(
            stage = self.stage.as_str(),
            files = files.len(),
            "checkpoint stored"
        );
        Ok(())
    }
}

/// A stage's progress, stop flags and deadline, on the worker's side.
struct Progress {
    stage: Stage,
    flags: Arc<StopFlags>,
    deadline: Instant,
    tx: watch::Sender<(f64, String)>,
    checkpoints: CheckpointStore,
    runtime: tokio::runtime::Handle,
}

impl Progress {
    /// Sets the time-out flag once the deadline has passed.
    fn stop_requested(&self) -> bool {
        if Instant::now() >= self.deadline {
            self.flags.timed_out.store(true, Ordering::Relaxed);
        }
        self.flags.any()
    }
}

impl StageProgress for Progress {
    fn report(&mut self, fraction: f64, message: &str) {
        let overall = pipeline::job_progress(self.stage, fraction);
        let _ = self.tx.send((overall, message.to_string()));
    }

    fn should_stop(&self) -> bool {
        self.stop_requested()
    }

    fn checkpoint(&mut self, files: &[&Path]) -> Result<(), StageError> {
        self.runtime.block_on(self.checkpoints.store(files))
    }
}

impl Worker {
    pub fn new(store: JobStore, artifacts: ArtifactStore, config: WorkerConfig) -> Self {
        Self {
            store,
            artifacts,
            config: Arc::new(config),
        }
    }

    /// Claims and runs jobs one after another until `shutdown` fires. A job in progress at
    /// shutdown stops at its next check and goes back to the queue.
    pub async fn run(&self, shutdown: CancellationToken) -> anyhow::Result<()> {
        tokio::fs::create_dir_all(&self.config.work_dir)
            .await
            .with_context(|| format!("cannot create {}", self.config.work_dir.display()))?;
        self.remove_stale_work_dirs().await;
        let device = &self.config.device;
        let adapter = device.adapter.as_ref();
        tracing::info!(
            worker = %self.config.id,
            device = %device.device,
            requested = %device.requested,
            adapter = adapter.map(|a| a.name.as_str()),
            backend = adapter.map(|a| a.backend.as_str()),
            device_type = adapter.map(|a| a.device_type.as_str()),
            "worker started"
        );
        self.register().await;
        let mut last_seen = Instant::now();
        while !shutdown.is_cancelled() {
            if last_seen.elapsed() >= WORKER_SEEN_INTERVAL {
                last_seen = Instant::now();
                if let Err(err) = self.store.worker_seen(&self.config.id).await {
                    tracing::warn!(error = %err, "cannot mark the worker as seen");
                }
            }
            let claimed = match self.store.claim(&self.config.id, self.config.lease).await {
                Ok(claimed) => claimed,
                Err(err) => {
                    tracing::warn!(error = %err, "cannot claim a job");
                    None
                }
            };
            match claimed {
                Some(claimed) => self.run_job(claimed, &shutdown).await,
                None => {
                    tokio::select! {
                        _ = shutdown.cancelled() => break,
                        _ = tokio::time::sleep(self.config.poll_interval) => {}
                    }
                }
            }
        }
        tracing::info!(worker = %self.config.id, "worker stopped");
        Ok(())
    }

    /// Records this worker and its device for `/metrics`; a failure is logged, since the
    /// worker can run jobs without it.
    async fn register(&self) {
        let device = &self.config.device;
        let adapter = device.adapter.as_ref();
        let worker = WorkerDevice {
            worker: self.config.id.clone(),
            device: device.device.clone(),
            adapter: adapter.map(|a| a.name.clone()),
            backend: adapter.map(|a| a.backend.clone()),
            device_type: adapter.map(|a| a.device_type.clone()),
        };
        if let Err(err) = self.store.register_worker(&worker).await {
            tracing::warn!(error = %err, "cannot register the worker's device");
        }
    }

    /// Removes the scratch folders a worker killed mid-job left behind: those of jobs that
    /// are gone, no longer running, or whose lease has run out (whoever claims such a job
    /// next fetches its stages again). A running job with a live lease may belong to another
    /// worker sharing the folder, so its scratch stays.
    async fn remove_stale_work_dirs(&self) {
        let Ok(mut entries) = tokio::fs::read_dir(&self.config.work_dir).await else {
            return;
        };
        let now = autorecon_jobs::now_ms();
        while let Ok(Some(entry)) = entries.next_entry().await {
            let name = entry.file_name().to_string_lossy().into_owned();
            if uuid::Uuid::parse_str(&name).is_err() || !entry.path().is_dir() {
                continue;
            }
            let job = match self.store.get_job(&name).await {
                Ok(job) => job,
                Err(err) => {
                    tracing::warn!(job_id = %name, error = %err, "cannot look up a work directory's job");
                    continue;
                }
            };
            let live = job.is_some_and(|job| {
                job.state == autorecon_api::JobState::Running
                    && job.deleted_at.is_none()
                    && job.lease_expires_at.is_some_and(|t| t > now)
            });
            if live {
                continue;
            }
            match tokio::fs::remove_dir_all(entry.path()).await {
                Ok(()) => tracing::info!(job_id = %name, "removed a stale work directory"),
                Err(err) => {
                    tracing::warn!(job_id = %name, error = %err, "cannot remove a stale work directory")
                }
            }
        }
    }

    async fn run_job(&self, claimed: ClaimedJob, shutdown: &CancellationToken) {
        let job = claimed.job;
        let worker = self.config.id.clone();
        tracing::info!(job_id = %job.id, attempt = claimed.attempt, worker = %worker, "job claimed");
        let flags = Arc::new(StopFlags::default());
        let done = CancellationToken::new();
        let heartbeat = tokio::spawn(keep_lease(
            self.store.clone(),
            job.id.clone(),
            worker.clone(),
            self.config.clone(),
            flags.clone(),
            shutdown.clone(),
            done.clone(),
        ));
        let work_dir = self.config.work_dir.join(&job.id);
        let outcome = self
            .run_stages(&job, claimed.attempt, &work_dir, &flags)
            .await;
        done.cancel();
        let _ = heartbeat.await;

        let finish = match outcome {
            Ok(frames) => Some(Finish::Succeeded {
                message: format!("done: {frames}"),
            }),
            Err(Ended::Stopped) if flags.lost.load(Ordering::Relaxed) => None,
            Err(Ended::Stopped) if flags.cancel.load(Ordering::Relaxed) => Some(Finish::Canceled),
            Err(Ended::Stopped) => {
                match self.store.release(&job.id, &worker).await {
                    Ok(()) => tracing::info!(job_id = %job.id, "job released for another worker"),
                    Err(err) => {
                        tracing::warn!(job_id = %job.id, error = %err, "cannot release the job: another worker takes it over when its lease runs out")
                    }
                }
                None
            }
            Err(Ended::Failed { code, message }) => Some(Finish::Failed { code, message }),
        };
        if let Some(finish) = finish {
            match self.store.finish_job(&job.id, &worker, finish).await {
                Ok(done) => {
                    tracing::info!(job_id = %job.id, state = done.state.as_str(), "job finished")
                }
                Err(err) => tracing::warn!(job_id = %job.id, error = %err, "cannot finish the job"),
            }
        }
        if let Err(err) = tokio::fs::remove_dir_all(&work_dir).await
            && err.kind() != std::io::ErrorKind::NotFound
        {
            tracing::warn!(path = %work_dir.display(), error = %err, "cannot remove a work directory");
        }
    }

    async fn run_stages(
        &self,
        job: &JobRecord,
        attempt: u32,
        work_dir: &Path,
        flags: &Arc<StopFlags>,
    ) -> Result<String, Ended> {
        tokio::fs::create_dir_all(work_dir)
            .await
            .map_err(|e| Ended::internal("creating the work directory", e))?;
        let input_name = job.input_key.rsplit('/').next().unwrap_or("input");
        let input = work_dir.join("input").join(input_name);
        if !tokio::fs::try_exists(&input).await.unwrap_or(false) {
            self.artifacts
                .download_to(&job.input_key, &input)
                .await
                .map_err(|e| Ended::internal("downloading the upload", e))?;
        }
        let cameras_key = known_cameras_key(&job.id);
        let cameras = work_dir.join("input").join("cameras.json");
        let has_cameras = self
            .artifacts
            .head(&cameras_key)
            .await
            .map_err(|e| Ended::internal("looking for known cameras", e))?
            .is_some();
        if has_cameras && !tokio::fs::try_exists(&cameras).await.unwrap_or(false) {
            self.artifacts
                .download_to(&cameras_key, &cameras)
                .await
                .map_err(|e| Ended::internal("downloading the known cameras", e))?;
        }
        let known_cameras = has_cameras.then_some(cameras);
        let completed = self
            .store
            .completed_stages(&job.id)
            .await
            .map_err(|e| Ended::internal("reading completed stages", e))?;
        for (i, &stage) in pipeline::STAGES.iter().enumerate() {
            if completed.contains(&stage) {
                let next_pending = pipeline::STAGES
                    .get(i + 1)
                    .is_some_and(|next| !completed.contains(next));
                if next_pending {
                    self.fetch_stage(job, stage, work_dir).await?;
                }
                tracing::info!(job_id = %job.id, stage = stage.as_str(), "stage already completed, skipped");
                continue;
            }
            if flags.any() {
                return Err(Ended::Stopped);
            }
            self.run_stage(
                job,
                attempt,
                stage,
                &input,
                known_cameras.as_deref(),
                work_dir,
                flags,
            )
            .await?;
        }
        let ran: Vec<&str> = pipeline::STAGES.iter().map(|s| s.as_str()).collect();
        Ok(format!("ran {}", ran.join(", ")))
    }

    async fn fetch_stage(
        &self,
        job: &JobRecord,
        stage: Stage,
        work_dir: &Path,
    ) -> Result<(), Ended> {
        let dir = pipeline::stage_dir(work_dir, stage);
        if tokio::fs::try_exists(&dir).await.unwrap_or(false) {
            return Ok(());
        }
        self.artifacts
            .download_prefix(&stage_prefix(&job.id, stage), &dir)
            .await
            .map_err(|e| Ended::internal("downloading the outputs of an earlier stage", e))?;
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    async fn run_stage(
        &self,
        job: &JobRecord,
        attempt: u32,
        stage: Stage,
        input: &Path,
        known_cameras: Option<&Path>,
        work_dir: &Path,
        flags: &Arc<StopFlags>,
    ) -> Result<(), Ended> {
        let worker = &self.config.id;
        self.store
            .begin_stage(
                &job.id,
                worker,
                attempt,
                stage,
                pipeline::job_progress(stage, 0.0),
            )
            .await
            .map_err(|e| lease_or_internal(e, flags))?;
        let timings = self
            .store
            .stage_timings(&job.id)
            .await
            .map_err(|e| Ended::internal("reading stage timings", e))?
            .into_iter()
            .map(|(stage, d)| StageTiming {
                stage,
                seconds: d.as_secs_f64(),
            })
            .collect::<Vec<_>>();

        let (tx, rx) = watch::channel((
            pipeline::job_progress(stage, 0.0),
            format!("{}: starting", stage.as_str()),
        ));
        let reporter = tokio::spawn(report_progress(
            self.store.clone(),
            job.id.clone(),
            worker.clone(),
            stage,
            rx,
        ));
        let checkpoints = checkpoint_prefix(&job.id, stage);
        let local_checkpoints = pipeline::checkpoint_dir(work_dir);
        let stored_checkpoints = self
            .artifacts
            .list(&checkpoints)
            .await
            .map_err(|e| Ended::internal("looking for checkpoints", e))?;
        if !stored_checkpoints.is_empty()
            && !tokio::fs::try_exists(&local_checkpoints)
                .await
                .unwrap_or(false)
        {
            let files = self
                .artifacts
                .download_prefix(&checkpoints, &local_checkpoints)
                .await
                .map_err(|e| Ended::internal("downloading checkpoints", e))?;
            tracing::info!(job_id = %job.id, stage = stage.as_str(), files, "checkpoint taken over from the store");
        }
        let checkpoints = CheckpointStore {
            stage,
            artifacts: self.artifacts.clone(),
            prefix: checkpoints,
            stored: Arc::new(AtomicBool::new(false)),
        };
        let started = Instant::now();
        let progress = Progress {
            stage,
            flags: flags.clone(),
            deadline: started + self.config.stage_timeout,
            tx,
            checkpoints: checkpoints.clone(),
            runtime: tokio::runtime::Handle::current(),
        };
        let request = StageRequest {
            stage,
            job_id: job.id.clone(),
            input_kind: job.input_kind,
            input: input.to_path_buf(),
            options: job.options.clone(),
            work_dir: work_dir.to_path_buf(),
            timings,
            limits: self.config.limits.clone(),
            known_cameras: known_cameras.map(Path::to_path_buf),
            models_dir: self.config.models_dir.clone(),
            checkpoint_interval: self.config.checkpoint_interval,
            device: self.config.device.clone(),
        };
        let result = match &self.config.runner {
            StageRunner::InProcess => tokio::task::spawn_blocking(move || {
                let mut progress = progress;
                request.run(&mut progress)
            })
            .await
            .map_err(|join| Ended::internal("running a stage", join))?,
            StageRunner::Child { program, args } => {
                run_child(program, args, &request, progress, self.config.stop_grace).await
            }
        };
        let _ = reporter.await;
        let output = match result {
            Ok(output) => output,
            Err(StageError::Stopped) if flags.timed_out.load(Ordering::Relaxed) => {
                return Err(Ended::timed_out(stage, self.config.stage_timeout));
            }
            Err(StageError::Stopped) => return Err(Ended::Stopped),
            Err(err @ StageError::Input { .. }) => {
                self.publish_failure_logs(job, stage, work_dir).await;
                return Err(Ended::Failed {
                    code: err.code(),
                    message: err.to_string(),
                });
            }
            Err(err @ StageError::Internal { .. }) => {
                let message = err.chain();
                tracing::error!(job_id = %job.id, stage = stage.as_str(), error = %message, "stage failed");
                self.publish_failure_logs(job, stage, work_dir).await;
                return Err(Ended::Failed {
                    code: ErrorCode::Internal,
                    message: format!(
                        "the {} stage failed unexpectedly: {message}",
                        stage.as_str()
                    ),
                });
            }
        };
        if flags.any() {
            return Err(Ended::Stopped);
        }
        let dir = pipeline::stage_dir(work_dir, stage);
        let prefix = stage_prefix(&job.id, stage);
        let stored = self
            .artifacts
            .put_dir(&prefix, &dir)
            .await
            .map_err(|e| Ended::internal("storing stage outputs", e))?;
        let artifacts = output
            .published
            .iter()
            .map(|p| {
                let object_key = format!("{prefix}/{}", p.file);
                let size = stored
                    .iter()
                    .find(|o| o.key == object_key)
                    .map(|o| o.size)
                    .ok_or_else(|| {
                        Ended::internal(
                            "publishing stage outputs",
                            format!("{} was not stored", p.file),
                        )
                    })?;
                Ok(NewArtifact {
                    name: p.name.clone(),
                    object_key,
                    size,
                    content_type: p.content_type.clone(),
                })
            })
            .collect::<Result<Vec<_>, Ended>>()?;
        self.store
            .complete_stage(&job.id, worker, attempt, stage, &artifacts)
            .await
            .map_err(|e| lease_or_internal(e, flags))?;
        let had_checkpoints =
            !stored_checkpoints.is_empty() || checkpoints.stored.load(Ordering::Relaxed);
        if had_checkpoints && let Err(err) = self.artifacts.delete_prefix(&checkpoints.prefix).await
        {
            tracing::warn!(job_id = %job.id, error = %err, "cannot remove stored checkpoints");
        }
        tracing::info!(
            job_id = %job.id,
            stage = stage.as_str(),
            seconds = started.elapsed().as_secs_f64(),
            artifacts = artifacts.len(),
            "stage completed"
        );
        Ok(())
    }
}

impl Worker {
    /// Stores what a failed stage's tools wrote to its `logs/` folder and lists it under the
    /// same name (`logs/<file>`: a job fails at one stage, so the names cannot meet), so that
    /// the job's error can point at the logs instead of quoting them. A log that cannot be
    /// stored is only logged here.
    async fn publish_failure_logs(&self, job: &JobRecord, stage: Stage, work_dir: &Path) {
        let logs = pipeline::stage_dir(work_dir, stage).join("logs");
        if !tokio::fs::try_exists(&logs).await.unwrap_or(false) {
            return;
        }
        let prefix = format!("{}/logs", stage_prefix(&job.id, stage));
        let stored = match self.artifacts.put_dir(&prefix, &logs).await {
            Ok(stored) => stored,
            Err(err) => {
                tracing::warn!(job_id = %job.id, stage = stage.as_str(), error = %err, "cannot store the failed stage's logs");
                return;
            }
        };
        let artifacts: Vec<NewArtifact> = stored
            .into_iter()
            .filter_map(|object| {
                let file = object.key.strip_prefix(&format!("{prefix}/"))?.to_string();
                Some(NewArtifact {
                    name: format!("logs/{file}"),
                    content_type: pipeline::content_type_for(&file).to_string(),
                    object_key: object.key,
                    size: object.size,
                })
            })
            .collect();
        if let Err(err) = self
            .store
            .add_artifacts(&job.id, &self.config.id, stage, &artifacts)
            .await
        {
            tracing::warn!(job_id = %job.id, stage = stage.as_str(), error = %err, "cannot list the failed stage's logs");
        }
    }
}

#[derive(Debug)]
enum Ended {
    Stopped,
    Failed { code: ErrorCode, message: String },
}

impl Ended {
    fn timed_out(stage: Stage, limit: Duration) -> Self {
        Ended::Failed {
            code: ErrorCode::TimedOut,
            message: format!(
                "the {} stage ran past its time limit of {}: try the preview preset or a shorter clip, or ask the operator to raise the worker's stage_timeout_seconds",
                stage.as_str(),
                human_duration(limit)
            ),
        }
    }

    fn internal(context: &str, err: impl std::fmt::Display) -> Self {
        tracing::error!(error = %err, context, "job failed");
        Ended::Failed {
            code: ErrorCode::Internal,
            message: format!(
                "internal error while {context}: try again, and report it if it keeps happening"
            ),
        }
    }
}

/// `90 s`, `12 minutes`, `6 hours`.
fn human_duration(d: Duration) -> String {
    let seconds = d.as_secs();
    match seconds {
        0..120 => format!("{seconds} s"),
        120..7200 => format!("{} minutes", seconds.div_ceil(60)),
        _ => format!("{:.1} hours", seconds as f64 / 3600.0).replace(".0 hours", " hours"),
    }
}

fn lease_or_internal(err: autorecon_jobs::StoreError, flags: &StopFlags) -> Ended {
    match err {
        autorecon_jobs::StoreError::LeaseLost(_) => {
            flags.lost.store(true, Ordering::Relaxed);
            Ended::Stopped
        }
        other => Ended::internal("updating the job", other),
    }
}

async fn keep_lease(
    store: JobStore,
    job_id: String,
    worker: String,
    config: Arc<WorkerConfig>,
    flags: Arc<StopFlags>,
    shutdown: CancellationToken,
    done: CancellationToken,
) {
    let mut last_seen = Instant::now();
    loop {
        tokio::select! {
            _ = done.cancelled() => return,
            _ = shutdown.cancelled(), if !flags.shutdown.load(Ordering::Relaxed) => {
                tracing::info!(job_id = %job_id, "shutting down: stopping the job at the next safe point");
                flags.shutdown.store(true, Ordering::Relaxed);
                continue;
            }
            _ = tokio::time::sleep(config.heartbeat) => {}
        }
        match store.heartbeat(&job_id, &worker, config.lease).await {
            Ok(HeartbeatOutcome::Held { cancel_requested }) => {
                if cancel_requested && !flags.cancel.swap(true, Ordering::Relaxed) {
                    tracing::info!(job_id = %job_id, "cancel requested");
                }
            }
            Ok(HeartbeatOutcome::Lost) => {
                tracing::warn!(job_id = %job_id, "lease lost: another worker has the job");
                flags.lost.store(true, Ordering::Relaxed);
                return;
            }
            Err(err) => tracing::warn!(job_id = %job_id, error = %err, "heartbeat failed"),
        }
        if last_seen.elapsed() >= WORKER_SEEN_INTERVAL {
            last_seen = Instant::now();
            if let Err(err) = store.worker_seen(&worker).await {
                tracing::warn!(error = %err, "cannot mark the worker as seen");
            }
        }
    }
}

/// Writes the latest progress to the job store, at most a few times a second.
async fn report_progress(
    store: JobStore,
    job_id: String,
    worker: String,
    stage: Stage,
    mut rx: watch::Receiver<(f64, String)>,
) {
    while rx.changed().await.is_ok() {
        let (progress, message) = rx.borrow_and_update().clone();
        if let Err(err) = store
            .set_progress(&job_id, &worker, stage, progress, &message)
            .await
        {
            tracing::debug!(job_id = %job_id, error = %err, "progress not recorded");
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    let (progress, message) = rx.borrow().clone();
    let _ = store
        .set_progress(&job_id, &worker, stage, progress, &message)
        .await;
}

/// Runs `request` in a child process (see [`isolation`]): asks it to stop once a stop flag
/// is set or the deadline has passed, and kills its process group when it has not ended
/// `grace` later.
async fn run_child(
    program: &Path,
    args: &[String],
    request: &StageRequest,
    mut progress: Progress,
    grace: Duration,
) -> Result<StageOutput, StageError> {
    let mut child = tokio::process::Command::new(program)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .process_group(0)
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| {
            StageError::internal(
                format!("starting the stage process {}", program.display()),
                e,
            )
        })?;
    let group = child.id().and_then(|pid| i32::try_from(pid).ok());
    let (Some(mut stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
        return Err(StageError::unexpected("the stage process has no pipes"));
    };
    let mut lines = BufReader::new(stdout).lines();
    send_line(&mut stdin, request)
        .await
        .map_err(|e| StageError::internal("sending the stage request", e))?;
    let mut answer: Option<Result<StageOutput, StageError>> = None;
    let mut stop_sent: Option<Instant> = None;
    let mut killed = false;
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            line = lines.next_line() => {
                let Ok(Some(line)) = line else { break };
                match serde_json::from_str::<ChildMessage>(&line) {
                    Ok(ChildMessage::Progress { fraction, message }) => {
                        progress.report(fraction, &message);
                    }
                    Ok(ChildMessage::Checkpoint { files }) => {
                        let files: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
                        let reply = match progress.checkpoints.store(&files).await {
                            Ok(()) => ParentMessage::CheckpointStored,
                            Err(err) => ParentMessage::CheckpointFailed { message: err.chain() },
                        };
                        let _ = send_line(&mut stdin, &reply).await;
                    }
                    Ok(ChildMessage::Done { published }) => {
                        answer = Some(Ok(StageOutput { published }));
                    }
                    Ok(ChildMessage::Failed(failure)) => answer = Some(Err(failure.into())),
                    Err(_) => tracing::debug!(line, "a line from the stage process that is not a message"),
                }
            }
            _ = tick.tick() => {
                if !progress.stop_requested() {
                    continue;
                }
                match stop_sent {
                    None => {
                        let _ = send_line(&mut stdin, &ParentMessage::Stop).await;
                        stop_sent = Some(Instant::now());
                    }
                    Some(asked) if asked.elapsed() >= grace => {
                        tracing::warn!(stage = request.stage.as_str(), job_id = %request.job_id, "the stage process did not stop when asked: killed");
                        kill_group(group, &mut child);
                        killed = true;
                        break;
                    }
                    Some(_) => {}
                }
            }
        }
    }
    drop(stdin);
    let status = match tokio::time::timeout(grace, child.wait()).await {
        Ok(status) => status,
        Err(_) => {
            kill_group(group, &mut child);
            killed = true;
            child.wait().await
        }
    };
    if stop_sent.is_some() || killed {
        return match answer {
            Some(Ok(output)) => Ok(output),
            _ => Err(StageError::Stopped),
        };
    }
    match (answer, status) {
        (Some(answer), _) => answer,
        (None, Ok(status)) => Err(StageError::unexpected(format!(
            "the stage process ended without an answer ({status})"
        ))),
        (None, Err(err)) => Err(StageError::internal("waiting for the stage process", err)),
    }
}

/// Kills the stage process and whatever it started in its group.
fn kill_group(group: Option<i32>, child: &mut tokio::process::Child) {
    if let Some(pid) = group {
        let _ = nix::sys::signal::killpg(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGKILL,
        );
    }
    let _ = child.start_kill();
}

async fn send_line(
    to: &mut (impl AsyncWrite + Unpin),
    message: &impl serde::Serialize,
) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(message).map_err(std::io::Error::other)?;
    line.push(b'\n');
    to.write_all(&line).await?;
    to.flush().await
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Harness {
        flags: Arc<StopFlags>,
        rx: watch::Receiver<(f64, String)>,
        store: ArtifactStore,
        dir: tempfile::TempDir,
    }

    fn progress(stage_timeout: Duration) -> (Progress, Harness) {
        let dir = tempfile::tempdir().unwrap();
        let store = ArtifactStore::local(&dir.path().join("store")).unwrap();
        let flags = Arc::new(StopFlags::default());
        let (tx, rx) = watch::channel((0.0, String::new()));
        let progress = Progress {
            stage: Stage::Reconstruct,
            flags: flags.clone(),
            deadline: Instant::now() + stage_timeout,
            tx,
            checkpoints: CheckpointStore {
                stage: Stage::Reconstruct,
                artifacts: store.clone(),
                prefix: "jobs/j/checkpoints/reconstruct".into(),
                stored: Arc::new(AtomicBool::new(false)),
            },
            runtime: tokio::runtime::Handle::current(),
        };
        (
            progress,
            Harness {
                flags,
                rx,
                store,
                dir,
            },
        )
    }

    fn request(work_dir: &Path) -> StageRequest {
        StageRequest {
            stage: Stage::Reconstruct,
            job_id: "j".into(),
            input_kind: autorecon_api::InputKind::Video,
            input: work_dir.join("input.mp4"),
            options: Default::default(),
            work_dir: work_dir.to_path_buf(),
            timings: Vec::new(),
            limits: pipeline::Limits::default(),
            known_cameras: None,
            models_dir: work_dir.join("models"),
            checkpoint_interval: Duration::from_secs(60),
            device: pipeline::DeviceReport::cpu(),
        }
    }

    async fn run_script(
        script: &str,
        progress: Progress,
        dir: &Path,
        grace: Duration,
    ) -> Result<StageOutput, StageError> {
        let args = vec!["-c".to_string(), script.to_string()];
        run_child(Path::new("/bin/sh"), &args, &request(dir), progress, grace).await
    }

    fn is_gone(pid: &str) -> bool {
        match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
            Err(_) => true,
            Ok(stat) => stat
                .rsplit(')')
                .next()
                .is_some_and(|rest| rest.trim_start().starts_with('Z')),
        }
    }

    #[tokio::test]
    async fn a_stage_that_ignores_the_stop_is_killed_with_its_group_after_the_grace() {
        let (progress, harness) = progress(Duration::from_secs(3600));
        let pid_file = harness.dir.path().join("grandchild.pid");
        let script = format!(
            "read request; sleep 1000 & echo $! > {}; while :; do :; done",
            pid_file.display()
        );
        let flags = harness.flags.clone();
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(300)).await;
            flags.cancel.store(true, Ordering::Relaxed);
        });
        let started = Instant::now();
        let result = run_script(
            &script,
            progress,
            harness.dir.path(),
            Duration::from_millis(500),
        )
        .await;
        let took = started.elapsed();
        assert!(matches!(result, Err(StageError::Stopped)), "{result:?}");
        assert!(took < Duration::from_secs(3), "stopping took {took:?}");
        let grandchild = std::fs::read_to_string(&pid_file).unwrap();
        let deadline = Instant::now() + Duration::from_secs(2);
        while !is_gone(grandchild.trim()) && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert!(
            is_gone(grandchild.trim()),
            "what the stage started was left running"
        );
    }

    #[tokio::test]
    async fn a_stage_past_its_deadline_is_stopped_and_marked_timed_out() {
        let (progress, harness) = progress(Duration::from_millis(200));
        let result = run_script(
            "read request; while read line; do [ \"$line\" = '\"stop\"' ] && exit 0; done",
            progress,
            harness.dir.path(),
            Duration::from_secs(5),
        )
        .await;
        assert!(matches!(result, Err(StageError::Stopped)), "{result:?}");
        assert!(harness.flags.timed_out.load(Ordering::Relaxed));
        assert!(!harness.flags.cancel.load(Ordering::Relaxed));
        let ended = Ended::timed_out(Stage::Reconstruct, Duration::from_secs(7200));
        let Ended::Failed { code, message } = ended else {
            panic!("{ended:?}")
        };
        assert_eq!(code, ErrorCode::TimedOut);
        assert!(message.contains("2 hours"), "{message}");
        assert_eq!(human_duration(Duration::from_secs(3)), "3 s");
        assert_eq!(human_duration(Duration::from_secs(600)), "10 minutes");
        assert_eq!(human_duration(Duration::from_secs(5400)), "90 minutes");
        assert_eq!(human_duration(Duration::from_secs(21600)), "6 hours");
    }

    #[tokio::test]
    async fn a_stage_process_that_dies_is_an_internal_error_with_its_status() {
        let (progress, harness) = progress(Duration::from_secs(3600));
        let result = run_script(
            "read request; kill -9 $$",
            progress,
            harness.dir.path(),
            Duration::from_secs(5),
        )
        .await;
        let err = result.expect_err("the process died");
        assert_eq!(err.code(), ErrorCode::Internal);
        assert!(err.chain().contains("signal: 9"), "{}", err.chain());
    }

    #[tokio::test]
    async fn progress_checkpoints_and_the_answer_cross_the_pipe() {
        let (progress, mut harness) = progress(Duration::from_secs(3600));
        let dir = harness.dir.path().to_path_buf();
        let checkpoint = dir.join("model.safetensors");
        std::fs::write(&checkpoint, b"weights").unwrap();
        let reply_file = dir.join("reply");
        let script = format!(
            r#"read request; echo "$request" > {dir}/request
echo 'not a message'
echo '{{"progress":{{"fraction":0.5,"message":"reconstruct: half"}}}}'
echo '{{"checkpoint":{{"files":["{checkpoint}"]}}}}'
read reply; echo "$reply" > {reply}
echo '{{"done":{{"published":[{{"name":"mesh.ply","file":"mesh.ply","content_type":"application/x-ply"}}]}}}}'"#,
            dir = dir.display(),
            checkpoint = checkpoint.display(),
            reply = reply_file.display()
        );
        let output = run_script(&script, progress, &dir, Duration::from_secs(5))
            .await
            .expect("the stage succeeds");
        assert_eq!(output.published.len(), 1);
        assert_eq!(output.published[0].name, "mesh.ply");
        let (overall, message) = harness.rx.borrow_and_update().clone();
        assert_eq!(message, "reconstruct: half");
        assert!((overall - pipeline::job_progress(Stage::Reconstruct, 0.5)).abs() < 1e-12);
        assert_eq!(
            std::fs::read_to_string(&reply_file).unwrap().trim(),
            "\"checkpoint_stored\""
        );
        let stored = harness
            .store
            .list("jobs/j/checkpoints/reconstruct")
            .await
            .unwrap();
        assert_eq!(stored.len(), 1, "{stored:?}");
        let sent: StageRequest =
            serde_json::from_str(&std::fs::read_to_string(dir.join("request")).unwrap()).unwrap();
        assert_eq!(sent.work_dir, dir);
        assert_eq!(sent.stage, Stage::Reconstruct);
    }
}

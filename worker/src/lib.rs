//! The job runner: claims jobs from the job store with a lease, keeps the lease alive,
//! runs the pipeline's stages off the async runtime, stores each stage's outputs in the
//! artifact store before the next starts, and ends the job.
//!
//! A job taken over after a crash resumes at the first stage that has not completed: a
//! stage counts as completed only once its outputs are stored and listed, in one
//! transaction, so nothing half-written is ever published.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use autorecon_api::{ErrorCode, Stage};
use autorecon_artifacts::ArtifactStore;
use autorecon_jobs::layout::{checkpoint_prefix, known_cameras_key, stage_prefix};
use autorecon_jobs::{ClaimedJob, Finish, HeartbeatOutcome, JobRecord, JobStore, NewArtifact};
use autorecon_pipeline::{self as pipeline, StageError, StageProgress, StageTiming};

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
}

impl StopFlags {
    fn any(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
            || self.lost.load(Ordering::Relaxed)
            || self.shutdown.load(Ordering::Relaxed)
    }
}

struct Progress {
    stage: Stage,
    flags: Arc<StopFlags>,
    tx: watch::Sender<(f64, String)>,
    /// Where checkpoints are kept for a takeover, and the runtime that uploads them.
    artifacts: ArtifactStore,
    checkpoints: String,
    runtime: tokio::runtime::Handle,
    /// Set once a checkpoint was stored, so that it is removed when the stage completes.
    checkpointed: Arc<AtomicBool>,
}

impl StageProgress for Progress {
    fn report(&mut self, fraction: f64, message: &str) {
        let overall = pipeline::job_progress(self.stage, fraction);
        let _ = self.tx.send((overall, message.to_string()));
    }

    fn should_stop(&self) -> bool {
        self.flags.any()
    }

    /// Uploads the checkpoint before training goes on, so that what the store holds is
    /// always a complete checkpoint a takeover can resume from.
    fn checkpoint(&mut self, files: &[&Path]) -> Result<(), StageError> {
        for file in files {
            let Some(name) = file.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            let key = format!("{}/{name}", self.checkpoints);
            self.runtime
                .block_on(self.artifacts.put_file(&key, file))
                .map_err(|e| StageError::internal(format!("storing the checkpoint {key}"), e))?;
        }
        self.checkpointed.store(true, Ordering::Relaxed);
        tracing::debug!(
            stage = self.stage.as_str(),
            files = files.len(),
            "checkpoint stored"
        );
        Ok(())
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
        tracing::info!(worker = %self.config.id, "worker started");
        while !shutdown.is_cancelled() {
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
                if let Err(err) = self.store.release(&job.id, &worker).await {
                    tracing::warn!(job_id = %job.id, error = %err, "cannot release the job");
                }
                tracing::info!(job_id = %job.id, "job released for another worker");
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
        let stored = self
            .artifacts
            .list(&checkpoints)
            .await
            .map_err(|e| Ended::internal("looking for checkpoints", e))?;
        if !stored.is_empty()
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
        let checkpointed = Arc::new(AtomicBool::new(false));
        let started = Instant::now();
        let progress = Progress {
            stage,
            flags: flags.clone(),
            tx,
            artifacts: self.artifacts.clone(),
            checkpoints: checkpoints.clone(),
            runtime: tokio::runtime::Handle::current(),
            checkpointed: checkpointed.clone(),
        };
        let job_id = job.id.clone();
        let input_kind = job.input_kind;
        let options = job.options.clone();
        let input = input.to_path_buf();
        let known_cameras = known_cameras.map(Path::to_path_buf);
        let work = work_dir.to_path_buf();
        let models_dir = self.config.models_dir.clone();
        let limits = self.config.limits.clone();
        let checkpoint_interval = self.config.checkpoint_interval;
        let result = tokio::task::spawn_blocking(move || {
            let mut progress = progress;
            let ctx = pipeline::StageContext {
                job_id: &job_id,
                input_kind,
                input: &input,
                options: &options,
                work_dir: &work,
                timings: &timings,
                limits: &limits,
                known_cameras: known_cameras.as_deref(),
                models_dir: &models_dir,
                checkpoint_interval,
            };
            pipeline::run_stage(stage, &ctx, &mut progress)
        })
        .await;
        let _ = reporter.await;
        let output = match result {
            Ok(Ok(output)) => output,
            Ok(Err(StageError::Stopped)) => return Err(Ended::Stopped),
            Ok(Err(err @ StageError::Input { .. })) => {
                return Err(Ended::Failed {
                    code: err.code(),
                    message: err.to_string(),
                });
            }
            Ok(Err(err @ StageError::Internal { .. })) => {
                let message = err.chain();
                tracing::error!(job_id = %job.id, stage = stage.as_str(), error = %message, "stage failed");
                return Err(Ended::Failed {
                    code: ErrorCode::Internal,
                    message: format!(
                        "the {} stage failed unexpectedly: {message}",
                        stage.as_str()
                    ),
                });
            }
            Err(join) => return Err(Ended::internal("running a stage", join)),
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
        let had_checkpoints = !stored.is_empty() || checkpointed.load(Ordering::Relaxed);
        if had_checkpoints && let Err(err) = self.artifacts.delete_prefix(&checkpoints).await {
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

#[derive(Debug)]
enum Ended {
    Stopped,
    Failed { code: ErrorCode, message: String },
}

impl Ended {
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

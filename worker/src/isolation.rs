//! Running a stage in a child process that can be stopped wherever it is.
//!
//! The worker writes a [`StageRequest`] as the first line of the child's stdin and reads
//! [`ChildMessage`] lines from its stdout; later stdin lines are [`ParentMessage`]s. The child
//! stops at its next check when asked; one that does not within the grace period (a loop in a
//! library that never checks) is killed with its process group. A crash, an abort or an
//! out-of-memory kill ends only the child: the worker reports it and claims the next job.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use autorecon_api::{ErrorCode, InputKind, JobOptions, Stage};
use autorecon_pipeline::{self as pipeline, Published, StageError, StageProgress, StageTiming};

/// Everything a stage run needs, as the child receives it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRequest {
    pub stage: Stage,
    pub job_id: String,
    pub input_kind: InputKind,
    pub input: PathBuf,
    pub options: JobOptions,
    pub work_dir: PathBuf,
    pub timings: Vec<StageTiming>,
    pub limits: pipeline::Limits,
    pub known_cameras: Option<PathBuf>,
    pub models_dir: PathBuf,
    pub checkpoint_interval: Duration,
    pub device: pipeline::DeviceReport,
}

impl StageRequest {
    /// Runs the stage in this process.
    pub fn run(
        &self,
        progress: &mut dyn StageProgress,
    ) -> Result<pipeline::StageOutput, StageError> {
        let ctx = pipeline::StageContext {
            job_id: &self.job_id,
            input_kind: self.input_kind,
            input: &self.input,
            options: &self.options,
            work_dir: &self.work_dir,
            timings: &self.timings,
            limits: &self.limits,
            known_cameras: self.known_cameras.as_deref(),
            models_dir: &self.models_dir,
            checkpoint_interval: self.checkpoint_interval,
            device: &self.device,
            hold_out_every: 0,
        };
        pipeline::run_stage(self.stage, &ctx, progress)
    }
}

/// A line from the child.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChildMessage {
    Progress {
        fraction: f64,
        message: String,
    },
    /// The files are complete; the child waits for [`ParentMessage::CheckpointStored`].
    Checkpoint {
        files: Vec<PathBuf>,
    },
    Done {
        published: Vec<Published>,
    },
    Failed(StageFailure),
}

/// How a stage that did not finish ended, as [`StageError`] without its source chain.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageFailure {
    Input { code: ErrorCode, message: String },
    Stopped,
    Internal { message: String },
}

impl From<&StageError> for StageFailure {
    fn from(err: &StageError) -> Self {
        match err {
            StageError::Input { code, message } => StageFailure::Input {
                code: *code,
                message: message.clone(),
            },
            StageError::Stopped => StageFailure::Stopped,
            StageError::Internal { .. } => StageFailure::Internal {
                message: err.chain(),
            },
        }
    }
}

impl From<StageFailure> for StageError {
    fn from(failure: StageFailure) -> Self {
        match failure {
            StageFailure::Input { code, message } => StageError::Input { code, message },
            StageFailure::Stopped => StageError::Stopped,
            StageFailure::Internal { message } => StageError::unexpected(message),
        }
    }
}

/// A line from the worker after the request.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParentMessage {
    Stop,
    CheckpointStored,
    CheckpointFailed { message: String },
}

#[derive(Debug, thiserror::Error)]
pub enum ChildError {
    #[error("cannot read the stage request")]
    Read(#[source] std::io::Error),
    #[error("the stage request is not valid")]
    Parse(#[source] serde_json::Error),
    #[error("cannot write to the worker")]
    Write(#[source] std::io::Error),
    #[error("cannot tie the stage process to its worker")]
    Tie(#[source] nix::Error),
    #[error("the worker that started this stage process is gone")]
    Orphaned,
}

/// Makes this process die with the worker that started it (Linux), so that a killed worker
/// leaves no stage running. The kernel ties the signal to the thread that spawned the child;
/// the worker spawns stages from its runtime's threads, which live as long as it does.
pub fn die_with_parent() -> Result<(), ChildError> {
    #[cfg(target_os = "linux")]
    {
        let parent = nix::unistd::getppid();
        nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGKILL)
            .map_err(ChildError::Tie)?;
        if nix::unistd::getppid() != parent {
            return Err(ChildError::Orphaned);
        }
    }
    Ok(())
}

/// Progress written at most this often; the last report of a stage is always written.
const PROGRESS_EVERY: Duration = Duration::from_millis(100);

struct ChildProgress<W: Write> {
    out: W,
    stop: Arc<AtomicBool>,
    replies: mpsc::Receiver<Result<(), String>>,
    last_sent: Option<Instant>,
    pending: Option<(f64, String)>,
}

impl<W: Write> ChildProgress<W> {
    fn send(&mut self, message: &ChildMessage) -> std::io::Result<()> {
        let mut line = serde_json::to_vec(message).map_err(std::io::Error::other)?;
        line.push(b'\n');
        self.out.write_all(&line)?;
        self.out.flush()
    }

    fn flush_progress(&mut self) -> std::io::Result<()> {
        if let Some((fraction, message)) = self.pending.take() {
            self.send(&ChildMessage::Progress { fraction, message })?;
            self.last_sent = Some(Instant::now());
        }
        Ok(())
    }
}

impl<W: Write> StageProgress for ChildProgress<W> {
    fn report(&mut self, fraction: f64, message: &str) {
        self.pending = Some((fraction, message.to_string()));
        if self.last_sent.is_none_or(|t| t.elapsed() >= PROGRESS_EVERY) {
            // A worker that stopped reading has gone; the stop flag ends the stage.
            if self.flush_progress().is_err() {
                self.stop.store(true, Ordering::Relaxed);
            }
        }
    }

    fn should_stop(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn checkpoint(&mut self, files: &[&Path]) -> Result<(), StageError> {
        let message = ChildMessage::Checkpoint {
            files: files.iter().map(|f| f.to_path_buf()).collect(),
        };
        self.flush_progress()
            .and_then(|()| self.send(&message))
            .map_err(|e| StageError::internal("asking the worker to store a checkpoint", e))?;
        match self.replies.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(message)) => Err(StageError::unexpected(format!(
                "storing the checkpoint: {message}"
            ))),
            Err(_) => Err(StageError::Stopped),
        }
    }
}

/// The child's side: reads the request from `input`, runs the stage, writes messages to
/// `output`. Stops when the worker says so or closes `input`.
pub fn serve_stage(
    mut input: impl BufRead + Send + 'static,
    output: impl Write,
) -> Result<(), ChildError> {
    let mut first = String::new();
    input.read_line(&mut first).map_err(ChildError::Read)?;
    let request: StageRequest = serde_json::from_str(&first).map_err(ChildError::Parse)?;
    let stop = Arc::new(AtomicBool::new(false));
    let (reply_tx, replies) = mpsc::channel();
    let stop_flag = stop.clone();
    std::thread::spawn(move || {
        for line in input.lines() {
            let Ok(line) = line else { break };
            match serde_json::from_str::<ParentMessage>(&line) {
                Ok(ParentMessage::Stop) => stop_flag.store(true, Ordering::Relaxed),
                Ok(ParentMessage::CheckpointStored) => {
                    let _ = reply_tx.send(Ok(()));
                }
                Ok(ParentMessage::CheckpointFailed { message }) => {
                    let _ = reply_tx.send(Err(message));
                }
                Err(err) => tracing::warn!(error = %err, "ignored a line from the worker"),
            }
        }
        stop_flag.store(true, Ordering::Relaxed);
    });
    let mut progress = ChildProgress {
        out: output,
        stop,
        replies,
        last_sent: None,
        pending: None,
    };
    let span =
        tracing::info_span!("stage", job_id = %request.job_id, stage = request.stage.as_str());
    let result = span.in_scope(|| request.run(&mut progress));
    let last = match &result {
        Ok(output) => ChildMessage::Done {
            published: output.published.clone(),
        },
        Err(err) => ChildMessage::Failed(err.into()),
    };
    progress
        .flush_progress()
        .and_then(|()| progress.send(&last))
        .map_err(ChildError::Write)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_cross_the_pipe_with_their_code_and_whole_message() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let internal = StageError::internal("reading cameras.json", io);
        let line = serde_json::to_string(&ChildMessage::Failed((&internal).into())).unwrap();
        let back: ChildMessage = serde_json::from_str(&line).unwrap();
        let ChildMessage::Failed(failure) = back else {
            panic!("{line}")
        };
        let err = StageError::from(failure);
        assert_eq!(err.code(), ErrorCode::Internal);
        assert_eq!(err.chain(), "reading cameras.json: no such file");

        let input = StageError::Input {
            code: ErrorCode::SfmFailed,
            message: "needs more texture".into(),
        };
        let line = serde_json::to_string(&ChildMessage::Failed((&input).into())).unwrap();
        let ChildMessage::Failed(failure) = serde_json::from_str(&line).unwrap() else {
            panic!("{line}")
        };
        let err = StageError::from(failure);
        assert_eq!(err.code(), ErrorCode::SfmFailed);
        assert_eq!(err.to_string(), "needs more texture");
    }

    #[test]
    fn a_bad_request_is_an_error_not_a_panic() {
        let out: Vec<u8> = Vec::new();
        let err = serve_stage(std::io::Cursor::new(b"{\"stage\": 5}\n".to_vec()), out)
            .expect_err("not a request");
        assert!(matches!(err, ChildError::Parse(_)), "{err}");
    }

    #[test]
    fn the_child_answers_a_stage_that_cannot_run_with_its_failure() {
        let dir = tempfile::tempdir().unwrap();
        let request = StageRequest {
            stage: Stage::Decompose,
            job_id: "j".into(),
            input_kind: InputKind::Video,
            input: dir.path().join("input.mp4"),
            options: JobOptions::default(),
            work_dir: dir.path().to_path_buf(),
            timings: Vec::new(),
            limits: pipeline::Limits::default(),
            known_cameras: None,
            models_dir: dir.path().join("models"),
            checkpoint_interval: Duration::from_secs(60),
            device: pipeline::DeviceReport::cpu(),
        };
        let mut input = serde_json::to_vec(&request).unwrap();
        input.push(b'\n');
        let mut out: Vec<u8> = Vec::new();
        serve_stage(std::io::Cursor::new(input), &mut out).expect("an answer");
        let text = String::from_utf8(out).unwrap();
        let last = text.lines().last().expect("a line");
        let Ok(ChildMessage::Failed(failure)) = serde_json::from_str::<ChildMessage>(last) else {
            panic!("{text}")
        };
        let err = StageError::from(failure);
        assert!(
            err.chain().contains(&dir.path().display().to_string()),
            "{}",
            err.chain()
        );
    }
}

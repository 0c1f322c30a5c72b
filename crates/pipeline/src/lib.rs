//! The stage graph: which stages exist, what each reads and writes, how much of a job's
//! time each takes, and how to run one on local folders with progress and cancellation.
//!
//! Everything here is blocking and works on the local filesystem; the worker moves stage
//! folders to and from the artifact store and runs stages off the async runtime.
//!
//! A job's work directory holds one folder per stage (`ingest/`, `package/`, ...), each
//! complete on its own: a stage reads only the folder of the stage before it.

pub mod asset;
pub mod decompose;
pub mod features;
pub mod files;
pub mod ingest;
pub mod models;
mod package;
pub mod reconstruct;
pub mod sfm;
pub mod visibility;

use std::path::{Path, PathBuf};
use std::time::Duration;

use autorecon_api::{ErrorCode, InputKind, JobOptions, Stage};
use serde::{Deserialize, Serialize};

pub use autorecon_neus_gpu::{AdapterInfo, Compute, DeviceChoice, DeviceReport};
pub use files::{REPORT_FILE, link_or_copy};
pub use package::{MASKS_ZIP, StageTiming};

/// The stages of a job, in order.
pub const STAGES: &[Stage] = &[
    Stage::Ingest,
    Stage::Sfm,
    Stage::Features,
    Stage::Decompose,
    Stage::Reconstruct,
    Stage::Extract,
    Stage::Package,
];

/// Expected share of a job's wall time per stage, for the job's overall progress (from
/// `autorecon bench` and the dev scenes with the `preview` preset on a 2-core CPU: training
/// is about seven tenths of a job).
pub fn stage_weight(stage: Stage) -> f64 {
    match stage {
        Stage::Ingest => 0.02,
        Stage::Sfm => 0.15,
        Stage::Features => 0.02,
        Stage::Decompose => 0.02,
        Stage::Reconstruct => 0.70,
        Stage::Extract => 0.07,
        Stage::Package => 0.02,
    }
}

/// Progress of the whole job when `stage` is `fraction` done.
pub fn job_progress(stage: Stage, fraction: f64) -> f64 {
    let total: f64 = STAGES.iter().map(|s| stage_weight(*s)).sum();
    let before: f64 = STAGES
        .iter()
        .take_while(|s| **s != stage)
        .map(|s| stage_weight(*s))
        .sum();
    ((before + stage_weight(stage) * fraction.clamp(0.0, 1.0)) / total).clamp(0.0, 1.0)
}

/// The stage whose folder `stage` reads, if any.
pub fn previous_stage(stage: Stage) -> Option<Stage> {
    let i = STAGES.iter().position(|s| *s == stage)?;
    i.checked_sub(1).map(|j| STAGES[j])
}

/// Where a stage reports progress and learns that it should stop.
pub trait StageProgress {
    /// `fraction` of this stage is done; `message` is short and human-readable.
    fn report(&mut self, fraction: f64, message: &str);
    /// True once the job was canceled or the worker must stop.
    fn should_stop(&self) -> bool;
    /// The stage wrote `files` (complete, in `StageContext::checkpoint_dir`), from which a rerun
    /// of the stage resumes; a worker keeps a copy where another worker taking the job over
    /// finds it. Nothing to do when running locally.
    fn checkpoint(&mut self, files: &[&Path]) -> Result<(), StageError> {
        let _ = files;
        Ok(())
    }
}

/// Reports `[from, to]` of the inner progress as this stage's 0–1.
pub(crate) struct Rescaled<'a> {
    pub inner: &'a mut dyn StageProgress,
    pub from: f64,
    pub to: f64,
}

impl StageProgress for Rescaled<'_> {
    fn report(&mut self, fraction: f64, message: &str) {
        let f = (fraction - self.from) / (self.to - self.from).max(1e-9);
        self.inner.report(f.clamp(0.0, 1.0), message);
    }

    fn should_stop(&self) -> bool {
        self.inner.should_stop()
    }

    fn checkpoint(&mut self, files: &[&Path]) -> Result<(), StageError> {
        self.inner.checkpoint(files)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The input cannot give a result; the message tells a person what to do.
    #[error("{message}")]
    Input { code: ErrorCode, message: String },
    #[error("stage stopped before it finished")]
    Stopped,
    /// A fault of ours or of the machine, not of the input.
    #[error("{context}")]
    Internal {
        context: String,
        #[source]
        source: Option<Box<dyn std::error::Error + Send + Sync>>,
    },
}

impl StageError {
    pub fn code(&self) -> ErrorCode {
        match self {
            StageError::Input { code, .. } => *code,
            StageError::Stopped | StageError::Internal { .. } => ErrorCode::Internal,
        }
    }

    /// An internal error: `context` says what was being done, `source` what went wrong.
    pub fn internal(
        context: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        StageError::Internal {
            context: context.into(),
            source: Some(source.into()),
        }
    }

    /// An internal error with no underlying error.
    pub fn unexpected(context: impl Into<String>) -> Self {
        StageError::Internal {
            context: context.into(),
            source: None,
        }
    }

    /// The message with every source after it (`context: source: ...`); a source whose
    /// message its parent's already ends with is not repeated.
    pub fn chain(&self) -> String {
        let mut text = self.to_string();
        let mut source = std::error::Error::source(self);
        while let Some(err) = source {
            let message = err.to_string();
            if !text.ends_with(&message) {
                text.push_str(": ");
                text.push_str(&message);
            }
            source = err.source();
        }
        text
    }
}

impl From<std::io::Error> for StageError {
    fn from(err: std::io::Error) -> Self {
        StageError::internal("i/o error", err)
    }
}

/// What a stage run needs.
pub struct StageContext<'a> {
    pub job_id: &'a str,
    pub input_kind: InputKind,
    /// The uploaded video or zip, on local disk.
    pub input: &'a Path,
    pub options: &'a JobOptions,
    /// The job's work directory: stage folders live in `work_dir/<stage>/`.
    pub work_dir: &'a Path,
    /// Per-stage wall times of the stages already done, for the report.
    pub timings: &'a [StageTiming],
    pub limits: &'a Limits,
    /// Known cameras uploaded with the job (`cameras.json` of the source video), if any.
    pub known_cameras: Option<&'a Path>,
    /// Model weights (a missing folder means none: weight-free paths are used).
    pub models_dir: &'a Path,
    /// Wall time between a long stage's checkpoints.
    pub checkpoint_interval: Duration,
    /// The device the worker asked for and opened, recorded in the reconstruct report.
    pub device: &'a DeviceReport,
    /// For measuring (`autorecon eval`): every n-th frame is left out of the texture
    /// ([`asset::ExportOptions::hold_out_every`]); 0 for jobs.
    pub hold_out_every: usize,
}

impl StageContext<'_> {
    pub fn stage_dir(&self, stage: Stage) -> PathBuf {
        stage_dir(self.work_dir, stage)
    }

    /// Where a stage keeps the checkpoints it resumes from: outside its folder, which a
    /// rerun wipes.
    pub fn checkpoint_dir(&self) -> PathBuf {
        checkpoint_dir(self.work_dir)
    }
}

/// Wall time between checkpoints of a long stage unless the worker says otherwise.
pub const DEFAULT_CHECKPOINT_INTERVAL: Duration = Duration::from_secs(120);

/// See [`StageContext::checkpoint_dir`].
pub fn checkpoint_dir(work_dir: &Path) -> PathBuf {
    work_dir.join("checkpoints")
}

pub fn stage_dir(work_dir: &Path, stage: Stage) -> PathBuf {
    work_dir.join(stage.as_str())
}

/// Bounds on the work one job may cause.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Limits {
    /// Time limit of each external tool call.
    pub tool_timeout: Duration,
    /// Longest video accepted, in seconds.
    pub max_duration_s: f64,
    /// Largest frame side accepted, in pixels.
    pub max_side: u32,
    /// Pixels of a working-resolution frame.
    pub working_pixels: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            tool_timeout: Duration::from_secs(600),
            max_duration_s: 900.0,
            max_side: 7680,
            working_pixels: 720_000,
        }
    }
}

/// A stage output published as a job artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Published {
    /// Artifact name, e.g. `frames/000.png`.
    pub name: String,
    /// Path relative to the stage folder.
    pub file: String,
    pub content_type: String,
}

#[derive(Debug, Clone, Default)]
pub struct StageOutput {
    pub published: Vec<Published>,
}

/// Runs one stage; its outputs are in `ctx.stage_dir(stage)` when it returns Ok. On error the
/// stage folder may hold partial files and must be discarded.
pub fn run_stage(
    stage: Stage,
    ctx: &StageContext<'_>,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let dir = ctx.stage_dir(stage);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::create_dir_all(&dir)?;
    match stage {
        Stage::Ingest => ingest::run(ctx, &dir, progress),
        Stage::Sfm => sfm::run(ctx, &dir, progress),
        Stage::Features => features::run(ctx, &dir, progress),
        Stage::Decompose => decompose::run(ctx, &dir, progress),
        Stage::Reconstruct => reconstruct::run_train_stage(ctx, &dir, progress),
        Stage::Extract => reconstruct::run_extract_stage(ctx, &dir, progress),
        Stage::Package => package::run(ctx, &dir, progress),
    }
}

/// Content type by file name.
pub fn content_type_for(name: &str) -> &'static str {
    let ext = name.rsplit('.').next().unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "json" => "application/json",
        "ply" => "application/x-ply",
        "obj" => "model/obj",
        "glb" => "model/gltf-binary",
        "usdz" => "model/vnd.usdz+zip",
        "mtl" => "model/mtl",
        "zip" => "application/zip",
        "mp4" => "video/mp4",
        "log" | "txt" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_is_monotonic_and_ends_at_one() {
        let mut last = 0.0;
        for stage in STAGES {
            for f in [0.0, 0.5, 1.0] {
                let p = job_progress(*stage, f);
                assert!(p >= last, "{p} after {last}");
                last = p;
            }
        }
        assert!((last - 1.0).abs() < 1e-12);
        assert_eq!(previous_stage(Stage::Ingest), None);
        assert_eq!(previous_stage(Stage::Sfm), Some(Stage::Ingest));
        assert_eq!(previous_stage(Stage::Features), Some(Stage::Sfm));
        assert_eq!(previous_stage(Stage::Decompose), Some(Stage::Features));
        assert_eq!(previous_stage(Stage::Reconstruct), Some(Stage::Decompose));
        assert_eq!(previous_stage(Stage::Extract), Some(Stage::Reconstruct));
        assert_eq!(previous_stage(Stage::Package), Some(Stage::Extract));
    }

    #[test]
    fn an_internal_error_keeps_its_source_and_says_it_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let err = StageError::internal("reading cameras.json", io);
        assert_eq!(err.code(), ErrorCode::Internal);
        assert_eq!(err.to_string(), "reading cameras.json");
        let source = std::error::Error::source(&err).expect("a source");
        assert_eq!(source.to_string(), "no such file");
        assert_eq!(err.chain(), "reading cameras.json: no such file");
        assert_eq!(
            StageError::unexpected("no stage before it").chain(),
            "no stage before it"
        );
    }
}

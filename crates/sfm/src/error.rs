//! What can go wrong in the SfM stage.

/// An SfM failure. `Failed` is the user-facing "the capture could not be reconstructed"
/// (job code `sfm_failed`); the others are environment, input or tool problems.
#[derive(Debug, thiserror::Error)]
pub enum SfmError {
    #[error("colmap not found on PATH: install the debian package colmap")]
    ColmapMissing,
    #[error("found {found} frames, need at least {needed}")]
    TooFewFrames { found: usize, needed: usize },
    #[error("{message}")]
    Failed {
        registered: usize,
        total: usize,
        message: String,
    },
    #[error("colmap {step} did not finish within {seconds} s")]
    Timeout { step: String, seconds: u64 },
    #[error("canceled")]
    Canceled,
    #[error("colmap {step} failed: {message}")]
    Tool { step: String, message: String },
    /// A COLMAP step ran and exited with an error; its whole output is in `logs/<step>.log`.
    #[error("colmap {step} exited with {status} (its log: logs/{step}.log)")]
    Exited {
        step: String,
        status: String,
        /// The last lines it wrote, for telling its failures apart (not for messages).
        log_tail: Vec<String>,
    },
    #[error("invalid input: {0}")]
    Input(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("corrupt COLMAP model: {0}")]
    Model(String),
}

impl SfmError {
    /// The job error code this maps to.
    pub fn code(&self) -> &'static str {
        match self {
            SfmError::Failed { .. } | SfmError::TooFewFrames { .. } | SfmError::Exited { .. } => {
                "sfm_failed"
            }
            SfmError::Canceled => "canceled",
            SfmError::Timeout { .. } => "timed_out",
            SfmError::Input(_) => "invalid_input",
            _ => "internal",
        }
    }
}

pub(crate) fn io_at(path: &std::path::Path, err: std::io::Error) -> SfmError {
    SfmError::Io(std::io::Error::new(
        err.kind(),
        format!("{}: {err}", path.display()),
    ))
}

//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong building, running, training, saving or loading a segmenter.
#[derive(Debug, thiserror::Error)]
pub enum SegmenterError {
    /// The configuration is inconsistent (for example `model_dim` not divisible by `heads`).
    #[error("invalid segmenter config: {0}")]
    Config(String),
    /// Input arrays do not have the sizes the model expects.
    #[error("invalid input: {0}")]
    Input(String),
    /// A checkpoint was made for another feature dimension.
    #[error("checkpoint {path} has input dimension {found}, expected {expected}")]
    CheckpointInputDim {
        path: PathBuf,
        expected: usize,
        found: usize,
    },
    /// A checkpoint file is not a valid segmenter checkpoint.
    #[error("invalid checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    /// Reading or writing a file failed.
    #[error("cannot access {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// None of the training samples has a labelled point.
    #[error("no training sample has a labelled point")]
    NoLabels,
    /// The training loss stopped being finite.
    #[error("training diverged at epoch {epoch} (loss {loss})")]
    Diverged { epoch: usize, loss: f64 },
    /// An error from candle.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
}

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum NeusError {
    #[error("no views to train on")]
    NoViews,
    #[error("bad image: {0}")]
    BadImage(String),
    #[error("no view sees the region to reconstruct")]
    RegionNotSeen,
    #[error("reconstruction diverged: {0}")]
    Diverged(String),
    /// A checkpoint's or a trained model's file cannot be used.
    #[error("checkpoint {}: {source}", path.display())]
    Checkpoint {
        path: PathBuf,
        #[source]
        source: CheckpointError,
    },
    /// Reading, writing or renaming a file failed.
    #[error("cannot access {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Why a checkpoint's file cannot be used.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// The metadata (`<name>.json`) does not parse or cannot be written.
    #[error("metadata: {0}")]
    Metadata(#[from] serde_json::Error),
    /// The weights or the optimiser's moments cannot be read or written.
    #[error("tensors: {0}")]
    Tensors(#[from] candle_core::Error),
    /// The checkpoint was written with other settings or for another domain.
    #[error("written with other settings")]
    OtherSettings,
}

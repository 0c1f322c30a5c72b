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
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("io: {0}")]
    Io(String),
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

//! Point-cloud segmentation transformer on candle.
//!
//! Each SfM point carries a feature vector (dimension `input_dim`) and a 3D position; a scene
//! also has a global prototype feature of the salient object. The prototype is the CLS token
//! (token 0), the points are the other tokens. A shared linear layer maps features and the
//! prototype to `model_dim`, a sine/cosine encoding of the normalised positions is projected
//! and added to the point tokens, and pre-LayerNorm transformer blocks with linear attention
//! (feature map `elu(x) + 1`, O(N) in the number of points) mix them. After a final
//! LayerNorm the logit of point `i` is `<token_i, cls> / sqrt(model_dim)` and its foreground
//! probability is the sigmoid of that; [`FOREGROUND_THRESHOLD`] splits it into labels.
//!
//! Positions are normalised inside the crate ([`normalise_positions`]): centred at the
//! per-axis median and divided by the 90th percentile distance to that centre, so callers pass
//! raw SfM coordinates in any frame and scale. Where the configuration asks for it, features
//! and prototype are standardised with the scene's own statistics ([`standardise_features`]).
//!
//! Checkpoints are one safetensors file whose metadata holds the configuration as JSON
//! (see [`Segmenter::save`]).

mod checkpoint;
mod config;
mod error;
mod fused;
mod model;
mod positions;
mod standardise;
mod train;

#[cfg(test)]
mod tests;

pub use candle_core::{DType, Device};
pub use config::SegmenterConfig;
pub use error::SegmenterError;
pub use model::{FOREGROUND_THRESHOLD, Segmenter, foreground_labels};
pub use positions::normalise_positions;
pub use standardise::standardise_features;
pub use train::{Augmentation, TrainConfig, TrainProgress, TrainingSample, train};

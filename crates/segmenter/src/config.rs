//! Model configuration.

use serde::{Deserialize, Serialize};

use crate::SegmenterError;

/// Architecture of the segmentation transformer. Stored in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmenterConfig {
    /// Dimension of the per-point features and of the prototype (48 for the colour backend,
    /// 384 for DINOv2 ViT-S/14 keys).
    pub input_dim: usize,
    /// Token dimension.
    pub model_dim: usize,
    /// Attention heads; `model_dim` must be a multiple of it.
    pub heads: usize,
    /// Transformer blocks.
    pub blocks: usize,
    /// Hidden width of each block's MLP as a multiple of `model_dim`.
    pub mlp_ratio: usize,
    /// Frequencies of the positional encoding per axis: `pi/2 * 2^k` for `k < pe_frequencies`,
    /// each giving a sine and a cosine.
    pub pe_frequencies: usize,
    /// Epsilon of every LayerNorm.
    pub layer_norm_eps: f64,
    /// Added to the linear attention's normaliser.
    pub attention_eps: f64,
    /// Standardise each feature dimension over the scene's points (zero mean, unit deviation)
    /// before the network, the prototype with the same statistics, so that the network sees
    /// how a point differs from the rest of its scene rather than absolute colours. Off by
    /// default: on the colour backend it generalised worse from generated scenes (see
    /// `models/README.md`). Absent in checkpoints written before it existed, which read as off.
    #[serde(default)]
    pub standardise_features: bool,
}

impl SegmenterConfig {
    /// The default architecture (96 wide, 6 heads, 2 blocks, MLP x4) for `input_dim` features.
    pub fn new(input_dim: usize) -> Self {
        Self {
            input_dim,
            model_dim: 96,
            heads: 6,
            blocks: 2,
            mlp_ratio: 4,
            pe_frequencies: 6,
            layer_norm_eps: 1e-5,
            attention_eps: 1e-6,
            standardise_features: false,
        }
    }

    /// Width of the positional encoding before its projection: the normalised position itself
    /// plus a sine and a cosine per axis and frequency.
    pub fn pe_dim(&self) -> usize {
        3 + 6 * self.pe_frequencies
    }

    /// Checks that the sizes fit together.
    pub fn validate(&self) -> Result<(), SegmenterError> {
        let fail = |m: &str| Err(SegmenterError::Config(m.to_string()));
        if self.input_dim == 0 {
            return fail("input_dim must be positive");
        }
        if self.model_dim == 0 || self.heads == 0 || self.mlp_ratio == 0 {
            return fail("model_dim, heads and mlp_ratio must be positive");
        }
        if !self.model_dim.is_multiple_of(self.heads) {
            return fail("model_dim must be a multiple of heads");
        }
        if self.pe_frequencies > 24 {
            return fail("pe_frequencies must be at most 24");
        }
        if !(self.layer_norm_eps > 0.0 && self.attention_eps > 0.0) {
            return fail("layer_norm_eps and attention_eps must be positive");
        }
        Ok(())
    }
}

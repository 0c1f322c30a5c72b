//! Checkpoints built into the binary, so that a fresh install works offline.
//!
//! `models/segmenter-color.safetensors` at the repository root is the segmentation
//! transformer trained on NCut pseudo-labels of generated scenes with the colour backend
//! (recipe: `models/README.md`); the build embeds it when it is there.

#[cfg(builtin_segmenter_color)]
const SEGMENTER_COLOR: Option<&[u8]> = Some(include_bytes!(env!("AUTORECON_SEGMENTER_COLOR")));
#[cfg(not(builtin_segmenter_color))]
const SEGMENTER_COLOR: Option<&[u8]> = None;

/// The built-in segmenter checkpoint for a feature backend, if there is one.
pub fn builtin_segmenter(backend: &str) -> Option<&'static [u8]> {
    match backend {
        "color" => SEGMENTER_COLOR,
        _ => None,
    }
}

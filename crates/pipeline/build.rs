//! Embeds the shipped segmenter checkpoint when the repository has one.

use std::path::Path;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(builtin_segmenter_color)");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    println!("cargo::rerun-if-changed={}", models.display());
    let checkpoint = models.join("segmenter-color.safetensors");
    if checkpoint.is_file() {
        println!("cargo::rustc-cfg=builtin_segmenter_color");
        println!(
            "cargo::rustc-env=AUTORECON_SEGMENTER_COLOR={}",
            checkpoint
                .canonicalize()
                .expect("checkpoint path")
                .display()
        );
    } else {
        println!(
            "cargo::warning=no {}: this build has no built-in segmentation transformer",
            checkpoint.display()
        );
    }
}

//! `autorecon models`: the DINOv2 weights the `dinov2` feature backend loads.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, bail};
use futures::StreamExt;

/// Downloads the official ViT-S/14 checkpoint and converts it into `models_dir`.
pub async fn fetch(models_dir: &Path, url: &str) -> anyhow::Result<()> {
    std::fs::create_dir_all(models_dir)
        .with_context(|| format!("cannot create {}", models_dir.display()))?;
    let download = tempfile::Builder::new()
        .prefix(".dinov2-download-")
        .suffix(".safetensors")
        .tempfile_in(models_dir)?;
    let response = reqwest::get(url)
        .await
        .with_context(|| format!("cannot reach {url} (no network? download it elsewhere and use `autorecon models import FILE`)"))?;
    if !response.status().is_success() {
        bail!("{url} answered {}", response.status());
    }
    let total = response.content_length();
    let mut file = download.reopen()?;
    let mut stream = response.bytes_stream();
    let (mut done, mut shown) = (0u64, 0u64);
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.with_context(|| format!("download from {url} broke off"))?;
        file.write_all(&chunk)?;
        done += chunk.len() as u64;
        if done - shown >= 8 << 20 {
            shown = done;
            match total {
                Some(t) => eprintln!("downloaded {} of {} MiB", done >> 20, t >> 20),
                None => eprintln!("downloaded {} MiB", done >> 20),
            }
        }
    }
    file.flush()?;
    drop(file);
    let path = download.path().to_path_buf();
    let dir = models_dir.to_path_buf();
    tokio::task::spawn_blocking(move || import(&path, &dir)).await?
}

/// Converts a checkpoint (Hugging Face `facebook/dinov2-small` or official torch-hub
/// naming, safetensors) into `models_dir`.
pub fn import(src: &Path, models_dir: &Path) -> anyhow::Result<()> {
    if !src.is_file() {
        bail!("{} does not exist", src.display());
    }
    let dst = autorecon_dinov2::default_weights_path(models_dir);
    let naming = autorecon_dinov2::import_weights(src, &dst)
        .with_context(|| format!("cannot import {}", src.display()))?;
    println!(
        "imported {} ({naming:?} naming) to {}",
        src.display(),
        dst.display()
    );
    Ok(())
}

/// Which weights are present.
pub fn list(models_dir: &Path) -> anyhow::Result<()> {
    let dinov2 = autorecon_dinov2::default_weights_path(models_dir);
    let state = if !dinov2.is_file() {
        "absent (autorecon models fetch, or models import FILE)".to_string()
    } else {
        match autorecon_dinov2::check_weights(&dinov2) {
            Ok(()) => "ok".to_string(),
            Err(e) => format!("unusable: {e}"),
        }
    };
    println!("dinov2 {}: {state}", dinov2.display());
    for backend in ["color", "dinov2"] {
        let path = models_dir.join(format!("segmenter-{backend}.safetensors"));
        let state = if path.is_file() {
            "present"
        } else if autorecon_pipeline::models::builtin_segmenter(backend).is_some() {
            "built in"
        } else {
            "absent (decompose uses ncut)"
        };
        println!("segmenter for {backend} {}: {state}", path.display());
    }
    Ok(())
}

//! Commands that run pipeline pieces on local folders, without a server: `sfm`,
//! `decompose`, `reconstruct`, `eval --scene`, `synth`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};

use autorecon_geometry::CamerasFile;
use autorecon_media as media;
use autorecon_pipeline::decompose::{DecomposeOptions, MethodChoice};
use autorecon_pipeline::{StageError, StageProgress};

/// Prints progress to stderr: a line per change of a few percent, or per new step.
pub struct TerminalProgress {
    last_fraction: f64,
    last_message: String,
    started: Instant,
}

impl TerminalProgress {
    pub fn new() -> Self {
        Self {
            last_fraction: -1.0,
            last_message: String::new(),
            started: Instant::now(),
        }
    }
}

impl StageProgress for TerminalProgress {
    fn report(&mut self, fraction: f64, message: &str) {
        let step = message.split(':').next().unwrap_or(message).to_string();
        let new_step = !self.last_message.starts_with(&step);
        if new_step || fraction - self.last_fraction >= 0.05 || fraction >= 1.0 {
            eprintln!(
                "[{:>6.1}s] {:>5.1}%  {message}",
                self.started.elapsed().as_secs_f64(),
                fraction * 100.0
            );
            let _ = std::io::stderr().flush();
            self.last_fraction = fraction;
            self.last_message = message.to_string();
        }
    }

    fn should_stop(&self) -> bool {
        false
    }
}

impl media::Progress for TerminalProgress {
    fn report(&mut self, fraction: f32, message: &str) {
        StageProgress::report(self, f64::from(fraction), &format!("ingest: {message}"));
    }

    fn canceled(&self) -> bool {
        false
    }
}

pub(crate) fn is_video(path: &Path) -> bool {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    matches!(ext.as_str(), "mp4" | "mov" | "m4v" | "mkv" | "webm" | "avi")
}

/// Zips the images of a folder (stored, sorted by name) so that they go through the same
/// checks and frame selection as an uploaded zip.
pub(crate) fn zip_folder(dir: &Path, zip_path: &Path) -> anyhow::Result<()> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
        })
        .collect();
    names.sort();
    if names.is_empty() {
        bail!("{} holds no png or jpeg images", dir.display());
    }
    let file = std::fs::File::create(zip_path)?;
    let mut zip = zip::ZipWriter::new(file);
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for path in names {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        zip.start_file(name, options)?;
        std::io::copy(&mut std::fs::File::open(&path)?, &mut zip)?;
    }
    zip.finish()?;
    Ok(())
}

/// `autorecon sfm INPUT --out DIR [--cameras FILE]`.
pub fn sfm(
    input: &Path,
    out: &Path,
    cameras: Option<&Path>,
    max_frames: usize,
) -> anyhow::Result<()> {
    let known = cameras
        .map(|path| {
            CamerasFile::read(path).with_context(|| format!("--cameras {}", path.display()))
        })
        .transpose()?;
    media::check_tools().context("sfm decodes videos with ffmpeg")?;
    autorecon_sfm::check_colmap()?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let staging = tempfile::Builder::new()
        .prefix(".autorecon-ingest-")
        .tempdir_in(out)?;
    let ingest_dir = staging.path().join("ingest");
    let opts = media::IngestOptions {
        max_frames,
        ..Default::default()
    };
    let mut progress = TerminalProgress::new();
    if input.is_dir() {
        let zip_path = staging.path().join("frames.zip");
        zip_folder(input, &zip_path)?;
        media::ingest_images_zip(&zip_path, &ingest_dir, &opts, &mut progress)?;
    } else if is_video(input) {
        media::ingest_video(input, &ingest_dir, &opts, &mut progress)?;
    } else if input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("zip"))
    {
        media::ingest_images_zip(input, &ingest_dir, &opts, &mut progress)?;
    } else {
        bail!(
            "{} is neither a video (mp4, mov, mkv, webm, avi), a zip of images nor a folder",
            input.display()
        );
    }
    let report = autorecon_pipeline::sfm::run_on_ingest(
        &ingest_dir,
        known.as_ref(),
        out,
        &autorecon_sfm::SfmOptions::default(),
        &mut progress,
    )
    .map_err(stage_error)?;
    println!(
        "sfm: {}/{} frames registered, {} points, mean reprojection error {:.3} px, {:.1} s",
        report.frames_registered,
        report.frames_total,
        report.points,
        report.mean_reprojection_error,
        report.seconds
    );
    println!("wrote {}", out.display());
    Ok(())
}

/// `autorecon decompose SFM_DIR --out DIR [--method ncut] [--features auto|dinov2|color]`.
pub fn decompose(
    sfm_dir: &Path,
    out: &Path,
    method: &str,
    features: autorecon_api::FeatureBackend,
    models_dir: &Path,
) -> anyhow::Result<()> {
    let method: MethodChoice = method
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--method: {e}"))?;
    if !sfm_dir.join("sparse").is_dir() || !sfm_dir.join("points.ply").is_file() {
        bail!(
            "{} is not an sfm folder (no sparse/ model or points.ply): run `autorecon sfm` first",
            sfm_dir.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let options = DecomposeOptions {
        backend: features,
        method,
        models_dir: models_dir.to_path_buf(),
        ..DecomposeOptions::default()
    };
    let mut progress = TerminalProgress::new();
    let report =
        autorecon_pipeline::decompose::run_decompose(sfm_dir, out, &options, &mut progress)
            .map_err(stage_error)?;
    let h = report.box_half_extents;
    println!(
        "decompose ({}, {}): {} of {} points on the object ({} filtered), box {:.3} x {:.3} x {:.3}{}, {:.1} s",
        report.method,
        report.backend,
        report.points_foreground,
        report.points_total,
        report.points_filtered,
        2.0 * h[0],
        2.0 * h[1],
        2.0 * h[2],
        if report.ground_fallback {
            " (no ground plane found: camera up used)"
        } else {
            ""
        },
        report.seconds
    );
    println!("wrote {}", out.display());
    Ok(())
}

/// `autorecon eval --scene SCENE --result RESULT [--json FILE]`.
pub fn eval(scene: &Path, result: &Path, json: Option<&Path>) -> anyhow::Result<()> {
    let scores = autorecon_eval::score_result(scene, result).with_context(|| {
        format!(
            "cannot score {} against {}",
            result.display(),
            scene.display()
        )
    })?;
    print!(
        "{}{}",
        autorecon_eval::format_table(std::slice::from_ref(&scores)),
        autorecon_eval::format_export_table(std::slice::from_ref(&scores))
    );
    if !scores.missing.is_empty() {
        println!("missing from the result: {}", scores.missing.join(", "));
    }
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_vec_pretty(&scores)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// `WIDTHxHEIGHT`.
pub fn parse_size(size: &str) -> anyhow::Result<(u32, u32)> {
    size.split_once('x')
        .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
        .with_context(|| format!("--size must be WIDTHxHEIGHT, got {size:?}"))
}

/// `autorecon synth --out DIR [--seed N] [--frames N] [--size WxH] [--mesh FILE | --shape KIND]
/// [--dark-base] [--edge-views]`.
pub fn synth(out: &Path, spec: &autorecon_synth::SceneSpec) -> anyhow::Result<()> {
    let started = Instant::now();
    let summary = autorecon_synth::generate(spec, out)?;
    println!(
        "wrote {} frames of {}x{} to {} in {:.1} s ({} object triangles)",
        summary.frames,
        spec.width,
        spec.height,
        out.display(),
        started.elapsed().as_secs_f64(),
        summary.object_triangles
    );
    Ok(())
}

/// `autorecon synth --hard-set --out DIR [--only NAMES]`: every scene of
/// [`autorecon_synth::hard_scenes`] (or those `only` names) in a folder of `out` named after it.
pub fn synth_hard_set(out: &Path, only: &[String], video: bool) -> anyhow::Result<()> {
    let scenes = autorecon_synth::hard_scenes();
    if let Some(unknown) = only
        .iter()
        .find(|name| !scenes.iter().any(|(known, _)| known == name))
    {
        let known: Vec<&str> = scenes.iter().map(|(name, _)| *name).collect();
        bail!(
            "--only: no hard scene is named {unknown} (there are {})",
            known.join(", ")
        );
    }
    for (name, spec) in scenes {
        if !only.is_empty() && !only.iter().any(|o| o == name) {
            continue;
        }
        let spec = autorecon_synth::SceneSpec { video, ..spec };
        synth(&out.join(name), &spec).with_context(|| format!("cannot generate scene {name}"))?;
    }
    Ok(())
}

/// The preset's training settings with the fields of the JSON object in `path` put over
/// them, objects merged field by field.
fn train_config_over(
    preset: autorecon_api::Preset,
    path: &Path,
) -> anyhow::Result<autorecon_neus::TrainConfig> {
    fn merge(
        base: &mut serde_json::Value,
        over: serde_json::Value,
        at: &str,
    ) -> anyhow::Result<()> {
        match (base, over) {
            (serde_json::Value::Object(base), serde_json::Value::Object(over)) => {
                for (key, value) in over {
                    let Some(slot) = base.get_mut(&key) else {
                        bail!("--train-config: unknown setting {at}{key}");
                    };
                    merge(slot, value, &format!("{at}{key}."))?;
                }
            }
            (slot, value) => *slot = value,
        }
        Ok(())
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--train-config: cannot read {}", path.display()))?;
    let over: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("--train-config: {} is not JSON", path.display()))?;
    if !over.is_object() {
        bail!("--train-config: {} must hold a JSON object", path.display());
    }
    let mut config = serde_json::to_value(autorecon_pipeline::reconstruct::train_config(preset))?;
    merge(&mut config, over, "")?;
    serde_json::from_value(config).with_context(|| {
        format!(
            "--train-config: {} has a field of the wrong type",
            path.display()
        )
    })
}

/// `autorecon reconstruct`: NeuS on a decompose folder, then masks and meshes.
pub fn reconstruct(
    decompose_dir: &Path,
    out: &Path,
    preset: autorecon_api::Preset,
    iterations: Option<usize>,
    seed: u64,
    train_config: Option<&Path>,
) -> anyhow::Result<()> {
    let train_config = train_config
        .map(|path| train_config_over(preset, path))
        .transpose()?;
    if iterations == Some(0) {
        bail!("--iterations must be at least 1");
    }
    for name in ["cameras.json", "region.json", "box.json", "points.ply"] {
        if !decompose_dir.join(name).is_file() {
            bail!(
                "{} is not a decompose folder (no {name}): run `autorecon decompose` first",
                decompose_dir.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let options = autorecon_pipeline::reconstruct::ReconstructOptions {
        preset,
        iterations,
        seed,
        train_config,
        checkpoint_dir: Some(out.join("checkpoint")),
        compute: open_compute()?,
        ..Default::default()
    };
    let mut progress = TerminalProgress::new();
    let report = autorecon_pipeline::reconstruct::run_reconstruct(
        decompose_dir,
        out,
        &options,
        &mut progress,
    )
    .map_err(stage_error)?;
    let _ = std::fs::remove_dir(out.join("checkpoint"));
    println!(
        "reconstruct ({}): {} steps of {} rays, psnr {:.1}, {} masks, mesh {} vertices / {} faces; train {:.1} s, extract {:.1} s",
        report.preset,
        report.iterations,
        report.rays_per_batch,
        report.final_psnr,
        report.masks,
        report.mesh_vertices,
        report.mesh_faces,
        report.train_seconds,
        report.extract_seconds
    );
    Ok(())
}

/// `autorecon extract RECONSTRUCT_DIR --out DIR [--mask-refine-radius N] [--target-faces N]
/// [--texture-format F] [--hold-out-every N]`.
pub fn extract(
    reconstruct_dir: &Path,
    out: &Path,
    mask_refine_radius: Option<usize>,
    mesh_resolution: Option<usize>,
    export: &autorecon_pipeline::asset::ExportOptions,
) -> anyhow::Result<()> {
    let model = reconstruct_dir.join(autorecon_pipeline::reconstruct::MODEL_FILE);
    if !model.is_file() {
        bail!(
            "{} is not a reconstruct folder (no {}): run `autorecon reconstruct` first",
            reconstruct_dir.display(),
            autorecon_pipeline::reconstruct::MODEL_FILE
        );
    }
    let refinement = mask_refine_radius.map(|radius| autorecon_neus::MaskRefinement {
        radius,
        ..Default::default()
    });
    let mut progress = TerminalProgress::new();
    let report = autorecon_pipeline::reconstruct::run_extract(
        reconstruct_dir,
        out,
        refinement,
        mesh_resolution,
        export,
        &open_compute()?,
        &mut progress,
    )
    .map_err(stage_error)?;
    println!(
        "extract: {} masks, mesh {} vertices / {} faces in {:.1} s",
        report.masks, report.mesh_vertices, report.mesh_faces, report.extract_seconds
    );
    Ok(())
}

/// A stage's error for the command line: an input error as `code: message`, any other with
/// its sources.
fn stage_error(err: StageError) -> anyhow::Error {
    match err {
        StageError::Input { code, message } => anyhow::anyhow!("{}: {message}", code.as_str()),
        other => anyhow::Error::new(other),
    }
}

/// The device `AUTORECON_DEVICE` asks for (`auto` when unset), for the mesh's SDF grid.
fn open_compute() -> anyhow::Result<autorecon_pipeline::Compute> {
    let choice = autorecon_pipeline::DeviceChoice::from_env()?;
    autorecon_pipeline::Compute::select(choice)
        .with_context(|| format!("cannot open the device AUTORECON_DEVICE={choice} asks for"))
}

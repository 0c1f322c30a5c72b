//! `autorecon train-segmenter`: the segmentation transformer trained on NCut pseudo-labels
//! of generated scenes (paper §4.1), written as a checkpoint `decompose` can load.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use autorecon_decompose::{
    DecomposeParams, LABEL_FILTERED, Method, camera_normalized_positions, training_targets,
};
use autorecon_features::PointFeatures;
use autorecon_geometry::{BoxFile, CamerasFile, Plane, ply};
use autorecon_pipeline::decompose::decompose_with_features;
use autorecon_pipeline::features::point_features;
use autorecon_segmenter::{TrainConfig, TrainingSample};

use crate::science::{TerminalProgress, sfm};

/// Settings of one training run.
#[derive(Debug, Clone)]
pub struct TrainArgs {
    pub out: PathBuf,
    pub scenes: usize,
    pub seed: u64,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub epochs: usize,
    /// Where generated scenes and their sfm/decompose folders go (kept for inspection).
    pub work: PathBuf,
    /// Standardise features per scene before the network.
    pub standardise_features: bool,
}

pub fn train_segmenter(args: &TrainArgs) -> anyhow::Result<()> {
    if args.scenes == 0 {
        bail!("--scenes must be at least 1");
    }
    std::fs::create_dir_all(&args.work)
        .with_context(|| format!("cannot create {}", args.work.display()))?;
    let started = Instant::now();
    let mut samples = Vec::new();
    for k in 0..args.scenes {
        let seed = args.seed + k as u64;
        match scene_sample(args, seed) {
            Ok(sample) => {
                let pos = sample.targets.iter().filter(|&&t| t == 1).count();
                let neg = sample.targets.iter().filter(|&&t| t == 0).count();
                eprintln!(
                    "scene {seed}: {} points, {pos} positive, {neg} negative",
                    sample.targets.len()
                );
                samples.push(sample);
            }
            // A generated scene NCut cannot decompose teaches nothing: skip it, say so.
            Err(err) => eprintln!("scene {seed}: skipped: {err:#}"),
        }
    }
    if samples.is_empty() {
        bail!("no generated scene could be decomposed with ncut");
    }
    let dim = samples[0].prototype.len();
    let mut config = TrainConfig::new(dim);
    config.epochs = args.epochs;
    config.seed = args.seed;
    config.model.standardise_features = args.standardise_features;
    config.augmentation.rotate = false;
    config.augmentation.rotate_about_z = true;
    // Objects fill more or less of the view from capture to capture.
    config.augmentation.scale = (0.6, 1.6);
    eprintln!(
        "training on {} scenes ({} features) for {} epochs",
        samples.len(),
        dim,
        config.epochs
    );
    let model = autorecon_segmenter::train(&samples, &config, &mut |p| {
        if p.epoch == 1 || p.epoch % 10 == 0 || p.epoch == p.epochs {
            eprintln!(
                "epoch {}/{}: loss {:.4}, accuracy {:.3}, {:.0} s",
                p.epoch,
                p.epochs,
                p.loss,
                p.accuracy,
                p.elapsed.as_secs_f64()
            );
        }
    })?;
    if let Some(parent) = args.out.parent() {
        std::fs::create_dir_all(parent)?;
    }
    model
        .save(&args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!(
        "wrote {} ({} scenes, {:.0} s)",
        args.out.display(),
        samples.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One generated scene through sfm (known cameras), colour features and NCut, as a
/// training sample of its unfiltered points.
fn scene_sample(args: &TrainArgs, seed: u64) -> anyhow::Result<TrainingSample> {
    let dir = args.work.join(format!("scene-{seed:03}"));
    let scene = dir.join("scene");
    let sfm_dir = dir.join("sfm");
    let dec_dir = dir.join("decompose");
    if !scene.join("cameras.json").is_file() {
        let spec = autorecon_synth::SceneSpec {
            seed,
            frames: args.frames,
            width: args.width,
            height: args.height,
            video: false,
            // Floors of any hue, so that no colour reads as "ground" by itself.
            ground_hues: (0.0, 1.0),
            ..Default::default()
        };
        autorecon_synth::generate(&spec, &scene)?;
    }
    if !sfm_dir.join("points.ply").is_file() {
        sfm(
            &scene.join("images"),
            &sfm_dir,
            Some(&scene.join("cameras.json")),
            args.frames,
        )?;
    }
    let mut progress = TerminalProgress::new();
    let features = point_features(&sfm_dir, &autorecon_features::ColorBackend, &mut progress)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    decompose_with_features(
        &sfm_dir,
        &dec_dir,
        &features,
        Method::Ncut,
        &DecomposeParams::default(),
        &mut progress,
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    sample_from(&features, &dec_dir)
}

fn sample_from(features: &PointFeatures, dec_dir: &Path) -> anyhow::Result<TrainingSample> {
    let points_path = dec_dir.join("points.ply");
    let cloud = ply::read_points(&points_path)
        .with_context(|| format!("cannot read {}", points_path.display()))?;
    let (Some(ids), Some(state)) = (cloud.scalar("point_id"), cloud.scalar("state")) else {
        bail!("{} lacks point_id or state", points_path.display());
    };
    let region = BoxFile::read(&dec_dir.join(autorecon_pipeline::decompose::REGION_FILE))?.to_box();
    let tight_file = BoxFile::read(&dec_dir.join("box.json"))?;
    let ground = tight_file.ground_plane.and_then(Plane::from_coefficients);
    let cameras = CamerasFile::read(&dec_dir.join("cameras.json"))?.poses();
    let labels: Vec<u8> = state.iter().map(|&s| s as u8).collect();
    let targets_all = training_targets(
        &labels,
        &cloud.positions,
        &tight_file.to_box(),
        &region,
        ground.as_ref(),
    );
    let positions_all = camera_normalized_positions(&cloud.positions, &cameras);
    let dim = features.dim();
    let mut sample = TrainingSample {
        features: Vec::new(),
        positions: Vec::new(),
        prototype: features.prototype.clone(),
        targets: Vec::new(),
    };
    for (i, &id) in ids.iter().enumerate() {
        if labels[i] == LABEL_FILTERED {
            continue;
        }
        let Some(row) = features.get(id as u64) else {
            bail!("point {id} has no features");
        };
        debug_assert_eq!(row.len(), dim);
        sample.features.extend_from_slice(row);
        sample.positions.push(positions_all[i]);
        sample.targets.push(targets_all[i]);
    }
    Ok(sample)
}

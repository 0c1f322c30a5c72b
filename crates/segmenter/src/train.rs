//! Training on labelled scenes: class-balanced binary cross-entropy on the labelled points,
//! AdamW with warm-up and cosine decay, a random subset of points per scene and step, and
//! augmentation (random rotation in SO(3), scale jitter, point jitter, feature dropout).

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use crate::model::check_inputs;
use crate::{
    Segmenter, SegmenterConfig, SegmenterError, normalise_positions, standardise_features,
};

/// One labelled scene.
#[derive(Debug, Clone, Default)]
pub struct TrainingSample {
    /// `n x input_dim` row-major.
    pub features: Vec<f32>,
    /// Raw positions, normalised during training as at inference.
    pub positions: Vec<[f32; 3]>,
    /// The scene's prototype feature (`input_dim` values).
    pub prototype: Vec<f32>,
    /// 1 foreground, 0 background, -1 ignored.
    pub targets: Vec<i8>,
}

/// Random changes applied to each scene at each step.
#[derive(Debug, Clone, PartialEq)]
pub struct Augmentation {
    /// Rotate the normalised positions by a uniformly random rotation (SfM frames have no
    /// known up axis).
    pub rotate: bool,
    /// When `rotate` is off: turn the positions about +z by a uniformly random angle, for
    /// inputs whose up axis is known (positions in the cameras' frame).
    pub rotate_about_z: bool,
    /// Scale the normalised positions by a log-uniform factor in this range.
    pub scale: (f32, f32),
    /// Standard deviation of Gaussian noise added to each normalised position.
    pub jitter: f32,
    /// Probability of zeroing each feature value (the rest are scaled by `1 / (1 - p)`).
    pub feature_dropout: f32,
}

impl Default for Augmentation {
    fn default() -> Self {
        Self {
            rotate: true,
            rotate_about_z: false,
            scale: (0.8, 1.25),
            jitter: 0.01,
            feature_dropout: 0.1,
        }
    }
}

impl Augmentation {
    /// No augmentation at all.
    pub fn none() -> Self {
        Self {
            rotate: false,
            rotate_about_z: false,
            scale: (1.0, 1.0),
            jitter: 0.0,
            feature_dropout: 0.0,
        }
    }
}

/// How to train.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    pub model: SegmenterConfig,
    /// Passes over the scenes; each pass takes one step per scene, in random order.
    pub epochs: usize,
    /// Points drawn per scene and step (all of them when the scene has fewer).
    pub points_per_scene: usize,
    /// Peak learning rate.
    pub learning_rate: f64,
    pub weight_decay: f64,
    /// Fraction of the steps spent warming the learning rate up linearly; a cosine decay to
    /// 5 % of the peak follows.
    pub warmup_fraction: f64,
    /// Weight foreground and background equally (each half of the loss) instead of every
    /// labelled point equally.
    pub class_balanced: bool,
    pub augmentation: Augmentation,
    /// Seeds the weights, the point subsets and the augmentation.
    pub seed: u64,
    pub device: Device,
}

impl TrainConfig {
    /// Defaults for the default architecture on `input_dim` features, on the CPU.
    pub fn new(input_dim: usize) -> Self {
        Self {
            model: SegmenterConfig::new(input_dim),
            epochs: 40,
            points_per_scene: 2048,
            learning_rate: 2e-3,
            weight_decay: 0.01,
            warmup_fraction: 0.05,
            class_balanced: true,
            augmentation: Augmentation::default(),
            seed: 0,
            device: Device::Cpu,
        }
    }
}

/// Reported after each epoch.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainProgress {
    /// 1-based.
    pub epoch: usize,
    pub epochs: usize,
    /// Mean loss of the epoch's steps.
    pub loss: f64,
    /// Fraction of the epoch's sampled labelled points classified correctly (during training,
    /// with augmentation).
    pub accuracy: f64,
    pub elapsed: Duration,
}

struct Scene {
    features: Vec<f32>,
    positions: Vec<[f32; 3]>,
    prototype: Vec<f32>,
    targets: Vec<i8>,
}

/// Trains a segmenter from scratch on `samples`, calling `progress` after every epoch.
pub fn train(
    samples: &[TrainingSample],
    config: &TrainConfig,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<Segmenter, SegmenterError> {
    config.model.validate()?;
    check_train_config(config)?;
    let d = config.model.input_dim;
    let mut scenes = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        let n = s.positions.len();
        check_inputs(d, n, &s.features, &s.prototype)
            .map_err(|e| SegmenterError::Input(format!("sample {i}: {e}")))?;
        if s.targets.len() != n {
            return Err(SegmenterError::Input(format!(
                "sample {i}: {} targets for {n} points",
                s.targets.len()
            )));
        }
        if let Some(t) = s.targets.iter().find(|t| !(-1..=1).contains(*t)) {
            return Err(SegmenterError::Input(format!(
                "sample {i}: target {t} is not 1, 0 or -1"
            )));
        }
        if s.targets.iter().all(|&t| t < 0) {
            continue;
        }
        let (features, prototype) = if config.model.standardise_features {
            standardise_features(&s.features, &s.prototype, d)
        } else {
            (s.features.clone(), s.prototype.clone())
        };
        scenes.push(Scene {
            features,
            positions: normalise_positions(&s.positions)?,
            prototype,
            targets: s.targets.clone(),
        });
    }
    if scenes.is_empty() {
        return Err(SegmenterError::NoLabels);
    }

    let model = Segmenter::new(config.model.clone(), &config.device, config.seed)?;
    let mut optimizer = AdamW::new(
        model.varmap.all_vars(),
        ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: config.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rng = StdRng::seed_from_u64(config.seed ^ 0x5eed_5eed_5eed_5eed);
    let total_steps = config.epochs * scenes.len();
    let warmup = ((total_steps as f64 * config.warmup_fraction).ceil() as usize).max(1);
    let start = Instant::now();
    let mut step = 0;
    let mut order: Vec<usize> = (0..scenes.len()).collect();
    for epoch in 1..=config.epochs {
        order.shuffle(&mut rng);
        let (mut loss_sum, mut steps, mut correct, mut counted) = (0.0, 0usize, 0usize, 0usize);
        for &s in &order {
            optimizer.set_learning_rate(learning_rate(config, step, warmup, total_steps));
            step += 1;
            let batch = draw(&scenes[s], config, &mut rng);
            let (f, p, c) = model.tensors(&batch.features, &batch.positions, &batch.prototype)?;
            let logits = model.network.forward(&f, &p, &c)?.squeeze(0)?;
            let Some(loss) = segmentation_loss(&logits, &batch.targets, config.class_balanced)?
            else {
                continue;
            };
            optimizer.backward_step(&loss)?;
            loss_sum += loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            steps += 1;
            let logits: Vec<f32> = logits.to_dtype(DType::F32)?.to_vec1()?;
            for (x, &t) in logits.iter().zip(&batch.targets) {
                if t >= 0 {
                    counted += 1;
                    correct += usize::from((*x > 0.0) == (t == 1));
                }
            }
        }
        let loss = loss_sum / steps.max(1) as f64;
        if !loss.is_finite() {
            return Err(SegmenterError::Diverged { epoch, loss });
        }
        progress(TrainProgress {
            epoch,
            epochs: config.epochs,
            loss,
            accuracy: correct as f64 / counted.max(1) as f64,
            elapsed: start.elapsed(),
        });
    }
    Ok(model)
}

fn check_train_config(config: &TrainConfig) -> Result<(), SegmenterError> {
    let a = &config.augmentation;
    let fail = |m: &str| Err(SegmenterError::Config(m.to_string()));
    if config.points_per_scene == 0 {
        return fail("points_per_scene must be positive");
    }
    if !(config.learning_rate > 0.0 && config.weight_decay >= 0.0) {
        return fail("learning_rate must be positive and weight_decay non-negative");
    }
    if !(0.0..=1.0).contains(&config.warmup_fraction) {
        return fail("warmup_fraction must be in [0, 1]");
    }
    if !(a.scale.0 > 0.0 && a.scale.0 <= a.scale.1) {
        return fail("augmentation scale must be a positive range");
    }
    if !(a.jitter >= 0.0 && (0.0..1.0).contains(&a.feature_dropout)) {
        return fail("jitter must be non-negative and feature_dropout in [0, 1)");
    }
    Ok(())
}

fn learning_rate(config: &TrainConfig, step: usize, warmup: usize, total: usize) -> f64 {
    let peak = config.learning_rate;
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let t = (step - warmup) as f64 / (total - warmup).max(1) as f64;
    let floor = 0.05 * peak;
    floor + (peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// A random subset of a scene's points with augmentation applied.
fn draw(scene: &Scene, config: &TrainConfig, rng: &mut StdRng) -> Scene {
    let d = config.model.input_dim;
    let n = scene.positions.len();
    let m = config.points_per_scene.min(n);
    let indices = rand::seq::index::sample(rng, n, m).into_vec();
    let a = &config.augmentation;
    let rotation = if a.rotate {
        random_rotation(rng)
    } else if a.rotate_about_z {
        let (s, c) = rng.random_range(0.0..std::f32::consts::TAU).sin_cos();
        [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    } else {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    };
    let scale = if a.scale.0 < a.scale.1 {
        rng.random_range(a.scale.0.ln()..a.scale.1.ln()).exp()
    } else {
        a.scale.0
    };
    let keep = 1.0 / (1.0 - a.feature_dropout);
    let mut features = Vec::with_capacity(m * d);
    let mut positions = Vec::with_capacity(m);
    let mut targets = Vec::with_capacity(m);
    for &i in &indices {
        for &v in &scene.features[i * d..(i + 1) * d] {
            let dropped = a.feature_dropout > 0.0 && rng.random::<f32>() < a.feature_dropout;
            features.push(if dropped { 0.0 } else { v * keep });
        }
        let p = scene.positions[i];
        positions.push(std::array::from_fn(|r| {
            let rotated: f32 = (0..3).map(|c| rotation[r][c] * p[c]).sum();
            rotated * scale + a.jitter * gaussian(rng)
        }));
        targets.push(scene.targets[i]);
    }
    Scene {
        features,
        positions,
        prototype: scene.prototype.clone(),
        targets,
    }
}

/// Uniform over SO(3) (Shoemake's random unit quaternion).
fn random_rotation(rng: &mut StdRng) -> [[f32; 3]; 3] {
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let tau = std::f32::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (x, y, z, w) = (
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    );
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn gaussian(rng: &mut StdRng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Binary cross-entropy on the labelled points (`targets >= 0`) of `logits` (n,), summed with
/// weights that add up to one: equal per point, or with `class_balanced` half for each class
/// present. Ignored points are not selected, so they get no gradient. `None` when no point is
/// labelled.
pub(crate) fn segmentation_loss(
    logits: &Tensor,
    targets: &[i8],
    class_balanced: bool,
) -> candle_core::Result<Option<Tensor>> {
    let labelled: Vec<u32> = (0..targets.len() as u32)
        .filter(|&i| targets[i as usize] >= 0)
        .collect();
    if labelled.is_empty() {
        return Ok(None);
    }
    let positives = labelled
        .iter()
        .filter(|&&i| targets[i as usize] == 1)
        .count();
    let negatives = labelled.len() - positives;
    let (w_pos, w_neg) = if class_balanced && positives > 0 && negatives > 0 {
        (0.5 / positives as f64, 0.5 / negatives as f64)
    } else {
        let w = 1.0 / labelled.len() as f64;
        (w, w)
    };
    let y: Vec<f64> = labelled
        .iter()
        .map(|&i| f64::from(targets[i as usize]))
        .collect();
    let w: Vec<f64> = y
        .iter()
        .map(|&y| if y > 0.5 { w_pos } else { w_neg })
        .collect();
    let (device, dtype) = (logits.device(), logits.dtype());
    let count = labelled.len();
    let index = Tensor::from_vec(labelled, count, device)?;
    let x = logits.index_select(&index, 0)?;
    let y = Tensor::from_vec(y, count, device)?.to_dtype(dtype)?;
    let w = Tensor::from_vec(w, count, device)?.to_dtype(dtype)?;
    // Stable form: max(x, 0) - x y + log(1 + exp(-|x|)).
    let bce = ((x.relu()? - (&x * &y)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    Ok(Some((bce * w)?.sum_all()?))
}

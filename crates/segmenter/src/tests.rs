//! Unit tests of the model, its gradients, training and checkpoints.

use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::model::linear_attention;
use crate::train::segmentation_loss;
use crate::{
    Augmentation, Segmenter, SegmenterConfig, SegmenterError, TrainConfig, TrainingSample,
    foreground_labels, normalise_positions, standardise_features, train,
};

fn random_inputs(rng: &mut StdRng, n: usize, d: usize) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
    let features = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let positions = (0..n)
        .map(|_| std::array::from_fn(|_| rng.random_range(-3.0..3.0)))
        .collect();
    let prototype = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
    (features, positions, prototype)
}

fn tiny_config(input_dim: usize) -> SegmenterConfig {
    SegmenterConfig {
        model_dim: 8,
        heads: 2,
        blocks: 2,
        mlp_ratio: 2,
        pe_frequencies: 2,
        ..SegmenterConfig::new(input_dim)
    }
}

fn gaussian(rng: &mut StdRng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn unit(v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.into_iter().map(|x| x / norm).collect()
}

/// Foreground: about a quarter of the points, in a ball, with features near the scene's
/// object feature (the first axis, perturbed per scene), which is also its prototype.
/// Background: three feature clusters orthogonal to it, spread around the ball. The whole
/// scene is then moved and scaled at random.
fn toy_scene(rng: &mut StdRng, n: usize, d: usize) -> TrainingSample {
    let object = unit(
        (0..d)
            .map(|i| f32::from(u8::from(i == 0)) + 0.2 * gaussian(rng))
            .collect(),
    );
    let clutter: Vec<Vec<f32>> = (0..3)
        .map(|_| {
            let v: Vec<f32> = (0..d).map(|_| gaussian(rng)).collect();
            let along: f32 = v.iter().zip(&object).map(|(a, b)| a * b).sum();
            unit(v.iter().zip(&object).map(|(a, b)| a - along * b).collect())
        })
        .collect();
    let scale = 10f32.powf(rng.random_range(-1.0..1.0));
    let offset: [f32; 3] = std::array::from_fn(|_| rng.random_range(-20.0..20.0));
    let mut sample = TrainingSample {
        prototype: object.iter().map(|v| v + 0.05 * gaussian(rng)).collect(),
        ..TrainingSample::default()
    };
    for _ in 0..n {
        let foreground = rng.random::<f32>() < 0.25;
        let (centre, radius) = if foreground {
            (&object, 0.5)
        } else {
            (&clutter[rng.random_range(0..3)], 3.0)
        };
        let p: [f32; 3] = loop {
            let p: [f32; 3] = std::array::from_fn(|_| rng.random_range(-radius..radius));
            let r2: f32 = p.iter().map(|c| c * c).sum();
            if r2 <= radius * radius && (foreground || r2 > 0.6 * 0.6) {
                break p;
            }
        };
        sample
            .positions
            .push(std::array::from_fn(|c| p[c] * scale + offset[c]));
        sample
            .features
            .extend(centre.iter().map(|v| v + 0.1 * gaussian(rng)));
        sample.targets.push(i8::from(foreground));
    }
    sample
}

#[test]
fn output_shapes() {
    let mut rng = StdRng::seed_from_u64(1);
    let model = Segmenter::new(SegmenterConfig::new(5), &Device::Cpu, 0).unwrap();
    for n in [1, 7, 1000] {
        let (f, p, c) = random_inputs(&mut rng, n, 5);
        let probabilities = model.predict(&f, &p, &c).unwrap();
        assert_eq!(probabilities.len(), n);
        assert!(probabilities.iter().all(|p| (0.0..=1.0).contains(p)));
        assert_eq!(foreground_labels(&probabilities).len(), n);
    }
    assert!(model.predict(&[], &[], &[0.0; 5]).unwrap().is_empty());
}

#[test]
fn bad_inputs_are_refused() {
    let model = Segmenter::new(SegmenterConfig::new(4), &Device::Cpu, 0).unwrap();
    let positions = [[0.0f32; 3]; 2];
    for (features, prototype) in [
        (vec![0.0; 7], vec![0.0; 4]),
        (vec![0.0; 8], vec![0.0; 3]),
        (vec![f32::NAN; 8], vec![0.0; 4]),
    ] {
        let err = model
            .predict(&features, &positions, &prototype)
            .unwrap_err();
        assert!(matches!(err, SegmenterError::Input(_)), "{err}");
    }
    let bad = SegmenterConfig {
        heads: 5,
        ..SegmenterConfig::new(4)
    };
    assert!(matches!(
        Segmenter::new(bad, &Device::Cpu, 0),
        Err(SegmenterError::Config(_))
    ));
}

#[test]
fn permutation_equivariance() {
    let mut rng = StdRng::seed_from_u64(2);
    let n = 200;
    let model = Segmenter::new(SegmenterConfig::new(6), &Device::Cpu, 3).unwrap();
    let (f, p, c) = random_inputs(&mut rng, n, 6);
    let mut order: Vec<usize> = (0..n).collect();
    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
    let f2: Vec<f32> = order
        .iter()
        .flat_map(|&i| f[i * 6..(i + 1) * 6].to_vec())
        .collect();
    let p2: Vec<[f32; 3]> = order.iter().map(|&i| p[i]).collect();
    let a = model.predict(&f, &p, &c).unwrap();
    let b = model.predict(&f2, &p2, &c).unwrap();
    for (j, &i) in order.iter().enumerate() {
        assert!((a[i] - b[j]).abs() < 1e-5, "{} vs {}", a[i], b[j]);
    }
}

#[test]
fn predictions_ignore_frame_offset_and_scale() {
    let mut rng = StdRng::seed_from_u64(4);
    let model = Segmenter::new(SegmenterConfig::new(3), &Device::Cpu, 1).unwrap();
    let (f, p, c) = random_inputs(&mut rng, 300, 3);
    let moved: Vec<[f32; 3]> = p
        .iter()
        .map(|q| std::array::from_fn(|i| q[i] * 4.0 + [10.0, -7.0, 3.0][i]))
        .collect();
    let a = model.predict(&f, &p, &c).unwrap();
    let b = model.predict(&f, &moved, &c).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "{x} vs {y}");
    }
}

#[test]
fn standardised_features_have_zero_mean_and_unit_deviation() {
    let mut rng = StdRng::seed_from_u64(21);
    let (n, d) = (400, 5);
    let features: Vec<f32> = (0..n * d)
        .map(|i| 3.0 * (i % d) as f32 + (1.0 + (i % d) as f32) * gaussian(&mut rng))
        .collect();
    // The prototype is the first point: it must land where that point lands.
    let prototype = features[..d].to_vec();
    let (z, c) = standardise_features(&features, &prototype, d);
    assert_eq!(c, z[..d].to_vec());
    for k in 0..d {
        let column: Vec<f64> = z.chunks_exact(d).map(|r| f64::from(r[k])).collect();
        let mean = column.iter().sum::<f64>() / n as f64;
        let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 1e-5, "dimension {k}: mean {mean}");
        assert!((var - 1.0).abs() < 1e-4, "dimension {k}: variance {var}");
    }
    // A constant dimension stays finite.
    let flat = vec![0.5f32; 10];
    let (z, c) = standardise_features(&flat, &[0.5, 0.5], 2);
    assert!(z.iter().chain(&c).all(|v| *v == 0.0));
}

#[test]
fn standardised_predictions_ignore_shifts_and_scales_of_each_feature() {
    let mut rng = StdRng::seed_from_u64(22);
    let config = SegmenterConfig {
        standardise_features: true,
        ..SegmenterConfig::new(4)
    };
    let model = Segmenter::new(config, &Device::Cpu, 3).unwrap();
    let (f, p, c) = random_inputs(&mut rng, 200, 4);
    let gain = [2.0f32, 0.5, 3.0, 1.5];
    let shift = [0.3f32, -1.0, 2.0, 0.0];
    let change = |v: &[f32]| -> Vec<f32> {
        v.iter()
            .enumerate()
            .map(|(i, x)| x * gain[i % 4] + shift[i % 4])
            .collect()
    };
    let a = model.predict(&f, &p, &c).unwrap();
    let b = model.predict(&change(&f), &p, &change(&c)).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "{x} vs {y}");
    }
    // Without standardisation the same change moves the predictions.
    let model = Segmenter::new(SegmenterConfig::new(4), &Device::Cpu, 3).unwrap();
    let a = model.predict(&f, &p, &c).unwrap();
    let b = model.predict(&change(&f), &p, &change(&c)).unwrap();
    assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
}

#[test]
fn configurations_from_before_standardisation_read_as_unstandardised() {
    let mut json = serde_json::to_value(SegmenterConfig::new(48)).unwrap();
    json.as_object_mut().unwrap().remove("standardise_features");
    let config: SegmenterConfig = serde_json::from_value(json).unwrap();
    assert!(!config.standardise_features);
}

#[test]
fn fused_inference_matches_the_differentiable_forward() {
    let mut rng = StdRng::seed_from_u64(11);
    // 1500 tokens span several of the kernels' row tasks.
    let model = Segmenter::new(SegmenterConfig::new(12), &Device::Cpu, 3).unwrap();
    // Biases, gains and offsets start constant; give them values so that every term counts.
    for var in model.varmap().all_vars() {
        if let &[n] = var.dims() {
            let values: Vec<f32> = (0..n).map(|_| rng.random_range(0.5..1.5)).collect();
            var.set(&Tensor::from_vec(values, n, &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let (f, p, c) = random_inputs(&mut rng, 1500, 12);
    let positions = normalise_positions(&p).unwrap();
    let (f, p, c) = model.tensors(&f, &positions, &c).unwrap();
    let flat = |t: Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let reference = flat(model.network.forward(&f, &p, &c).unwrap());
    for _ in 0..2 {
        // Twice: the in-place kernels must leave weights and inputs as they were.
        let fused = flat(model.network.infer(&f, &p, &c).unwrap());
        assert_eq!(fused.len(), reference.len());
        for (a, b) in fused.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
        }
    }
}

#[test]
fn linear_attention_matches_naive_reference() {
    let mut rng = StdRng::seed_from_u64(5);
    let (t, heads, d) = (5, 2, 3);
    let c = heads * d;
    let draw = |rng: &mut StdRng| -> Vec<f64> {
        (0..t * c).map(|_| rng.random_range(-2.0..2.0)).collect()
    };
    let (q, k, v) = (draw(&mut rng), draw(&mut rng), draw(&mut rng));
    let tensor = |x: &[f64]| Tensor::from_slice(x, (1, t, c), &Device::Cpu).unwrap();
    let eps = 1e-6;
    let out: Vec<f64> = linear_attention(&tensor(&q), &tensor(&k), &tensor(&v), heads, eps)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let phi = |x: f64| if x > 0.0 { x + 1.0 } else { x.exp() };
    for h in 0..heads {
        for i in 0..t {
            let mut numerator = vec![0.0; d];
            let mut denominator = 0.0;
            for j in 0..t {
                let sim: f64 = (0..d)
                    .map(|e| phi(q[i * c + h * d + e]) * phi(k[j * c + h * d + e]))
                    .sum();
                denominator += sim;
                for e in 0..d {
                    numerator[e] += sim * v[j * c + h * d + e];
                }
            }
            for e in 0..d {
                let expected = numerator[e] / (denominator + eps);
                let got = out[i * c + h * d + e];
                assert!((expected - got).abs() < 1e-12, "{expected} vs {got}");
            }
        }
    }
}

fn loss_of(model: &Segmenter, sample: &TrainingSample) -> Tensor {
    let positions = normalise_positions(&sample.positions).unwrap();
    let (f, p, c) = model
        .tensors(&sample.features, &positions, &sample.prototype)
        .unwrap();
    let logits = model
        .network
        .forward(&f, &p, &c)
        .unwrap()
        .squeeze(0)
        .unwrap();
    segmentation_loss(&logits, &sample.targets, true)
        .unwrap()
        .unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

#[test]
fn gradients_match_finite_differences() {
    let mut rng = StdRng::seed_from_u64(6);
    let n = 9;
    let model = Segmenter::with_dtype(tiny_config(4), DType::F64, &Device::Cpu, 7).unwrap();
    let (features, positions, prototype) = random_inputs(&mut rng, n, 4);
    let sample = TrainingSample {
        features,
        positions,
        prototype,
        targets: vec![1, 0, -1, 1, 0, 0, -1, 1, 0],
    };
    let grads = loss_of(&model, &sample).backward().unwrap();
    let vars = model.varmap.data().lock().unwrap().clone();
    let checks = [
        ("input.weight", 5),
        ("position.weight", 11),
        ("blocks.0.attention.qkv.weight", 3),
        ("blocks.0.attention.qkv.weight", 70),
        ("blocks.1.mlp.fc1.bias", 2),
        ("blocks.1.attention.proj.weight", 9),
        ("blocks.0.norm1.gamma", 1),
        ("norm.beta", 4),
    ];
    let h = 1e-6;
    for (name, index) in checks {
        let var: &Var = &vars[name];
        let original: Vec<f64> = var.flatten_all().unwrap().to_vec1().unwrap();
        let set = |value: f64| {
            let mut values = original.clone();
            values[index] = value;
            let t = Tensor::from_vec(values, var.shape(), &Device::Cpu).unwrap();
            var.set(&t).unwrap();
        };
        set(original[index] + h);
        let plus = scalar(&loss_of(&model, &sample));
        set(original[index] - h);
        let minus = scalar(&loss_of(&model, &sample));
        set(original[index]);
        let numeric = (plus - minus) / (2.0 * h);
        let analytic: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let analytic = analytic[index];
        assert!(
            (analytic - numeric).abs() <= 1e-7 + 1e-4 * numeric.abs(),
            "{name}[{index}]: autograd {analytic}, finite differences {numeric}"
        );
        assert!(numeric.abs() > 1e-9, "{name}[{index}] has no gradient");
    }
}

#[test]
fn ignored_targets_get_no_gradient() {
    let values = [0.3f64, -1.2, 2.0, 0.1, -0.4, 5.0];
    let targets = [1i8, -1, 0, -1, 1, -1];
    let logits = Var::from_slice(&values, 6, &Device::Cpu).unwrap();
    let loss = segmentation_loss(logits.as_tensor(), &targets, true)
        .unwrap()
        .unwrap();
    let grad: Vec<f64> = loss
        .backward()
        .unwrap()
        .get(logits.as_tensor())
        .unwrap()
        .to_vec1()
        .unwrap();
    for (i, (&g, &t)) in grad.iter().zip(&targets).enumerate() {
        if t < 0 {
            assert_eq!(g, 0.0, "ignored point {i} got gradient {g}");
        } else {
            assert!(g.abs() > 1e-6, "labelled point {i} got no gradient");
        }
    }
    // Balanced: two positives and one negative each carry half of the loss.
    let sp = |x: f64| (1.0 + x.exp()).ln();
    let expected = 0.25 * (sp(-0.3) + sp(0.4)) + 0.5 * sp(2.0);
    assert!((scalar(&loss) - expected).abs() < 1e-12);
    assert!(
        segmentation_loss(logits.as_tensor(), &[-1; 6], true)
            .unwrap()
            .is_none()
    );
}

#[test]
fn training_separates_toy_scene() {
    let mut rng = StdRng::seed_from_u64(8);
    let d = 8;
    let samples: Vec<TrainingSample> = (0..4).map(|_| toy_scene(&mut rng, 400, d)).collect();
    let held_out = toy_scene(&mut rng, 1000, d);
    let config = TrainConfig {
        epochs: 15,
        points_per_scene: 256,
        seed: 3,
        ..TrainConfig::new(d)
    };
    let mut reports = Vec::new();
    let model = train(&samples, &config, &mut |p| reports.push(p)).unwrap();
    assert_eq!(reports.len(), 15);
    assert!(
        reports.last().unwrap().loss < reports[0].loss,
        "{reports:?}"
    );
    let labels = foreground_labels(
        &model
            .predict(&held_out.features, &held_out.positions, &held_out.prototype)
            .unwrap(),
    );
    let correct = labels
        .iter()
        .zip(&held_out.targets)
        .filter(|(l, t)| **l == (**t == 1))
        .count();
    let accuracy = correct as f64 / labels.len() as f64;
    assert!(accuracy > 0.95, "held-out accuracy {accuracy}, {reports:?}");
}

#[test]
fn training_is_reproducible() {
    let mut rng = StdRng::seed_from_u64(9);
    let samples: Vec<TrainingSample> = (0..2).map(|_| toy_scene(&mut rng, 100, 4)).collect();
    let config = TrainConfig {
        model: tiny_config(4),
        epochs: 2,
        points_per_scene: 64,
        ..TrainConfig::new(4)
    };
    let run = || {
        let model = train(&samples, &config, &mut |_| {}).unwrap();
        let s = &samples[0];
        model
            .predict(&s.features, &s.positions, &s.prototype)
            .unwrap()
    };
    assert_eq!(run(), run());
    let unlabelled = TrainingSample {
        targets: vec![-1; 100],
        ..samples[0].clone()
    };
    assert!(matches!(
        train(&[unlabelled], &config, &mut |_| {}),
        Err(SegmenterError::NoLabels)
    ));
    let no_augmentation = TrainConfig {
        augmentation: Augmentation::none(),
        ..config.clone()
    };
    train(&samples, &no_augmentation, &mut |_| {}).unwrap();
}

#[test]
fn checkpoint_round_trip() {
    let mut rng = StdRng::seed_from_u64(10);
    let model = Segmenter::new(SegmenterConfig::new(6), &Device::Cpu, 11).unwrap();
    let (f, p, c) = random_inputs(&mut rng, 50, 6);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("segmenter.safetensors");
    model.save(&path).unwrap();
    let loaded = Segmenter::load(&path, 6, &Device::Cpu).unwrap();
    assert_eq!(loaded.config(), model.config());
    assert_eq!(
        model.predict(&f, &p, &c).unwrap(),
        loaded.predict(&f, &p, &c).unwrap()
    );
}

#[test]
fn checkpoint_with_wrong_input_dim_is_refused() {
    let model = Segmenter::new(SegmenterConfig::new(48), &Device::Cpu, 0).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("colour.safetensors");
    model.save(&path).unwrap();
    let err = Segmenter::load(&path, 384, &Device::Cpu).unwrap_err();
    assert!(
        matches!(
            err,
            SegmenterError::CheckpointInputDim {
                expected: 384,
                found: 48,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("input dimension 48, expected 384"));
    std::fs::write(&path, b"not a checkpoint").unwrap();
    assert!(matches!(
        Segmenter::load(&path, 48, &Device::Cpu),
        Err(SegmenterError::Checkpoint { .. })
    ));
}

//! Each kernel against the CPU op it stands for, on random inputs, on whatever adapter
//! `AUTORECON_DEVICE=gpu` opens here (lavapipe on a machine without a GPU). Forward values
//! agree to f32 rounding; gradients summed in another order (atomics, chunked reductions)
//! to a relative 1e-4 of the largest value.

use std::sync::Arc;

use autorecon_neus::composite::{ForegroundSamples, composite_with};
use autorecon_neus::hashgrid::{HashGrid, HashGridConfig};
use autorecon_neus::ops::{linear, linear_relu};
use autorecon_neus::optim::Adam as CpuAdam;
use autorecon_neus_gpu::{
    Adam, AdamState, AdamStep, Compositor, Compute, DeviceChoice, Foreground, Gpu, HashEncoding,
    Mlp, SampleRows,
};
use candle_core::{Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn gpu() -> Arc<Gpu> {
    match Compute::select(DeviceChoice::Gpu) {
        Ok(Compute::Gpu(gpu)) => {
            eprintln!("adapter: {}", gpu.info());
            gpu
        }
        Ok(Compute::Cpu) => unreachable!("gpu never falls back to the cpu"),
        Err(e) => {
            panic!("no gpu adapter for the parity tests (scripts/setup.sh installs lavapipe): {e}")
        }
    }
}

fn random(rng: &mut StdRng, n: usize, low: f32, high: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(low..high)).collect()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Largest difference relative to the reference's largest magnitude (at least 1).
fn assert_close(what: &str, got: &[f32], want: &[f32], tolerance: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let (worst, at) = got
        .iter()
        .zip(want)
        .enumerate()
        .map(|(i, (g, w))| ((g - w).abs(), i))
        .fold((0f32, 0), |a, b| if b.0 > a.0 { b } else { a });
    assert!(
        worst <= tolerance * scale,
        "{what}: differs by {worst} at {at} ({} against {}), scale {scale}",
        got[at],
        want[at]
    );
    eprintln!("{what}: max difference {worst:.3e} (scale {scale:.3e})");
}

fn grid_config(smoothstep: bool) -> HashGridConfig {
    HashGridConfig {
        levels: 8,
        features_per_level: 2,
        log2_table_size: 12,
        base_resolution: 4,
        finest_resolution: 200,
        smoothstep,
    }
}

/// Both backward paths are checked: float atomics (where the adapter has them) with linear
/// weights, compare-and-swap with smoothstep ones.
#[test]
fn the_hash_encoding_and_its_table_gradient_match_the_cpu() {
    let gpu = gpu();
    for smoothstep in [false, true] {
        let config = grid_config(smoothstep);
        let mut rng = StdRng::seed_from_u64(7);
        let layout = autorecon_neus::hashgrid::GridLayout::new(&config);
        assert!(layout.levels().iter().any(|l| l.dense));
        assert!(layout.levels().iter().any(|l| !l.dense));
        let table_values = random(&mut rng, layout.entries() * 2, -1.0, 1.0);
        let n = 5_000;
        let mut positions = random(&mut rng, n * 3, -0.1, 1.1);
        positions[0] = f32::NAN;
        positions[4] = f32::INFINITY;
        positions[8] = 1.0;
        let width = layout.output_dim();
        let mut grad = random(&mut rng, n * width, -1.0, 1.0);
        grad[..width * 10].fill(0.0);

        let table =
            Var::from_vec(table_values.clone(), (layout.entries(), 2), &Device::Cpu).unwrap();
        let grid = HashGrid::from_table(&config, table.as_tensor().clone()).unwrap();
        let p = Tensor::from_vec(positions.clone(), (n, 3), &Device::Cpu).unwrap();
        let encoded = grid.forward(&p).unwrap();
        let g = Tensor::from_vec(grad.clone(), (n, width), &Device::Cpu).unwrap();
        let grads = (encoded.clone() * g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let want_table_grad = values(grads.get(table.as_tensor()).unwrap());

        let float_atomics = gpu.float_atomics() && !smoothstep;
        let encoding = HashEncoding::with_atomics(&gpu, &layout, float_atomics).unwrap();
        let positions = gpu.upload(&positions);
        let table = gpu.upload(&table_values);
        let out = gpu.zeros(n * width);
        let grad = gpu.upload(&grad);
        let grad_table = gpu.zeros(encoding.table_len());
        let mut encoder = gpu.begin();
        encoding
            .encode(&gpu, &mut encoder, &positions, &table, &out)
            .unwrap();
        encoding
            .backward(&gpu, &mut encoder, &positions, &grad, &grad_table)
            .unwrap();
        gpu.finish(encoder);
        assert_close(
            &format!("encoding (smoothstep {smoothstep})"),
            &gpu.read(&out).unwrap(),
            &values(&encoded),
            1e-5,
        );
        assert_close(
            &format!("table gradient (smoothstep {smoothstep}, float atomics {float_atomics})"),
            &gpu.read(&grad_table).unwrap(),
            &want_table_grad,
            1e-4,
        );
    }
}

#[test]
fn a_wrongly_sized_buffer_is_an_error_not_a_dispatch() {
    let gpu = gpu();
    let layout = autorecon_neus::hashgrid::GridLayout::new(&grid_config(false));
    let encoding = HashEncoding::new(&gpu, &layout).unwrap();
    let mut encoder = gpu.begin();
    let err = encoding
        .encode(
            &gpu,
            &mut encoder,
            &gpu.zeros(7),
            &gpu.zeros(encoding.table_len()),
            &gpu.zeros(1),
        )
        .unwrap_err();
    assert!(err.to_string().contains("(n, 3)"), "{err}");
    let mlp = Mlp::new(&gpu, &[4, 8, 2]).unwrap();
    let workspace = mlp.workspace(&gpu, 3);
    let err = mlp
        .forward(
            &gpu,
            &mut encoder,
            &gpu.zeros(mlp.parameter_count()),
            &gpu.zeros(11),
            &gpu.zeros(6),
            &workspace,
        )
        .unwrap_err();
    assert!(
        err.to_string().contains("the input must be (3, 4)"),
        "{err}"
    );
    assert!(Mlp::new(&gpu, &[4, 65, 2]).is_err());
}

/// The CPU network: candle's custom dense ops, ReLU between layers.
fn cpu_mlp(x: &Tensor, layers: &[(Var, Var)]) -> Tensor {
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        h = if i + 1 < layers.len() {
            linear_relu(&h, w.as_tensor(), b.as_tensor()).unwrap()
        } else {
            linear(&h, w.as_tensor(), b.as_tensor()).unwrap()
        };
    }
    h
}

#[test]
fn each_network_s_forward_and_backward_match_the_cpu() {
    let gpu = gpu();
    // The foreground's SDF and colour networks, the background's and the ground's.
    for widths in [
        vec![35, 64, 16],
        vec![31, 64, 64, 3],
        vec![24, 64, 16],
        vec![23, 32, 3],
    ] {
        let mut rng = StdRng::seed_from_u64(widths.iter().sum::<usize>() as u64);
        let rows = 3_000;
        let inputs = widths[0];
        let outputs = *widths.last().unwrap();
        let layers: Vec<(Vec<f32>, Vec<f32>)> = widths
            .windows(2)
            .map(|w| {
                let bound = (6.0 / (w[0] + w[1]) as f32).sqrt();
                (
                    random(&mut rng, w[0] * w[1], -bound, bound),
                    random(&mut rng, w[1], -0.1, 0.1),
                )
            })
            .collect();
        let x = random(&mut rng, rows * inputs, -1.0, 1.0);
        let g = random(&mut rng, rows * outputs, -1.0, 1.0);

        let vars: Vec<(Var, Var)> = widths
            .windows(2)
            .zip(&layers)
            .map(|(w, (weight, bias))| {
                (
                    Var::from_vec(weight.clone(), (w[0], w[1]), &Device::Cpu).unwrap(),
                    Var::from_vec(bias.clone(), w[1], &Device::Cpu).unwrap(),
                )
            })
            .collect();
        let xv = Var::from_vec(x.clone(), (rows, inputs), &Device::Cpu).unwrap();
        let out = cpu_mlp(xv.as_tensor(), &vars);
        let gt = Tensor::from_vec(g.clone(), (rows, outputs), &Device::Cpu).unwrap();
        let grads = (out.clone() * gt)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let mut want_grad_params = Vec::new();
        for (w, b) in &vars {
            want_grad_params.extend(values(grads.get(w.as_tensor()).unwrap()));
            want_grad_params.extend(values(grads.get(b.as_tensor()).unwrap()));
        }

        let mlp = Mlp::new(&gpu, &widths).unwrap();
        let pairs: Vec<(&[f32], &[f32])> = layers
            .iter()
            .map(|(w, b)| (w.as_slice(), b.as_slice()))
            .collect();
        let packed = mlp.pack(&pairs).unwrap();
        assert_eq!(mlp.unpack(&packed), layers);
        let parameters = gpu.upload(&packed);
        let input = gpu.upload(&x);
        let output = gpu.zeros(rows * outputs);
        let workspace = mlp.workspace(&gpu, rows);
        let grad_output = gpu.upload(&g);
        let grad_input = gpu.zeros(rows * inputs);
        // The parameters' gradient is added to: start it at 1 and take 1 off.
        let grad_parameters = gpu.upload(&vec![1.0; mlp.parameter_count()]);
        let mut encoder = gpu.begin();
        mlp.forward(&gpu, &mut encoder, &parameters, &input, &output, &workspace)
            .unwrap();
        mlp.backward(
            &gpu,
            &mut encoder,
            &parameters,
            &input,
            &grad_output,
            &grad_input,
            &grad_parameters,
            &workspace,
        )
        .unwrap();
        gpu.finish(encoder);
        let name = format!("{widths:?}");
        assert_close(
            &format!("{name} output"),
            &gpu.read(&output).unwrap(),
            &values(&out),
            1e-5,
        );
        assert_close(
            &format!("{name} input gradient"),
            &gpu.read(&grad_input).unwrap(),
            &values(grads.get(xv.as_tensor()).unwrap()),
            1e-5,
        );
        let got: Vec<f32> = gpu
            .read(&grad_parameters)
            .unwrap()
            .iter()
            .map(|v| v - 1.0)
            .collect();
        assert_close(
            &format!("{name} parameter gradient"),
            &got,
            &want_grad_params,
            1e-4,
        );
    }
}

#[test]
fn compositing_forward_and_backward_match_the_cpu() {
    let gpu = gpu();
    let mut rng = StdRng::seed_from_u64(3);
    let (rays, samples) = (700, 88);
    // Dense enough that most rays fall under the transmittance cut-off on the way.
    let alpha: Vec<f32> = (0..rays * samples)
        .map(|_| {
            if rng.random_bool(0.3) {
                rng.random_range(0.0..0.6)
            } else {
                0.0
            }
        })
        .collect();
    let rgb = random(&mut rng, rays * samples * 3, 0.0, 1.0);
    let marks: Vec<bool> = (0..rays * samples).map(|_| rng.random_bool(0.7)).collect();
    let grad = random(&mut rng, rays * 5, -1.0, 1.0);
    let compositor = Compositor::new(&gpu);
    for marked in [false, true] {
        let foreground = if marked {
            ForegroundSamples::Marked(Arc::new(marks.clone()))
        } else {
            ForegroundSamples::Leading(64)
        };
        let a = Var::from_vec(alpha.clone(), (rays, samples), &Device::Cpu).unwrap();
        let c = Var::from_vec(rgb.clone(), (rays, samples, 3), &Device::Cpu).unwrap();
        let out = composite_with(a.as_tensor(), c.as_tensor(), foreground).unwrap();
        let g = Tensor::from_vec(grad.clone(), (rays, 5), &Device::Cpu).unwrap();
        let grads = (out.clone() * g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let grad_alpha = values(grads.get(a.as_tensor()).unwrap());
        let grad_rgb = values(grads.get(c.as_tensor()).unwrap());
        let mut want_packed = Vec::with_capacity(rays * samples * 4);
        for s in 0..rays * samples {
            want_packed.push(grad_alpha[s]);
            want_packed.extend_from_slice(&grad_rgb[3 * s..3 * s + 3]);
        }
        assert!(grad_alpha.iter().filter(|v| **v == 0.0).count() > rays * samples / 4);

        let alpha_gpu = gpu.upload(&alpha);
        let rgb_gpu = gpu.upload(&rgb);
        let marks_gpu = gpu.upload_u32(&marks.iter().map(|&m| m as u32).collect::<Vec<_>>());
        let foreground = || {
            if marked {
                Foreground::Marked(&marks_gpu)
            } else {
                Foreground::Leading(64)
            }
        };
        let composited = gpu.zeros(rays * 5);
        let grad_gpu = gpu.upload(&grad);
        let packed = gpu.zeros(rays * samples * 4);
        let mut encoder = gpu.begin();
        compositor
            .forward(
                &gpu,
                &mut encoder,
                SampleRows {
                    alpha: &alpha_gpu,
                    rgb: &rgb_gpu,
                    samples,
                    foreground: foreground(),
                },
                &composited,
            )
            .unwrap();
        compositor
            .backward(
                &gpu,
                &mut encoder,
                SampleRows {
                    alpha: &alpha_gpu,
                    rgb: &rgb_gpu,
                    samples,
                    foreground: foreground(),
                },
                &grad_gpu,
                &packed,
            )
            .unwrap();
        gpu.finish(encoder);
        assert_close(
            &format!("composite (marked {marked})"),
            &gpu.read(&composited).unwrap(),
            &values(&out),
            1e-5,
        );
        assert_close(
            &format!("composite backward (marked {marked})"),
            &gpu.read(&packed).unwrap(),
            &want_packed,
            1e-5,
        );
    }
}

#[test]
fn adam_steps_match_the_cpu_dense_and_lazy() {
    let gpu = gpu();
    let adam = Adam::new(&gpu);
    for sparse in [false, true] {
        let mut rng = StdRng::seed_from_u64(11);
        let n = 10_000;
        let theta = random(&mut rng, n, -1.0, 1.0);
        let var = Var::from_vec(theta.clone(), n, &Device::Cpu).unwrap();
        let mut cpu = CpuAdam::new();
        let lr_scale = if sparse { 10.0 } else { 1.0 };
        cpu.add("p", var.clone(), sparse, lr_scale);
        let theta_gpu = gpu.upload(&theta);
        let state = AdamState::zeros(&gpu, n);
        let gradient = gpu.zeros(n);
        for step in 1..=4 {
            let mut g = random(&mut rng, n, -1.0, 1.0);
            // Entries no sample touched this step.
            for v in g.iter_mut().step_by(3) {
                *v = 0.0;
            }
            let gt = Tensor::from_vec(g.clone(), n, &Device::Cpu).unwrap();
            let grads = (var.as_tensor() * gt)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let lr = 1e-2;
            cpu.step(&grads, lr).unwrap();
            gpu.write(&gradient, &g).unwrap();
            let mut encoder = gpu.begin();
            adam.step(
                &gpu,
                &mut encoder,
                AdamStep {
                    step,
                    rate: (lr * lr_scale) as f32,
                    beta1: 0.9,
                    beta2: 0.99,
                    eps: if sparse { 1e-15 } else { 1e-8 },
                    sparse,
                    clear_gradient: true,
                },
                &theta_gpu,
                &state,
                &gradient,
            )
            .unwrap();
            gpu.finish(encoder);
            assert_close(
                &format!("adam (sparse {sparse}) step {step}"),
                &gpu.read(&theta_gpu).unwrap(),
                &values(var.as_tensor()),
                1e-6,
            );
            assert!(gpu.read(&gradient).unwrap().iter().all(|v| *v == 0.0));
        }
    }
}

#[test]
fn the_sdf_grid_matches_the_cpu_field_with_every_level_and_coarse_to_fine() {
    use autorecon_neus::field::{ForegroundField, init_rng};
    use autorecon_neus::{FieldConfig, HashGridConfig};
    use autorecon_neus_gpu::SdfField;
    use candle_core::DType;
    use candle_nn::VarMap;

    let gpu = gpu();
    let config = FieldConfig {
        grid: HashGridConfig {
            levels: 8,
            log2_table_size: 14,
            finest_resolution: 256,
            ..HashGridConfig::default()
        },
        ..FieldConfig::default()
    };
    let varmap = VarMap::new();
    let mut field = ForegroundField::new(&config, &varmap, &Device::Cpu, &mut init_rng(5)).unwrap();
    // A trained field reads its encoding: give every weight and the table random values
    // (the initial sphere switches the encoding off).
    let mut rng = StdRng::seed_from_u64(9);
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let n = var.elem_count();
        let scale = if name.contains("table") { 0.5 } else { 0.3 };
        let values = random(&mut rng, n, -scale, scale);
        var.set(
            &Tensor::from_vec(values, var.shape(), &Device::Cpu)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap(),
        )
        .unwrap();
    }
    let points: Vec<[f32; 3]> = (0..20_000)
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.05f32..1.05)))
        .collect();
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    let positions = Tensor::from_vec(flat, (points.len(), 3), &Device::Cpu).unwrap();
    for active in [None, Some(3)] {
        field.set_active_levels(active);
        let want = values(&field.sdf(&positions).unwrap());
        let sdf = SdfField::new(&gpu, &field).unwrap();
        let got = sdf.values(&gpu, &points, 7_000).unwrap();
        assert_close(
            &format!("sdf grid (active levels {active:?})"),
            &got,
            &want,
            1e-5,
        );
    }
}

#[test]
fn the_rays_opacity_for_the_masks_matches_the_cpu_model() {
    use autorecon_neus::{
        Domain, FieldConfig, HashGridConfig, OccupancyGrid, RayBatch, RenderConfig, SceneModel,
    };
    use autorecon_neus_gpu::SdfField;
    use candle_core::DType;
    use nalgebra::Vector3;

    let gpu = gpu();
    let grid = HashGridConfig {
        levels: 6,
        log2_table_size: 14,
        finest_resolution: 128,
        ..HashGridConfig::default()
    };
    let config = FieldConfig {
        grid: grid.clone(),
        background_grid: grid,
        ..FieldConfig::default()
    };
    let domain = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
    let mut model =
        SceneModel::new(&config, RenderConfig::default(), domain, &Device::Cpu, 3).unwrap();
    // The initial sphere with noise on every foreground weight and a random table (the
    // sphere's first layer ignores the encoding until the noise switches it on), and a soft
    // inverse deviation, so that the rays' opacities spread over (0, 1).
    let mut rng = StdRng::seed_from_u64(21);
    for (name, var) in model.varmap.data().lock().unwrap().iter() {
        if !name.starts_with("fg.") || name == "fg.variance" {
            continue;
        }
        let scale = if name.contains("table") { 0.5 } else { 0.05 };
        let noise = random(&mut rng, var.elem_count(), -scale, scale);
        let noise = Tensor::from_vec(noise, var.shape(), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
    }
    model.foreground.set_inv_s_cap(Some(4.0));
    let inv_s = values(&model.foreground.inv_s().unwrap())[0];
    let occupancy = OccupancyGrid::full(32, &domain);
    let mut rays = RayBatch::default();
    while rays.len() < 3_000 {
        let origin: [f32; 3] = std::array::from_fn(|_| rng.random_range(-3f32..3.0));
        let aim: [f32; 3] = std::array::from_fn(|k| rng.random_range(-0.8f32..0.8) - origin[k]);
        let n = aim.iter().map(|v| v * v).sum::<f32>().sqrt();
        rays.push(&domain, &occupancy, origin, aim.map(|v| v / n));
    }
    let want = model.foreground_opacity(&rays).unwrap();
    let samples = model.render.foreground_samples + 1;
    let field = SdfField::new(&gpu, &model.foreground).unwrap();
    let got = field
        .opacity(&gpu, &model.opacity_points(&rays), samples, inv_s, 20_000)
        .unwrap();
    let between = want.iter().filter(|o| **o > 0.05 && **o < 0.95).count();
    assert!(
        between * 5 >= want.len(),
        "only {between} of {} opacities between 0.05 and 0.95 (inv_s {inv_s})",
        want.len()
    );
    eprintln!(
        "{between} of {} opacities between 0.05 and 0.95",
        want.len()
    );
    assert_close("ray opacity", &got, &want, 1e-5);
    assert!(
        field.opacity(&gpu, &[0.0; 9], 2, inv_s, 100).is_err(),
        "points that are not whole rays are refused"
    );
}

/// The CPU's gradients of `layers`, packed as `mlp` packs its parameters.
fn packed_gradients(
    grads: &candle_core::backprop::GradStore,
    layers: &[autorecon_neus::field::Dense],
    mlp: &Mlp,
) -> Vec<f32> {
    let layer_grads: Vec<(Vec<f32>, Vec<f32>)> = layers
        .iter()
        .map(|d| {
            (
                values(grads.get(d.weight()).unwrap()),
                values(grads.get(d.bias()).unwrap()),
            )
        })
        .collect();
    let pairs: Vec<(&[f32], &[f32])> = layer_grads
        .iter()
        .map(|(w, b)| (w.as_slice(), b.as_slice()))
        .collect();
    mlp.pack(&pairs).unwrap()
}

/// A scene model over `[-1, 1]³` with small hash grids, `nf` foreground, `nb` background and
/// `ng` ground samples (a ground field when `ng > 0`), its weights as initialised from `seed`.
fn small_scene(
    nf: usize,
    nb: usize,
    ng: usize,
    seed: u64,
) -> (autorecon_neus::SceneModel, autorecon_neus::Domain) {
    use autorecon_neus::field::GroundConfig;
    use autorecon_neus::{Domain, FieldConfig, HashGridConfig, RenderConfig, SceneModel};
    use nalgebra::Vector3;

    let grid = HashGridConfig {
        levels: 6,
        log2_table_size: 13,
        finest_resolution: 128,
        ..HashGridConfig::default()
    };
    let config = FieldConfig {
        grid: grid.clone(),
        background_grid: grid,
        ground: (ng > 0).then(GroundConfig::default),
        ..FieldConfig::default()
    };
    let render = RenderConfig {
        foreground_samples: nf,
        background_samples: nb,
        ground_samples: ng,
        ..RenderConfig::default()
    };
    let domain = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
    let model = SceneModel::new(&config, render, domain, &Device::Cpu, seed).unwrap();
    (model, domain)
}

/// [`assert_close`] relative to the reference's largest magnitude however small it is.
fn assert_close_to_its_scale(what: &str, got: &[f32], want: &[f32], tolerance: f32) {
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(scale > 0.0, "{what}: the reference is zero");
    let unit = |v: &[f32]| v.iter().map(|x| x / scale).collect::<Vec<_>>();
    eprintln!("{what}: scale {scale:.3e}");
    assert_close(what, &unit(got), &unit(want), tolerance);
}

/// A foreground field off its initial sphere: noise on every weight (which switches the
/// encoding on) and a random table.
fn noisy_foreground(seed: u64) -> (candle_nn::VarMap, autorecon_neus::field::ForegroundField) {
    use autorecon_neus::field::{ForegroundField, init_rng};
    use autorecon_neus::{FieldConfig, HashGridConfig};
    use candle_core::DType;

    let config = FieldConfig {
        grid: HashGridConfig {
            levels: 6,
            log2_table_size: 13,
            finest_resolution: 128,
            ..HashGridConfig::default()
        },
        ..FieldConfig::default()
    };
    let varmap = candle_nn::VarMap::new();
    let field = ForegroundField::new(&config, &varmap, &Device::Cpu, &mut init_rng(seed)).unwrap();
    let mut rng = StdRng::seed_from_u64(seed + 1);
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        if name == "fg.variance" {
            continue;
        }
        let scale = if name.contains("table") { 0.3 } else { 0.03 };
        let noise = random(&mut rng, var.elem_count(), -scale, scale);
        let noise = Tensor::from_vec(noise, var.shape(), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
    }
    drop(data);
    (varmap, field)
}

/// Centres in the region and their signed distance to a ball off the field's initial one.
fn fit_batch(rng: &mut StdRng, n: usize) -> (Vec<f32>, Vec<f32>) {
    let centres = random(rng, 3 * n, -0.8, 0.8);
    let wanted = centres
        .chunks_exact(3)
        .map(|p| ((p[0] - 0.15).powi(2) + p[1].powi(2) + (p[2] + 0.1).powi(2)).sqrt() - 0.35)
        .collect();
    (centres, wanted)
}

const FIT_STEP_H: f32 = 4e-3;
const FIT_EIKONAL_WEIGHT: f32 = 0.1;

/// The CPU's fit loss as `autorecon_neus::train::Trainer` builds it, with its two terms.
fn cpu_fit_loss(
    field: &autorecon_neus::field::ForegroundField,
    centres: &[f32],
    wanted: &[f32],
) -> (Tensor, f32, f32) {
    use autorecon_neus::field::{derivatives_from, difference_points};
    let n = wanted.len();
    let points = Tensor::from_vec(centres.to_vec(), (n, 3), &Device::Cpu).unwrap();
    let probes = Tensor::cat(
        &[
            points.clone(),
            difference_points(&points, FIT_STEP_H, false).unwrap(),
        ],
        0,
    )
    .unwrap();
    let sdf = field.sdf(&probes).unwrap();
    let wanted = Tensor::from_vec(wanted.to_vec(), n, &Device::Cpu).unwrap();
    let fit = (sdf.narrow(0, 0, n).unwrap() - wanted)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap();
    let (grad, _) =
        derivatives_from(&sdf.narrow(0, n, 6 * n).unwrap(), n, FIT_STEP_H, false).unwrap();
    let eikonal = ((grad.sqr().unwrap().sum(1).unwrap() + 1e-10)
        .unwrap()
        .sqrt()
        .unwrap()
        - 1.0)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap();
    let loss = (&fit + (&eikonal * f64::from(FIT_EIKONAL_WEIGHT)).unwrap()).unwrap();
    let (fit, eikonal) = (fit.to_scalar().unwrap(), eikonal.to_scalar().unwrap());
    (loss, fit, eikonal)
}

#[test]
fn the_surface_fit_s_losses_and_gradient_match_the_cpu_field_s() {
    use autorecon_neus_gpu::{SdfField, SurfaceFit};

    let gpu = gpu();
    let (_varmap, field) = noisy_foreground(11);
    let mut rng = StdRng::seed_from_u64(12);
    let n = 1_500;
    let (centres, wanted) = fit_batch(&mut rng, n);
    let (loss, fit, eikonal) = cpu_fit_loss(&field, &centres, &wanted);
    let grads = loss.backward().unwrap();

    let sdf = SdfField::new(&gpu, &field).unwrap();
    let mut surface_fit = SurfaceFit::new(&gpu, &sdf, n, FIT_STEP_H, FIT_EIKONAL_WEIGHT).unwrap();
    let losses = surface_fit
        .accumulate(&gpu, &sdf, &centres, &wanted)
        .unwrap();
    assert_close("fit term", &[losses.fit], &[fit], 1e-5);
    assert_close("eikonal term", &[losses.eikonal], &[eikonal], 1e-4);
    let gradient = surface_fit.gradient();
    let table_grad = values(grads.get(field.grid().table()).unwrap());
    assert!(
        table_grad.iter().filter(|g| **g != 0.0).count() > table_grad.len() / 10,
        "the table's gradient is not exercised"
    );
    assert_close_to_its_scale(
        "the table's gradient",
        &gpu.read(&gradient.table).unwrap(),
        &table_grad,
        1e-4,
    );
    let mlp = Mlp::new(&gpu, &[3 + field.grid().output_dim(), 64, 16]).unwrap();
    assert_close_to_its_scale(
        "the network's gradient",
        &gpu.read(&gradient.parameters).unwrap(),
        &packed_gradients(&grads, field.sdf_layers(), &mlp),
        1e-4,
    );
    let err = surface_fit
        .accumulate(&gpu, &sdf, &centres[3..], &wanted)
        .unwrap_err();
    assert!(err.to_string().contains("coordinates"), "{err}");
}

#[test]
fn the_surface_fit_follows_the_cpu_s_steps_and_its_weights_go_back_to_the_cpu_field() {
    use autorecon_neus_gpu::{SdfField, SdfStep, SurfaceFit};

    let gpu = gpu();
    let (_cpu_vars, cpu_field) = noisy_foreground(31);
    let (_gpu_vars, gpu_field) = noisy_foreground(31);
    let rate = 1e-3;
    let mut adam = CpuAdam::new();
    adam.add(
        "table",
        Var::from_tensor(cpu_field.grid().table()).unwrap(),
        true,
        10.0,
    );
    for (i, dense) in cpu_field.sdf_layers().iter().enumerate() {
        adam.add(
            &format!("{i}.weight"),
            Var::from_tensor(dense.weight()).unwrap(),
            false,
            1.0,
        );
        adam.add(
            &format!("{i}.bias"),
            Var::from_tensor(dense.bias()).unwrap(),
            false,
            1.0,
        );
    }
    let sdf = SdfField::new(&gpu, &gpu_field).unwrap();
    let n = 1_024;
    let mut surface_fit = SurfaceFit::new(&gpu, &sdf, n, FIT_STEP_H, FIT_EIKONAL_WEIGHT).unwrap();
    let mut rng = StdRng::seed_from_u64(32);
    let settings = SdfStep {
        rate: rate as f32,
        table_rate_scale: 10.0,
    };
    let steps = 40;
    let mut first = None;
    let mut last = None;
    for step in 0..steps {
        let (centres, wanted) = fit_batch(&mut rng, n);
        let (loss, fit, _) = cpu_fit_loss(&cpu_field, &centres, &wanted);
        adam.step(&loss.backward().unwrap(), rate).unwrap();
        let losses = surface_fit
            .step(&gpu, &sdf, &centres, &wanted, settings)
            .unwrap();
        assert!(
            (losses.fit - fit).abs() <= 1e-3 * fit.max(1e-3),
            "step {step}: fit term {} on the gpu, {fit} on the cpu",
            losses.fit
        );
        first.get_or_insert(losses.fit);
        last = Some(losses.fit);
    }
    assert_eq!(surface_fit.steps(), steps);
    let (first, last) = (first.unwrap(), last.unwrap());
    assert!(
        last < 0.7 * first,
        "the fit term went from {first} to {last}"
    );
    eprintln!("fit term {first:.4} -> {last:.4} over {steps} steps");

    let probe: Vec<[f32; 3]> = (0..4_000)
        .map(|_| std::array::from_fn(|_| rng.random_range(-0.9f32..0.9)))
        .collect();
    let flat: Vec<f32> = probe.iter().flatten().copied().collect();
    let positions = Tensor::from_vec(flat, (probe.len(), 3), &Device::Cpu).unwrap();
    let cpu_trained = values(&cpu_field.sdf(&positions).unwrap());
    let gpu_trained = sdf.values(&gpu, &probe, 1_500).unwrap();
    // Adam's normalised steps carry the f32 rounding of small gradients into whole steps, so
    // the two trajectories part by a little more than rounding after 40 steps.
    assert_close(
        "the sdf after the same steps",
        &gpu_trained,
        &cpu_trained,
        5e-3,
    );
    let before = values(&gpu_field.sdf(&positions).unwrap());
    sdf.store(&gpu, &gpu_field).unwrap();
    let stored = values(&gpu_field.sdf(&positions).unwrap());
    assert!(
        before
            .iter()
            .zip(&stored)
            .any(|(a, b)| (a - b).abs() > 1e-2),
        "the cpu field did not change"
    );
    assert_close("the stored field's sdf", &stored, &gpu_trained, 1e-5);
}

#[test]
fn the_photometric_step_s_loss_and_gradients_match_the_cpu_model_s_with_a_background() {
    photometric_step_parity(false);
}

#[test]
fn the_photometric_step_s_loss_and_gradients_match_the_cpu_model_s_with_the_ground_too() {
    photometric_step_parity(true);
}

/// The step's loss and every gradient against the CPU model's on one batch without jitter,
/// with a background and, with `ground`, the ground field merged by depth.
fn photometric_step_parity(ground: bool) {
    use autorecon_neus::composite::{FOREGROUND_OPACITY, RED};
    const OPACITY_WEIGHT: f32 = 0.05;
    const KEEP_OUT_WEIGHT: f32 = 0.1;
    use autorecon_neus::field::spherical_harmonics;
    use autorecon_neus::{OccupancyGrid, RayBatch};
    use autorecon_neus_gpu::{PhotometricStep, RayInputs, SdfField};
    use candle_core::DType;

    let gpu = gpu();
    let (model, domain) = small_scene(32, 12, if ground { 8 } else { 0 }, 8);
    let mut rng = StdRng::seed_from_u64(41);
    {
        let data = model.varmap.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            if name.as_str() == "fg.variance" {
                continue;
            }
            let var = &data[name];
            let scale = if name.contains("table") { 0.3 } else { 0.03 };
            let noise = random(&mut rng, var.elem_count(), -scale, scale);
            let noise = Tensor::from_vec(noise, var.shape(), &Device::Cpu)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
            var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
        }
    }
    let occupancy = OccupancyGrid::full(32, &domain);
    let mut cast = Vec::new();
    while cast.len() < 600 {
        let origin: [f32; 3] = std::array::from_fn(|_| rng.random_range(-3f32..3.0));
        let low = if ground { -0.95 } else { -0.5 };
        let aim: [f32; 3] = std::array::from_fn(|k| {
            let at = if k == 2 {
                rng.random_range(low..0.5f32)
            } else {
                rng.random_range(-0.5f32..0.5)
            };
            at - origin[k]
        });
        let n = aim.iter().map(|v| v * v).sum::<f32>().sqrt();
        if domain.intersect(origin, aim.map(|v| v / n)).is_some() {
            cast.push((origin, aim.map(|v| v / n), random(&mut rng, 3, 0.0, 1.0)));
        }
    }
    let r = cast.len();
    let mut rays = RayBatch::default();
    let mut wanted = Vec::with_capacity(3 * r);
    for (origin, direction, colour) in &cast {
        assert!(rays.push(&domain, &occupancy, *origin, *direction));
        wanted.extend_from_slice(colour);
    }
    let target = Tensor::from_vec(wanted.clone(), (r, 3), &Device::Cpu).unwrap();
    // Jittered samples: the CPU's rendering and the GPU's layout draw the same offsets.
    let jitter = || StdRng::seed_from_u64(77);
    let rendered = model
        .render_with(&rays, Some(&mut jitter() as &mut dyn rand::RngCore), None)
        .unwrap();
    let color_l1 = (rendered.composite.narrow(1, RED, 3).unwrap() - target)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap();
    // The trainer's beta prior on the foreground opacity.
    let o = rendered
        .composite
        .narrow(1, FOREGROUND_OPACITY, 1)
        .unwrap()
        .clamp(0.0, 1.0)
        .unwrap();
    let opacity_prior = ((&o + 1e-2).unwrap().log().unwrap()
        + ((1.0 - &o).unwrap() + 1e-2).unwrap().log().unwrap())
    .unwrap()
    .mean_all()
    .unwrap();
    let mut loss = (&color_l1 + (&opacity_prior * f64::from(OPACITY_WEIGHT)).unwrap()).unwrap();
    // The ground keep-out at points near the floor, some of them in its slab.
    let near_floor: Vec<[f32; 3]> = (0..400)
        .map(|_| {
            [
                rng.random_range(-0.9f32..0.9),
                rng.random_range(-0.9f32..0.9),
                rng.random_range(-1.0f32..-0.8),
            ]
        })
        .collect();
    let keep_out = model
        .ground_opacity(&near_floor)
        .unwrap()
        .map(|o| o.mean_all().unwrap());
    assert_eq!(keep_out.is_some(), ground);
    if let Some(term) = &keep_out {
        loss = (loss + (term * f64::from(KEEP_OUT_WEIGHT)).unwrap()).unwrap();
    }
    let grads = loss.backward().unwrap();
    // Rays the foreground covers in part, and rays that reach the background.
    let foreground = values(&rendered.composite.narrow(1, 4, 1).unwrap());
    let partial = foreground
        .iter()
        .filter(|o| **o > 0.05 && **o < 0.95)
        .count();
    assert!(
        partial * 10 >= r,
        "only {partial} of {r} rays are partly opaque"
    );
    let open = foreground.iter().filter(|o| **o < 0.999).count();
    let closed = r - open;
    assert!(
        open * 4 >= r && closed > 0,
        "{open} of {r} rays see the background"
    );
    let field = &model.foreground;

    let sdf = SdfField::new(&gpu, field).unwrap();
    let mut step = PhotometricStep::new(&gpu, &sdf, &model, r).unwrap();
    step.set_opacity_weight(OPACITY_WEIGHT);
    let directions = spherical_harmonics(&rays.directions);
    let samples = model.sample_layout(&rays, Some(&mut jitter() as &mut dyn rand::RngCore));
    if let Some(l) = &samples.ground {
        let crossing = l.crosses.iter().filter(|c| **c > 0.0).count();
        assert!(
            crossing * 10 >= r,
            "only {crossing} of {r} rays cross the ground's slab"
        );
        let merged = l
            .columns
            .chunks(32 + 8)
            .filter(|c| {
                c[..32]
                    .iter()
                    .enumerate()
                    .any(|(k, col)| *col as usize != k)
            })
            .count();
        assert!(
            merged > 0,
            "no ray's ground samples fall among its foreground's"
        );
    }
    let got = step
        .accumulate(
            &gpu,
            &sdf,
            RayInputs {
                samples: &samples,
                directions: &directions,
                wanted: &wanted,
            },
        )
        .unwrap();
    if let Some(term) = &keep_out {
        let (unit, step_len) = model.ground_unit_points(&near_floor).unwrap();
        assert!(unit.len() / 3 > 50 && unit.len() / 3 < near_floor.len());
        let got = step
            .accumulate_keep_out(&gpu, &unit, step_len, KEEP_OUT_WEIGHT)
            .unwrap();
        assert_close("the keep-out", &[got], &[term.to_scalar().unwrap()], 1e-5);
    }
    assert_close(
        "the losses",
        &[got.color_l1, got.opacity_prior],
        &[
            color_l1.to_scalar().unwrap(),
            opacity_prior.to_scalar().unwrap(),
        ],
        1e-5,
    );
    let sdf_mlp = Mlp::new(&gpu, &[3 + field.grid().output_dim(), 64, 16]).unwrap();
    assert_close_to_its_scale(
        "the sdf network's gradient",
        &gpu.read(&step.sdf_gradient().parameters).unwrap(),
        &packed_gradients(&grads, field.sdf_layers(), &sdf_mlp),
        1e-4,
    );
    let gradients = step.gradients(&gpu).unwrap();
    let networks = step.networks();
    let background = &model.background;
    for (what, got, want) in [
        (
            "the colour network's gradient",
            &gradients[0],
            packed_gradients(&grads, field.color_layers(), networks[0]),
        ),
        (
            "the variance's gradient",
            &gradients[1],
            values(grads.get(field.variance()).unwrap()),
        ),
        (
            "the background table's gradient",
            &gradients[2],
            values(grads.get(background.grid().table()).unwrap()),
        ),
        (
            "the background density network's gradient",
            &gradients[3],
            packed_gradients(&grads, background.density_layers(), networks[1]),
        ),
        (
            "the background colour network's gradient",
            &gradients[4],
            packed_gradients(&grads, background.color_layers(), networks[2]),
        ),
    ] {
        assert_close_to_its_scale(what, got, &want, 1e-4);
    }
    if let Some((ground_field, _)) = &model.ground {
        for (what, got, want) in [
            (
                "the ground table's gradient",
                &gradients[5],
                values(grads.get(ground_field.grid().table()).unwrap()),
            ),
            (
                "the ground density network's gradient",
                &gradients[6],
                packed_gradients(&grads, ground_field.density_layers(), networks[3]),
            ),
            (
                "the ground colour network's gradient",
                &gradients[7],
                packed_gradients(&grads, ground_field.color_layers(), networks[4]),
            ),
        ] {
            assert_close_to_its_scale(what, got, &want, 1e-4);
        }
    }
    assert_close_to_its_scale(
        "the table's gradient",
        &gpu.read(&step.sdf_gradient().table).unwrap(),
        &values(grads.get(field.grid().table()).unwrap()),
        1e-4,
    );
}

#[test]
fn foreground_steps_on_the_gpu_lower_the_loss_and_their_weights_go_back_to_the_cpu_model() {
    use autorecon_neus::composite::RED;
    use autorecon_neus::field::spherical_harmonics;
    use autorecon_neus::{OccupancyGrid, RayBatch};
    use autorecon_neus_gpu::{PhotometricStep, RayInputs, SdfField, SdfStep};

    let gpu = gpu();
    let (model, domain) = small_scene(24, 0, 0, 9);
    let occupancy = OccupancyGrid::full(32, &domain);
    let mut rng = StdRng::seed_from_u64(51);
    let mut rays = RayBatch::default();
    while rays.len() < 256 {
        let origin: [f32; 3] = std::array::from_fn(|_| rng.random_range(-3f32..3.0));
        let aim: [f32; 3] = std::array::from_fn(|k| rng.random_range(-0.3f32..0.3) - origin[k]);
        let n = aim.iter().map(|v| v * v).sum::<f32>().sqrt();
        rays.push(&domain, &occupancy, origin, aim.map(|v| v / n));
    }
    let r = rays.len();
    // Every pixel one colour: the object is seen whole, so the colour network has to learn it.
    let wanted: Vec<f32> = (0..r).flat_map(|_| [0.8, 0.25, 0.4]).collect();
    let field = &model.foreground;
    let sdf = SdfField::new(&gpu, field).unwrap();
    let mut step = PhotometricStep::new(&gpu, &sdf, &model, r).unwrap();
    let samples = model.sample_layout(&rays, None);
    let directions = spherical_harmonics(&rays.directions);
    let inputs = RayInputs {
        samples: &samples,
        directions: &directions,
        wanted: &wanted,
    };
    let settings = SdfStep {
        rate: 1e-2,
        table_rate_scale: 10.0,
    };
    let mut losses = Vec::new();
    for _ in 0..30 {
        losses.push(step.step(&gpu, &sdf, inputs, settings).unwrap().color_l1);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    eprintln!(
        "l1 loss {first:.4} -> {last:.4} over {} steps",
        losses.len()
    );
    assert!(last < 0.5 * first, "the loss went from {first} to {last}");

    step.store(&gpu, &sdf, &model).unwrap();
    let rendered = model.render_with(&rays, None, None).unwrap();
    let target = Tensor::from_vec(wanted.clone(), (r, 3), &Device::Cpu).unwrap();
    let cpu_loss: f32 = (rendered.composite.narrow(1, RED, 3).unwrap() - target)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    let gpu_loss = step.accumulate(&gpu, &sdf, inputs).unwrap().color_l1;
    assert_close("the stored model's loss", &[cpu_loss], &[gpu_loss], 1e-5);
    assert!(
        step.accumulate(
            &gpu,
            &sdf,
            RayInputs {
                directions: &directions[1..],
                ..inputs
            }
        )
        .is_err(),
        "a batch of the wrong size is refused"
    );
}

#[test]
fn the_regularisers_losses_and_gradient_match_the_cpu_field_s() {
    use autorecon_neus::field::{derivatives_from, difference_points};
    use autorecon_neus_gpu::{PriorPoints, Regularisers, SdfField};

    let gpu = gpu();
    let (_varmap, field) = noisy_foreground(61);
    let mut rng = StdRng::seed_from_u64(62);
    let (n, prior_points) = (700, 500);
    let (eikonal_weight, prior_weight) = (0.1f32, 0.07f32);
    let sdf = SdfField::new(&gpu, &field).unwrap();
    let mut regularisers = Regularisers::new(&gpu, &sdf, n, prior_points, FIT_STEP_H).unwrap();
    // A second step with fewer priors than the first: rows the first used pass nothing back.
    for (nf, ng) in [(500, 500), (300, 120)] {
        let centres = random(&mut rng, 3 * n, -0.9, 0.9);
        let fg = random(&mut rng, 3 * nf, -0.6, 0.6);
        let fg_thresholds = random(&mut rng, nf, 0.0, 0.2);
        let ground = random(&mut rng, 3 * ng, -0.9, 0.9);
        let ground_thresholds = random(&mut rng, ng, 0.0, 0.5);

        let tensor =
            |v: &[f32], rows: usize| Tensor::from_vec(v.to_vec(), (rows, 3), &Device::Cpu).unwrap();
        let shifted = difference_points(&tensor(&centres, n), FIT_STEP_H, false).unwrap();
        let sdf_of = |t: &Tensor| field.sdf(t).unwrap();
        let (grad, _) = derivatives_from(&sdf_of(&shifted), n, FIT_STEP_H, false).unwrap();
        let eikonal = ((grad.sqr().unwrap().sum(1).unwrap() + 1e-10)
            .unwrap()
            .sqrt()
            .unwrap()
            - 1.0)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        let threshold = |v: &[f32]| Tensor::from_vec(v.to_vec(), v.len(), &Device::Cpu).unwrap();
        let fg_term = (sdf_of(&tensor(&fg, nf)).abs().unwrap() - threshold(&fg_thresholds))
            .unwrap()
            .relu()
            .unwrap()
            .mean_all()
            .unwrap();
        let ground_term = (threshold(&ground_thresholds)
            - sdf_of(&tensor(&ground, ng)).abs().unwrap())
        .unwrap()
        .relu()
        .unwrap()
        .mean_all()
        .unwrap();
        let loss = ((&eikonal * f64::from(eikonal_weight)).unwrap()
            + ((&fg_term + &ground_term).unwrap() * f64::from(prior_weight)).unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();

        let gradient = sdf.gradient(&gpu);
        let losses = regularisers
            .accumulate(
                &gpu,
                &sdf,
                &centres,
                PriorPoints {
                    positions: &fg,
                    thresholds: &fg_thresholds,
                },
                PriorPoints {
                    positions: &ground,
                    thresholds: &ground_thresholds,
                },
                (eikonal_weight, prior_weight),
                &gradient,
            )
            .unwrap();
        let want = [
            eikonal.to_scalar::<f32>().unwrap(),
            fg_term.to_scalar().unwrap(),
            ground_term.to_scalar().unwrap(),
        ];
        assert!(want[1] > 0.0 && want[2] > 0.0, "both priors act: {want:?}");
        assert_close(
            &format!("the regularisers ({nf} and {ng} priors)"),
            &[losses.eikonal, losses.foreground_prior, losses.ground_prior],
            &want,
            1e-5,
        );
        assert_close_to_its_scale(
            "the table's gradient",
            &gpu.read(&gradient.table).unwrap(),
            &values(grads.get(field.grid().table()).unwrap()),
            1e-4,
        );
        let mlp = Mlp::new(&gpu, &[3 + field.grid().output_dim(), 64, 16]).unwrap();
        assert_close_to_its_scale(
            "the network's gradient",
            &gpu.read(&gradient.parameters).unwrap(),
            &packed_gradients(&grads, field.sdf_layers(), &mlp),
            1e-4,
        );
    }
}

#[test]
fn adam_s_state_crosses_between_the_cpu_and_the_gpu_and_the_next_step_agrees() {
    use autorecon_neus::composite::RED;
    use autorecon_neus::field::spherical_harmonics;
    use autorecon_neus::{OccupancyGrid, RayBatch};
    use autorecon_neus_gpu::{PhotometricStep, RayInputs, SdfField, SdfStep};

    let gpu = gpu();
    let (model, domain) = small_scene(24, 8, 8, 12);
    // The trainer's optimiser: every variable, tables lazy at ten times the rate.
    let mut adam = CpuAdam::new();
    {
        let data = model.varmap.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let table = name.ends_with("grid.table");
            adam.add(
                name,
                data[name].clone(),
                table,
                if table { 10.0 } else { 1.0 },
            );
        }
    }
    let occupancy = OccupancyGrid::full(32, &domain);
    let mut rng = StdRng::seed_from_u64(71);
    let mut rays = RayBatch::default();
    while rays.len() < 300 {
        let origin: [f32; 3] = std::array::from_fn(|_| rng.random_range(-3f32..3.0));
        let aim: [f32; 3] = std::array::from_fn(|k| {
            let at = if k == 2 {
                rng.random_range(-0.95f32..0.5)
            } else {
                rng.random_range(-0.5f32..0.5)
            };
            at - origin[k]
        });
        let n = aim.iter().map(|v| v * v).sum::<f32>().sqrt();
        rays.push(&domain, &occupancy, origin, aim.map(|v| v / n));
    }
    let r = rays.len();
    let wanted = random(&mut rng, 3 * r, 0.0, 1.0);
    let target = Tensor::from_vec(wanted.clone(), (r, 3), &Device::Cpu).unwrap();
    let rate = 1e-3;
    let cpu_step = |adam: &mut CpuAdam| {
        let rendered = model.render_with(&rays, None, None).unwrap();
        let loss = (rendered.composite.narrow(1, RED, 3).unwrap() - &target)
            .unwrap()
            .abs()
            .unwrap()
            .mean_all()
            .unwrap();
        adam.step(&loss.backward().unwrap(), rate).unwrap();
    };
    for _ in 0..3 {
        cpu_step(&mut adam);
    }
    // A GPU run takes over the CPU's weights and moments.
    let cpu_state = adam.state().unwrap();
    let sdf = SdfField::new(&gpu, &model.foreground).unwrap();
    let mut step = PhotometricStep::new(&gpu, &sdf, &model, r).unwrap();
    step.restore_optimiser_state(&gpu, &sdf, &model, &cpu_state)
        .unwrap();
    let crossed = step.optimiser_state(&gpu, &sdf, &model).unwrap();
    let mut keys: Vec<&String> = cpu_state.keys().collect();
    keys.sort();
    assert_eq!(crossed.len(), cpu_state.len(), "{keys:?}");
    for key in &keys {
        assert_eq!(
            values(&crossed[*key].to_dtype(candle_core::DType::F32).unwrap()),
            values(&cpu_state[*key].to_dtype(candle_core::DType::F32).unwrap()),
            "{key} after the crossing"
        );
    }
    // The next step on both paths.
    let samples = model.sample_layout(&rays, None);
    let directions = spherical_harmonics(&rays.directions);
    step.step(
        &gpu,
        &sdf,
        RayInputs {
            samples: &samples,
            directions: &directions,
            wanted: &wanted,
        },
        SdfStep {
            rate: rate as f32,
            table_rate_scale: 10.0,
        },
    )
    .unwrap();
    cpu_step(&mut adam);
    let gpu_state = step.optimiser_state(&gpu, &sdf, &model).unwrap();
    let cpu_state = adam.state().unwrap();
    assert_eq!(
        values(
            &gpu_state["steps"]
                .to_dtype(candle_core::DType::F32)
                .unwrap()
        ),
        vec![4.0]
    );
    for key in keys.iter().filter(|k| k.ends_with(".m")) {
        assert_close_to_its_scale(
            &format!("{key} after the next step"),
            &values(&gpu_state[*key]),
            &values(&cpu_state[*key]),
            1e-4,
        );
    }
    let probe: Vec<[f32; 3]> = (0..2_000)
        .map(|_| std::array::from_fn(|_| rng.random_range(-0.9f32..0.9)))
        .collect();
    let flat: Vec<f32> = probe.iter().flatten().copied().collect();
    let positions = Tensor::from_vec(flat, (probe.len(), 3), &Device::Cpu).unwrap();
    assert_close(
        "the sdf after the next step",
        &sdf.values(&gpu, &probe, 1_000).unwrap(),
        &values(&model.foreground.sdf(&positions).unwrap()),
        1e-4,
    );
    let mut missing = cpu_state.clone();
    missing.remove(keys[0].as_str());
    assert!(
        step.restore_optimiser_state(&gpu, &sdf, &model, &missing)
            .is_err(),
        "a state without {} is refused",
        keys[0]
    );
}

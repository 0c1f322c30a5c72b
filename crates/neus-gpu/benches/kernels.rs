//! The kernels at the sizes of one `preview` training step, on the adapter that
//! `AUTORECON_DEVICE` picks (`gpu` by default here, so lavapipe where there is no GPU),
//! beside the CPU ops they stand for: foreground hash grid forward + backward (65 samples
//! of 512 rays), the SDF and colour MLPs forward + backward, compositing forward + backward
//! (512 x 88) and an Adam step over the foreground table; and, apart from the step, the SDF
//! network alone over the step's points, one batch of the masks' rays and the photometric pass
//! of the whole model (the CPU model against the device's step, the host's work for the batch
//! and the uploads included, its loss read back). Medians of `RUNS`
//! after one untimed run; a GPU time includes its submission and the wait for it, not the
//! upload of its inputs, except for the masks' rays, whose points go up and opacities come
//! back as in the extract stage.

use std::time::{Duration, Instant};

use autorecon_neus::composite::composite;
use autorecon_neus::field::spherical_harmonics;
use autorecon_neus::hashgrid::{GridLayout, HashGrid, HashGridConfig};
use autorecon_neus::ops::{linear, linear_relu};
use autorecon_neus::optim::Adam as CpuAdam;
use autorecon_neus::{Domain, FieldConfig, OccupancyGrid, RayBatch, RenderConfig, SceneModel};
use autorecon_neus_gpu::{
    Adam, AdamState, AdamStep, Compositor, Compute, DeviceChoice, Foreground, HashEncoding, Mlp,
    PhotometricStep, RayInputs, SampleRows, SdfField,
};
use candle_core::{DType, Device, Tensor, Var};
use nalgebra::Vector3;

const RUNS: usize = 7;
const RAYS: usize = 512;
const FOREGROUND_SAMPLES: usize = 65;
const SAMPLES: usize = 88;
/// Rays of one batch of the extract stage's masks.
const MASK_RAYS: usize = 4096;

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn time<T>(mut f: impl FnMut() -> T) -> Duration {
    f();
    let mut times = Vec::with_capacity(RUNS);
    for _ in 0..RUNS {
        let start = Instant::now();
        std::hint::black_box(f());
        times.push(start.elapsed());
    }
    median(times)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let choice = match std::env::var(DeviceChoice::ENV) {
        Ok(v) if !v.is_empty() => v.parse()?,
        _ => DeviceChoice::Gpu,
    };
    let Compute::Gpu(gpu) = Compute::select(choice)? else {
        return Err("the kernel bench needs a gpu adapter (AUTORECON_DEVICE=gpu)".into());
    };
    println!(
        "adapter {} (driver {}), float atomics {}, cpu side on {} rayon threads",
        gpu.info(),
        gpu.info().driver,
        gpu.float_atomics(),
        rayon_threads()
    );
    let grid_config = HashGridConfig {
        log2_table_size: 17,
        finest_resolution: 1024,
        ..HashGridConfig::default()
    };
    let layout = GridLayout::new(&grid_config);
    let points = RAYS * FOREGROUND_SAMPLES;
    let mut rows = Vec::new();

    // Hash grid.
    let table = Var::rand(-1e-4f32, 1e-4, (layout.entries(), 2), &Device::Cpu)?;
    let mut grid = HashGrid::from_table(&grid_config, table.as_tensor().clone())?;
    let _collected = grid.collect_gradient();
    let positions = Tensor::rand(0f32, 1f32, (points, 3), &Device::Cpu)?;
    let cpu_hash = time(|| {
        let out = grid.forward(&positions).unwrap();
        out.sum_all().unwrap().backward().unwrap()
    });
    let encoding = HashEncoding::new(&gpu, &layout)?;
    let positions_gpu = gpu.upload(&positions.flatten_all()?.to_vec1()?);
    let table_gpu = gpu.upload(&table.as_tensor().flatten_all()?.to_vec1()?);
    let encoded = gpu.zeros(points * encoding.output_dim());
    let ones = gpu.upload(&vec![1.0; points * encoding.output_dim()]);
    let grad_table = gpu.zeros(encoding.table_len());
    let gpu_hash = time(|| {
        let mut encoder = gpu.begin();
        encoding
            .encode(&gpu, &mut encoder, &positions_gpu, &table_gpu, &encoded)
            .unwrap();
        encoding
            .backward(&gpu, &mut encoder, &positions_gpu, &ones, &grad_table)
            .unwrap();
        gpu.finish(encoder);
        gpu.wait().unwrap()
    });
    rows.push((
        format!("hash grid fwd + bwd ({points} points)"),
        cpu_hash,
        gpu_hash,
    ));

    // The SDF and colour networks.
    let sdf_widths = [3 + layout.output_dim(), 64, 16];
    let color_widths = [15 + 16, 64, 64, 3];
    let color_rows = RAYS * (FOREGROUND_SAMPLES - 1);
    let net = |widths: &[usize]| -> Vec<(Var, Var)> {
        widths
            .windows(2)
            .map(|w| {
                (
                    Var::rand(-0.1f32, 0.1, (w[0], w[1]), &Device::Cpu).unwrap(),
                    Var::zeros(w[1], DType::F32, &Device::Cpu).unwrap(),
                )
            })
            .collect()
    };
    let run = |net: &[(Var, Var)], x: &Tensor| {
        let mut h = x.clone();
        for (i, (w, b)) in net.iter().enumerate() {
            h = if i + 1 < net.len() {
                linear_relu(&h, w.as_tensor(), b.as_tensor()).unwrap()
            } else {
                linear(&h, w.as_tensor(), b.as_tensor()).unwrap()
            };
        }
        h
    };
    let sdf_net = net(&sdf_widths);
    let color_net = net(&color_widths);
    let sdf_in = Tensor::rand(-1f32, 1f32, (points, sdf_widths[0]), &Device::Cpu)?;
    let color_in = Tensor::rand(-1f32, 1f32, (color_rows, color_widths[0]), &Device::Cpu)?;
    let cpu_mlps = time(|| {
        let g = run(&sdf_net, &sdf_in);
        let c = run(&color_net, &color_in);
        (g.sum_all().unwrap() + c.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap()
    });
    struct Net {
        mlp: Mlp,
        parameters: autorecon_neus_gpu::Buffer,
        grad: autorecon_neus_gpu::Buffer,
        input: autorecon_neus_gpu::Buffer,
        output: autorecon_neus_gpu::Buffer,
        grad_output: autorecon_neus_gpu::Buffer,
        grad_input: autorecon_neus_gpu::Buffer,
        workspace: autorecon_neus_gpu::Workspace,
    }
    let gpu_net = |widths: &[usize], net: &[(Var, Var)], x: &Tensor, rows: usize| {
        let mlp = Mlp::new(&gpu, widths).unwrap();
        let layers: Vec<(Vec<f32>, Vec<f32>)> = net
            .iter()
            .map(|(w, b)| {
                (
                    w.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                    b.as_tensor().to_vec1().unwrap(),
                )
            })
            .collect();
        let pairs: Vec<(&[f32], &[f32])> = layers
            .iter()
            .map(|(w, b)| (w.as_slice(), b.as_slice()))
            .collect();
        let parameters = gpu.upload(&mlp.pack(&pairs).unwrap());
        let outputs = mlp.outputs();
        Net {
            grad: gpu.zeros(mlp.parameter_count()),
            input: gpu.upload(&x.flatten_all().unwrap().to_vec1().unwrap()),
            output: gpu.zeros(rows * outputs),
            grad_output: gpu.upload(&vec![1.0; rows * outputs]),
            grad_input: gpu.zeros(rows * widths[0]),
            workspace: mlp.workspace(&gpu, rows),
            parameters,
            mlp,
        }
    };
    let nets = [
        gpu_net(&sdf_widths, &sdf_net, &sdf_in, points),
        gpu_net(&color_widths, &color_net, &color_in, color_rows),
    ];
    let gpu_mlps = time(|| {
        let mut encoder = gpu.begin();
        for n in &nets {
            n.mlp
                .forward(
                    &gpu,
                    &mut encoder,
                    &n.parameters,
                    &n.input,
                    &n.output,
                    &n.workspace,
                )
                .unwrap();
            n.mlp
                .backward(
                    &gpu,
                    &mut encoder,
                    &n.parameters,
                    &n.input,
                    &n.grad_output,
                    &n.grad_input,
                    &n.grad,
                    &n.workspace,
                )
                .unwrap();
        }
        gpu.finish(encoder);
        gpu.wait().unwrap()
    });
    let cpu_sdf_forward = time(|| run(&sdf_net, &sdf_in));
    let gpu_sdf_forward = time(|| {
        let n = &nets[0];
        let mut encoder = gpu.begin();
        n.mlp
            .forward(
                &gpu,
                &mut encoder,
                &n.parameters,
                &n.input,
                &n.output,
                &n.workspace,
            )
            .unwrap();
        gpu.finish(encoder);
        gpu.wait().unwrap()
    });
    rows.push((
        format!("SDF MLP forward alone, as the mesh's grid ({points} x 35 rows)"),
        cpu_sdf_forward,
        gpu_sdf_forward,
    ));
    rows.push((
        format!("SDF + colour MLPs fwd + bwd ({points} x 35, {color_rows} x 31 rows)"),
        cpu_mlps,
        gpu_mlps,
    ));

    // Compositing.
    let alpha = Var::rand(0f32, 0.2, (RAYS, SAMPLES), &Device::Cpu)?;
    let rgb = Var::rand(0f32, 1.0, (RAYS, SAMPLES, 3), &Device::Cpu)?;
    let cpu_composite = time(|| {
        composite(&alpha, &rgb, FOREGROUND_SAMPLES - 1)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    });
    let compositor = Compositor::new(&gpu);
    let alpha_gpu = gpu.upload(&alpha.as_tensor().flatten_all()?.to_vec1()?);
    let rgb_gpu = gpu.upload(&rgb.as_tensor().flatten_all()?.to_vec1()?);
    let composited = gpu.zeros(RAYS * 5);
    let grad_composited = gpu.upload(&vec![1.0; RAYS * 5]);
    let grad_samples = gpu.zeros(RAYS * SAMPLES * 4);
    let gpu_composite = time(|| {
        let mut encoder = gpu.begin();
        let fg = || Foreground::Leading(FOREGROUND_SAMPLES - 1);
        compositor
            .forward(
                &gpu,
                &mut encoder,
                SampleRows {
                    alpha: &alpha_gpu,
                    rgb: &rgb_gpu,
                    samples: SAMPLES,
                    foreground: fg(),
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
                    samples: SAMPLES,
                    foreground: fg(),
                },
                &grad_composited,
                &grad_samples,
            )
            .unwrap();
        gpu.finish(encoder);
        gpu.wait().unwrap()
    });
    rows.push((
        format!("compositing fwd + bwd ({RAYS} x {SAMPLES})"),
        cpu_composite,
        gpu_composite,
    ));

    // Adam over the foreground table (dense, the worst case of the lazy rule).
    let n = layout.entries() * 2;
    let theta = Var::rand(-1f32, 1f32, n, &Device::Cpu)?;
    let g = Tensor::rand(-1f32, 1f32, n, &Device::Cpu)?;
    let grads = (theta.as_tensor() * &g)?.sum_all()?.backward()?;
    let mut cpu_adam = CpuAdam::new();
    cpu_adam.add("table", theta.clone(), true, 10.0);
    let cpu_step = time(|| cpu_adam.step(&grads, 1e-3).unwrap());
    let adam = Adam::new(&gpu);
    let theta_gpu = gpu.upload(&theta.as_tensor().to_vec1()?);
    let state = AdamState::zeros(&gpu, n);
    let gradient = gpu.upload(&g.to_vec1()?);
    let mut step = 0;
    let gpu_step = time(|| {
        step += 1;
        let mut encoder = gpu.begin();
        adam.step(
            &gpu,
            &mut encoder,
            AdamStep {
                step,
                rate: 1e-2,
                beta1: 0.9,
                beta2: 0.99,
                eps: 1e-15,
                sparse: true,
                clear_gradient: false,
            },
            &theta_gpu,
            &state,
            &gradient,
        )
        .unwrap();
        gpu.finish(encoder);
        gpu.wait().unwrap()
    });
    rows.push((
        format!("adam over the table ({n} values)"),
        cpu_step,
        gpu_step,
    ));

    // The masks' rays: one batch of the extract stage, the SDF at every ray's points and the
    // opacity along it, with the points made on the host as the stage makes them.
    let field_config = FieldConfig {
        grid: grid_config.clone(),
        ..FieldConfig::default()
    };
    let domain = Domain::from_bounds(Vector3::new(-1.0, -1.0, -1.0), Vector3::new(1.0, 1.0, 1.0));
    let model = SceneModel::new(
        &field_config,
        RenderConfig::default(),
        domain,
        &Device::Cpu,
        1,
    )?;
    let occupancy = OccupancyGrid::full(64, &domain);
    let mut rays = RayBatch::default();
    for i in 0..MASK_RAYS {
        let (u, v) = ((i % 64) as f32 / 64.0 - 0.5, (i / 64) as f32 / 64.0 - 0.5);
        let d = [u, v, 1.0f32];
        let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        rays.push(&domain, &occupancy, [0.0, 0.0, -3.0], d.map(|x| x / n));
    }
    let samples = model.render.foreground_samples + 1;
    let inv_s = model.foreground.inv_s()?.to_vec1::<f32>()?[0];
    let field = SdfField::new(&gpu, &model.foreground)?;
    let cpu_masks = time(|| model.foreground_opacity(&rays).unwrap());
    let gpu_masks = time(|| {
        field
            .opacity(&gpu, &model.opacity_points(&rays), samples, inv_s, 65_536)
            .unwrap()
    });
    rows.push((
        format!(
            "masks' ray opacity alone ({} rays x {samples} points)",
            rays.len()
        ),
        cpu_masks,
        gpu_masks,
    ));

    // The photometric pass of the whole model (foreground, ground, background), forward and
    // backward, at the step's rays: the CPU model against the device's step, whose time holds
    // the host's work for the batch (sample points, the ground's layout, the uploads).
    let scene = SceneModel::new(
        &field_config,
        RenderConfig::default(),
        domain,
        &Device::Cpu,
        2,
    )?;
    let mut step_rays = RayBatch::default();
    for i in 0..RAYS {
        let (u, v) = ((i % 32) as f32 / 32.0 - 0.5, (i / 32) as f32 / 16.0 - 0.5);
        let d = [0.6 * u, 0.6 * v, 1.0f32];
        let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        step_rays.push(&domain, &occupancy, [0.0, 0.0, -3.0], d.map(|x| x / n));
    }
    let wanted: Vec<f32> = (0..step_rays.len() * 3)
        .map(|i| (i % 7) as f32 / 7.0)
        .collect();
    let target = Tensor::from_vec(wanted.clone(), (step_rays.len(), 3), &Device::Cpu)?;
    let cpu_photometric = time(|| {
        let rendered = scene.render_with(&step_rays, None, None).unwrap();
        (rendered.composite.narrow(1, 0, 3).unwrap() - &target)
            .unwrap()
            .abs()
            .unwrap()
            .mean_all()
            .unwrap()
            .backward()
            .unwrap()
    });
    let step_sdf = SdfField::new(&gpu, &scene.foreground)?;
    let mut photometric = PhotometricStep::new(&gpu, &step_sdf, &scene, step_rays.len())?;
    let nb = scene.render.background_samples;
    let gpu_photometric = time(|| {
        let samples = scene.sample_layout(&step_rays, None);
        let directions = spherical_harmonics(&step_rays.directions);
        photometric
            .accumulate(
                &gpu,
                &step_sdf,
                RayInputs {
                    samples: &samples,
                    directions: &directions,
                    wanted: &wanted,
                },
            )
            .unwrap()
    });
    let render = &scene.render;
    rows.push((
        format!(
            "photometric pass fwd + bwd alone ({} rays x {}+{}+{})",
            step_rays.len(),
            render.foreground_samples,
            render.ground_samples,
            nb
        ),
        cpu_photometric,
        gpu_photometric,
    ));

    println!(
        "{:<66} {:>10} {:>10} {:>9}",
        "part (one preview step's size)", "cpu ms", "gpu ms", "gpu/cpu"
    );
    let (mut cpu_total, mut gpu_total) = (0.0, 0.0);
    for (name, cpu, gpu) in &rows {
        if !name.contains("alone") {
            cpu_total += ms(*cpu);
            gpu_total += ms(*gpu);
        }
        println!(
            "{name:<66} {:>10.2} {:>10.2} {:>9.2}",
            ms(*cpu),
            ms(*gpu),
            ms(*gpu) / ms(*cpu)
        );
    }
    println!(
        "{:<66} {:>10.2} {:>10.2} {:>9.2}",
        "sum of the step's parts",
        cpu_total,
        gpu_total,
        gpu_total / cpu_total
    );
    println!(
        "RESULT adapter={:?} cpu_parts_ms={cpu_total:.2} gpu_parts_ms={gpu_total:.2}",
        gpu.info().to_string()
    );
    Ok(())
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
}

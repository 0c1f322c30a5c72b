//! Training throughput of the `preview` preset on the ray-traced ball scene (48 views,
//! 480×360): rays/s and samples/s of whole steps, then the time of the parts of a step measured
//! alone on the same sizes (hash grid forward + backward, the MLPs forward + backward, the
//! compositing op), as shares of a step, and the process's peak memory. Medians of `RUNS`.
//!
//! `NEUS_BENCH_STEPS` sets how many steps are timed (default 30), after `NEUS_BENCH_WARMUP`
//! untimed ones (default 150). `NEUS_BENCH_WITHOUT=ground` times the preset without its
//! ground field, for comparison.

use std::time::{Duration, Instant};

use autorecon_neus::ball;
use autorecon_neus::composite::composite;
use autorecon_neus::ops::{linear, linear_relu};
use autorecon_neus::{Device, FieldConfig, HashGridConfig, TrainConfig, Trainer};
use candle_core::{Tensor, Var};

const RUNS: usize = 7;

// As the binary: large tensors come and go every step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The `preview` preset's settings, as `autorecon_pipeline::reconstruct::train_config` gives
/// them (this crate cannot depend on the pipeline).
fn preview_config() -> TrainConfig {
    TrainConfig {
        field: FieldConfig {
            grid: HashGridConfig {
                log2_table_size: 17,
                finest_resolution: 1024,
                ..HashGridConfig::default()
            },
            ..FieldConfig::default()
        },
        inv_s_cap_start: 20.0,
        inv_s_cap_end: 300.0,
        inv_s_cap_ramp: 0.6,
        ..TrainConfig::default()
    }
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn time<T>(mut f: impl FnMut() -> T) -> Duration {
    let mut times = Vec::with_capacity(RUNS);
    f();
    for _ in 0..RUNS {
        let start = Instant::now();
        std::hint::black_box(f());
        times.push(start.elapsed());
    }
    median(times)
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps: usize = std::env::var("NEUS_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let mut config = preview_config();
    let without = std::env::var("NEUS_BENCH_WITHOUT").unwrap_or_default();
    for part in without.split(',').filter(|p| !p.is_empty()) {
        match part {
            "ground" => config.field.ground = None,
            other => return Err(format!("NEUS_BENCH_WITHOUT: unknown part {other:?}").into()),
        }
    }
    let domain = ball::domain();
    let images = ball::images(48, (480, 360));
    let mut trainer = Trainer::new(
        images,
        domain,
        ball::priors(&domain),
        config.clone(),
        &Device::Cpu,
    )?;
    // Past the occupancy grid's start and the first steps, so that steps are timed as most of
    // training runs (a surface that stops rays early, a narrowed occupancy grid).
    let warmup: usize = std::env::var("NEUS_BENCH_WARMUP")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(150);
    trainer.config.occupancy_start = 0;
    for _ in 0..warmup {
        trainer.train_step()?;
    }
    let mut step_times = Vec::with_capacity(steps);
    let mut parts = Vec::with_capacity(steps);
    for _ in 0..steps {
        let start = Instant::now();
        let stats = trainer.train_step()?;
        step_times.push(start.elapsed());
        parts.push(stats.seconds);
    }
    let part_median = |f: &dyn Fn(&autorecon_neus::train::StepSeconds) -> f64| {
        median(
            parts
                .iter()
                .map(|p| Duration::from_secs_f64(f(p)))
                .collect(),
        )
    };
    let phases = [
        (
            "occupancy update (amortised: median)",
            part_median(&|p| p.occupancy),
        ),
        ("sampling + rendering forward", part_median(&|p| p.render)),
        ("regularisers forward", part_median(&|p| p.regularizers)),
        ("backward", part_median(&|p| p.backward)),
        ("optimiser", part_median(&|p| p.optimizer)),
    ];
    let occupancy_mean: f64 = parts.iter().map(|p| p.occupancy).sum::<f64>() / parts.len() as f64;
    let step = median(step_times);
    let rays = config.rays_per_batch;
    let nf = config.render.foreground_samples;
    let nb = config.render.background_samples;
    let samples = rays * (nf + 1 + nb);
    println!(
        "device cpu, {} rayon threads, preview preset{}",
        rayon::current_num_threads(),
        if without.is_empty() {
            String::new()
        } else {
            format!(" without {without}")
        }
    );
    println!(
        "step median {:.1} ms over {steps} steps: {:.0} rays/s, {:.0} samples/s ({rays} rays, {} foreground + {nb} background samples each)",
        step.as_secs_f64() * 1e3,
        rays as f64 / step.as_secs_f64(),
        samples as f64 / step.as_secs_f64(),
        nf + 1
    );
    println!(
        "occupied cells {:.1} %, occupancy update mean {:.1} ms per step",
        trainer.occupancy.occupied_fraction() * 100.0,
        occupancy_mean * 1e3
    );
    println!(
        "{:<44} {:>10} {:>9}",
        "phase of a step", "median ms", "% of step"
    );
    for (name, d) in phases {
        println!(
            "{name:<44} {:>10.1} {:>9.1}",
            d.as_secs_f64() * 1e3,
            d.as_secs_f64() / step.as_secs_f64() * 100.0
        );
    }

    // The parts alone, at the sizes of one step.
    let n_fg = rays * (nf + 1);
    let grid_config = &config.field.grid;
    let layout = autorecon_neus::hashgrid::GridLayout::new(grid_config);
    let table = Var::zeros(
        (layout.entries(), grid_config.features_per_level),
        candle_core::DType::F32,
        &Device::Cpu,
    )?;
    let mut grid = autorecon_neus::HashGrid::from_table(grid_config, table.as_tensor().clone())?;
    // As in training: the table's gradient is collected outside the backward.
    let _collected = grid.collect_gradient();
    let positions = Tensor::rand(0f32, 1f32, (n_fg, 3), &Device::Cpu)?;
    let hash = time(|| {
        let out = grid.forward(&positions).unwrap();
        out.sum_all().unwrap().backward().unwrap()
    });
    let width = 3 + grid.output_dim();
    let hidden = config.field.hidden;
    let input = Tensor::rand(-1f32, 1f32, (n_fg, width), &Device::Cpu)?;
    let c_hidden = config.field.color_hidden;
    let layer = |i: usize, o: usize| {
        (
            Var::rand(-0.1f32, 0.1, (i, o), &Device::Cpu).unwrap(),
            Var::zeros(o, candle_core::DType::F32, &Device::Cpu).unwrap(),
        )
    };
    let mut sdf_net = vec![layer(width, hidden)];
    for _ in 1..config.field.sdf_layers {
        sdf_net.push(layer(hidden, hidden));
    }
    sdf_net.push(layer(hidden, 1 + config.field.geometry_features));
    let color_net = [
        layer(config.field.geometry_features + 16, c_hidden),
        layer(c_hidden, c_hidden),
        layer(c_hidden, 3),
    ];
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
    let color_in = Tensor::rand(
        -1f32,
        1f32,
        (rays * nf, config.field.geometry_features + 16),
        &Device::Cpu,
    )?;
    let mlps = time(|| {
        let g = run(&sdf_net, &input);
        let c = run(&color_net, &color_in);
        (g.sum_all().unwrap() + c.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap()
    });
    let alpha = Var::rand(0f32, 0.2, (rays, nf + nb), &Device::Cpu)?;
    let rgb = Var::rand(0f32, 1.0, (rays, nf + nb, 3), &Device::Cpu)?;
    let render = time(|| {
        composite(&alpha, &rgb, nf)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    });
    let share = |d: Duration| d.as_secs_f64() / step.as_secs_f64() * 100.0;
    println!(
        "{:<44} {:>10} {:>9}",
        "part (alone, one step's size)", "median ms", "% of step"
    );
    for (name, d) in [
        ("foreground hash grid forward + backward", hash),
        ("foreground SDF and colour MLPs fwd + bwd", mlps),
        ("compositing forward + backward", render),
    ] {
        println!(
            "{name:<44} {:>10.1} {:>9.1}",
            d.as_secs_f64() * 1e3,
            share(d)
        );
    }
    println!("peak memory {:.0} MB", peak_rss_mb());
    Ok(())
}

//! Inference time of the segmenter at 2k, 10k and 50k points for 48- and 384-dimensional
//! features (median of several runs, untrained weights), then the time of one training
//! epoch on 10 scenes of 5k points with 2048 points per step. `SEGMENTER_BENCH_DEVICE=cuda` runs
//! it on the first GPU when the crate is built with the `cuda` feature.

use std::time::{Duration, Instant};

use autorecon_segmenter::{Device, Segmenter, SegmenterConfig, TrainConfig, TrainingSample, train};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const RUNS: usize = 5;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let device = match std::env::var("SEGMENTER_BENCH_DEVICE").as_deref() {
        Ok("cuda") => Device::new_cuda(0)?,
        _ => Device::Cpu,
    };
    println!("device {device:?}, median of {RUNS} runs after one warm-up run");
    println!(
        "{:>6} {:>8} {:>12} {:>14}",
        "dim", "points", "median ms", "us per point"
    );
    let mut rng = StdRng::seed_from_u64(1);
    for dim in [48usize, 384] {
        let model = Segmenter::new(SegmenterConfig::new(dim), &device, 0)?;
        for n in [2_000usize, 10_000, 50_000] {
            let features: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let positions: Vec<[f32; 3]> = (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(-5.0..5.0)))
                .collect();
            let prototype: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            model.predict(&features, &positions, &prototype)?;
            let mut times: Vec<Duration> = (0..RUNS)
                .map(|_| {
                    let start = Instant::now();
                    let p = model.predict(&features, &positions, &prototype);
                    let elapsed = start.elapsed();
                    p.map(|p| {
                        assert_eq!(p.len(), n);
                        elapsed
                    })
                })
                .collect::<Result<_, _>>()?;
            times.sort();
            let median = times[RUNS / 2];
            println!(
                "{dim:>6} {n:>8} {:>12.1} {:>14.2}",
                median.as_secs_f64() * 1e3,
                median.as_secs_f64() * 1e6 / n as f64
            );
        }
    }
    for dim in [48usize, 384] {
        let samples: Vec<TrainingSample> = (0..10)
            .map(|_| {
                let n = 5_000;
                TrainingSample {
                    features: (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
                    positions: (0..n)
                        .map(|_| std::array::from_fn(|_| rng.random_range(-5.0..5.0)))
                        .collect(),
                    prototype: (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
                    targets: (0..n).map(|_| rng.random_range(-1..=1)).collect(),
                }
            })
            .collect();
        let config = TrainConfig {
            epochs: 1,
            device: device.clone(),
            ..TrainConfig::new(dim)
        };
        let start = Instant::now();
        train(&samples, &config, &mut |_| {})?;
        let elapsed = start.elapsed().as_secs_f64();
        println!(
            "training, dim {dim}: one epoch (10 steps of {} points) {:.2} s, {:.0} ms per step",
            config.points_per_scene,
            elapsed,
            elapsed * 100.0
        );
    }
    Ok(())
}

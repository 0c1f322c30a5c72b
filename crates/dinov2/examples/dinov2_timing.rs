//! Times one 480×360 frame through the `dinov2` backend at patch strides 14 and 7 and
//! prints the median of a few runs (5 unless given). Uses the weights at the path given as
//! second argument, or random ViT-S/14 weights (the timing does not depend on the values).
//!
//! `cargo run -p autorecon-dinov2 --example dinov2_timing [--features cuda] [-- RUNS [WEIGHTS]]`

use std::time::Instant;

use autorecon_dinov2::{Dinov2, Dinov2Backend, Dinov2Config, Dinov2Options, import};
use autorecon_features::FeatureBackend;
use candle_core::DType;
use candle_nn::VarBuilder;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = args
        .first()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(5)
        .max(1);
    let device = autorecon_dinov2::default_device();
    let image = image::RgbImage::from_fn(480, 360, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8])
    });
    println!("device: {device:?}, image 480x360, {runs} runs after one warm-up");
    // How fast this machine multiplies matrices right now (other load shows here).
    let a = candle_core::Tensor::randn(0f32, 1.0, (1024, 1024), &device)?;
    a.matmul(&a)?;
    let t = Instant::now();
    for _ in 0..5 {
        a.matmul(&a)?.sum_all()?.to_scalar::<f32>()?;
    }
    let gflops = 5.0 * 2.0 * 1024f64.powi(3) / t.elapsed().as_secs_f64() / 1e9;
    println!("f32 matmul 1024x1024: {gflops:.1} GFLOP/s");
    for stride in [14, 7] {
        let options = Dinov2Options {
            stride,
            device: device.clone(),
            ..Default::default()
        };
        let backend = match args.get(1) {
            Some(path) => Dinov2Backend::load(std::path::Path::new(path), options)?,
            None => {
                let cfg = Dinov2Config::vit_small();
                let w = import::random_weights(&cfg, &device)?;
                let vb = VarBuilder::from_tensors(w, DType::F32, &device);
                Dinov2Backend::from_model(Dinov2::new(cfg, vb)?, options)?
            }
        };
        let map = backend.extract(&image)?;
        let mut times = Vec::with_capacity(runs);
        for _ in 0..runs {
            let t = Instant::now();
            let m = backend.extract(&image)?;
            times.push(t.elapsed().as_secs_f64());
            assert_eq!(m.data.len(), map.data.len());
        }
        times.sort_by(f64::total_cmp);
        println!(
            "stride {stride:2}: grid {}x{}, median {:.3} s (min {:.3}, max {:.3})",
            map.grid_width,
            map.grid_height,
            times[times.len() / 2],
            times[0],
            times[times.len() - 1]
        );
    }
    Ok(())
}

//! NCut against the segmentation transformer on the same cloud: median wall time of each
//! at several cloud sizes (`cargo bench -p autorecon-decompose --bench segmentation`).
//!
//! NCut builds its fully connected graph on every point (`max_points` = the cloud size), as
//! the paper's 100× comparison does; the transformer runs on all points at once. The
//! transformer's weights are freshly initialised: its cost does not depend on their values.

use std::time::{Duration, Instant};

use autorecon_decompose::{NcutParams, ncut};
use autorecon_geometry::Vector3;
use autorecon_segmenter::{Device, Segmenter, SegmenterConfig};
use rand::{Rng, SeedableRng, rngs::StdRng};

const HEADS: usize = 6;
const HEAD_DIM: usize = 8;

/// A ground disk and a box on it, with two distinct feature clusters.
fn cloud(n: usize, seed: u64) -> (Vec<Vector3<f64>>, Vec<f32>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let dim = HEADS * HEAD_DIM;
    let centre_a: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
    let centre_b: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
    let mut xyz = Vec::with_capacity(n);
    let mut features = Vec::with_capacity(n * dim);
    for i in 0..n {
        let object = i % 3 == 0;
        let p = if object {
            Vector3::new(
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>(),
            )
        } else {
            let r = 3.0 * rng.random::<f64>().sqrt();
            let t = rng.random::<f64>() * std::f64::consts::TAU;
            Vector3::new(r * t.cos(), r * t.sin(), 0.0)
        };
        xyz.push(p);
        let c = if object { &centre_b } else { &centre_a };
        features.extend(c.iter().map(|v| v + 0.1 * (rng.random::<f32>() - 0.5)));
    }
    (xyz, features)
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn main() {
    let sizes: Vec<usize> = std::env::var("SEGMENTATION_BENCH_SIZES")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![2_000, 10_000]);
    let model =
        Segmenter::new(SegmenterConfig::new(HEADS * HEAD_DIM), &Device::Cpu, 0).expect("segmenter");
    println!(
        "{:>8}  {:>12}  {:>16}  {:>8}",
        "points", "ncut (ms)", "transformer (ms)", "speed-up"
    );
    for n in sizes {
        let (xyz, features) = cloud(n, n as u64);
        let params = NcutParams {
            max_points: n,
            ..NcutParams::default()
        };
        let ncut_runs = if n > 5_000 { 3 } else { 5 };
        let ncut_times: Vec<Duration> = (0..ncut_runs)
            .map(|k| {
                let t = Instant::now();
                let r = ncut(&xyz, &features, HEADS, HEAD_DIM, &params, k);
                std::hint::black_box(r);
                t.elapsed()
            })
            .collect();
        let positions: Vec<[f32; 3]> = xyz
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let prototype = features[..HEADS * HEAD_DIM].to_vec();
        let _ = model.predict(&features, &positions, &prototype);
        let tf_times: Vec<Duration> = (0..7)
            .map(|_| {
                let t = Instant::now();
                let p = model
                    .predict(&features, &positions, &prototype)
                    .expect("predict");
                std::hint::black_box(p);
                t.elapsed()
            })
            .collect();
        let (a, b) = (median(ncut_times), median(tf_times));
        println!(
            "{n:>8}  {:>12.1}  {:>16.1}  {:>7.0}x",
            a.as_secs_f64() * 1e3,
            b.as_secs_f64() * 1e3,
            a.as_secs_f64() / b.as_secs_f64()
        );
    }
}

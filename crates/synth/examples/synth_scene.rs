//! Generates one synthetic scene:
//! `synth_scene OUT_DIR [SEED] [FRAMES] [--no-video] [--ss=N] [--size=WxH] [--clutter=N]`.

use std::path::PathBuf;
use std::time::Instant;

use autorecon_synth::{SceneSpec, generate};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let positional: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let Some(out) = positional.first() else {
        eprintln!(
            "usage: synth_scene OUT_DIR [SEED] [FRAMES] [--no-video] [--ss=N] [--size=WxH] [--clutter=N]"
        );
        std::process::exit(2);
    };
    let mut spec = SceneSpec::default();
    if let Some(s) = positional.get(1) {
        spec.seed = s.parse().expect("seed must be an integer");
    }
    if let Some(f) = positional.get(2) {
        spec.frames = f.parse().expect("frames must be an integer");
    }
    spec.video = !args.iter().any(|a| a == "--no-video");
    for a in &args {
        if let Some(v) = a.strip_prefix("--ss=") {
            spec.supersample = v.parse().expect("--ss takes an integer");
        } else if let Some(v) = a.strip_prefix("--clutter=") {
            spec.clutter = v.parse().expect("--clutter takes an integer");
        } else if let Some((w, h)) = a.strip_prefix("--size=").and_then(|v| v.split_once('x')) {
            spec.width = w.parse().expect("--size takes WxH");
            spec.height = h.parse().expect("--size takes WxH");
        }
    }
    let start = Instant::now();
    match generate(&spec, &PathBuf::from(out)) {
        Ok(s) => println!(
            "{} frames, {} object triangles, mean mask {} px, {:.2} s",
            s.frames,
            s.object_triangles,
            s.mask_pixels.iter().sum::<u64>() / s.frames.max(1) as u64,
            start.elapsed().as_secs_f64()
        ),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}

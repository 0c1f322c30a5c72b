//! Runs the SfM stage on a folder of frames: `cargo run -p autorecon-sfm --example sfm --
//! FRAMES OUT [--known cameras.json] [--threads N]`.

use std::path::PathBuf;

use autorecon_geometry::CamerasFile;
use autorecon_sfm::{SfmOptions, SfmProgress, run_sfm};

struct Print;

impl SfmProgress for Print {
    fn report(&mut self, fraction: f64, message: &str) {
        eprintln!("{:5.1}% {message}", fraction * 100.0);
    }
    fn should_stop(&self) -> bool {
        false
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: sfm FRAMES OUT [--known cameras.json] [--threads N]");
        std::process::exit(2);
    }
    let mut opts = SfmOptions::default();
    let mut known = None;
    let mut i = 2;
    while i + 1 < args.len() {
        match args[i].as_str() {
            "--known" => {
                known = Some(CamerasFile::read(&PathBuf::from(&args[i + 1])).expect("cameras.json"))
            }
            "--threads" => opts.threads = Some(args[i + 1].parse().expect("threads")),
            other => panic!("unknown option {other}"),
        }
        i += 2;
    }
    match run_sfm(
        &PathBuf::from(&args[0]),
        &[],
        known.as_ref(),
        &PathBuf::from(&args[1]),
        &opts,
        &mut Print,
    ) {
        Ok(report) => println!("{}", serde_json::to_string_pretty(&report).unwrap()),
        Err(e) => {
            eprintln!("error ({}): {e}", e.code());
            std::process::exit(1);
        }
    }
}

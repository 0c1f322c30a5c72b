//! Ingests one video or zip of frames and prints how long it took:
//! `cargo run --release -p autorecon-media --example ingest -- INPUT OUT_DIR [MAX_FRAMES]`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use autorecon_media::{IngestOptions, NoProgress, ingest_images_zip, ingest_video};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(input), Some(out)) = (args.first(), args.get(1)) else {
        eprintln!("usage: ingest INPUT OUT_DIR [MAX_FRAMES]");
        return ExitCode::FAILURE;
    };
    let (input, out) = (PathBuf::from(input), PathBuf::from(out));
    let mut opts = IngestOptions::default();
    if let Some(max) = args.get(2).and_then(|m| m.parse().ok()) {
        opts.max_frames = max;
    }
    let start = Instant::now();
    let result = if input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("zip"))
    {
        ingest_images_zip(&input, &out, &opts, &mut NoProgress)
    } else {
        ingest_video(&input, &out, &opts, &mut NoProgress)
    };
    match result {
        Ok(report) => {
            let seconds = start.elapsed().as_secs_f64();
            println!(
                "{} source frames {}x{} -> {} frames {}x{} in {seconds:.2} s ({:.1} source frames/s)",
                report.source_frame_count,
                report.source_width,
                report.source_height,
                report.frames.len(),
                report.width,
                report.height,
                report.source_frame_count as f64 / seconds
            );
            ExitCode::SUCCESS
        }
        Err(err) => {
            eprintln!("error: {err}");
            ExitCode::FAILURE
        }
    }
}

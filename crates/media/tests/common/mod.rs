#![allow(dead_code)]

use std::fs;
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use autorecon_media::Progress;
use image::{ImageFormat, RgbImage};
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipWriter};

/// Runs ffmpeg with `args` after the usual quiet flags and panics if it fails.
pub fn ffmpeg(args: &[&str]) {
    let out = Command::new("ffmpeg")
        .args(["-nostdin", "-hide_banner", "-v", "error", "-y"])
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("ffmpeg runs");
    assert!(
        out.status.success(),
        "ffmpeg {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Encodes a lavfi source graph into `dir/name` with libx264 (B-frames included).
pub fn video(dir: &Path, name: &str, source: &str, extra: &[&str]) -> PathBuf {
    let path = dir.join(name);
    let mut args = vec![
        "-f", "lavfi", "-i", source, "-c:v", "libx264", "-pix_fmt", "yuv420p",
    ];
    args.extend_from_slice(extra);
    args.push(path.to_str().unwrap());
    ffmpeg(&args);
    path
}

/// A phone-style clip: stored landscape with a display matrix that turns it by 90°.
pub fn rotated(dir: &Path, source: &str) -> PathBuf {
    let plain = video(dir, "plain.mp4", source, &[]);
    let path = dir.join("rotated.mp4");
    ffmpeg(&[
        "-i",
        plain.to_str().unwrap(),
        "-c",
        "copy",
        "-metadata:s:v",
        "rotate=90",
        path.to_str().unwrap(),
    ]);
    path
}

pub fn png(image: &RgbImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A `w`x`h` image whose checkerboard contrast is `contrast` on a background `base`.
pub fn checker(w: u32, h: u32, base: u8, contrast: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let v = if (x + y) % 2 == 0 {
            base.saturating_add(contrast)
        } else {
            base
        };
        image::Rgb([v, v, v])
    })
}

pub enum Entry<'a> {
    File(&'a str, Vec<u8>),
    Dir(&'a str),
    Symlink(&'a str, &'a str),
}

pub fn zip(path: &Path, entries: &[Entry<'_>]) {
    let mut writer = ZipWriter::new(fs::File::create(path).unwrap());
    let options = SimpleFileOptions::default().compression_method(CompressionMethod::Deflated);
    for entry in entries {
        match entry {
            Entry::File(name, data) => {
                writer.start_file(*name, options).unwrap();
                writer.write_all(data).unwrap();
            }
            Entry::Dir(name) => writer.add_directory(*name, options).unwrap(),
            Entry::Symlink(name, target) => writer.add_symlink(*name, *target, options).unwrap(),
        }
    }
    writer.finish().unwrap();
}

/// Records every report and cancels once `canceled` has been asked `cancel_after` times.
#[derive(Default)]
pub struct Recorder {
    pub reports: Vec<(f32, String)>,
    pub cancel_after: Option<usize>,
    pub asked: std::cell::Cell<usize>,
}

impl Progress for Recorder {
    fn report(&mut self, fraction: f32, message: &str) {
        self.reports.push((fraction, message.to_string()));
    }

    fn canceled(&self) -> bool {
        self.asked.set(self.asked.get() + 1);
        self.cancel_after.is_some_and(|n| self.asked.get() > n)
    }
}

impl Recorder {
    pub fn assert_complete(&self) {
        assert!(!self.reports.is_empty());
        assert!(
            self.reports.windows(2).all(|w| w[0].0 <= w[1].0),
            "progress went backwards: {:?}",
            self.reports
        );
        assert!(self.reports.iter().all(|(f, _)| (0.0..=1.0).contains(f)));
        assert_eq!(self.reports.last().unwrap().0, 1.0);
    }
}

/// Processes whose command line mentions `needle`, e.g. a test's private input path.
pub fn processes_mentioning(needle: &str) -> Vec<String> {
    let mut found = Vec::new();
    for entry in fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmdline) = fs::read(entry.path().join("cmdline")) {
            let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
            if cmdline.contains(needle) && !cmdline.contains("cargo") {
                found.push(cmdline);
            }
        }
    }
    found
}

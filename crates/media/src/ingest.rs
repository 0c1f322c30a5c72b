//! Turning an upload into the pipeline's frames: `out_dir/images/NNN.png` at working
//! resolution plus `out_dir/ingest.json`.

use std::fs;
use std::io::{self, Cursor};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use image::imageops::{self, FilterType};
use image::{DynamicImage, ImageError, ImageFormat, ImageReader, RgbImage};
use serde::{Deserialize, Serialize};

use crate::MediaError;
use crate::archive::{self, ZipLimits};
use crate::error::lowercase_first;
use crate::frames::{bins, frame_file, select_sharpest, variance_of_laplacian, working_size};
use crate::probe::{self, FORMAT_WHITELIST, ProbeLimits, VideoInfo};
use crate::process::{self, ChildGuard, FFMPEG, Streamed};

#[derive(Debug, Clone)]
pub struct IngestOptions {
    /// At most this many frames are kept; longer inputs keep the sharpest frame of each of
    /// `max_frames` equal bins.
    pub max_frames: usize,
    /// Frames are downscaled (never upscaled) to at most this many pixels.
    pub max_pixels: u64,
    /// Fewer kept frames than this is [`MediaError::TooFewFrames`].
    pub min_frames: usize,
    /// The time each ffmpeg run may take.
    pub timeout: Duration,
    pub probe: ProbeLimits,
    /// Where the stderr of an ffmpeg run that failed is kept (`ffmpeg-<pass>.log`); the error
    /// names the file instead of quoting it.
    pub log_dir: Option<PathBuf>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        Self {
            max_frames: 120,
            max_pixels: 720_000,
            min_frames: 3,
            timeout: Duration::from_secs(600),
            probe: ProbeLimits::default(),
            log_dir: None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IngestedFrame {
    /// Position in the output, from 0.
    pub index: usize,
    /// Decoded frame number in the video, or position among the sorted image entries of a zip.
    pub source_index: u64,
    /// Path relative to the output folder, e.g. `images/000.png`.
    pub file: String,
    /// Variance of the Laplacian of the frame's grey levels at working resolution.
    pub sharpness: f64,
    /// The zip entry the frame came from.
    pub source_name: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IngestReport {
    /// `video` or `images`.
    pub source_kind: String,
    pub source_width: u32,
    pub source_height: u32,
    /// Working resolution of the written frames.
    pub width: u32,
    pub height: u32,
    /// Frames decoded from the video, or images in the zip.
    pub source_frame_count: u64,
    pub frames: Vec<IngestedFrame>,
    pub video: Option<VideoInfo>,
}

/// Where a long ingest reports how far it is and learns that it should stop.
pub trait Progress {
    /// `fraction` is in [0, 1] for the ingest as a whole.
    fn report(&mut self, fraction: f32, message: &str);
    fn canceled(&self) -> bool;
}

/// A [`Progress`] that ignores reports and never cancels.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn report(&mut self, _fraction: f32, _message: &str) {}

    fn canceled(&self) -> bool {
        false
    }
}

/// Share of the progress bar taken by the first (sharpness) pass over a video.
const SCAN_SHARE: f32 = 0.7;
const STAGING_DIR: &str = ".ingest-staging";
const REPORT_FILE: &str = "ingest.json";
const IMAGES_DIR: &str = "images";
const MAX_IMAGE_SIDE: u32 = 16_384;
const MAX_IMAGE_ALLOC: u64 = 1024 * 1024 * 1024;

/// Probes a video, keeps at most `opts.max_frames` of its frames and writes them to `out_dir`.
///
/// Decodes twice: once to grey at working size to score every frame, once to colour with
/// a `select` filter for the chosen ones. The output is assembled in `out_dir/.ingest-staging`
/// and moved into place only on success, replacing an earlier ingest's output; on failure
/// `out_dir` is left as it was (created if missing). One ingest per `out_dir` at a time.
pub fn ingest_video(
    input: &Path,
    out_dir: &Path,
    opts: &IngestOptions,
    progress: &mut dyn Progress,
) -> Result<IngestReport, MediaError> {
    check_options(opts)?;
    progress.report(0.0, "probing video");
    let probed = probe::probe(input, &opts.probe)?;
    let info = probed.info;
    let (width, height) = working_size(info.width, info.height, opts.max_pixels);
    let (w, h) = (width as usize, height as usize);
    let staging = Staging::new(out_dir)?;

    let expected = info.frame_count.max(1) as usize;
    let mut sharpness = Vec::with_capacity(expected.min(100_000));
    let mut bar = Bar::new(0.0, SCAN_SHARE);
    let mut cmd = decode_command(
        input,
        probed.stream_index,
        &format!("scale={width}:{height}:flags=area,format=gray"),
        "gray",
    );
    let guard = ChildGuard::spawn(&mut cmd, FFMPEG, opts.timeout)?;
    let scanned = process::stream_frames(
        guard,
        w * h,
        progress,
        move |gray| variance_of_laplacian(&gray, w, h),
        &mut |score, progress| {
            sharpness.push(score);
            bar.update(progress, sharpness.len(), expected, "scoring frames");
            Ok(())
        },
    )?;
    check_decode(&scanned, input, opts, "scan")?;
    let decoded = sharpness.len();
    if decoded == 0 {
        return Err(MediaError::invalid(
            "no frame of the video could be decoded: export it again or upload another file",
        ));
    }

    let chosen = select_sharpest(&sharpness, opts.max_frames);
    if chosen.len() < opts.min_frames {
        return Err(MediaError::TooFewFrames {
            found: chosen.len(),
            needed: opts.min_frames,
        });
    }
    let scale =
        format!("scale={width}:{height}:flags=area+accurate_rnd+full_chroma_int,format=rgb24");
    let filter = if chosen.len() == decoded {
        scale
    } else {
        let picks = chosen.iter().map(|n| format!("eq(n\\,{n})")).collect();
        format!("select={},{scale}", sum_expression(picks))
    };
    let mut frames = Vec::with_capacity(chosen.len());
    let mut bar = Bar::new(SCAN_SHARE, 1.0);
    let mut cmd = decode_command(input, probed.stream_index, &filter, "rgb24");
    let guard = ChildGuard::spawn(&mut cmd, FFMPEG, opts.timeout)?;
    let written = process::stream_frames(
        guard,
        w * h * 3,
        progress,
        |rgb| rgb,
        &mut |rgb, progress| {
            let index = frames.len();
            let Some(&source) = chosen.get(index) else {
                return Err(MediaError::Tool {
                    tool: FFMPEG,
                    message: format!(
                        "the select filter passed more than the {} chosen frames",
                        chosen.len()
                    ),
                });
            };
            let file = frame_file(index, chosen.len());
            write_png(&staging.path(&file), width, height, rgb)?;
            frames.push(IngestedFrame {
                index,
                source_index: source as u64,
                file,
                sharpness: sharpness[source],
                source_name: None,
            });
            bar.update(progress, frames.len(), chosen.len(), "writing frames");
            Ok(())
        },
    )?;
    check_decode(&written, input, opts, "decode")?;
    if frames.len() != chosen.len() {
        return Err(MediaError::Tool {
            tool: FFMPEG,
            message: format!(
                "the second decode gave {} of the {} chosen frames",
                frames.len(),
                chosen.len()
            ),
        });
    }

    let report = IngestReport {
        source_kind: "video".into(),
        source_width: info.width,
        source_height: info.height,
        width,
        height,
        source_frame_count: decoded as u64,
        frames,
        video: Some(info),
    };
    staging.commit(&report)?;
    progress.report(1.0, "frames extracted");
    Ok(report)
}

/// [`ingest_images_zip_with_limits`] with the default [`ZipLimits`].
pub fn ingest_images_zip(
    input: &Path,
    out_dir: &Path,
    opts: &IngestOptions,
    progress: &mut dyn Progress,
) -> Result<IngestReport, MediaError> {
    ingest_images_zip_with_limits(input, out_dir, opts, &ZipLimits::default(), progress)
}

/// Validates a zip of frames, keeps at most `opts.max_frames` of them (the sharpest of each
/// bin, in name order) and writes them to `out_dir` at working size.
///
/// All images must have one size (after their EXIF orientation is applied). Output is
/// written as in [`ingest_video`]: all of it on success, none of it on failure.
pub fn ingest_images_zip_with_limits(
    input: &Path,
    out_dir: &Path,
    opts: &IngestOptions,
    limits: &ZipLimits,
    progress: &mut dyn Progress,
) -> Result<IngestReport, MediaError> {
    check_options(opts)?;
    progress.report(0.0, "checking images");
    let mut archive = archive::open(input)?;
    let entries = archive::scan(&archive, limits)?;
    let count = entries.len();
    let kept = count.min(opts.max_frames);
    if kept < opts.min_frames {
        return Err(MediaError::TooFewFrames {
            found: kept,
            needed: opts.min_frames,
        });
    }
    let staging = Staging::new(out_dir)?;

    let mut sizes: Option<((u32, u32), (u32, u32))> = None;
    let mut total_read = 0u64;
    let mut done = 0usize;
    let mut bar = Bar::new(0.0, 1.0);
    let mut frames = Vec::with_capacity(kept);
    for bin in bins(count, opts.max_frames) {
        let mut best: Option<(f64, usize, RgbImage)> = None;
        for position in bin {
            if progress.canceled() {
                return Err(MediaError::Canceled);
            }
            let entry = &entries[position];
            let data = archive::read_entry(&mut archive, entry, limits, &mut total_read)?;
            let image = decode_image(&data, &entry.name)?;
            let source = image.dimensions();
            let ((first, first_name), work) = match sizes {
                Some((first, work)) => ((first, entries[0].name.as_str()), work),
                None => {
                    let work = working_size(source.0, source.1, opts.max_pixels);
                    sizes = Some((source, work));
                    ((source, entry.name.as_str()), work)
                }
            };
            if source != first {
                return Err(MediaError::invalid(format!(
                    "the images differ in size: {first_name:?} is {}x{} but {:?} is {}x{}, all frames must come from one camera at one resolution",
                    first.0, first.1, entry.name, source.0, source.1
                )));
            }
            let image = if work == source {
                image
            } else {
                imageops::resize(&image, work.0, work.1, FilterType::CatmullRom)
            };
            let gray = imageops::grayscale(&image);
            let score = variance_of_laplacian(gray.as_raw(), work.0 as usize, work.1 as usize);
            if best.as_ref().is_none_or(|(top, _, _)| score > *top) {
                best = Some((score, position, image));
            }
            done += 1;
            bar.update(progress, done, count, "reading images");
        }
        let Some((score, position, image)) = best else {
            continue;
        };
        let index = frames.len();
        let file = frame_file(index, kept);
        let (w, h) = image.dimensions();
        write_png(&staging.path(&file), w, h, image.into_raw())?;
        frames.push(IngestedFrame {
            index,
            source_index: position as u64,
            file,
            sharpness: score,
            source_name: Some(entries[position].name.clone()),
        });
    }

    let ((source_width, source_height), (width, height)) =
        sizes.ok_or_else(|| MediaError::invalid("the zip archive contains no images"))?;
    let report = IngestReport {
        source_kind: "images".into(),
        source_width,
        source_height,
        width,
        height,
        source_frame_count: count as u64,
        frames,
        video: None,
    };
    staging.commit(&report)?;
    progress.report(1.0, "frames extracted");
    Ok(report)
}

fn check_options(opts: &IngestOptions) -> Result<(), MediaError> {
    if opts.max_frames == 0 {
        return Err(MediaError::invalid("max_frames must be at least 1"));
    }
    Ok(())
}

fn decode_command(input: &Path, stream_index: usize, filter: &str, pix_fmt: &str) -> Command {
    let mut cmd = process::command(FFMPEG);
    cmd.args([
        "-nostdin",
        "-hide_banner",
        "-nostats",
        "-v",
        "error",
        "-protocol_whitelist",
        "file",
        "-format_whitelist",
        FORMAT_WHITELIST,
        "-i",
    ])
    .arg(process::file_url(input))
    .args(["-map", &format!("0:{stream_index}")])
    .args(["-fps_mode", "passthrough", "-vf", filter])
    .args(["-f", "rawvideo", "-pix_fmt", pix_fmt, "pipe:1"]);
    cmd
}

/// Joins terms with `+` as a tree of parenthesised groups: ffmpeg's expression parser
/// refuses more than about 100 terms in one sum.
fn sum_expression(mut terms: Vec<String>) -> String {
    const FAN_OUT: usize = 32;
    while terms.len() > FAN_OUT {
        terms = terms
            .chunks(FAN_OUT)
            .map(|group| format!("({})", group.join("+")))
            .collect();
    }
    terms.join("+")
}

fn check_decode(
    streamed: &Streamed,
    input: &Path,
    opts: &IngestOptions,
    pass: &str,
) -> Result<(), MediaError> {
    if !streamed.status.success() {
        let url = process::file_url(input).to_string_lossy().into_owned();
        let reason = process::reason(&streamed.stderr, &url);
        let log = keep_log(opts, pass, &streamed.stderr.replace(&url, "input"));
        let damaged = [
            "Invalid data",
            "partial file",
            "corrupt",
            "Error while decoding",
        ]
        .iter()
        .any(|sign| streamed.stderr.contains(sign));
        return Err(if damaged {
            MediaError::invalid(format!(
                "the video could not be decoded ({reason}{log}): export it again or upload another file"
            ))
        } else {
            MediaError::Tool {
                tool: FFMPEG,
                message: format!("exited with {} ({reason}{log})", streamed.status),
            }
        });
    }
    if streamed.partial {
        return Err(MediaError::Tool {
            tool: FFMPEG,
            message: "the raw frame stream ended in the middle of a frame".into(),
        });
    }
    Ok(())
}

/// Writes a failed run's stderr to `log_dir/ffmpeg-<pass>.log`; returns `; its log:
/// logs/...` for the message, or nothing when there is no log folder or it cannot be
/// written.
fn keep_log(opts: &IngestOptions, pass: &str, stderr: &str) -> String {
    let Some(dir) = &opts.log_dir else {
        return String::new();
    };
    let name = format!("ffmpeg-{pass}.log");
    match fs::create_dir_all(dir).and_then(|()| fs::write(dir.join(&name), stderr)) {
        Ok(()) => format!("; its log: logs/{name}"),
        Err(err) => {
            tracing::warn!(error = %err, dir = %dir.display(), "cannot keep the ffmpeg log");
            String::new()
        }
    }
}

fn decode_image(data: &[u8], name: &str) -> Result<RgbImage, MediaError> {
    let not_image = |detail: String| {
        MediaError::invalid(format!(
            "the zip entry {name:?} is not a readable jpg or png image ({}): export the frame again",
            lowercase_first(&detail)
        ))
    };
    let mut reader = ImageReader::new(Cursor::new(data))
        .with_guessed_format()
        .map_err(|err| not_image(err.to_string()))?;
    if !matches!(reader.format(), Some(ImageFormat::Png | ImageFormat::Jpeg)) {
        return Err(not_image("unknown content".into()));
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    let decode = || -> Result<DynamicImage, ImageError> {
        let mut decoder = reader.into_decoder()?;
        let orientation = image::ImageDecoder::orientation(&mut decoder)?;
        let mut image = DynamicImage::from_decoder(decoder)?;
        image.apply_orientation(orientation);
        Ok(image)
    };
    match decode() {
        Ok(image) if image.width().min(image.height()) < crate::probe::MIN_FRAME_SIDE => {
            Err(MediaError::invalid(format!(
                "the zip entry {name:?} is {}x{}, smaller than {} pixels a side: upload the original photos, not thumbnails",
                image.width(),
                image.height(),
                crate::probe::MIN_FRAME_SIDE
            )))
        }
        Ok(image) => Ok(image.into_rgb8()),
        Err(ImageError::Limits(err)) => Err(MediaError::invalid(format!(
            "the zip entry {name:?} is too large to decode ({}): use images of at most {MAX_IMAGE_SIDE} pixels a side",
            lowercase_first(&err.to_string())
        ))),
        Err(err) => Err(not_image(err.to_string())),
    }
}

fn write_png(path: &Path, width: u32, height: u32, rgb: Vec<u8>) -> Result<(), MediaError> {
    let image = RgbImage::from_raw(width, height, rgb)
        .ok_or_else(|| MediaError::Image("frame buffer does not match its size".into()))?;
    image
        .save_with_format(path, ImageFormat::Png)
        .map_err(|err| match err {
            ImageError::IoError(err) => MediaError::Io(err),
            err => MediaError::Image(format!("cannot write {}: {err}", path.display())),
        })
}

/// Throttles progress reports to about one per percent.
struct Bar {
    start: f32,
    end: f32,
    last: f32,
}

impl Bar {
    fn new(start: f32, end: f32) -> Self {
        Self {
            start,
            end,
            last: f32::NEG_INFINITY,
        }
    }

    fn update(&mut self, progress: &mut dyn Progress, done: usize, total: usize, message: &str) {
        let share = (done as f32 / total.max(1) as f32).min(1.0);
        let fraction = self.start + (self.end - self.start) * share;
        if fraction - self.last >= 0.01 || done == total {
            self.last = fraction;
            progress.report(fraction, message);
        }
    }
}

/// A folder inside `out_dir` that collects the output and is moved into place only on
/// success; dropped uncommitted, it is removed.
struct Staging {
    out_dir: PathBuf,
    root: PathBuf,
    committed: bool,
}

impl Staging {
    fn new(out_dir: &Path) -> Result<Self, MediaError> {
        let root = out_dir.join(STAGING_DIR);
        remove_dir_if_present(&root)?;
        fs::create_dir_all(root.join(IMAGES_DIR))?;
        Ok(Self {
            out_dir: out_dir.to_path_buf(),
            root,
            committed: false,
        })
    }

    fn path(&self, file: &str) -> PathBuf {
        self.root.join(file)
    }

    /// Replaces any earlier `images/` and `ingest.json`; `ingest.json` goes last, so that
    /// its presence means the frames are complete.
    fn commit(mut self, report: &IngestReport) -> Result<(), MediaError> {
        let json = serde_json::to_vec_pretty(report).map_err(io::Error::other)?;
        fs::write(self.root.join(REPORT_FILE), json)?;
        let images = self.out_dir.join(IMAGES_DIR);
        let report_file = self.out_dir.join(REPORT_FILE);
        remove_file_if_present(&report_file)?;
        remove_dir_if_present(&images)?;
        fs::rename(self.root.join(IMAGES_DIR), &images)?;
        if let Err(err) = fs::rename(self.root.join(REPORT_FILE), &report_file) {
            let _ = fs::remove_dir_all(&images);
            return Err(err.into());
        }
        self.committed = true;
        fs::remove_dir_all(&self.root)?;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.root);
        }
    }
}

fn remove_dir_if_present(path: &Path) -> io::Result<()> {
    match fs::remove_dir_all(path) {
        Err(err) if err.kind() != io::ErrorKind::NotFound => Err(err),
        _ => Ok(()),
    }
}

fn remove_file_if_present(path: &Path) -> io::Result<()> {
    match fs::remove_file(path) {
        Err(err) if err.kind() != io::ErrorKind::NotFound => Err(err),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_stay_shallow() {
        let terms = |n: usize| (0..n).map(|i| i.to_string()).collect::<Vec<_>>();
        assert_eq!(sum_expression(terms(3)), "0+1+2");
        let big = sum_expression(terms(1000));
        assert!(big.starts_with("(0+1+"), "{big}");
        assert_eq!(big.matches('(').count(), 32);
        for n in [33, 1025, 40_000] {
            let expr = sum_expression(terms(n));
            assert!(widest_sum(&expr) <= 32, "{n} terms");
        }
    }

    /// The most terms in any one parenthesised sum.
    fn widest_sum(expr: &str) -> usize {
        let mut stack = vec![1];
        let mut widest = 1;
        for c in expr.chars() {
            match c {
                '(' => stack.push(1),
                ')' => widest = widest.max(stack.pop().unwrap()),
                '+' => *stack.last_mut().unwrap() += 1,
                _ => {}
            }
        }
        widest.max(stack[0])
    }

    #[test]
    fn a_failed_run_s_log_is_kept_and_named_only_with_a_log_folder() {
        let dir = tempfile::tempdir().unwrap();
        let without = IngestOptions::default();
        assert_eq!(keep_log(&without, "scan", "boom"), "");
        let with = IngestOptions {
            log_dir: Some(dir.path().join("logs")),
            ..IngestOptions::default()
        };
        assert_eq!(
            keep_log(&with, "scan", "line one\nboom\n"),
            "; its log: logs/ffmpeg-scan.log"
        );
        let kept = fs::read_to_string(dir.path().join("logs/ffmpeg-scan.log")).unwrap();
        assert_eq!(kept, "line one\nboom\n");
    }
}

//! Deciding whether an uploaded file is a video we accept, with ffprobe.

use std::collections::HashMap;
use std::path::Path;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::MediaError;
use crate::process::{self, FFPROBE};

/// The demuxers we accept, as ffmpeg's `format_whitelist` option. Everything else (image2,
/// concat, hls, tty, ...) is refused before a demuxer can open further files.
pub(crate) const FORMAT_WHITELIST: &str = "mov,mp4,m4a,3gp,3g2,mj2,matroska,webm,avi";

const ACCEPTED_FORMATS: [&str; 3] = ["mov,mp4,m4a,3gp,3g2,mj2", "matroska,webm", "avi"];
const ACCEPTED_HINT: &str = "upload a video in mp4, mov, mkv, webm or avi";

/// The smallest frame side accepted, in pixels: below it no feature detector finds anything to
/// match.
pub const MIN_FRAME_SIDE: u32 = 16;

/// Bounds on what a video may be before any decoding starts.
#[derive(Debug, Clone)]
pub struct ProbeLimits {
    pub max_duration_s: f64,
    pub max_width: u32,
    pub max_height: u32,
    pub max_frames: u64,
    /// The time ffprobe may take.
    pub timeout: Duration,
}

impl Default for ProbeLimits {
    fn default() -> Self {
        Self {
            max_duration_s: 600.0,
            max_width: 7680,
            max_height: 7680,
            max_frames: 100_000,
            timeout: Duration::from_secs(30),
        }
    }
}

/// What ffprobe says about the video stream of an accepted file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VideoInfo {
    /// `mp4`, `mov`, `matroska` or `avi`.
    pub container: String,
    /// ffmpeg's codec name, e.g. `h264`.
    pub codec: String,
    /// Display size: a stream rotated by 90° reports its size after rotation, the size frames
    /// decode to.
    pub width: u32,
    pub height: u32,
    pub duration_s: f64,
    /// Packets counted in the stream, which for video is one per frame.
    pub frame_count: u64,
    pub fps: f64,
}

pub(crate) struct Probed {
    pub info: VideoInfo,
    /// ffmpeg's index of the stream `info` describes, for `-map 0:N`.
    pub stream_index: usize,
}

/// Probes `path` with ffprobe and checks it against `limits`.
///
/// Reads the whole file once (`-count_packets`, demuxing only), so the frame count is real
/// rather than what a header claims.
pub fn probe_video(path: &Path, limits: &ProbeLimits) -> Result<VideoInfo, MediaError> {
    probe(path, limits).map(|probed| probed.info)
}

pub(crate) fn probe(path: &Path, limits: &ProbeLimits) -> Result<Probed, MediaError> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(MediaError::invalid(format!(
            "{} is not a regular file",
            path.display()
        )));
    }
    if meta.len() == 0 {
        return Err(MediaError::invalid(
            "the file is empty: upload the video again",
        ));
    }
    let url = process::file_url(path);
    let mut cmd = process::command(FFPROBE);
    cmd.args([
        "-hide_banner",
        "-v",
        "error",
        "-protocol_whitelist",
        "file",
        "-format_whitelist",
        FORMAT_WHITELIST,
        "-show_format",
        "-show_streams",
        "-count_packets",
        "-of",
        "json",
    ])
    .arg(&url);
    let out = process::run_capture(&mut cmd, FFPROBE, limits.timeout)?;
    if !out.status.success() {
        return Err(unreadable(&out.stderr, &url.to_string_lossy()));
    }
    let parsed: ProbeOutput =
        serde_json::from_slice(&out.stdout).map_err(|err| MediaError::Tool {
            tool: FFPROBE,
            message: format!("unexpected json output: {err}"),
        })?;
    check(parsed, limits)
}

/// Turns ffprobe's complaint about an unreadable file into a message for a person.
fn unreadable(stderr: &str, url: &str) -> MediaError {
    // ffmpeg logs a refused demuxer as "[png_pipe @ 0x55d0] Format not on whitelist '...'".
    let refused = stderr.lines().find_map(|line| {
        line.contains("Format not on whitelist")
            .then(|| line.strip_prefix('[')?.split(" @ ").next())
            .flatten()
    });
    if let Some(format) = refused {
        return refused_format(format);
    }
    if stderr.contains("moov atom not found") {
        return MediaError::invalid(
            "the file has no mp4 index (moov atom): it is damaged or was cut off during upload, upload the complete video",
        );
    }
    MediaError::invalid(format!(
        "the file is not a video ffprobe can read ({}): {ACCEPTED_HINT}",
        process::reason(stderr, url)
    ))
}

fn refused_format(format: &str) -> MediaError {
    let what = if format.starts_with("image2") || format.ends_with("_pipe") {
        "the file is an image, not a video".to_string()
    } else if matches!(format, "concat" | "hls" | "dash" | "ffmetadata") {
        "the file is a playlist or list of files, not a video".to_string()
    } else {
        format!("the file is in the {format} format, which is not accepted")
    };
    MediaError::invalid(format!("{what}: {ACCEPTED_HINT}"))
}

fn check(parsed: ProbeOutput, limits: &ProbeLimits) -> Result<Probed, MediaError> {
    let format = parsed.format.unwrap_or_default();
    let format_name = format.format_name.clone().unwrap_or_default();
    if !ACCEPTED_FORMATS.contains(&format_name.as_str()) {
        return Err(refused_format(&format_name));
    }
    let stream = parsed
        .streams
        .iter()
        .find(|s| s.codec_type.as_deref() == Some("video") && !s.is_attached_picture())
        .ok_or_else(|| {
            MediaError::invalid("the file has no video stream: upload a video, not an audio file")
        })?;

    let (mut width, mut height) = (stream.width.unwrap_or(0), stream.height.unwrap_or(0));
    if width == 0 || height == 0 {
        return Err(MediaError::invalid(
            "the video stream has no picture size: the file is damaged, export it again",
        ));
    }
    if stream.rotation().rem_euclid(180) == 90 {
        std::mem::swap(&mut width, &mut height);
    }
    if width.min(height) < MIN_FRAME_SIDE {
        return Err(MediaError::invalid(format!(
            "the video is {width}x{height}, smaller than {MIN_FRAME_SIDE} pixels a side: upload the original recording, not a thumbnail"
        )));
    }
    if width > limits.max_width || height > limits.max_height {
        return Err(MediaError::invalid(format!(
            "the video is {width}x{height}, larger than the limit of {}x{}: record or export it at a lower resolution",
            limits.max_width, limits.max_height
        )));
    }

    let read_packets = stream.nb_read_packets.as_deref().and_then(parse_u64);
    let declared_frames = stream.nb_frames.as_deref().and_then(parse_u64);
    let frame_count = read_packets.or(declared_frames).unwrap_or(0);
    if frame_count == 0 {
        return Err(MediaError::invalid(
            "the video has no frames: the file is damaged or incomplete, upload it again",
        ));
    }
    if let Some(declared) = declared_frames {
        // Edit lists and the like can make the two differ a little; a cut-off upload loses many.
        if frame_count.saturating_mul(10) < declared.saturating_mul(9) {
            return Err(MediaError::invalid(format!(
                "the video is truncated: only {frame_count} of its {declared} frames are in the file, upload the complete file"
            )));
        }
    }
    if frame_count > limits.max_frames {
        return Err(MediaError::invalid(format!(
            "the video has {frame_count} frames, more than the limit of {}: upload a shorter clip",
            limits.max_frames
        )));
    }

    let fps = [
        stream.avg_frame_rate.as_deref(),
        stream.r_frame_rate.as_deref(),
    ]
    .into_iter()
    .flatten()
    .find_map(parse_rate);
    let duration_s = [format.duration.as_deref(), stream.duration.as_deref()]
        .into_iter()
        .flatten()
        .find_map(parse_seconds)
        .or_else(|| fps.map(|fps| frame_count as f64 / fps))
        .unwrap_or(0.0);
    if duration_s > limits.max_duration_s {
        return Err(MediaError::invalid(format!(
            "the video is {duration_s:.1} s long, longer than the limit of {:.0} s: upload a shorter clip",
            limits.max_duration_s
        )));
    }
    let fps = fps
        .or_else(|| (duration_s > 0.0).then(|| frame_count as f64 / duration_s))
        .unwrap_or(0.0);

    let container = match format_name.as_str() {
        "mov,mp4,m4a,3gp,3g2,mj2" => {
            let brand = format.tags.get("major_brand").map(|b| b.trim());
            if brand == Some("qt") { "mov" } else { "mp4" }
        }
        "matroska,webm" => "matroska",
        other => other,
    };
    Ok(Probed {
        info: VideoInfo {
            container: container.to_string(),
            codec: stream.codec_name.clone().unwrap_or_default(),
            width,
            height,
            duration_s,
            frame_count,
            fps,
        },
        stream_index: stream.index,
    })
}

fn parse_u64(s: &str) -> Option<u64> {
    s.trim().parse().ok()
}

fn parse_seconds(s: &str) -> Option<f64> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|d| d.is_finite() && *d >= 0.0)
}

/// Parses ffprobe's `30000/1001`; `0/0` means unknown.
fn parse_rate(s: &str) -> Option<f64> {
    let (num, den) = s.split_once('/')?;
    let (num, den): (f64, f64) = (num.trim().parse().ok()?, den.trim().parse().ok()?);
    let rate = num / den;
    (rate.is_finite() && rate > 0.0).then_some(rate)
}

#[derive(Debug, Deserialize)]
struct ProbeOutput {
    #[serde(default)]
    streams: Vec<ProbeStream>,
    format: Option<ProbeFormat>,
}

#[derive(Debug, Default, Deserialize)]
struct ProbeFormat {
    format_name: Option<String>,
    duration: Option<String>,
    #[serde(default)]
    tags: HashMap<String, String>,
}

#[derive(Debug, Deserialize)]
struct ProbeStream {
    index: usize,
    codec_type: Option<String>,
    codec_name: Option<String>,
    width: Option<u32>,
    height: Option<u32>,
    avg_frame_rate: Option<String>,
    r_frame_rate: Option<String>,
    duration: Option<String>,
    nb_frames: Option<String>,
    nb_read_packets: Option<String>,
    #[serde(default)]
    disposition: HashMap<String, i64>,
    #[serde(default)]
    tags: HashMap<String, String>,
    #[serde(default)]
    side_data_list: Vec<serde_json::Value>,
}

impl ProbeStream {
    fn is_attached_picture(&self) -> bool {
        self.disposition.get("attached_pic").copied().unwrap_or(0) != 0
    }

    /// Rotation in degrees from the display matrix, or the older `rotate` tag.
    fn rotation(&self) -> i64 {
        self.side_data_list
            .iter()
            .find_map(|side| side.get("rotation")?.as_f64())
            .map(|r| r.round() as i64)
            .or_else(|| self.tags.get("rotate")?.trim().parse().ok())
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_rates() {
        assert_eq!(parse_rate("25/1"), Some(25.0));
        assert!((parse_rate("30000/1001").unwrap() - 29.97).abs() < 0.01);
        assert_eq!(parse_rate("0/0"), None);
        assert_eq!(parse_rate("garbage"), None);
    }

    #[test]
    fn names_refused_formats() {
        let err = unreadable(
            "[png_pipe @ 0x55d0] Format not on whitelist 'mov'\nfile:x.png: Invalid argument\n",
            "file:x.png",
        );
        assert!(err.to_string().contains("an image"), "{err}");
        let err = unreadable("[concat @ 0x1] Format not on whitelist 'mov'\n", "file:x");
        assert!(err.to_string().contains("playlist"), "{err}");
        let err = unreadable(
            "file:/srv/x.mp4: Invalid data found when processing input\n",
            "file:/srv/x.mp4",
        );
        assert_eq!(
            err.to_string(),
            "the file is not a video ffprobe can read (invalid data found when processing input): \
             upload a video in mp4, mov, mkv, webm or avi"
        );
    }
}

//! A capture recorded the way a phone records one: a continuous video whose frames are
//! integrated over an open shutter along the moving orbit (motion blur), with sensor noise,
//! auto-exposure and white balance drifting over the clip, encoded as H.264 at a phone's
//! bitrate. Only the video and a mask per video frame are written.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use autorecon_geometry::Intrinsics;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;
use serde::Serialize;

use crate::orbit::{Orbit, Wobble};
use crate::render::{Light, World, render_colour, render_mask, write_png};
use crate::{SynthError, ffmpeg_error, io_err, pad_to_even};

/// How the phone's camera records.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhoneCamera {
    /// Frames per second of the video.
    pub fps: u32,
    /// Fraction of each frame interval the shutter is open (0.5 is 1/60 s at 30 fps).
    pub shutter: f64,
    /// Instants along the open shutter whose renders are averaged into a frame (1 is sharp).
    pub blur_samples: u32,
    /// Standard deviation of the sensor noise at mid-grey, in 8-bit levels; it grows with
    /// the signal (shot noise) from a floor (read noise).
    pub noise: f64,
    /// The largest excursion of auto-exposure from its mean over the clip, in stops.
    pub exposure_drift_stops: f64,
    /// The largest relative change of white balance's red and blue gains over the clip.
    pub white_balance_drift: f64,
    /// The H.264 stream's average bitrate in kbit/s.
    pub bitrate_kbps: u32,
}

impl Default for PhoneCamera {
    /// A phone's main camera filming 1080p at 30 fps indoors.
    fn default() -> Self {
        Self {
            fps: 30,
            shutter: 0.5,
            blur_samples: 4,
            noise: 3.0,
            exposure_drift_stops: 0.4,
            white_balance_drift: 0.06,
            bitrate_kbps: 16_000,
        }
    }
}

impl PhoneCamera {
    pub(crate) fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: &str| Err(SynthError::Spec(m.into()));
        if !(1..=240).contains(&self.fps) {
            return bad("phone fps must be 1 to 240");
        }
        if !(0.0..=1.0).contains(&self.shutter) {
            return bad("phone shutter must be a fraction of the frame interval, 0 to 1");
        }
        if !(1..=16).contains(&self.blur_samples) {
            return bad("phone blur_samples must be 1 to 16");
        }
        if !(0.0..=64.0).contains(&self.noise) {
            return bad("phone noise must be 0 to 64 levels");
        }
        if !(0.0..=3.0).contains(&self.exposure_drift_stops) {
            return bad("phone exposure drift must be 0 to 3 stops");
        }
        if !(0.0..=0.5).contains(&self.white_balance_drift) {
            return bad("phone white balance drift must be 0 to 0.5");
        }
        if !(100..=200_000).contains(&self.bitrate_kbps) {
            return bad("phone bitrate must be 100 to 200000 kbit/s");
        }
        Ok(())
    }
}

/// The camera's processing of one frame: exposure gain and white balance's per-channel
/// gains at the frame's time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub(crate) struct FrameTone {
    pub gain: f64,
    pub white_balance: [f64; 3],
}

/// Auto-exposure and white balance over the clip, smooth in time.
struct ToneDrift {
    exposure: Wobble,
    red: Wobble,
    blue: Wobble,
}

impl ToneDrift {
    fn new(seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x7068_6f6e_6500_0001);
        Self {
            exposure: Wobble::new(&mut rng, 3.0),
            red: Wobble::new(&mut rng, 2.0),
            blue: Wobble::new(&mut rng, 2.0),
        }
    }

    fn at(&self, camera: &PhoneCamera, s: f64) -> FrameTone {
        let wb = camera.white_balance_drift;
        FrameTone {
            gain: (camera.exposure_drift_stops * self.exposure.at(s)).exp2(),
            white_balance: [1.0 + wb * self.red.at(s), 1.0, 1.0 + wb * self.blue.at(s)],
        }
    }
}

/// One 8-bit frame from the exposure's mean colour (`[0, 1]` per channel): tone, then noise
/// whose variance grows with the signal, then quantisation. The noise is a function of
/// `(seed, frame)` alone.
pub(crate) fn develop(
    colour: &[f64],
    tone: FrameTone,
    noise: f64,
    seed: u64,
    frame: u64,
) -> Vec<u8> {
    let mut noise_source = NoiseSource::new(seed, frame);
    let sigma_mid = noise / 255.0;
    colour
        .chunks_exact(3)
        .flat_map(|px| {
            let mut out = [0u8; 3];
            for (ch, value) in out.iter_mut().enumerate() {
                let v = (px[ch] * tone.gain * tone.white_balance[ch]).clamp(0.0, 1.0);
                let sigma = sigma_mid * (0.25 + 1.5 * v).sqrt();
                let noisy = v + sigma * noise_source.normal();
                *value = (noisy * 255.0).round().clamp(0.0, 255.0) as u8;
            }
            out
        })
        .collect()
}

/// Standard normal deviates from a counter-based hash, cheap enough for every channel of
/// every pixel of a 1080p clip.
struct NoiseSource {
    state: u64,
    spare: Option<f64>,
}

impl NoiseSource {
    fn new(seed: u64, frame: u64) -> Self {
        Self {
            state: seed
                .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                .wrapping_add(frame.wrapping_mul(0xd1b5_4a32_d192_ed03)),
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `(0, 1]`.
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let (u, v) = (self.uniform(), self.uniform());
        let r = (-2.0 * u.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * v).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

/// What [`record`] reports for `scene.json`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Recording {
    pub camera: PhoneCamera,
    pub seconds: f64,
    pub gain_range: [f64; 2],
    pub red_gain_range: [f64; 2],
    pub blue_gain_range: [f64; 2],
    #[serde(skip)]
    pub mask_pixels: Vec<u64>,
}

/// Records `frames` frames along `orbit` into `out/video.mp4` and writes the object's mask
/// of each (at the frame's mid-exposure camera, which is the frame's pose in cameras.json)
/// as `out/masks/NNN.png`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn record(
    world: &World,
    light: &Light,
    k: &Intrinsics,
    orbit: &Orbit,
    frames: usize,
    camera: &PhoneCamera,
    seed: u64,
    out: &Path,
) -> Result<Recording, SynthError> {
    let drift = ToneDrift::new(seed);
    let tones: Vec<FrameTone> = (0..frames)
        .map(|i| drift.at(camera, i as f64 / frames as f64))
        .collect();
    let masks = out.join("masks");
    std::fs::create_dir_all(&masks).map_err(io_err(&masks))?;
    let video = out.join("video.mp4");
    let mut encoder = Encoder::start(&video, k.width, k.height, camera)?;
    let chunk = rayon::current_num_threads().max(1) * 2;
    let mut mask_pixels = Vec::with_capacity(frames);
    let indices: Vec<usize> = (0..frames).collect();
    for group in indices.chunks(chunk) {
        let rendered = group
            .par_iter()
            .map(|&i| {
                let pose = orbit.pose(i as f64 / frames as f64);
                let mask = render_mask(world, k, &pose);
                let mpath = out.join(format!("masks/{i:03}.png"));
                write_png(&mpath, &mask, k.width, k.height, false)?;
                let colour = exposure(world, light, k, orbit, frames, camera, i);
                let rgb = develop(&colour, tones[i], camera.noise, seed, i as u64);
                Ok((rgb, mask.iter().filter(|&&m| m != 0).count() as u64))
            })
            .collect::<Result<Vec<_>, SynthError>>()?;
        for (rgb, pixels) in rendered {
            encoder.write(&rgb)?;
            mask_pixels.push(pixels);
        }
    }
    encoder.finish()?;
    let range = |f: &dyn Fn(&FrameTone) -> f64| {
        tones
            .iter()
            .map(f)
            .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], x| {
                [lo.min(x), hi.max(x)]
            })
            .map(|x| (x * 1e4).round() / 1e4)
    };
    Ok(Recording {
        camera: camera.clone(),
        seconds: frames as f64 / f64::from(camera.fps),
        gain_range: range(&|t| t.gain),
        red_gain_range: range(&|t| t.white_balance[0]),
        blue_gain_range: range(&|t| t.white_balance[2]),
        mask_pixels,
    })
}

/// The mean colour of frame `i` over its open shutter: `blur_samples` renders at instants
/// spread evenly over the exposure, which is centred on the frame's time.
fn exposure(
    world: &World,
    light: &Light,
    k: &Intrinsics,
    orbit: &Orbit,
    frames: usize,
    camera: &PhoneCamera,
    i: usize,
) -> Vec<f64> {
    let n = camera.blur_samples.max(1);
    let mut sum: Vec<f64> = Vec::new();
    for j in 0..n {
        let offset = camera.shutter * ((f64::from(j) + 0.5) / f64::from(n) - 0.5);
        let pose = orbit.pose((i as f64 + offset) / frames as f64);
        let colour = render_colour(world, light, k, &pose);
        if sum.is_empty() {
            sum = colour;
        } else {
            sum.iter_mut().zip(&colour).for_each(|(s, c)| *s += c);
        }
    }
    let inv = 1.0 / f64::from(n);
    sum.iter_mut().for_each(|s| *s *= inv);
    sum
}

/// ffmpeg encoding raw RGB frames from its standard input as a phone's H.264 stream.
struct Encoder {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
}

impl Encoder {
    fn start(
        path: &Path,
        width: u32,
        height: u32,
        camera: &PhoneCamera,
    ) -> Result<Self, SynthError> {
        let kbps = camera.bitrate_kbps;
        let mut cmd = Command::new("ffmpeg");
        cmd.args(["-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-framerate", &camera.fps.to_string(), "-i", "-"]);
        pad_to_even(&mut cmd, width, height);
        cmd.args([
            "-c:v",
            "libx264",
            "-preset",
            "veryfast",
            "-profile:v",
            "high",
        ])
        .args(["-b:v", &format!("{kbps}k")])
        .args(["-maxrate", &format!("{}k", kbps + kbps / 4)])
        .args(["-bufsize", &format!("{}k", kbps * 2)])
        .args(["-g", &camera.fps.to_string(), "-pix_fmt", "yuv420p"])
        .arg(path)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(ffmpeg_error)?;
        let stdin = child.stdin.take();
        Ok(Self { child, stdin })
    }

    fn write(&mut self, rgb: &[u8]) -> Result<(), SynthError> {
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(SynthError::Ffmpeg("the encoder's input is closed".into()));
        };
        if stdin.write_all(rgb).is_err() {
            self.stdin = None;
            return Err(self.failure());
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(), SynthError> {
        drop(self.stdin.take());
        let stderr = self.read_stderr();
        let status = self
            .child
            .wait()
            .map_err(|e| SynthError::Ffmpeg(e.to_string()))?;
        if !status.success() {
            return Err(SynthError::Ffmpeg(stderr.trim().to_string()));
        }
        Ok(())
    }

    fn read_stderr(&mut self) -> String {
        let mut stderr = String::new();
        if let Some(mut pipe) = self.child.stderr.take() {
            let _ = std::io::Read::read_to_string(&mut pipe, &mut stderr);
        }
        stderr
    }

    /// The error of an encoder that stopped reading: what it printed.
    fn failure(&mut self) -> SynthError {
        drop(self.stdin.take());
        let _ = self.child.kill();
        let stderr = self.read_stderr();
        let _ = self.child.wait();
        SynthError::Ffmpeg(format!("the encoder stopped: {}", stderr.trim()))
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        if self.stdin.is_some() {
            drop(self.stdin.take());
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(value: f64, pixels: usize) -> Vec<f64> {
        vec![value; pixels * 3]
    }

    const NEUTRAL: FrameTone = FrameTone {
        gain: 1.0,
        white_balance: [1.0, 1.0, 1.0],
    };

    #[test]
    fn without_noise_or_tone_a_frame_is_its_quantised_colour() {
        let colour = vec![0.0, 0.5, 1.0, 0.25, 0.75, 2.0];
        assert_eq!(
            develop(&colour, NEUTRAL, 0.0, 1, 0),
            vec![0, 128, 255, 64, 191, 255]
        );
    }

    #[test]
    fn noise_has_the_asked_spread_at_mid_grey_and_is_a_function_of_seed_and_frame() {
        let pixels = 40_000;
        let colour = flat(0.5, pixels);
        let a = develop(&colour, NEUTRAL, 3.0, 7, 3);
        let values: Vec<f64> = a.iter().map(|&v| f64::from(v)).collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let sd =
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
        assert!((mean - 127.5).abs() < 0.2, "mean {mean}");
        // Quantisation adds 1/12 of a level squared to the variance.
        let expected = (9.0f64 + 1.0 / 12.0).sqrt();
        assert!((sd - expected).abs() < 0.1, "sd {sd} against {expected}");
        assert_eq!(a, develop(&colour, NEUTRAL, 3.0, 7, 3));
        assert_ne!(a, develop(&colour, NEUTRAL, 3.0, 7, 4));
        assert_ne!(a, develop(&colour, NEUTRAL, 3.0, 8, 3));
    }

    #[test]
    fn the_tone_drifts_within_its_bounds_and_moves_over_the_clip() {
        let camera = PhoneCamera::default();
        let drift = ToneDrift::new(5);
        let tones: Vec<FrameTone> = (0..300)
            .map(|i| drift.at(&camera, i as f64 / 300.0))
            .collect();
        let (lo, hi) = tones.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), t| {
            (lo.min(t.gain), hi.max(t.gain))
        });
        let bound = camera.exposure_drift_stops.exp2();
        assert!(lo >= 1.0 / bound - 1e-9 && hi <= bound + 1e-9, "{lo}..{hi}");
        assert!(hi / lo > 1.1, "auto-exposure barely moves: {lo}..{hi}");
        for t in &tones {
            assert_eq!(t.white_balance[1], 1.0);
            for ch in [0, 2] {
                assert!((t.white_balance[ch] - 1.0).abs() <= camera.white_balance_drift + 1e-9);
            }
        }
        let step = tones
            .windows(2)
            .map(|w| (w[1].gain / w[0].gain).log2().abs())
            .fold(0.0f64, f64::max);
        assert!(step < 0.05, "exposure jumps by {step} stops between frames");
    }

    #[test]
    fn a_gain_brightens_and_white_balance_tints() {
        let colour = flat(0.4, 1);
        let tone = FrameTone {
            gain: 1.5,
            white_balance: [1.1, 1.0, 0.9],
        };
        let v = develop(&colour, tone, 0.0, 0, 0);
        assert_eq!(v, vec![168, 153, 138]);
    }
}

//! A weight-free colour and texture backend.
//!
//! Every grid cell (stride 4 px) gets 6 heads of 8 dimensions. Each head mixes a colour
//! cue with another cue, so that the grouped cosine (maximum over heads) stays
//! discriminative even where one cue is uninformative (a flat floor and a flat object
//! share a gradient histogram, not a colour):
//!
//! | head | first half                  | second half                            |
//! |------|-----------------------------|----------------------------------------|
//! | 0    | CIE Lab mean, 4 px window   | Lab mean, 8 px                         |
//! | 1    | Lab mean, 12 px             | Lab mean, 20 px                        |
//! | 2    | Lab mean, 28 px             | Lab standard deviation, 12 px          |
//! | 3    | Lab mean, 8 px              | gradient orientation histogram, 8 px   |
//! | 4    | Lab mean, 16 px             | texture energy (gradients 8 / 24 px, L std 24 px) |
//! | 5    | soft hue histogram (7 hue bins weighted by chroma + achromatic), 16 px |
//!
//! Scalar cues are embedded as `(x / scale, 1)` and normalised, so that their cosine
//! falls smoothly with distance and never wraps around. Window means come from integral
//! images (one per channel), so the cost does not depend on the window size.

use rayon::prelude::*;

use crate::{FeatureBackend, FeatureError, FeatureMap, normalize_heads};

const STRIDE: usize = 4;
const HEADS: usize = 6;
const HEAD_DIM: usize = 8;

// Per-pixel channels.
const L: usize = 0;
const A: usize = 1;
const B: usize = 2;
const L2: usize = 3;
const GRAD: usize = 6;
const ORIENT: usize = 7;
const ORIENT_BINS: usize = 3;
const HUE: usize = ORIENT + ORIENT_BINS;
const HUE_BINS: usize = 7;
const ACHROMATIC: usize = HUE + HUE_BINS;
const CHANNELS: usize = ACHROMATIC + 1;

/// Colour scale (Lab units) of the colour embedding.
const COLOR_SCALE: f64 = 25.0;
/// Chroma above which a pixel counts as fully chromatic in the hue histogram.
const CHROMA_FULL: f64 = 30.0;
/// Mean gradient magnitude (L units per pixel) below which a window reads as flat.
const FLAT_GRADIENT: f64 = 1.5;
const GRADIENT_SCALE: f64 = 3.0;
const STD_SCALE: f64 = 8.0;

/// The offline colour / texture backend (48-d: 6 heads × 8).
#[derive(Debug, Clone, Default)]
pub struct ColorBackend;

impl FeatureBackend for ColorBackend {
    fn name(&self) -> &'static str {
        "color"
    }

    fn heads(&self) -> usize {
        HEADS
    }

    fn head_dim(&self) -> usize {
        HEAD_DIM
    }

    fn extract(&self, image: &image::RgbImage) -> Result<FeatureMap, FeatureError> {
        Ok(self.extract_map(image))
    }
}

impl ColorBackend {
    fn extract_map(&self, image: &image::RgbImage) -> FeatureMap {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let gw = w.div_ceil(STRIDE);
        let gh = h.div_ceil(STRIDE);
        let dim = HEADS * HEAD_DIM;
        if w == 0 || h == 0 {
            return FeatureMap {
                grid_width: 0,
                grid_height: 0,
                stride: STRIDE as f64,
                heads: HEADS,
                head_dim: HEAD_DIM,
                data: Vec::new(),
                prototype: vec![0.0; dim],
            };
        }
        let integrals = Integrals::new(&pixel_channels(image, w, h), w, h);
        let mut data = vec![0.0f32; gw * gh * dim];
        data.par_chunks_mut(gw * dim)
            .enumerate()
            .for_each(|(gy, row)| {
                for (gx, out) in row.chunks_exact_mut(dim).enumerate() {
                    let cx = (gx as f64 + 0.5) * STRIDE as f64;
                    let cy = (gy as f64 + 0.5) * STRIDE as f64;
                    describe(&integrals, cx, cy, out);
                }
            });
        let mut prototype = vec![0.0f64; dim];
        for cell in data.chunks_exact(dim) {
            for (p, c) in prototype.iter_mut().zip(cell) {
                *p += f64::from(*c);
            }
        }
        let mut prototype: Vec<f32> = prototype.iter().map(|p| *p as f32).collect();
        normalize_heads(&mut prototype, HEADS);
        FeatureMap {
            grid_width: gw,
            grid_height: gh,
            stride: STRIDE as f64,
            heads: HEADS,
            head_dim: HEAD_DIM,
            data,
            prototype,
        }
    }
}

/// sRGB (0–255) to CIE Lab (D65).
fn srgb_to_lab(rgb: [u8; 3]) -> [f64; 3] {
    let lin = rgb.map(|c| {
        let c = f64::from(c) / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    });
    let x = (0.4124 * lin[0] + 0.3576 * lin[1] + 0.1805 * lin[2]) / 0.95047;
    let y = 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2];
    let z = (0.0193 * lin[0] + 0.1192 * lin[1] + 0.9505 * lin[2]) / 1.08883;
    let f = |t: f64| {
        if t > 0.008856 {
            t.cbrt()
        } else {
            7.787 * t + 16.0 / 116.0
        }
    };
    let (fx, fy, fz) = (f(x), f(y), f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// Adds `weight` to two neighbouring bins of a circular histogram at position `t` (in bins).
fn soft_bin(out: &mut [f32], t: f64, weight: f64) {
    let n = out.len();
    let t = t.rem_euclid(n as f64);
    let i0 = t.floor() as usize % n;
    let f = t - t.floor();
    out[i0] += ((1.0 - f) * weight) as f32;
    out[(i0 + 1) % n] += (f * weight) as f32;
}

/// Per-pixel channels, `CHANNELS` values per pixel, row-major.
fn pixel_channels(image: &image::RgbImage, w: usize, h: usize) -> Vec<f32> {
    let lab: Vec<[f64; 3]> = image.pixels().map(|p| srgb_to_lab(p.0)).collect();
    let mut out = vec![0.0f32; w * h * CHANNELS];
    out.par_chunks_mut(w * CHANNELS)
        .enumerate()
        .for_each(|(y, row)| {
            let lum = |x: isize, y: isize| {
                let x = x.clamp(0, w as isize - 1) as usize;
                let y = y.clamp(0, h as isize - 1) as usize;
                lab[y * w + x][0]
            };
            for (x, px) in row.chunks_exact_mut(CHANNELS).enumerate() {
                let [l, a, b] = lab[y * w + x];
                px[L] = l as f32;
                px[A] = a as f32;
                px[B] = b as f32;
                px[L2] = (l * l) as f32;
                px[L2 + 1] = (a * a) as f32;
                px[L2 + 2] = (b * b) as f32;
                let (xi, yi) = (x as isize, y as isize);
                let gx = (lum(xi + 1, yi - 1) + 2.0 * lum(xi + 1, yi) + lum(xi + 1, yi + 1)
                    - lum(xi - 1, yi - 1)
                    - 2.0 * lum(xi - 1, yi)
                    - lum(xi - 1, yi + 1))
                    / 8.0;
                let gy = (lum(xi - 1, yi + 1) + 2.0 * lum(xi, yi + 1) + lum(xi + 1, yi + 1)
                    - lum(xi - 1, yi - 1)
                    - 2.0 * lum(xi, yi - 1)
                    - lum(xi + 1, yi - 1))
                    / 8.0;
                let mag = gx.hypot(gy);
                px[GRAD] = mag as f32;
                if mag > 0.0 {
                    // Unsigned orientation in [0, pi), bins every pi / ORIENT_BINS.
                    let theta = gy.atan2(gx).rem_euclid(std::f64::consts::PI);
                    let t = theta / std::f64::consts::PI * ORIENT_BINS as f64;
                    soft_bin(&mut px[ORIENT..ORIENT + ORIENT_BINS], t, mag);
                }
                let chroma = a.hypot(b);
                let cw = (chroma / CHROMA_FULL).min(1.0);
                if cw > 0.0 {
                    let hue = b.atan2(a).rem_euclid(std::f64::consts::TAU);
                    let t = hue / std::f64::consts::TAU * HUE_BINS as f64;
                    soft_bin(&mut px[HUE..HUE + HUE_BINS], t, cw);
                }
                px[ACHROMATIC] = (1.0 - cw) as f32;
            }
        });
    out
}

/// Summed-area tables, one per channel, `(w + 1) * (h + 1)` each.
struct Integrals {
    w: usize,
    h: usize,
    tables: Vec<Vec<f64>>,
}

impl Integrals {
    fn new(pixels: &[f32], w: usize, h: usize) -> Integrals {
        let tables = (0..CHANNELS)
            .into_par_iter()
            .map(|c| {
                let stride = w + 1;
                let mut t = vec![0.0f64; stride * (h + 1)];
                for y in 0..h {
                    let mut run = 0.0f64;
                    for x in 0..w {
                        run += f64::from(pixels[(y * w + x) * CHANNELS + c]);
                        t[(y + 1) * stride + x + 1] = t[y * stride + x + 1] + run;
                    }
                }
                t
            })
            .collect();
        Integrals { w, h, tables }
    }

    /// Means of all channels over a `size`-pixel square window centred at (cx, cy),
    /// clipped to the image.
    fn window(&self, cx: f64, cy: f64, size: usize) -> [f64; CHANNELS] {
        let half = size as f64 / 2.0;
        let clip = |v: f64, n: usize| (v.round().max(0.0) as usize).min(n);
        let (x0, x1) = (clip(cx - half, self.w), clip(cx + half, self.w));
        let (y0, y1) = (clip(cy - half, self.h), clip(cy + half, self.h));
        // Keep at least one pixel, even for a centre on the border.
        let (x0, x1) = if x1 > x0 {
            (x0, x1)
        } else {
            (x1.saturating_sub(1), x1.max(1))
        };
        let (y0, y1) = if y1 > y0 {
            (y0, y1)
        } else {
            (y1.saturating_sub(1), y1.max(1))
        };
        let area = ((x1 - x0) * (y1 - y0)) as f64;
        let s = self.w + 1;
        let mut out = [0.0; CHANNELS];
        for (o, t) in out.iter_mut().zip(&self.tables) {
            *o = (t[y1 * s + x1] - t[y0 * s + x1] - t[y1 * s + x0] + t[y0 * s + x0]) / area;
        }
        out
    }
}

/// `(x / scale, 1)`-style embedding of a few scalars, L2-normalised, into `out`.
fn embed(out: &mut [f32], values: &[f64], scale: f64) {
    debug_assert_eq!(out.len(), values.len() + 1);
    let mut v: Vec<f64> = values.iter().map(|x| x / scale).collect();
    v.push(1.0);
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    for (o, x) in out.iter_mut().zip(v) {
        *o = (x / n) as f32;
    }
}

fn color_part(out: &mut [f32], m: &[f64; CHANNELS]) {
    embed(out, &[m[L] - 50.0, m[A], m[B]], COLOR_SCALE);
}

fn std_of(m: &[f64; CHANNELS], c: usize) -> f64 {
    (m[L2 + c] - m[L + c] * m[L + c]).max(0.0).sqrt()
}

/// Scales the two halves of a head so that its cosine is `alpha * first + (1 - alpha) *
/// second` for unit halves.
fn mix(head: &mut [f32], alpha: f32) {
    let (first, second) = head.split_at_mut(HEAD_DIM / 2);
    first.iter_mut().for_each(|x| *x *= alpha.sqrt());
    second.iter_mut().for_each(|x| *x *= (1.0 - alpha).sqrt());
}

fn describe(it: &Integrals, cx: f64, cy: f64, out: &mut [f32]) {
    let w4 = it.window(cx, cy, 4);
    let w8 = it.window(cx, cy, 8);
    let w12 = it.window(cx, cy, 12);
    let w16 = it.window(cx, cy, 16);
    let w20 = it.window(cx, cy, 20);
    let w24 = it.window(cx, cy, 24);
    let w28 = it.window(cx, cy, 28);
    let q = HEAD_DIM / 2;
    let mut heads = out.chunks_exact_mut(HEAD_DIM);

    let h = heads.next().expect("head 0");
    color_part(&mut h[..q], &w4);
    color_part(&mut h[q..], &w8);
    mix(h, 0.5);

    let h = heads.next().expect("head 1");
    color_part(&mut h[..q], &w12);
    color_part(&mut h[q..], &w20);
    mix(h, 0.5);

    let h = heads.next().expect("head 2");
    color_part(&mut h[..q], &w28);
    embed(
        &mut h[q..],
        &[std_of(&w12, 0), std_of(&w12, 1), std_of(&w12, 2)],
        STD_SCALE,
    );
    mix(h, 0.6);

    let h = heads.next().expect("head 3");
    color_part(&mut h[..q], &w8);
    let hist = &w8[ORIENT..ORIENT + ORIENT_BINS];
    let mut v = [hist[0], hist[1], hist[2], FLAT_GRADIENT];
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    for (o, x) in h[q..].iter_mut().zip(v) {
        *o = x as f32;
    }
    mix(h, 0.6);

    let h = heads.next().expect("head 4");
    color_part(&mut h[..q], &w16);
    embed(
        &mut h[q..],
        &[
            w8[GRAD],
            w24[GRAD],
            std_of(&w24, 0) * GRADIENT_SCALE / STD_SCALE,
        ],
        GRADIENT_SCALE,
    );
    mix(h, 0.6);

    let h = heads.next().expect("head 5");
    for (o, x) in h.iter_mut().zip(&w16[HUE..=ACHROMATIC]) {
        *o = *x as f32;
    }
    normalize_heads(h, 1);
}

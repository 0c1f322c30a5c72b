//! The `dinov2` feature backend: resizes and normalises a frame, runs the network and
//! returns the last block's attention keys as a [`FeatureMap`] in original image pixels.
//!
//! Geometry. The frame is scaled by `k = long_side / max(width, height)` and placed in a
//! canvas whose sides are multiples of the patch size `P`, shifted right and down by
//! `o = (P - s) / 2` network pixels for stride `s` (0 at stride 14, 3.5 at stride 7); the
//! rest of the canvas is padding (zero after normalisation, the ImageNet mean colour).
//! Token `g` along an axis covers canvas pixels `[g s, g s + P)`, so its centre `g s + P/2`
//! is at original pixel `(g s + P/2 - o) / k = (g + 0.5) s / k`: exactly the
//! [`FeatureMap`] convention with `stride = s / k`. The resampling (a triangle filter
//! widened by `1/k` when shrinking) is done here so that the sub-pixel shift is exact.

use autorecon_features::{FeatureBackend, FeatureError, FeatureMap};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

use crate::error::Dinov2Error;
use crate::import;
use crate::model::{Dinov2, Dinov2Config};

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Settings of the backend.
#[derive(Debug, Clone)]
pub struct Dinov2Options {
    /// Target length of the image's long side in pixels before padding.
    pub long_side: u32,
    /// Patch stride: 14, or 7 for overlapping patches (four times the tokens).
    pub stride: usize,
    /// Images of the same size run together, at most this many at a time.
    pub batch_size: usize,
    pub device: Device,
}

impl Default for Dinov2Options {
    fn default() -> Self {
        Self {
            long_side: 480,
            stride: 14,
            batch_size: 4,
            device: default_device(),
        }
    }
}

/// The first CUDA device when built with the `cuda` feature and one is present, else CPU.
pub fn default_device() -> Device {
    #[cfg(feature = "cuda")]
    {
        if let Ok(d) = Device::cuda_if_available(0) {
            return d;
        }
    }
    Device::Cpu
}

/// Where an image lands in the network input, and how the token grid maps back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputLayout {
    /// Resize factor from original to network pixels.
    pub scale: f64,
    /// Shift of the resized image inside the canvas, in network pixels (both axes).
    pub offset: f64,
    pub canvas_width: usize,
    pub canvas_height: usize,
    pub grid_width: usize,
    pub grid_height: usize,
    /// Original image pixels per grid cell, `stride / scale`.
    pub stride: f64,
}

/// DINOv2 ViT-S/14 key features.
#[derive(Debug)]
pub struct Dinov2Backend {
    model: Dinov2,
    options: Dinov2Options,
}

impl Dinov2Backend {
    /// Loads ViT-S/14 weights in official naming from `path` (see [`import::check_weights`]).
    pub fn load(path: &Path, options: Dinov2Options) -> Result<Self, Dinov2Error> {
        import::check_weights(path)?;
        let bytes = std::fs::read(path).map_err(|source| Dinov2Error::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &options.device)?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &options.device);
        let model = Dinov2::new(Dinov2Config::vit_small(), vb)?;
        Self::from_model(model, options)
    }

    /// Wraps a model; its stride is set to `options.stride`.
    pub fn from_model(model: Dinov2, options: Dinov2Options) -> Result<Self, Dinov2Error> {
        if options.long_side == 0 || options.batch_size == 0 {
            return Err(Dinov2Error::Config(
                "long_side and batch_size must be positive".into(),
            ));
        }
        let mut cfg = model.config().clone();
        cfg.stride = options.stride;
        cfg.validate().map_err(Dinov2Error::Config)?;
        let model = model.with_stride(options.stride)?;
        Ok(Self { model, options })
    }

    pub fn model(&self) -> &Dinov2 {
        &self.model
    }

    pub fn options(&self) -> &Dinov2Options {
        &self.options
    }

    /// The layout of a `width` × `height` image.
    pub fn layout(&self, width: u32, height: u32) -> InputLayout {
        let cfg = self.model.config();
        let p = cfg.patch_size;
        let s = cfg.stride;
        let scale = self.options.long_side as f64 / width.max(height).max(1) as f64;
        let offset = (p - s) as f64 / 2.0;
        let canvas = |len: u32| {
            let need = len as f64 * scale + offset;
            let cells = ((need - 1e-9) / p as f64).ceil().max(1.0) as usize;
            cells * p
        };
        let (canvas_width, canvas_height) = (canvas(width), canvas(height));
        InputLayout {
            scale,
            offset,
            canvas_width,
            canvas_height,
            grid_width: (canvas_width - p) / s + 1,
            grid_height: (canvas_height - p) / s + 1,
            stride: s as f64 / scale,
        }
    }

    /// The normalised network input of one image, `(3, canvas_height, canvas_width)`
    /// row-major, and its layout.
    pub fn preprocess(
        &self,
        image: &image::RgbImage,
    ) -> Result<(Vec<f32>, InputLayout), Dinov2Error> {
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 {
            return Err(Dinov2Error::Input(format!("empty image {w}x{h}")));
        }
        let l = self.layout(w, h);
        let xs = taps(w as usize, l.canvas_width, l.scale, l.offset);
        let ys = taps(h as usize, l.canvas_height, l.scale, l.offset);
        let (cw, ch) = (l.canvas_width, l.canvas_height);
        // Horizontal pass over every source row: rows × canvas columns × 3.
        let raw = image.as_raw();
        let mut horiz = vec![0.0f32; h as usize * cw * 3];
        for y in 0..h as usize {
            let row = &raw[y * w as usize * 3..(y + 1) * w as usize * 3];
            let out = &mut horiz[y * cw * 3..(y + 1) * cw * 3];
            for (x, t) in xs.iter().enumerate() {
                let Some(t) = t else { continue };
                let mut acc = [0.0f32; 3];
                for (k, wt) in t.weights.iter().enumerate() {
                    let px = &row[(t.index + k) * 3..(t.index + k) * 3 + 3];
                    for (a, &v) in acc.iter_mut().zip(px) {
                        *a += wt * v as f32;
                    }
                }
                out[x * 3..x * 3 + 3].copy_from_slice(&acc);
            }
        }
        // Vertical pass, normalisation, channel-first layout; padding stays 0.
        let mut data = vec![0.0f32; 3 * ch * cw];
        for (y, t) in ys.iter().enumerate() {
            let Some(t) = t else { continue };
            for (x, tx) in xs.iter().enumerate() {
                if tx.is_none() {
                    continue;
                }
                let mut acc = [0.0f32; 3];
                for (k, wt) in t.weights.iter().enumerate() {
                    let sy = t.index + k;
                    let px = &horiz[(sy * cw + x) * 3..(sy * cw + x) * 3 + 3];
                    for (a, &v) in acc.iter_mut().zip(px) {
                        *a += wt * v;
                    }
                }
                for (c, a) in acc.iter().enumerate() {
                    data[(c * ch + y) * cw + x] = (a / 255.0 - MEAN[c]) / STD[c];
                }
            }
        }
        Ok((data, l))
    }

    /// Features of several images; images of equal size run in batches.
    pub fn extract_batch(
        &self,
        images: &[image::RgbImage],
    ) -> Result<Vec<FeatureMap>, Dinov2Error> {
        let mut out = Vec::with_capacity(images.len());
        let mut start = 0;
        while start < images.len() {
            let dims = images[start].dimensions();
            let mut end = start + 1;
            while end < images.len()
                && end - start < self.options.batch_size
                && images[end].dimensions() == dims
            {
                end += 1;
            }
            out.extend(self.run_batch(&images[start..end])?);
            start = end;
        }
        Ok(out)
    }

    /// Images of one size through the network.
    fn run_batch(&self, images: &[image::RgbImage]) -> Result<Vec<FeatureMap>, Dinov2Error> {
        let mut data = Vec::new();
        let mut layout = None;
        for im in images {
            let (d, l) = self.preprocess(im)?;
            data.extend_from_slice(&d);
            layout = Some(l);
        }
        let l = layout.expect("at least one image");
        let b = images.len();
        let pixels = Tensor::from_vec(data, (b, 3, l.canvas_height, l.canvas_width), &Device::Cpu)?
            .to_device(self.model.device())?;
        let (keys, (rows, cols)) = self.model.forward_keys(&pixels)?;
        if (rows, cols) != (l.grid_height, l.grid_width) {
            return Err(Dinov2Error::Config(format!(
                "token grid {rows}x{cols} differs from the layout's {}x{}",
                l.grid_height, l.grid_width
            )));
        }
        let cfg = self.model.config();
        let dim = cfg.embed_dim;
        let keys = keys
            .to_dtype(DType::F32)?
            .to_device(&Device::Cpu)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let per_image = (1 + rows * cols) * dim;
        Ok(keys
            .chunks_exact(per_image)
            .map(|k| FeatureMap {
                grid_width: cols,
                grid_height: rows,
                stride: l.stride,
                heads: cfg.num_heads,
                head_dim: cfg.head_dim(),
                data: k[dim..].to_vec(),
                prototype: k[..dim].to_vec(),
            })
            .collect())
    }
}

impl FeatureBackend for Dinov2Backend {
    fn name(&self) -> &'static str {
        "dinov2"
    }

    fn heads(&self) -> usize {
        self.model.config().num_heads
    }

    fn head_dim(&self) -> usize {
        self.model.config().head_dim()
    }

    fn extract(&self, image: &image::RgbImage) -> Result<FeatureMap, FeatureError> {
        let mut maps = self.extract_batch(std::slice::from_ref(image))?;
        Ok(maps.remove(0))
    }
}

/// Source taps of one output sample: consecutive source indices from `index` (clamped to
/// the image when read) with normalised weights.
struct Taps {
    index: usize,
    weights: Vec<f32>,
}

/// For each of `out` canvas samples along an axis of `len` source pixels, the taps of a
/// triangle filter, or `None` for padding. Canvas sample `p` (centre `p + 0.5`) sits at
/// source position `(p + 0.5 - offset) / scale`.
fn taps(len: usize, out: usize, scale: f64, offset: f64) -> Vec<Option<Taps>> {
    let radius = (1.0 / scale).max(1.0);
    (0..out)
        .map(|p| {
            let x = (p as f64 + 0.5 - offset) / scale;
            if x < 0.0 || x >= len as f64 {
                return None;
            }
            let c = x - 0.5; // in source index space
            let lo = (c - radius).floor() as i64 + 1;
            let hi = (c + radius).ceil() as i64 - 1;
            let mut pairs: Vec<(usize, f64)> = Vec::new();
            for i in lo..=hi {
                let wt = 1.0 - (i as f64 - c).abs() / radius;
                if wt > 0.0 {
                    pairs.push((i.clamp(0, len as i64 - 1) as usize, wt));
                }
            }
            if pairs.is_empty() {
                pairs.push(((c.round().max(0.0) as usize).min(len - 1), 1.0));
            }
            // Merge clamped duplicates into a consecutive run.
            let index = pairs.iter().map(|p| p.0).min().expect("non-empty");
            let last = pairs.iter().map(|p| p.0).max().expect("non-empty");
            let total: f64 = pairs.iter().map(|p| p.1).sum();
            let mut weights = vec![0.0f32; last - index + 1];
            for (i, wt) in pairs {
                weights[i - index] += (wt / total) as f32;
            }
            Some(Taps { index, weights })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::taps;

    #[test]
    fn unit_scale_without_offset_copies_pixels() {
        let t = taps(5, 14, 1.0, 0.0);
        for (p, t) in t.iter().enumerate() {
            match t {
                Some(t) => {
                    assert!(p < 5);
                    assert_eq!(t.index, p);
                    assert_eq!(t.weights, vec![1.0]);
                }
                None => assert!(p >= 5),
            }
        }
    }

    #[test]
    fn half_pixel_offset_averages_neighbours() {
        let t = taps(5, 14, 1.0, 3.5);
        assert!(t[2].is_none());
        let t4 = t[4].as_ref().unwrap();
        assert_eq!((t4.index, t4.weights.as_slice()), (0, &[0.5f32, 0.5][..]));
        // The first content sample sits on the image's left edge: clamped.
        let t3 = t[3].as_ref().unwrap();
        assert_eq!((t3.index, t3.weights.as_slice()), (0, &[1.0f32][..]));
        assert!(t[7].is_some() && t[8].is_none());
    }

    #[test]
    fn shrinking_widens_the_filter() {
        let t = taps(40, 14, 0.25, 0.0);
        let t1 = t[1].as_ref().unwrap();
        // centre at source 5.5: weights over 2..=9, symmetric.
        assert_eq!(t1.index, 2);
        assert_eq!(t1.weights.len(), 8);
        let s: f32 = t1.weights.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!((t1.weights[0] - t1.weights[7]).abs() < 1e-6);
    }
}

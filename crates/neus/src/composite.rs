//! Front-to-back alpha compositing of fixed-length sample rows as a candle custom op.
//!
//! Input: `alpha` of shape `(rays, samples)` and `rgb` of shape `(rays, samples, 3)`, samples
//! ordered along each ray, with which of them are the foreground field's (the first few of
//! each row, or any marked set where other fields' samples lie between). Output `(rays, 5)`:
//! colour, total opacity, foreground opacity. The backward pass is the usual
//! suffix recursion, without dividing by `1 − α`, and gives samples behind a transmittance of
//! [`MIN_TRANSMITTANCE`] exactly zero gradient.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{contiguous_f32, par_filled};

/// Columns of the composite's output.
pub const RED: usize = 0;
pub const OPACITY: usize = 3;
pub const FOREGROUND_OPACITY: usize = 4;

/// Transmittance below which a sample's contribution is negligible: the renderer does not
/// evaluate its colour and the backward gives it no gradient, so that the networks' backward
/// passes (the hash tables' scatter above all) skip the samples hidden behind a surface.
pub const MIN_TRANSMITTANCE: f32 = 1e-3;

/// Rays per rayon task.
const CHUNK: usize = 64;

fn check_shapes(alpha: &Layout, rgb: &Layout) -> candle_core::Result<(usize, usize)> {
    let (rays, samples) = alpha.shape().dims2()?;
    if rgb.shape().dims() != [rays, samples, 3] {
        candle_core::bail!(
            "composite: rgb must be ({rays}, {samples}, 3), got {:?}",
            rgb.shape()
        )
    }
    Ok((rays, samples))
}

/// Which samples of each row are the foreground's.
#[derive(Debug, Clone)]
pub enum ForegroundSamples {
    /// The first `n` of every row.
    Leading(usize),
    /// One mark per sample, row-major `(rays, samples)`.
    Marked(Arc<Vec<bool>>),
}

impl ForegroundSamples {
    fn check(&self, rays: usize, samples: usize) -> candle_core::Result<()> {
        match self {
            Self::Marked(marks) if marks.len() != rays * samples => candle_core::bail!(
                "composite: {} foreground marks for ({rays}, {samples}) samples",
                marks.len()
            ),
            _ => Ok(()),
        }
    }

    #[inline]
    fn contains(&self, ray: usize, sample: usize, samples: usize) -> bool {
        match self {
            Self::Leading(n) => sample < *n,
            Self::Marked(marks) => marks[ray * samples + sample],
        }
    }
}

struct Composite {
    foreground: ForegroundSamples,
}

impl CustomOp2 for Composite {
    fn name(&self) -> &'static str {
        "composite"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rays, samples) = check_shapes(l1, l2)?;
        self.foreground.check(rays, samples)?;
        let alpha = contiguous_f32(s1, l1, "composite: alpha")?;
        let rgb = contiguous_f32(s2, l2, "composite: rgb")?;
        let mut out = vec![0f32; rays * 5];
        out.par_chunks_mut(5 * CHUNK)
            .enumerate()
            .for_each(|(chunk, rows)| {
                for (k, row) in rows.chunks_mut(5).enumerate() {
                    let r = chunk * CHUNK + k;
                    let a = &alpha[r * samples..(r + 1) * samples];
                    let c = &rgb[r * samples * 3..(r + 1) * samples * 3];
                    let mut transmittance = 1.0f32;
                    let mut acc = [0f32; 5];
                    for (i, &ai) in a.iter().enumerate() {
                        let w = transmittance * ai;
                        acc[0] += w * c[3 * i];
                        acc[1] += w * c[3 * i + 1];
                        acc[2] += w * c[3 * i + 2];
                        acc[3] += w;
                        if self.foreground.contains(r, i, samples) {
                            acc[4] += w;
                        }
                        transmittance *= 1.0 - ai;
                    }
                    row.copy_from_slice(&acc);
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rays, 5))))
    }

    fn bwd(
        &self,
        alpha: &Tensor,
        rgb: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = alpha.apply_op3_no_bwd(
            rgb,
            &grad_res.contiguous()?,
            &CompositeBackward {
                foreground: self.foreground.clone(),
            },
        )?;
        let samples = alpha.dim(1)?;
        let grad_alpha = packed.narrow(2, 0, 1)?.squeeze(2)?;
        let grad_rgb = packed.narrow(2, 1, 3)?;
        debug_assert_eq!(grad_alpha.dim(1)?, samples);
        Ok((Some(grad_alpha), Some(grad_rgb)))
    }
}

/// Gradients of alpha and rgb packed as `(rays, samples, 4)`.
struct CompositeBackward {
    foreground: ForegroundSamples,
}

impl CustomOp3 for CompositeBackward {
    fn name(&self) -> &'static str {
        "composite-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rays, samples) = check_shapes(l1, l2)?;
        self.foreground.check(rays, samples)?;
        if l3.shape().dims() != [rays, 5] {
            candle_core::bail!("composite: output gradient must be ({rays}, 5)")
        }
        let alpha = contiguous_f32(s1, l1, "composite: alpha")?;
        let rgb = contiguous_f32(s2, l2, "composite: rgb")?;
        let grad = contiguous_f32(s3, l3, "composite: output gradient")?;
        let out = par_filled(rays * samples * 4, samples * 4 * CHUNK, |chunk, rows| {
            let mut transmittances = vec![0f32; samples];
            for (k, row) in rows.chunks_mut(samples * 4).enumerate() {
                let r = chunk * CHUNK + k;
                let a = &alpha[r * samples..(r + 1) * samples];
                let c = &rgb[r * samples * 3..(r + 1) * samples * 3];
                let g = &grad[r * 5..r * 5 + 5];
                let mut t = 1.0f32;
                for (i, &ai) in a.iter().enumerate() {
                    transmittances[i] = t;
                    t *= 1.0 - ai;
                }
                // suffix = Σ_{j>i} Π_{i<k<j} (1 − α_k) α_j s_j
                let mut suffix = 0f32;
                for i in (0..samples).rev() {
                    let s = g[0] * c[3 * i]
                        + g[1] * c[3 * i + 1]
                        + g[2] * c[3 * i + 2]
                        + g[OPACITY]
                        + if self.foreground.contains(r, i, samples) {
                            g[FOREGROUND_OPACITY]
                        } else {
                            0.0
                        };
                    let ti = transmittances[i];
                    let dst = &mut row[4 * i..4 * i + 4];
                    if ti >= MIN_TRANSMITTANCE {
                        let w = ti * a[i];
                        dst[0] = ti * (s - suffix);
                        dst[1] = w * g[0];
                        dst[2] = w * g[1];
                        dst[3] = w * g[2];
                    }
                    suffix = a[i] * s + (1.0 - a[i]) * suffix;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((rays, samples, 4))))
    }
}

/// Composites `alpha` `(rays, samples)` and `rgb` `(rays, samples, 3)` into `(rays, 5)`:
/// colour, opacity, and the opacity of the first `foreground` samples of each ray.
pub fn composite(alpha: &Tensor, rgb: &Tensor, foreground: usize) -> candle_core::Result<Tensor> {
    composite_with(alpha, rgb, ForegroundSamples::Leading(foreground))
}

/// [`composite`] with the foreground's samples named by `foreground`.
pub fn composite_with(
    alpha: &Tensor,
    rgb: &Tensor,
    foreground: ForegroundSamples,
) -> candle_core::Result<Tensor> {
    alpha
        .contiguous()?
        .apply_op2(&rgb.contiguous()?, Composite { foreground })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// The same composite written with candle's own ops: weights from an explicit product.
    fn reference(
        alpha: &[Vec<f32>],
        rgb: &[Vec<[f32; 3]>],
        is_foreground: impl Fn(usize, usize) -> bool,
    ) -> Vec<[f64; 5]> {
        alpha
            .iter()
            .zip(rgb)
            .enumerate()
            .map(|(r, (a, c))| {
                let mut out = [0f64; 5];
                let mut t = 1.0f64;
                for i in 0..a.len() {
                    let w = t * a[i] as f64;
                    for k in 0..3 {
                        out[k] += w * c[i][k] as f64;
                    }
                    out[3] += w;
                    if is_foreground(r, i) {
                        out[4] += w;
                    }
                    t *= 1.0 - a[i] as f64;
                }
                out
            })
            .collect()
    }

    #[test]
    fn forward_matches_the_definition_and_gradients_match_finite_differences() {
        check_against_reference(ForegroundSamples::Leading(5), 1);
    }

    #[test]
    fn marked_foreground_samples_match_the_definition_and_finite_differences() {
        let (rays, samples) = (7, 9);
        let marks = (0..rays * samples).map(|i| (i * 7 + i / samples) % 3 != 0);
        check_against_reference(ForegroundSamples::Marked(Arc::new(marks.collect())), 2);
    }

    fn check_against_reference(fg: ForegroundSamples, seed: u64) {
        let mut rng = StdRng::seed_from_u64(seed);
        let (rays, samples) = (7, 9);
        let is_fg = |r: usize, i: usize| fg.contains(r, i, samples);
        let a: Vec<f32> = (0..rays * samples)
            .map(|i| {
                if i % 4 == 0 {
                    0.999
                } else {
                    rng.random_range(0.0..0.6)
                }
            })
            .collect();
        let c: Vec<f32> = (0..rays * samples * 3)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let alpha = Var::from_vec(a.clone(), (rays, samples), &Device::Cpu).unwrap();
        let rgb = Var::from_vec(c.clone(), (rays, samples, 3), &Device::Cpu).unwrap();
        let weights: Vec<f32> = (0..rays * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w = Tensor::from_vec(weights.clone(), (rays, 5), &Device::Cpu).unwrap();

        let out: Vec<Vec<f32>> = composite_with(&alpha, &rgb, fg.clone())
            .unwrap()
            .to_vec2()
            .unwrap();
        let to_rows = |a: &[f32], c: &[f32]| {
            let al: Vec<Vec<f32>> = a.chunks(samples).map(<[f32]>::to_vec).collect();
            let co: Vec<Vec<[f32; 3]>> = c
                .chunks(samples * 3)
                .map(|r| r.chunks(3).map(|p| [p[0], p[1], p[2]]).collect())
                .collect();
            (al, co)
        };
        let (al, co) = to_rows(&a, &c);
        let expected = reference(&al, &co, is_fg);
        for (o, e) in out.iter().zip(&expected) {
            for k in 0..5 {
                assert!((o[k] as f64 - e[k]).abs() < 1e-5, "{o:?} vs {e:?}");
            }
        }

        let loss = composite_with(&alpha, &rgb, fg.clone())
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let ga: Vec<f32> = grads
            .get(&alpha)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let gc: Vec<f32> = grads
            .get(&rgb)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let value = |a: &[f32], c: &[f32]| -> f64 {
            let (al, co) = to_rows(a, c);
            reference(&al, &co, is_fg)
                .iter()
                .zip(weights.chunks(5))
                .map(|(o, w)| (0..5).map(|k| o[k] * w[k] as f64).sum::<f64>())
                .sum()
        };
        // Samples behind a negligible transmittance get exactly zero gradient; the rest the
        // composite's own.
        let hidden: Vec<bool> = a
            .chunks(samples)
            .flat_map(|row| {
                let mut t = 1.0f32;
                row.iter().map(move |&ai| {
                    let before = t;
                    t *= 1.0 - ai;
                    before < MIN_TRANSMITTANCE
                })
            })
            .collect();
        assert!(hidden.iter().any(|&h| h) && hidden.iter().any(|&h| !h));
        let h = 1e-3f32;
        for i in 0..a.len() {
            if hidden[i] {
                assert_eq!(ga[i], 0.0, "alpha {i} is hidden");
                assert!(gc[3 * i..3 * i + 3].iter().all(|&g| g == 0.0));
                continue;
            }
            let (mut plus, mut minus) = (a.clone(), a.clone());
            plus[i] += h;
            minus[i] -= h;
            let numeric = (value(&plus, &c) - value(&minus, &c)) / (2.0 * h as f64);
            assert!(
                (numeric - ga[i] as f64).abs() < 1e-3,
                "alpha {i}: {} vs {numeric}",
                ga[i]
            );
        }
        for i in (0..c.len()).filter(|i| !hidden[i / 3]) {
            let (mut plus, mut minus) = (c.clone(), c.clone());
            plus[i] += h;
            minus[i] -= h;
            let numeric = (value(&a, &plus) - value(&a, &minus)) / (2.0 * h as f64);
            assert!(
                (numeric - gc[i] as f64).abs() < 1e-3,
                "rgb {i}: {} vs {numeric}",
                gc[i]
            );
        }
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let alpha = Tensor::zeros((3, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let rgb = Tensor::zeros((3, 5, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(composite(&alpha, &rgb, 2).is_err());
        let alpha = Tensor::zeros((3, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
        let marks = ForegroundSamples::Marked(Arc::new(vec![true; 14]));
        assert!(composite_with(&alpha, &rgb, marks).is_err());
    }
}

//! Inference kernels for the CPU: bias add (optionally followed by the erf GELU) and residual
//! add in place, and a row-wise LayerNorm, each one pass over its buffer split across threads.
//! candle runs element-wise ops on one thread and allocates a buffer for each; at 10k points
//! those passes cost as much as the matrix products. Forward only: training keeps the
//! differentiable tensor ops.

use candle_core::{CpuStorage, CustomOp3, InplaceOp2, Layout, Shape, Tensor, bail};
use rayon::prelude::*;

/// Rows handed to one task; small enough to balance two to sixteen threads on 10k rows.
const ROWS_PER_TASK: usize = 256;

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, name: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{name}: f32 storage expected")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{name}: contiguous layout expected"),
    }
}

fn contiguous_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    name: &str,
) -> candle_core::Result<&'a mut [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{name}: f32 storage expected")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&mut v[start..end]),
        None => bail!("{name}: contiguous layout expected"),
    }
}

fn gelu_erf(x: f32) -> f32 {
    0.5 * x * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `x[r, :] += bias` for every row `r`, then the erf GELU when `gelu` is set.
struct AddBias {
    gelu: bool,
}

impl InplaceOp2 for AddBias {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let bias = contiguous(s2, l2, self.name())?;
        let x = contiguous_mut(s1, l1, self.name())?;
        let width = bias.len();
        if width == 0 || !x.len().is_multiple_of(width) {
            bail!("add-bias: {} values do not form rows of {width}", x.len())
        }
        let gelu = self.gelu;
        x.par_chunks_mut(width * ROWS_PER_TASK).for_each(|rows| {
            for row in rows.chunks_exact_mut(width) {
                for (v, b) in row.iter_mut().zip(bias) {
                    let s = *v + b;
                    *v = if gelu { gelu_erf(s) } else { s };
                }
            }
        });
        Ok(())
    }
}

/// `x += y` element-wise, same shape.
struct AddAssign;

impl InplaceOp2 for AddAssign {
    fn name(&self) -> &'static str {
        "add-assign"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let y = contiguous(s2, l2, self.name())?;
        let x = contiguous_mut(s1, l1, self.name())?;
        if x.len() != y.len() {
            bail!("add-assign: {} and {} values", x.len(), y.len())
        }
        const CHUNK: usize = 16 * 1024;
        x.par_chunks_mut(CHUNK)
            .zip(y.par_chunks(CHUNK))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, b)| *a += b));
        Ok(())
    }
}

/// LayerNorm over the last dimension: `(x - mean) / sqrt(var + eps) * gamma + beta`, with the
/// biased variance, accumulated in f64 per row.
struct LayerNormRows {
    eps: f64,
}

impl CustomOp3 for LayerNormRows {
    fn name(&self) -> &'static str {
        "layer-norm-rows"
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
        let x = contiguous(s1, l1, self.name())?;
        let gamma = contiguous(s2, l2, self.name())?;
        let beta = contiguous(s3, l3, self.name())?;
        let width = gamma.len();
        if width == 0 || beta.len() != width || l1.dims().last() != Some(&width) {
            bail!("layer-norm-rows: rows of {width} values expected")
        }
        let eps = self.eps;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(width * ROWS_PER_TASK)
            .zip(x.par_chunks(width * ROWS_PER_TASK))
            .for_each(|(out_rows, rows)| {
                for (o, r) in out_rows
                    .chunks_exact_mut(width)
                    .zip(rows.chunks_exact(width))
                {
                    let mean = r.iter().map(|&v| f64::from(v)).sum::<f64>() / width as f64;
                    let var = r
                        .iter()
                        .map(|&v| (f64::from(v) - mean).powi(2))
                        .sum::<f64>()
                        / width as f64;
                    let inv = 1.0 / (var + eps).sqrt();
                    for (((o, &v), g), b) in o.iter_mut().zip(r).zip(gamma).zip(beta) {
                        *o = ((f64::from(v) - mean) * inv) as f32 * g + b;
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Whether the kernels here apply: a contiguous f32 tensor on the CPU.
pub(crate) fn applies(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32
}

/// `x + bias` (then GELU), reusing `x`'s buffer; `x` must not be shared.
pub(crate) fn add_bias(x: Tensor, bias: &Tensor, gelu: bool) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    x.inplace_op2(&bias.contiguous()?, &AddBias { gelu })?;
    Ok(x)
}

/// `x + y`, reusing `x`'s buffer; `x` must not be shared.
pub(crate) fn add_assign(x: Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    x.inplace_op2(&y.contiguous()?, &AddAssign)?;
    Ok(x)
}

/// Row-wise LayerNorm of `x` into a new tensor.
pub(crate) fn layer_norm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op3_no_bwd(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        &LayerNormRows { eps },
    )
}

//! Fused element-wise ops for the MLPs: bias addition with or without a ReLU, as custom ops
//! whose backward is one pass (candle's generic ReLU and bias-gradient paths dominated a
//! training step's backward on the CPU).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::contiguous_f32;

/// Rows per rayon task.
const ROWS: usize = 256;

fn dims(h: &Layout, b: &Layout) -> candle_core::Result<(usize, usize)> {
    let (rows, cols) = h.shape().dims2()?;
    if b.shape().dims() != [cols] {
        candle_core::bail!("bias must be ({cols},), got {:?}", b.shape())
    }
    Ok((rows, cols))
}

struct BiasAct {
    relu: bool,
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        if self.relu { "bias-relu" } else { "bias-add" }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rows, cols) = dims(l1, l2)?;
        let h = contiguous_f32(s1, l1, "input")?;
        let b = contiguous_f32(s2, l2, "bias")?;
        let mut out = vec![0f32; rows * cols];
        let relu = self.relu;
        out.par_chunks_mut(cols * ROWS)
            .zip(h.par_chunks(cols * ROWS))
            .for_each(|(o, x)| {
                for (orow, xrow) in o.chunks_mut(cols).zip(x.chunks(cols)) {
                    for ((o, x), b) in orow.iter_mut().zip(xrow).zip(b) {
                        let v = x + b;
                        *o = if relu && v < 0.0 { 0.0 } else { v };
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, cols))))
    }

    fn bwd(
        &self,
        _h: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_h = if self.relu {
            res.apply_op2_no_bwd(&grad, &ReluMask)?
        } else {
            grad
        };
        let grad_b = grad_h.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad_h), Some(grad_b)))
    }
}

/// `grad` where the ReLU's output is positive, zero elsewhere.
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out_values = contiguous_f32(s1, l1, "relu output")?;
        let grad = contiguous_f32(s2, l2, "gradient")?;
        if out_values.len() != grad.len() {
            candle_core::bail!("relu mask: sizes differ")
        }
        let mut out = vec![0f32; grad.len()];
        out.par_chunks_mut(16_384)
            .zip(out_values.par_chunks(16_384))
            .zip(grad.par_chunks(16_384))
            .for_each(|((o, y), g)| {
                for ((o, y), g) in o.iter_mut().zip(y).zip(g) {
                    *o = if *y > 0.0 { *g } else { 0.0 };
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Sum over rows of a `(rows, cols)` matrix.
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, cols) = l.shape().dims2()?;
        let x = contiguous_f32(s, l, "matrix")?;
        let sum = x
            .par_chunks(cols * ROWS * 4)
            .map(|block| {
                let mut acc = vec![0f32; cols];
                for row in block.chunks(cols) {
                    for (a, v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
                acc
            })
            .reduce(
                || vec![0f32; cols],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        *x += y;
                    }
                    a
                },
            );
        Ok((CpuStorage::F32(sum), Shape::from(cols)))
    }
}

/// `relu(h + b)` for `h` `(rows, cols)` and `b` `(cols,)`.
pub fn bias_relu(h: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    h.contiguous()?.apply_op2(b, BiasAct { relu: true })
}

/// `h + b` for `h` `(rows, cols)` and `b` `(cols,)`.
pub fn bias_add(h: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    h.contiguous()?.apply_op2(b, BiasAct { relu: false })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn fused_ops_match_candle_and_their_gradients_too() {
        let h = Var::rand(-1f32, 1.0, (300, 7), &Device::Cpu).unwrap();
        let b = Var::rand(-0.5f32, 0.5, 7, &Device::Cpu).unwrap();
        let w = Tensor::rand(-1f32, 1.0, (300, 7), &Device::Cpu).unwrap();
        for relu in [true, false] {
            let fused = if relu {
                bias_relu(&h, &b).unwrap()
            } else {
                bias_add(&h, &b).unwrap()
            };
            let plain = h.broadcast_add(&b).unwrap();
            let plain = if relu { plain.relu().unwrap() } else { plain };
            let diff: f32 = (&fused - &plain)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(diff < 1e-6);
            let gf = fused
                .mul(&w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gp = plain
                .mul(&w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for var in [&h, &b] {
                let a = gf.get(var).unwrap();
                let e = gp.get(var).unwrap();
                let d: f32 = (a - e)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar()
                    .unwrap();
                assert!(d < 1e-4, "relu {relu}: {d}");
            }
        }
    }
}

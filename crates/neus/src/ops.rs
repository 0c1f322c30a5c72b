//! Fused ops for the MLPs: a dense layer `x W + b` with or without a ReLU as one custom op.
//!
//! candle's own path for a layer is a matrix product and a bias op, two nodes of the graph:
//! each product zeroes its output before gemm overwrites it, and the backward zeroes a
//! gradient buffer per node and adds into it, all on the calling thread. Here the products go
//! straight to gemm into buffers that are not zeroed first (gemm does not read its
//! destination when told not to), the bias and the ReLU are applied in the same pass over
//! the output on rayon's pool, and the backward gives the three gradients at once.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{contiguous_f32, par_filled};

/// Rows per rayon task.
const ROWS: usize = 256;

/// A strided view of a row-major buffer as a matrix: element `(r, c)` is at
/// `r * row_stride + c * column_stride`.
#[derive(Clone, Copy)]
struct View<'a> {
    values: &'a [f32],
    row_stride: usize,
    column_stride: usize,
}

impl<'a> View<'a> {
    fn rows(values: &'a [f32], columns: usize) -> Self {
        Self {
            values,
            row_stride: columns,
            column_stride: 1,
        }
    }

    fn transposed(values: &'a [f32], columns: usize) -> Self {
        Self {
            values,
            row_stride: 1,
            column_stride: columns,
        }
    }

    /// Whether every element of a `(rows, columns)` matrix lies inside the buffer.
    fn covers(&self, rows: usize, columns: usize) -> bool {
        rows == 0
            || columns == 0
            || (rows - 1) * self.row_stride + (columns - 1) * self.column_stride < self.values.len()
    }
}

/// The row-major `(m, n)` product of `lhs` `(m, k)` and `rhs` `(k, n)`.
#[allow(unsafe_code)]
fn product(m: usize, n: usize, k: usize, lhs: View, rhs: View) -> candle_core::Result<Vec<f32>> {
    if !lhs.covers(m, k) || !rhs.covers(k, n) {
        candle_core::bail!("product: ({m}, {k}) x ({k}, {n}) does not fit its operands")
    }
    if m == 0 || n == 0 || k == 0 {
        return Ok(vec![0.0; m * n]);
    }
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let mut out = Vec::with_capacity(m * n);
    // SAFETY: the views cover every element gemm reads (checked above) and `out` has room for
    // the `m * n` values it writes, with strides that stay inside it. With `read_dst` false gemm
    // never reads the destination, it writes every element of it (k > 0), so `out` is fully
    // initialised when its length is set.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.values.as_ptr(),
            lhs.column_stride as isize,
            lhs.row_stride as isize,
            rhs.values.as_ptr(),
            rhs.column_stride as isize,
            rhs.row_stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        out.set_len(m * n);
    }
    Ok(out)
}

fn dims2(layout: &Layout, what: &str) -> candle_core::Result<(usize, usize)> {
    layout
        .shape()
        .dims2()
        .map_err(|_| candle_core::Error::Msg(format!("{what} must be a matrix")))
}

/// `x W + b`, then a ReLU or not.
struct Linear {
    relu: bool,
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        if self.relu { "linear-relu" } else { "linear" }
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
        let (rows, inputs) = dims2(l1, "linear: input")?;
        let (weight_rows, outputs) = dims2(l2, "linear: weight")?;
        if weight_rows != inputs || l3.shape().dims() != [outputs] {
            candle_core::bail!(
                "linear: ({rows}, {inputs}) input, {:?} weight and {:?} bias do not fit",
                l2.shape(),
                l3.shape()
            )
        }
        let x = contiguous_f32(s1, l1, "linear: input")?;
        let w = contiguous_f32(s2, l2, "linear: weight")?;
        let b = contiguous_f32(s3, l3, "linear: bias")?;
        let mut out = product(
            rows,
            outputs,
            inputs,
            View::rows(x, inputs),
            View::rows(w, outputs),
        )?;
        let relu = self.relu;
        out.par_chunks_mut(outputs.max(1) * ROWS).for_each(|block| {
            for row in block.chunks_mut(outputs) {
                for (o, b) in row.iter_mut().zip(b) {
                    let v = *o + b;
                    *o = if relu && v < 0.0 { 0.0 } else { v };
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad = if self.relu {
            res.apply_op2_no_bwd(&grad, &ReluMask)?
        } else {
            grad
        };
        let grad_x = grad.apply_op2_no_bwd(&w.contiguous()?, &LinearGradient::Input)?;
        let grad_w = x
            .contiguous()?
            .apply_op2_no_bwd(&grad, &LinearGradient::Weight)?;
        let grad_b = grad.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad_x), Some(grad_w), Some(grad_b)))
    }
}

/// A dense layer's input gradient `g Wᵀ` (arguments `g` `(rows, outputs)` and `W`
/// `(inputs, outputs)`) or weight gradient `xᵀ g` (arguments `x` `(rows, inputs)` and `g`).
enum LinearGradient {
    Input,
    Weight,
}

impl CustomOp2 for LinearGradient {
    fn name(&self) -> &'static str {
        match self {
            Self::Input => "linear-input-gradient",
            Self::Weight => "linear-weight-gradient",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a_rows, a_columns) = dims2(l1, "linear: gradient's first argument")?;
        let (b_rows, b_columns) = dims2(l2, "linear: gradient's second argument")?;
        let a = contiguous_f32(s1, l1, "linear: gradient's first argument")?;
        let b = contiguous_f32(s2, l2, "linear: gradient's second argument")?;
        let (m, n, k, lhs, rhs) = match self {
            Self::Input if b_columns == a_columns => (
                a_rows,
                b_rows,
                a_columns,
                View::rows(a, a_columns),
                View::transposed(b, b_columns),
            ),
            Self::Weight if b_rows == a_rows => (
                a_columns,
                b_columns,
                a_rows,
                View::transposed(a, a_columns),
                View::rows(b, b_columns),
            ),
            _ => candle_core::bail!(
                "linear: {:?} and {:?} do not fit for a gradient",
                l1.shape(),
                l2.shape()
            ),
        };
        let out = product(m, n, k, lhs, rhs)?;
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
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
        const BLOCK: usize = 16_384;
        let out = par_filled(grad.len(), BLOCK, |block, out| {
            let start = block * BLOCK;
            let y = &out_values[start..start + out.len()];
            let g = &grad[start..start + out.len()];
            for ((o, y), g) in out.iter_mut().zip(y).zip(g) {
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
            .par_chunks(cols.max(1) * ROWS * 4)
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

/// `relu(x W + b)` for `x` `(rows, inputs)`, `W` `(inputs, outputs)` and `b` `(outputs,)`.
pub fn linear_relu(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, b, Linear { relu: true })
}

/// `x W + b` for `x` `(rows, inputs)`, `W` `(inputs, outputs)` and `b` `(outputs,)`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, b, Linear { relu: false })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The largest absolute difference between two tensors of the same shape.
    pub(crate) fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn fused_layers_match_candle_and_their_gradients_too() {
        // Shapes on gemm's different paths: one row, one output, a tiny product, a tall one.
        for (rows, inputs, outputs) in [
            (300, 7, 5),
            (1, 9, 4),
            (40, 6, 1),
            (3, 2, 3),
            (2000, 35, 64),
        ] {
            let x = Var::rand(-1f32, 1.0, (rows, inputs), &Device::Cpu).unwrap();
            let w = Var::rand(-1f32, 1.0, (inputs, outputs), &Device::Cpu).unwrap();
            let b = Var::rand(-0.5f32, 0.5, outputs, &Device::Cpu).unwrap();
            let weights = Tensor::rand(-1f32, 1.0, (rows, outputs), &Device::Cpu).unwrap();
            for relu in [true, false] {
                let fused = if relu {
                    linear_relu(&x, &w, &b).unwrap()
                } else {
                    linear(&x, &w, &b).unwrap()
                };
                let plain = x.matmul(&w).unwrap().broadcast_add(&b).unwrap();
                let plain = if relu { plain.relu().unwrap() } else { plain };
                assert!(max_difference(&fused, &plain) < 1e-5);
                let loss = |t: &Tensor| t.mul(&weights).unwrap().sum_all().unwrap();
                let gf = loss(&fused).backward().unwrap();
                let gp = loss(&plain).backward().unwrap();
                for (name, var) in [("x", &x), ("w", &w), ("b", &b)] {
                    let d = max_difference(gf.get(var).unwrap(), gp.get(var).unwrap());
                    assert!(
                        d < 1e-3,
                        "({rows}, {inputs}, {outputs}) relu {relu}: {name} differs by {d}"
                    );
                }
            }
        }
    }

    #[test]
    fn layers_that_do_not_fit_are_errors() {
        let x = Tensor::zeros((4, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::zeros((2, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(5, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(linear(&x, &w, &b).is_err());
        let w = Tensor::zeros((3, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(linear_relu(&x, &w, &b).is_err());
    }
}

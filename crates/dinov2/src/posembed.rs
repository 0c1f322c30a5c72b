//! Bicubic resampling weights along one axis, matching PyTorch's `upsample_bicubic2d`
//! with `align_corners=False` and an explicit scale factor (what the official DINOv2
//! `interpolate_pos_encoding` calls): cubic convolution with a = −0.75, source positions
//! `(dst + 0.5) / scale − 0.5`, indices clamped to the border, no antialiasing.

const A: f64 = -0.75;

fn cubic_near(x: f64) -> f64 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic_far(x: f64) -> f64 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// Row-major `(output, input)` matrix `R` such that `out = R · in` resamples an axis of
/// `input` samples to `output` samples with the given scale factor (output / input
/// spacing ratio as passed to `F.interpolate(scale_factor=...)`).
pub fn bicubic_matrix(input: usize, output: usize, scale: f64) -> Vec<f32> {
    let mut r = vec![0.0f32; output * input];
    if input == 0 {
        return r;
    }
    let last = input as i64 - 1;
    for o in 0..output {
        let src = (o as f64 + 0.5) / scale - 0.5;
        let i0 = src.floor();
        let t = src - i0;
        let weights = [
            cubic_far(t + 1.0),
            cubic_near(t),
            cubic_near(1.0 - t),
            cubic_far(2.0 - t),
        ];
        for (k, w) in weights.into_iter().enumerate() {
            let i = (i0 as i64 - 1 + k as i64).clamp(0, last) as usize;
            r[o * input + i] += w as f32;
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resample2(m: &[f32], n: usize, out: usize, scale: f64) -> Vec<f32> {
        let r = bicubic_matrix(n, out, scale);
        let mut res = vec![0.0f32; out * out];
        for y in 0..out {
            for x in 0..out {
                let mut s = 0.0;
                for i in 0..n {
                    for j in 0..n {
                        s += r[y * n + i] * r[x * n + j] * m[i * n + j];
                    }
                }
                res[y * out + x] = s;
            }
        }
        res
    }

    #[test]
    fn matches_pytorch_bicubic_upsampling() {
        // F.interpolate(tensor([[[[1., 2.], [3., 4.]]]]), scale_factor=2, mode="bicubic",
        // align_corners=False), worked out with PyTorch's cubic-convolution coefficients.
        let expected: [f64; 16] = [
            0.68359375, 1.015625, 1.5625, 1.89453125, 1.34765625, 1.6796875, 2.2265625, 2.55859375,
            2.44140625, 2.7734375, 3.3203125, 3.65234375, 3.10546875, 3.4375, 3.984375, 4.31640625,
        ];
        let got = resample2(&[1.0, 2.0, 3.0, 4.0], 2, 4, 2.0);
        for (g, e) in got.iter().zip(expected) {
            assert!((*g as f64 - e).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn rows_sum_to_one() {
        for (n, out) in [(37, 26), (37, 35), (37, 69), (37, 51), (5, 3)] {
            let r = bicubic_matrix(n, out, (out as f64 + 0.1) / n as f64);
            for row in r.chunks_exact(n) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
    }
}

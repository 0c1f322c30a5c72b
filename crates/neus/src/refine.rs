//! Masks whose edges follow the frame: the rendered foreground opacity filtered by a colour
//! guided filter (He, Sun and Tang, "Guided Image Filtering"), whose output is locally an
//! affine function of the frame's colour, so that a soft or slightly misplaced contour moves
//! onto the colour edge next to it. Where the opacity is flat over a window (inside the object
//! or far from it) the filter returns it unchanged.

use serde::{Deserialize, Serialize};

/// The guided filter's window and regularisation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaskRefinement {
    /// Half side of the square window in pixels (0: no refinement).
    pub radius: usize,
    /// Regularisation of the colour covariance (colours in `[0, 1]`): edges whose contrast
    /// is well under `sqrt(eps)` do not move the mask.
    pub eps: f32,
    /// Times the filter is applied, each to the previous pass's mask (`> 0.5`): one pass
    /// moves a contour part of the way to the edge, as the window's mean opacity on the
    /// edge's side.
    #[serde(default = "one_pass")]
    pub passes: usize,
}

fn one_pass() -> usize {
    1
}

impl Default for MaskRefinement {
    fn default() -> Self {
        Self {
            radius: 4,
            eps: 1e-3,
            passes: 3,
        }
    }
}

impl MaskRefinement {
    pub fn off() -> Self {
        Self {
            radius: 0,
            ..Self::default()
        }
    }

    /// `opacity` (`width × height`) guided by `rgb` (`width × height × 3`, in `[0, 1]`),
    /// refined; the input unchanged when the radius is 0.
    pub fn apply(&self, opacity: &[f32], rgb: &[f32], width: usize, height: usize) -> Vec<f32> {
        if self.radius == 0 || width == 0 || height == 0 {
            return opacity.to_vec();
        }
        let mut out = opacity.to_vec();
        for pass in 0..self.passes.max(1) {
            if pass > 0 {
                out.iter_mut()
                    .for_each(|o| *o = if *o > 0.5 { 1.0 } else { 0.0 });
            }
            out = guided_filter(rgb, &out, width, height, self.radius, self.eps);
        }
        out
    }
}

/// Means over the `(2r + 1)²` window around each pixel, clipped at the image's border, of
/// several planes at once, from one summed-area table per plane.
struct BoxMeans {
    width: usize,
    height: usize,
    radius: usize,
}

impl BoxMeans {
    fn mean(&self, plane: &[f64]) -> Vec<f64> {
        let (w, h, r) = (self.width, self.height, self.radius);
        let stride = w + 1;
        let mut table = vec![0.0f64; stride * (h + 1)];
        for y in 0..h {
            let mut row = 0.0;
            for x in 0..w {
                row += plane[y * w + x];
                table[(y + 1) * stride + x + 1] = table[y * stride + x + 1] + row;
            }
        }
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let sum =
                    table[y1 * stride + x1] - table[y0 * stride + x1] - table[y1 * stride + x0]
                        + table[y0 * stride + x0];
                out[y * w + x] = sum / ((y1 - y0) * (x1 - x0)) as f64;
            }
        }
        out
    }
}

/// The colour guided filter of `input` by `guide`; f64 inside, since the window's variances
/// are differences of close means.
fn guided_filter(
    guide: &[f32],
    input: &[f32],
    width: usize,
    height: usize,
    radius: usize,
    eps: f32,
) -> Vec<f32> {
    let n = width * height;
    let boxes = BoxMeans {
        width,
        height,
        radius,
    };
    let channel = |c: usize| -> Vec<f64> { (0..n).map(|i| f64::from(guide[i * 3 + c])).collect() };
    let planes = [channel(0), channel(1), channel(2)];
    let p: Vec<f64> = input.iter().map(|&v| f64::from(v)).collect();
    let product =
        |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x * y).collect() };
    let mean_i: Vec<Vec<f64>> = planes.iter().map(|c| boxes.mean(c)).collect();
    let mean_p = boxes.mean(&p);
    let mean_ip: Vec<Vec<f64>> = planes.iter().map(|c| boxes.mean(&product(c, &p))).collect();
    // The guide's covariance, upper triangle: rr, rg, rb, gg, gb, bb.
    let pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];
    let mean_ii: Vec<Vec<f64>> = pairs
        .iter()
        .map(|&(a, b)| boxes.mean(&product(&planes[a], &planes[b])))
        .collect();
    let eps = f64::from(eps);
    let mut coeffs: [Vec<f64>; 4] = std::array::from_fn(|_| vec![0.0; n]);
    for i in 0..n {
        let mi = [mean_i[0][i], mean_i[1][i], mean_i[2][i]];
        let cov_ip: [f64; 3] = std::array::from_fn(|c| mean_ip[c][i] - mi[c] * mean_p[i]);
        let s = |k: usize| {
            let (a, b) = pairs[k];
            mean_ii[k][i] - mi[a] * mi[b] + if a == b { eps } else { 0.0 }
        };
        let a = solve_symmetric3([s(0), s(1), s(2), s(3), s(4), s(5)], cov_ip);
        coeffs[0][i] = a[0];
        coeffs[1][i] = a[1];
        coeffs[2][i] = a[2];
        coeffs[3][i] = mean_p[i] - a[0] * mi[0] - a[1] * mi[1] - a[2] * mi[2];
    }
    let means: Vec<Vec<f64>> = coeffs.iter().map(|c| boxes.mean(c)).collect();
    (0..n)
        .map(|i| {
            let q = means[0][i] * planes[0][i]
                + means[1][i] * planes[1][i]
                + means[2][i] * planes[2][i]
                + means[3][i];
            q as f32
        })
        .collect()
}

/// `x` with `S x = v` for the symmetric positive definite `S` given by its upper triangle
/// `[s00, s01, s02, s11, s12, s22]` (Cramer's rule; zero if `S` is singular).
fn solve_symmetric3(s: [f64; 6], v: [f64; 3]) -> [f64; 3] {
    let [a, b, c, d, e, f] = s;
    // Cofactors of [[a b c] [b d e] [c e f]].
    let c00 = d * f - e * e;
    let c01 = c * e - b * f;
    let c02 = b * e - c * d;
    let c11 = a * f - c * c;
    let c12 = b * c - a * e;
    let c22 = a * d - b * b;
    let det = a * c00 + b * c01 + c * c02;
    if det.abs() < 1e-300 {
        return [0.0; 3];
    }
    [
        (c00 * v[0] + c01 * v[1] + c02 * v[2]) / det,
        (c01 * v[0] + c11 * v[1] + c12 * v[2]) / det,
        (c02 * v[0] + c12 * v[1] + c22 * v[2]) / det,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame split by a vertical colour edge at column `edge`: red left, blue right, with
    /// a faint texture so the colour varies inside each side too.
    fn split_frame(width: usize, height: usize, edge: usize) -> Vec<f32> {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            for x in 0..width {
                let t = 0.02 * (((x * 7 + y * 13) % 5) as f32 / 4.0);
                if x < edge {
                    rgb.extend_from_slice(&[0.8 + t, 0.2, 0.1 + t]);
                } else {
                    rgb.extend_from_slice(&[0.1, 0.3 + t, 0.7]);
                }
            }
        }
        rgb
    }

    /// Opacity 1 left of `edge` with a linear ramp `soft` pixels wide around it.
    fn soft_mask(width: usize, height: usize, edge: f32, soft: f32) -> Vec<f32> {
        (0..height)
            .flat_map(|_| {
                (0..width).map(move |x| (0.5 - (x as f32 + 0.5 - edge) / soft).clamp(0.0, 1.0))
            })
            .collect()
    }

    fn edge_column(opacity: &[f32], width: usize, row: usize) -> usize {
        (0..width)
            .find(|&x| opacity[row * width + x] <= 0.5)
            .unwrap_or(width)
    }

    #[test]
    fn a_contour_off_the_colour_edge_moves_onto_it() {
        let (w, h) = (48, 24);
        let rgb = split_frame(w, h, 20);
        for edge in [17.5f32, 22.5] {
            let opacity = soft_mask(w, h, edge, 2.0);
            assert_ne!(edge_column(&opacity, w, 12), 20);
            let refined = MaskRefinement::default().apply(&opacity, &rgb, w, h);
            for row in [0, 12, 23] {
                assert_eq!(
                    edge_column(&refined, w, row),
                    20,
                    "contour at {edge} in row {row}"
                );
            }
        }
    }

    #[test]
    fn flat_opacity_and_a_flat_frame_leave_the_mask_alone() {
        let (w, h) = (32, 16);
        let rgb = split_frame(w, h, 10);
        for value in [0.0f32, 1.0] {
            let flat = vec![value; w * h];
            let refined = MaskRefinement::default().apply(&flat, &rgb, w, h);
            assert!(refined.iter().all(|v| (v - value).abs() < 1e-4), "{value}");
        }
        // Without a colour edge there is nothing to follow: the contour stays where it was.
        let grey = vec![0.5f32; w * h * 3];
        let opacity = soft_mask(w, h, 16.5, 2.0);
        let refined = MaskRefinement::default().apply(&opacity, &grey, w, h);
        assert_eq!(edge_column(&refined, w, 8), edge_column(&opacity, w, 8));
    }

    #[test]
    fn radius_zero_is_the_identity() {
        let (w, h) = (8, 4);
        let opacity = soft_mask(w, h, 4.0, 3.0);
        let out = MaskRefinement::off().apply(&opacity, &split_frame(w, h, 2), w, h);
        assert_eq!(out, opacity);
    }

    #[test]
    fn the_three_by_three_solve_inverts_a_covariance() {
        let s = [4.0, 1.0, 0.5, 3.0, 0.2, 2.0];
        let x = [0.3, -1.2, 2.5];
        let v = [
            s[0] * x[0] + s[1] * x[1] + s[2] * x[2],
            s[1] * x[0] + s[3] * x[1] + s[4] * x[2],
            s[2] * x[0] + s[4] * x[1] + s[5] * x[2],
        ];
        let got = solve_symmetric3(s, v);
        for k in 0..3 {
            assert!((got[k] - x[k]).abs() < 1e-12, "{got:?}");
        }
        assert_eq!(solve_symmetric3([0.0; 6], v), [0.0; 3]);
    }
}

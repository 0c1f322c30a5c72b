//! Dense feature maps, bilinear sampling and the grouped cosine similarity.

/// A dense grid of descriptors over one image.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub grid_width: usize,
    pub grid_height: usize,
    /// Image pixels per grid cell; cell (gx, gy) is centred at
    /// ((gx + 0.5) * stride, (gy + 0.5) * stride).
    pub stride: f64,
    pub heads: usize,
    pub head_dim: usize,
    /// Row-major `[y][x][heads * head_dim]`.
    pub data: Vec<f32>,
    /// Global image-mean descriptor, `heads * head_dim`.
    pub prototype: Vec<f32>,
}

impl FeatureMap {
    /// Descriptor length, `heads * head_dim`.
    pub fn dim(&self) -> usize {
        self.heads * self.head_dim
    }

    /// The descriptor of cell (gx, gy).
    pub fn cell(&self, gx: usize, gy: usize) -> &[f32] {
        let d = self.dim();
        let i = (gy * self.grid_width + gx) * d;
        &self.data[i..i + d]
    }

    /// Bilinear sample at image pixel position (u, v), where the centre of the top-left
    /// pixel is (0.5, 0.5); positions beyond the outer cell centres are clamped.
    pub fn sample(&self, u: f64, v: f64) -> Vec<f32> {
        let d = self.dim();
        if self.grid_width == 0 || self.grid_height == 0 {
            return vec![0.0; d];
        }
        let (x0, x1, fx) = axis(u / self.stride - 0.5, self.grid_width);
        let (y0, y1, fy) = axis(v / self.stride - 0.5, self.grid_height);
        let weights = [
            ((1.0 - fx) * (1.0 - fy), x0, y0),
            (fx * (1.0 - fy), x1, y0),
            ((1.0 - fx) * fy, x0, y1),
            (fx * fy, x1, y1),
        ];
        let mut out = vec![0.0f32; d];
        for (w, x, y) in weights {
            if w == 0.0 {
                continue;
            }
            for (o, c) in out.iter_mut().zip(self.cell(x, y)) {
                *o += (w as f32) * c;
            }
        }
        out
    }
}

/// Lower index, upper index and fraction along one grid axis, clamped.
fn axis(g: f64, n: usize) -> (usize, usize, f64) {
    let max = (n - 1) as f64;
    let g = if g.is_finite() {
        g.clamp(0.0, max)
    } else {
        0.0
    };
    let i0 = g.floor() as usize;
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, g - i0 as f64)
}

/// Grouped cosine similarity (paper eq. 3): the maximum over heads of the cosine
/// between the two descriptors' head slices. Zero-length heads count as 0.
pub fn grouped_cosine(a: &[f32], b: &[f32], heads: usize) -> f32 {
    assert_eq!(a.len(), b.len(), "descriptors differ in length");
    if heads == 0 || a.is_empty() {
        return 0.0;
    }
    let hd = a.len() / heads;
    let mut best = f32::NEG_INFINITY;
    for (ha, hb) in a.chunks_exact(hd).zip(b.chunks_exact(hd)) {
        let (mut dot, mut na, mut nb) = (0.0f32, 0.0f32, 0.0f32);
        for (x, y) in ha.iter().zip(hb) {
            dot += x * y;
            na += x * x;
            nb += y * y;
        }
        let c = if na > 0.0 && nb > 0.0 {
            dot / (na.sqrt() * nb.sqrt())
        } else {
            0.0
        };
        best = best.max(c);
    }
    best
}

/// L2-normalises every head slice of `v` in place; all-zero heads stay zero.
pub fn normalize_heads(v: &mut [f32], heads: usize) {
    if heads == 0 || v.is_empty() {
        return;
    }
    let hd = v.len() / heads;
    for h in v.chunks_exact_mut(hd) {
        let n = h.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 0.0 {
            h.iter_mut().for_each(|x| *x /= n);
        }
    }
}

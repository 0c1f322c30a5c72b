//! Binary masks, Mask IoU and Boundary IoU (Cheng et al. 2021).

use std::path::Path;

use autorecon_geometry::{Vector2, convex_hull_2d};

use crate::EvalError;

/// A binary mask, row-major, `data[y * width + x]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub width: usize,
    pub height: usize,
    pub data: Vec<bool>,
}

impl Mask {
    /// An all-background mask.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![false; width * height],
        }
    }

    /// A mask from a predicate on (x, y).
    pub fn from_fn(width: usize, height: usize, f: impl Fn(usize, usize) -> bool) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    pub fn get(&self, x: usize, y: usize) -> bool {
        self.data[y * self.width + x]
    }

    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&v| v).count()
    }

    /// Nearest-neighbour resampling by the pixel-centre rule: the output pixel (i, j) takes
    /// the input pixel whose area holds the point ((i + 0.5) sx, (j + 0.5) sy).
    pub fn resized(&self, width: usize, height: usize) -> Mask {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let sx = self.width as f64 / width as f64;
        let sy = self.height as f64 / height as f64;
        let src = |i: usize, s: f64, n: usize| (((i as f64 + 0.5) * s) as usize).min(n - 1);
        Mask::from_fn(width, height, |x, y| {
            if self.width == 0 || self.height == 0 {
                return false;
            }
            self.get(src(x, sx, self.width), src(y, sy, self.height))
        })
    }

    /// Erosion by a (2r+1)×(2r+1) square, with everything outside the image treated as
    /// background. This equals `r` iterations of `cv2.erode` with a 3×3 kernel on the mask
    /// padded by one zero pixel, as the Boundary IoU reference does.
    pub fn eroded(&self, r: usize) -> Mask {
        let (w, h) = (self.width, self.height);
        // A pixel survives when the whole window [x-r, x+r] lies inside the image and is
        // foreground: a separable test, rows first, then columns, with prefix counts.
        let window_full = |line: &[bool]| -> Vec<bool> {
            let n = line.len();
            let mut prefix = vec![0usize; n + 1];
            for (i, &v) in line.iter().enumerate() {
                prefix[i + 1] = prefix[i] + usize::from(v);
            }
            (0..n)
                .map(|i| i >= r && i + r < n && prefix[i + r + 1] - prefix[i - r] == 2 * r + 1)
                .collect()
        };
        let mut rows = vec![false; w * h];
        for y in 0..h {
            let out = window_full(&self.data[y * w..(y + 1) * w]);
            rows[y * w..(y + 1) * w].copy_from_slice(&out);
        }
        let mut data = vec![false; w * h];
        let mut column = vec![false; h];
        for x in 0..w {
            for y in 0..h {
                column[y] = rows[y * w + x];
            }
            for (y, v) in window_full(&column).into_iter().enumerate() {
                data[y * w + x] = v;
            }
        }
        Mask {
            width: w,
            height: h,
            data,
        }
    }

    /// The inner boundary band of width `d`: the mask minus its erosion by `d`.
    pub fn boundary(&self, d: usize) -> Mask {
        self.minus(&self.eroded(d))
    }

    /// The pixels of this mask that are not in `other` (the same size).
    pub fn minus(&self, other: &Mask) -> Mask {
        Mask {
            width: self.width,
            height: self.height,
            data: self
                .data
                .iter()
                .zip(&other.data)
                .map(|(&a, &b)| a && !b)
                .collect(),
        }
    }
}

/// Reads an 8-bit (or 16-bit) grey, grey-alpha, RGB or RGBA PNG; a pixel is foreground when
/// its first channel (grey or red) is above 127 (above 32767 for 16-bit images).
pub fn read_png(path: &Path) -> Result<Mask, EvalError> {
    let img = image::open(path).map_err(|e| EvalError::Image {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let gray = img.to_luma8();
    let (w, h) = gray.dimensions();
    let data = match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(|v| v > 127).collect(),
        image::DynamicImage::ImageLumaA8(g) => {
            g.into_raw().chunks_exact(2).map(|p| p[0] > 127).collect()
        }
        image::DynamicImage::ImageRgb8(g) => {
            g.into_raw().chunks_exact(3).map(|p| p[0] > 127).collect()
        }
        image::DynamicImage::ImageRgba8(g) => {
            g.into_raw().chunks_exact(4).map(|p| p[0] > 127).collect()
        }
        _ => gray.into_raw().into_iter().map(|v| v > 127).collect(),
    };
    Ok(Mask {
        width: w as usize,
        height: h as usize,
        data,
    })
}

fn check_sizes(a: &Mask, b: &Mask) {
    assert!(
        a.width == b.width && a.height == b.height,
        "mask sizes differ: {}x{} vs {}x{}",
        a.width,
        a.height,
        b.width,
        b.height
    );
}

fn iou_of(a: &[bool], b: &[bool]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        inter += usize::from(x && y);
        union += usize::from(x || y);
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// Intersection over union of the foregrounds; 1.0 when both masks are empty.
///
/// # Panics
/// When the masks differ in size (resize first with [`Mask::resized`]).
pub fn mask_iou(a: &Mask, b: &Mask) -> f64 {
    check_sizes(a, b);
    iou_of(&a.data, &b.data)
}

/// Band width of Boundary IoU: `max(1, round(dilation_ratio · image diagonal))`.
pub fn boundary_width(width: usize, height: usize, dilation_ratio: f64) -> usize {
    let diag = ((width * width + height * height) as f64).sqrt();
    ((dilation_ratio * diag).round() as usize).max(1)
}

/// Boundary IoU exactly as the reference `boundary_iou(gt, dt, dilation_ratio)` of Cheng et
/// al. 2021: with `d = max(1, round(dilation_ratio · diagonal))`, each mask's boundary is the
/// mask minus its erosion by `d` (3×3 kernel, `d` iterations, the image border counting as
/// background), and the result is |G_d ∩ P_d| / |G_d ∪ P_d|. The paper uses a ratio of 0.02.
/// Where the reference divides 0 by 0 (both masks empty) this returns 1.0.
///
/// # Panics
/// When the masks differ in size.
pub fn boundary_iou(gt: &Mask, pred: &Mask, dilation_ratio: f64) -> f64 {
    check_sizes(gt, pred);
    let d = boundary_width(gt.width, gt.height, dilation_ratio);
    iou_of(&gt.boundary(d).data, &pred.boundary(d).data)
}

/// The pixels whose centres lie in the convex polygon `hull` (counter-clockwise, pixel
/// coordinates with pixel centres at +0.5).
pub fn polygon_mask(width: usize, height: usize, hull: &[Vector2<f64>]) -> Mask {
    if hull.len() < 3 {
        return Mask::new(width, height);
    }
    Mask::from_fn(width, height, |x, y| {
        let p = Vector2::new(x as f64 + 0.5, y as f64 + 0.5);
        (0..hull.len()).all(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
            let (e, d) = (b - a, p - a);
            e.x * d.y - e.y * d.x >= 0.0
        })
    })
}

/// The convex hull of a mask's pixels (of their corners, so that a one-pixel mask keeps its
/// pixel).
pub fn convex_hull_mask(mask: &Mask) -> Mask {
    let mut corners = Vec::new();
    for y in 0..mask.height {
        let row = &mask.data[y * mask.width..(y + 1) * mask.width];
        let (Some(first), Some(last)) = (row.iter().position(|&v| v), row.iter().rposition(|&v| v))
        else {
            continue;
        };
        for x in [first, last + 1] {
            corners.push(Vector2::new(x as f64, y as f64));
            corners.push(Vector2::new(x as f64, (y + 1) as f64));
        }
    }
    polygon_mask(mask.width, mask.height, &convex_hull_2d(&corners))
}

/// IoU of the two masks' foregrounds counted inside `window` only; None when neither has a
/// foreground pixel there.
///
/// # Panics
/// When the masks differ in size.
pub fn windowed_iou(gt: &Mask, pred: &Mask, window: &Mask) -> Option<f64> {
    check_sizes(gt, pred);
    check_sizes(gt, window);
    let (mut inter, mut union) = (0usize, 0usize);
    for ((&g, &p), &w) in gt.data.iter().zip(&pred.data).zip(&window.data) {
        if w {
            inter += usize::from(g && p);
            union += usize::from(g || p);
        }
    }
    (union > 0).then(|| inter as f64 / union as f64)
}

/// The smallest share of the silhouette's convex hull that gaps must cover for [`gap_iou`] to
/// score a frame: below it the "gaps" are the outline's rasterisation.
pub const MIN_GAP_SHARE: f64 = 0.02;

/// How well `pred` keeps the gaps of the ground-truth silhouette open: the IoU of the
/// background inside the convex hull of `gt` (holes, and space between legs or between an arm
/// and the body) with the background of `pred` there. None when the gaps cover less than
/// [`MIN_GAP_SHARE`] of the hull.
///
/// # Panics
/// When the masks differ in size.
pub fn gap_iou(gt: &Mask, pred: &Mask) -> Option<f64> {
    check_sizes(gt, pred);
    let hull = convex_hull_mask(gt);
    let hull_pixels = hull.count();
    let gt_gaps = hull.minus(gt);
    if hull_pixels == 0 || (gt_gaps.count() as f64) < MIN_GAP_SHARE * hull_pixels as f64 {
        return None;
    }
    let pred_gaps = hull.minus(pred);
    Some(iou_of(&gt_gaps.data, &pred_gaps.data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_between_legs_are_scored_and_a_filled_gap_scores_zero() {
        // A table seen from the side: a top over two legs, 40 × 40.
        let table = Mask::from_fn(40, 40, |x, y| {
            (y < 10 && (5..35).contains(&x))
                || (y >= 10 && ((5..9).contains(&x) || (31..35).contains(&x)))
        });
        assert_eq!(gap_iou(&table, &table), Some(1.0));
        let filled = Mask::from_fn(40, 40, |x, _| (5..35).contains(&x));
        assert_eq!(gap_iou(&table, &filled), Some(0.0));
        let half = Mask::from_fn(40, 40, |x, y| {
            table.get(x, y) || (y >= 25 && (5..35).contains(&x))
        });
        let score = gap_iou(&table, &half).unwrap();
        assert!((score - 15.0 / 30.0).abs() < 0.02, "{score}");
        // A convex silhouette has no gaps to score.
        assert_eq!(gap_iou(&square(40, 5, 5, 20), &square(40, 5, 5, 20)), None);
    }

    #[test]
    fn windowed_iou_counts_only_the_window() {
        let gt = square(20, 0, 0, 10);
        let pred = square(20, 0, 0, 5);
        let window = Mask::from_fn(20, 20, |_, y| y < 5);
        assert_eq!(windowed_iou(&gt, &pred, &window), Some(0.5));
        assert_eq!(windowed_iou(&gt, &pred, &Mask::new(20, 20)), None);
        let hull = polygon_mask(
            10,
            10,
            &[
                Vector2::new(0.0, 0.0),
                Vector2::new(10.0, 0.0),
                Vector2::new(10.0, 10.0),
                Vector2::new(0.0, 10.0),
            ],
        );
        assert_eq!(hull.count(), 100);
    }

    fn square(n: usize, x0: usize, y0: usize, side: usize) -> Mask {
        Mask::from_fn(n, n, |x, y| {
            x >= x0 && x < x0 + side && y >= y0 && y < y0 + side
        })
    }

    /// Erosion the slow way: `r` passes of a 3×3 min filter, outside = background.
    fn erode_naive(m: &Mask, r: usize) -> Mask {
        let mut cur = m.clone();
        for _ in 0..r {
            let prev = cur.clone();
            cur = Mask::from_fn(m.width, m.height, |x, y| {
                (-1i64..=1).all(|dy| {
                    (-1i64..=1).all(|dx| {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        xx >= 0
                            && yy >= 0
                            && (xx as usize) < m.width
                            && (yy as usize) < m.height
                            && prev.get(xx as usize, yy as usize)
                    })
                })
            });
        }
        cur
    }

    #[test]
    fn erosion_matches_iterated_3x3() {
        let m = Mask::from_fn(13, 9, |x, y| (x * 7 + y * 3) % 11 != 0 || x < 4);
        for r in 0..4 {
            assert_eq!(m.eroded(r), erode_naive(&m, r), "r = {r}");
        }
    }

    #[test]
    fn mask_iou_of_overlapping_squares() {
        let a = square(10, 0, 0, 5);
        let b = square(10, 1, 0, 5);
        // 20 shared pixels, 30 in the union.
        assert!((mask_iou(&a, &b) - 20.0 / 30.0).abs() < 1e-12);
        assert_eq!(mask_iou(&Mask::new(4, 4), &Mask::new(4, 4)), 1.0);
        assert_eq!(mask_iou(&a, &Mask::new(10, 10)), 0.0);
    }

    #[test]
    fn boundary_of_a_5x5_square() {
        // 5×5 square in a 9×9 image, d = 1: the boundary is the 16-pixel ring.
        let m = square(9, 2, 2, 5);
        let b = m.boundary(1);
        assert_eq!(b.count(), 16);
        assert!(!b.get(4, 4) && b.get(2, 2) && b.get(6, 4));
        // A square touching the image border: the border counts as background.
        let edge = square(9, 0, 0, 5);
        assert_eq!(edge.boundary(1).count(), 16);
        assert_eq!(edge.boundary(2).count(), 25 - 1);
    }

    #[test]
    fn boundary_iou_hand_computed() {
        // 20×20 image: diagonal 28.28, 0.02 → round(0.566) = 1 → d = 1.
        assert_eq!(boundary_width(20, 20, 0.02), 1);
        assert_eq!(boundary_width(480, 360, 0.02), 12);
        let g = square(20, 5, 5, 5);
        let p = square(20, 6, 5, 5);
        // G ring: y∈{5,9} with x∈5..=9, or x∈{5,9} with y∈6..=8; P ring: the same with
        // x∈6..=10. Shared: rows y=5 and y=9 for x∈6..=9 (8 pixels); in rows 6..=8 the G ring
        // has x=5,9 and the P ring x=6,10, no overlap. Each ring has 16 pixels: 8 / 24.
        let expected = 8.0 / 24.0;
        assert!((boundary_iou(&g, &p, 0.02) - expected).abs() < 1e-12);
        assert_eq!(boundary_iou(&g, &g, 0.02), 1.0);
        assert_eq!(
            boundary_iou(&Mask::new(20, 20), &Mask::new(20, 20), 0.02),
            1.0
        );
        // Boundary IoU is stricter than mask IoU for a shifted large object.
        let big_g = square(20, 2, 2, 14);
        let big_p = square(20, 3, 2, 14);
        assert!(boundary_iou(&big_g, &big_p, 0.02) < mask_iou(&big_g, &big_p));
    }

    #[test]
    fn png_round_trip_and_resize() {
        let dir = std::env::temp_dir().join(format!("autorecon-eval-mask-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let gray = image::GrayImage::from_fn(6, 4, |x, y| {
            image::Luma([if x >= 3 && y < 2 { 255 } else { 0 }])
        });
        let p = dir.join("m.png");
        gray.save(&p).unwrap();
        let m = read_png(&p).unwrap();
        assert_eq!((m.width, m.height, m.count()), (6, 4, 6));
        let rgb = image::RgbImage::from_fn(6, 4, |x, _| {
            image::Rgb([if x < 2 { 200 } else { 100 }, 0, 0])
        });
        let p2 = dir.join("rgb.png");
        rgb.save(&p2).unwrap();
        assert_eq!(read_png(&p2).unwrap().count(), 8);
        let up = m.resized(12, 8);
        assert_eq!(up.count(), 24);
        assert_eq!(up.resized(6, 4), m);
        assert!(read_png(&dir.join("missing.png")).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}

//! Frame arithmetic shared by the video and the image ingest: working size, sharpness and
//! the choice of frames.

use std::ops::Range;

/// The largest size with the aspect of `width`x`height` and at most `max_pixels` pixels;
/// never larger than the input.
pub fn working_size(width: u32, height: u32, max_pixels: u64) -> (u32, u32) {
    let (w, h) = (u64::from(width), u64::from(height));
    let max_pixels = max_pixels.max(1);
    if w == 0 || h == 0 || w * h <= max_pixels {
        return (width, height);
    }
    let scale = (max_pixels as f64 / (w * h) as f64).sqrt();
    let mut nw = ((w as f64 * scale).floor() as u64).clamp(1, w);
    let mut nh = ((h as f64 * scale).floor() as u64).clamp(1, h);
    // Guards against the square root rounding up by a hair.
    while nw * nh > max_pixels {
        if nw * h >= nh * w && nw > 1 {
            nw -= 1;
        } else if nh > 1 {
            nh -= 1;
        } else {
            nw -= 1;
        }
    }
    (nw as u32, nh as u32)
}

/// Variance of the 4-neighbour Laplacian over the interior pixels of an 8-bit grey image;
/// a blurred frame scores low. Images smaller than 3x3 score 0.
pub fn variance_of_laplacian(gray: &[u8], width: usize, height: usize) -> f64 {
    if width < 3 || height < 3 || gray.len() < width * height {
        return 0.0;
    }
    let mut sum = 0i64;
    let mut sum_sq = 0i64;
    for y in 1..height - 1 {
        let above = &gray[(y - 1) * width..y * width];
        let row = &gray[y * width..(y + 1) * width];
        let below = &gray[(y + 1) * width..(y + 2) * width];
        for x in 1..width - 1 {
            let lap = i64::from(above[x]) + i64::from(below[x]) + i64::from(row[x - 1])
                - 4 * i64::from(row[x])
                + i64::from(row[x + 1]);
            sum += lap;
            sum_sq += lap * lap;
        }
    }
    let n = ((width - 2) * (height - 2)) as f64;
    let mean = sum as f64 / n;
    (sum_sq as f64 / n - mean * mean).max(0.0)
}

/// Splits `0..n` into `bins` contiguous ranges of (nearly) equal length; one per item when
/// `n <= bins`.
pub(crate) fn bins(n: usize, bins: usize) -> Vec<Range<usize>> {
    if n <= bins {
        return (0..n).map(|i| i..i + 1).collect();
    }
    (0..bins)
        .map(|i| i * n / bins..(i + 1) * n / bins)
        .collect()
}

/// The index of the sharpest frame in each of `max_frames` bins, in increasing order; ties go
/// to the earlier frame.
pub(crate) fn select_sharpest(sharpness: &[f64], max_frames: usize) -> Vec<usize> {
    bins(sharpness.len(), max_frames)
        .into_iter()
        .map(|bin| {
            bin.clone().fold(bin.start, |best, i| {
                if sharpness[i] > sharpness[best] {
                    i
                } else {
                    best
                }
            })
        })
        .collect()
}

/// Output file name of the `index`-th of `count` frames: `images/007.png`, with more digits
/// only when there are more than 1000 frames.
pub(crate) fn frame_file(index: usize, count: usize) -> String {
    let digits = count.saturating_sub(1).max(1).to_string().len().max(3);
    format!("images/{index:0digits$}.png")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn working_size_keeps_aspect_within_budget() {
        let (w, h) = working_size(1920, 1080, 720_000);
        assert!(u64::from(w) * u64::from(h) <= 720_000);
        assert!(
            (1125..=1131).contains(&w) && (630..=636).contains(&h),
            "{w}x{h}"
        );
        assert!((f64::from(w) * 1080.0 / 1920.0 - f64::from(h)).abs() <= 1.0);

        let (w, h) = working_size(1080, 1920, 720_000);
        assert!(u64::from(w) * u64::from(h) <= 720_000);
        assert!((f64::from(h) * 1080.0 / 1920.0 - f64::from(w)).abs() <= 1.0);

        for (sw, sh) in [(3840, 2160), (4032, 3024), (7680, 100), (10_000, 1)] {
            let (w, h) = working_size(sw, sh, 720_000);
            assert!(
                u64::from(w) * u64::from(h) <= 720_000,
                "{sw}x{sh} -> {w}x{h}"
            );
            assert!(w >= 1 && h >= 1 && w <= sw && h <= sh);
            let aspect = f64::from(sw) / f64::from(sh);
            assert!((f64::from(h) * aspect - f64::from(w)).abs() <= aspect.max(1.0) + 1.0);
        }
    }

    #[test]
    fn working_size_never_upscales() {
        assert_eq!(working_size(64, 48, 720_000), (64, 48));
        assert_eq!(working_size(1200, 600, 720_000), (1200, 600));
    }

    #[test]
    fn laplacian_variance_of_constant_and_checkerboard() {
        let flat = vec![128u8; 32 * 24];
        assert_eq!(variance_of_laplacian(&flat, 32, 24), 0.0);
        let checker: Vec<u8> = (0..32 * 24)
            .map(|i| if (i % 32 + i / 32) % 2 == 0 { 255 } else { 0 })
            .collect();
        let v = variance_of_laplacian(&checker, 32, 24);
        assert!(v > 100_000.0, "{v}");
        assert_eq!(variance_of_laplacian(&[1, 2, 3, 4], 2, 2), 0.0);
    }

    #[test]
    fn bins_cover_everything_once() {
        for (n, m) in [(10, 3), (121, 120), (1000, 120), (7, 7), (5, 10)] {
            let b = bins(n, m);
            assert_eq!(b.len(), m.min(n));
            assert_eq!(b.first().unwrap().start, 0);
            assert_eq!(b.last().unwrap().end, n);
            assert!(b.windows(2).all(|w| w[0].end == w[1].start));
            assert!(b.iter().all(|r| !r.is_empty()));
        }
    }

    #[test]
    fn selects_sharpest_per_bin() {
        let s = [1.0, 5.0, 2.0, 2.0, 0.0, 9.0, 3.0, 3.0, 3.0];
        assert_eq!(select_sharpest(&s, 3), vec![1, 5, 6]);
        assert_eq!(select_sharpest(&s, 20), (0..9).collect::<Vec<_>>());
    }

    #[test]
    fn frame_files_pad_to_three_digits() {
        assert_eq!(frame_file(7, 120), "images/007.png");
        assert_eq!(frame_file(999, 1000), "images/999.png");
        assert_eq!(frame_file(7, 1001), "images/0007.png");
        assert_eq!(frame_file(0, 1), "images/000.png");
    }
}

//! How close a rendered image is to a real one inside a mask: PSNR over the RGB values and
//! SSIM (Wang et al. 2004) of the luma, both from the 8-bit sRGB values.

use image::RgbImage;

use crate::Mask;

/// PSNR in dB over the pixels of `mask` (peak 255); None when the mask is empty or the sizes
/// differ. Identical pixels give infinity.
pub fn masked_psnr(a: &RgbImage, b: &RgbImage, mask: &Mask) -> Option<f64> {
    if !same_size(a, b, mask) {
        return None;
    }
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, (pa, pb)) in a.pixels().zip(b.pixels()).enumerate() {
        if mask.data[i] {
            for c in 0..3 {
                let d = f64::from(pa[c]) - f64::from(pb[c]);
                sum += d * d;
            }
            n += 3;
        }
    }
    (n > 0).then(|| 10.0 * (255.0f64 * 255.0 / (sum / n as f64)).log10())
}

/// Mean SSIM of the luma over the pixels of `mask`, with an 11 × 11 Gaussian window
/// (σ = 1.5) and the usual constants; None when the mask is empty or the sizes differ.
pub fn masked_ssim(a: &RgbImage, b: &RgbImage, mask: &Mask) -> Option<f64> {
    if !same_size(a, b, mask) {
        return None;
    }
    let (w, h) = (a.width() as usize, a.height() as usize);
    let x = luma(a);
    let y = luma(b);
    let product = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<_>>();
    let mu_x = blur(&x, w, h);
    let mu_y = blur(&y, w, h);
    let xx = blur(&product(&x, &x), w, h);
    let yy = blur(&product(&y, &y), w, h);
    let xy = blur(&product(&x, &y), w, h);
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let (mut sum, mut n) = (0.0, 0usize);
    for i in 0..w * h {
        if !mask.data[i] {
            continue;
        }
        let (mx, my) = (mu_x[i], mu_y[i]);
        let (vx, vy, cov) = (xx[i] - mx * mx, yy[i] - my * my, xy[i] - mx * my);
        sum +=
            ((2.0 * mx * my + c1) * (2.0 * cov + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2));
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

fn same_size(a: &RgbImage, b: &RgbImage, mask: &Mask) -> bool {
    a.dimensions() == b.dimensions()
        && (a.width() as usize, a.height() as usize) == (mask.width, mask.height)
}

fn luma(image: &RgbImage) -> Vec<f64> {
    image
        .pixels()
        .map(|p| 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]))
        .collect()
}

/// A separable Gaussian blur (11 taps, σ = 1.5), renormalised at the borders.
fn blur(values: &[f64], w: usize, h: usize) -> Vec<f64> {
    const RADIUS: isize = 5;
    let taps: Vec<f64> = (-RADIUS..=RADIUS)
        .map(|d| (-(d * d) as f64 / (2.0 * 1.5 * 1.5)).exp())
        .collect();
    let pass = |input: &[f64], horizontal: bool| {
        let mut out = vec![0.0; input.len()];
        for y in 0..h {
            for x in 0..w {
                let (mut sum, mut weight) = (0.0, 0.0);
                for (k, &t) in taps.iter().enumerate() {
                    let d = k as isize - RADIUS;
                    let (sx, sy) = if horizontal {
                        (x as isize + d, y as isize)
                    } else {
                        (x as isize, y as isize + d)
                    };
                    if sx < 0 || sy < 0 || sx >= w as isize || sy >= h as isize {
                        continue;
                    }
                    sum += t * input[sy as usize * w + sx as usize];
                    weight += t;
                }
                out[y * w + x] = sum / weight;
            }
        }
        out
    };
    pass(&pass(values, true), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(seed: u32, w: u32, h: u32) -> RgbImage {
        let mut state = seed;
        RgbImage::from_fn(w, h, |_, _| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let v = (state >> 24) as u8;
            image::Rgb([v, v / 2, 255 - v])
        })
    }

    fn full(w: usize, h: usize) -> Mask {
        Mask {
            width: w,
            height: h,
            data: vec![true; w * h],
        }
    }

    #[test]
    fn psnr_follows_the_error_inside_the_mask_only() {
        let a = RgbImage::from_pixel(8, 8, image::Rgb([100, 100, 100]));
        let mut b = a.clone();
        for x in 0..8 {
            b.put_pixel(x, 0, image::Rgb([110, 110, 110]));
        }
        let mut mask = full(8, 8);
        assert_eq!(masked_psnr(&a, &a, &mask), Some(f64::INFINITY));
        // One row of eight off by 10: MSE 100 / 8.
        let psnr = masked_psnr(&a, &b, &mask).unwrap();
        assert!((psnr - 10.0 * (255.0f64.powi(2) * 8.0 / 100.0).log10()).abs() < 1e-9);
        for x in 0..8 {
            mask.data[x] = false;
        }
        assert_eq!(masked_psnr(&a, &b, &mask), Some(f64::INFINITY));
        assert_eq!(masked_psnr(&a, &b, &Mask::new(8, 8)), None);
    }

    #[test]
    fn ssim_is_one_for_the_same_image_and_drops_for_another() {
        let a = noise(1, 32, 24);
        let mask = full(32, 24);
        assert!((masked_ssim(&a, &a, &mask).unwrap() - 1.0).abs() < 1e-9);
        let other = masked_ssim(&a, &noise(2, 32, 24), &mask).unwrap();
        assert!(other < 0.2, "unrelated noise: {other}");
        let shifted = RgbImage::from_fn(32, 24, |x, y| *a.get_pixel((x + 1) % 32, y));
        assert!(masked_ssim(&a, &shifted, &mask).unwrap() < 0.5);
    }
}

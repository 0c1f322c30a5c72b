//! Per-scene standardisation of the point features.

/// Deviations below this are treated as this (a dimension constant over the scene).
const MIN_DEVIATION: f64 = 1e-3;

/// Subtracts each dimension's mean over the `n x dim` row-major `features` and divides by its
/// standard deviation; the prototype is mapped with the same statistics. Returns both.
pub fn standardise_features(
    features: &[f32],
    prototype: &[f32],
    dim: usize,
) -> (Vec<f32>, Vec<f32>) {
    let n = features.len().checked_div(dim).unwrap_or(0);
    if n == 0 {
        return (features.to_vec(), prototype.to_vec());
    }
    let mut mean = vec![0.0f64; dim];
    for row in features.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += f64::from(v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut var = vec![0.0f64; dim];
    for row in features.chunks_exact(dim) {
        for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (f64::from(v) - m).powi(2);
        }
    }
    let scale: Vec<f64> = var
        .iter()
        .map(|s| 1.0 / (s / n as f64).sqrt().max(MIN_DEVIATION))
        .collect();
    let map = |row: &[f32]| -> Vec<f32> {
        row.iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((&v, m), s)| ((f64::from(v) - m) * s) as f32)
            .collect()
    };
    let standardised = features.chunks_exact(dim).flat_map(map).collect();
    (standardised, map(prototype))
}

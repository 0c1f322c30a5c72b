//! Normalisation of raw SfM positions.

use crate::SegmenterError;

/// Fraction of points that lie within unit distance after normalisation.
const RADIUS_QUANTILE: f64 = 0.9;

/// Centres `positions` at their per-axis median and divides by the 90th percentile of the
/// distances to that centre (1 when that is zero), so that the result no longer depends on the
/// frame's origin or scale. Fails on a non-finite coordinate.
pub fn normalise_positions(positions: &[[f32; 3]]) -> Result<Vec<[f32; 3]>, SegmenterError> {
    if let Some(i) = positions
        .iter()
        .position(|p| p.iter().any(|c| !c.is_finite()))
    {
        return Err(SegmenterError::Input(format!(
            "position {i} has a non-finite coordinate"
        )));
    }
    if positions.is_empty() {
        return Ok(Vec::new());
    }
    let mut centre = [0.0f64; 3];
    let mut axis: Vec<f64> = Vec::with_capacity(positions.len());
    for (c, centre) in centre.iter_mut().enumerate() {
        axis.clear();
        axis.extend(positions.iter().map(|p| f64::from(p[c])));
        *centre = median(&mut axis);
    }
    let mut distances: Vec<f64> = positions
        .iter()
        .map(|p| {
            (0..3)
                .map(|c| (f64::from(p[c]) - centre[c]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let k = ((distances.len() - 1) as f64 * RADIUS_QUANTILE).round() as usize;
    let (_, radius, _) = distances.select_nth_unstable_by(k, f64::total_cmp);
    let radius = if *radius > 0.0 && radius.is_finite() {
        *radius
    } else {
        1.0
    };
    Ok(positions
        .iter()
        .map(|p| std::array::from_fn(|c| ((f64::from(p[c]) - centre[c]) / radius) as f32))
        .collect())
}

fn median(values: &mut [f64]) -> f64 {
    let n = values.len();
    let mid = n / 2;
    let (low, upper, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    if n % 2 == 1 {
        *upper
    } else {
        let lower = low.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lower + *upper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_removes_offset_and_scale() {
        let raw: Vec<[f32; 3]> = (0..101)
            .map(|i| {
                let t = i as f32 * 0.37;
                [t.sin(), t.cos(), (t * 0.5).sin()]
            })
            .collect();
        let moved: Vec<[f32; 3]> = raw
            .iter()
            .map(|p| [p[0] * 20.0 + 5.0, p[1] * 20.0 - 3.0, p[2] * 20.0 + 100.0])
            .collect();
        let a = normalise_positions(&raw).unwrap();
        let b = normalise_positions(&moved).unwrap();
        for (p, q) in a.iter().zip(&b) {
            for c in 0..3 {
                assert!((p[c] - q[c]).abs() < 1e-4, "{p:?} {q:?}");
            }
        }
        let inside = a
            .iter()
            .filter(|p| p.iter().map(|c| c * c).sum::<f32>() <= 1.0 + 1e-5)
            .count();
        assert!(inside >= 90, "{inside}");
    }

    #[test]
    fn normalisation_of_degenerate_clouds() {
        assert_eq!(
            normalise_positions(&[[1.0, 2.0, 3.0]]).unwrap(),
            vec![[0.0; 3]]
        );
        assert!(normalise_positions(&[]).unwrap().is_empty());
        assert!(matches!(
            normalise_positions(&[[f32::NAN, 0.0, 0.0]]),
            Err(SegmenterError::Input(_))
        ));
    }
}

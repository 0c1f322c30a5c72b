//! Principal component analysis of point sets.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// Mean, principal axes (columns, unit, by descending variance, right-handed) and the
/// variances along them (population covariance). Empty input gives zeros and the identity.
pub fn principal_axes(points: &[Vector3<f64>]) -> (Vector3<f64>, Matrix3<f64>, Vector3<f64>) {
    if points.is_empty() {
        return (Vector3::zeros(), Matrix3::identity(), Vector3::zeros());
    }
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| {
            let d = p - mean;
            d * d.transpose()
        })
        .sum::<Matrix3<f64>>()
        / n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Matrix3::from_columns(&order.map(|i| eig.eigenvectors.column(i).into_owned()));
    if axes.determinant() < 0.0 {
        axes.set_column(2, &(-axes.column(2)));
    }
    let vars = Vector3::from_fn(|i, _| eig.eigenvalues[order[i]].max(0.0));
    (mean, axes, vars)
}

/// 2D version of [`principal_axes`]: mean, axes (columns, descending variance, a proper
/// rotation), variances.
pub fn principal_axes_2d(points: &[Vector2<f64>]) -> (Vector2<f64>, Matrix2<f64>, Vector2<f64>) {
    if points.is_empty() {
        return (Vector2::zeros(), Matrix2::identity(), Vector2::zeros());
    }
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector2<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| {
            let d = p - mean;
            d * d.transpose()
        })
        .sum::<Matrix2<f64>>()
        / n;
    let eig = cov.symmetric_eigen();
    let (a, b) = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    let mut axes = Matrix2::from_columns(&[
        eig.eigenvectors.column(a).into_owned(),
        eig.eigenvectors.column(b).into_owned(),
    ]);
    if axes.determinant() < 0.0 {
        axes.set_column(1, &(-axes.column(1)));
    }
    let vars = Vector2::new(eig.eigenvalues[a].max(0.0), eig.eigenvalues[b].max(0.0));
    (mean, axes, vars)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    #[test]
    fn recovers_the_axes_of_an_anisotropic_cloud() {
        let mut rng = StdRng::seed_from_u64(5);
        let rot = Rotation3::from_euler_angles(0.3, -0.5, 1.1);
        let pts: Vec<Vector3<f64>> = (0..4000)
            .map(|_| {
                let l = Vector3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.2..0.2),
                );
                rot * l + Vector3::new(1.0, 2.0, 3.0)
            })
            .collect();
        let (mean, axes, vars) = principal_axes(&pts);
        assert!((mean - Vector3::new(1.0, 2.0, 3.0)).norm() < 0.1);
        assert!(vars[0] > vars[1] && vars[1] > vars[2]);
        assert!((vars[0] - 3.0).abs() < 0.3, "{vars}");
        for k in 0..3 {
            assert!(axes.column(k).dot(&rot.matrix().column(k)).abs() > 0.99);
        }
        assert!((axes.determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn two_dimensional_axes() {
        let pts: Vec<Vector2<f64>> = (0..100)
            .map(|i| {
                let t = f64::from(i) / 10.0;
                Vector2::new(t, 0.5 * t + if i % 2 == 0 { 0.1 } else { -0.1 })
            })
            .collect();
        let (mean, axes, vars) = principal_axes_2d(&pts);
        assert!((mean - Vector2::new(4.95, 2.475)).norm() < 1e-9);
        let dir = Vector2::new(1.0, 0.5).normalize();
        assert!(axes.column(0).dot(&dir).abs() > 0.999);
        assert!(vars[0] > vars[1]);
        assert!((axes.determinant() - 1.0).abs() < 1e-9);
        assert_eq!(principal_axes_2d(&[]).2, Vector2::zeros());
    }
}

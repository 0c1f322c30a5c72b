//! Planes: least-squares and RANSAC fits.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng, rngs::StdRng};

use crate::pca::principal_axes;

/// The plane `normal · x + d = 0` with a unit normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub d: f64,
}

impl Plane {
    /// The plane through `point` with normal `normal` (normalised here); None for a zero
    /// normal.
    pub fn from_point_normal(point: &Vector3<f64>, normal: &Vector3<f64>) -> Option<Plane> {
        let n = normal.try_normalize(1e-300)?;
        Some(Plane {
            normal: n,
            d: -n.dot(point),
        })
    }

    /// The plane `a x + b y + c z + d = 0` (rescaled to a unit normal); None for a zero normal.
    pub fn from_coefficients(c: [f64; 4]) -> Option<Plane> {
        let n = Vector3::new(c[0], c[1], c[2]);
        let len = n.norm();
        (len > 1e-300).then(|| Plane {
            normal: n / len,
            d: c[3] / len,
        })
    }

    /// `[a, b, c, d]`, as `box.json`'s `ground_plane` stores it.
    pub fn coefficients(&self) -> [f64; 4] {
        [self.normal.x, self.normal.y, self.normal.z, self.d]
    }

    /// The plane z = 0 with normal +z.
    pub fn z_up() -> Plane {
        Plane {
            normal: Vector3::z(),
            d: 0.0,
        }
    }

    /// Signed distance, positive on the side the normal points to.
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) + self.d
    }

    /// The orthogonal projection of `p` onto the plane.
    pub fn project(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p - self.normal * self.distance(p)
    }

    /// The same plane with the opposite normal.
    pub fn flipped(&self) -> Plane {
        Plane {
            normal: -self.normal,
            d: -self.d,
        }
    }

    /// The same plane, its normal pointing to the side of `p` (unchanged if `p` is on it).
    pub fn oriented_towards(&self, p: &Vector3<f64>) -> Plane {
        if self.distance(p) < 0.0 {
            self.flipped()
        } else {
            *self
        }
    }

    /// Through three points; None if they are (nearly) collinear.
    pub fn through(a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>) -> Option<Plane> {
        let n = (b - a).cross(&(c - a));
        let scale = (b - a).norm_squared().max((c - a).norm_squared());
        if n.norm_squared() <= 1e-24 * scale * scale || scale == 0.0 {
            return None;
        }
        Plane::from_point_normal(a, &n).map(canonical_sign)
    }
}

/// Flips the plane so the normal's largest-magnitude component is positive (a fixed sign
/// for fits, whose sign is otherwise arbitrary; a z-up ground gets +z).
fn canonical_sign(p: Plane) -> Plane {
    let n = p.normal;
    let k = n.iamax();
    if n[k] < 0.0 { p.flipped() } else { p }
}

/// Least-squares plane (normal = direction of least variance, through the mean); None for
/// fewer than 3 points or (nearly) collinear points. The normal's largest component is
/// positive.
pub fn fit_least_squares(points: &[Vector3<f64>]) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let (mean, axes, vars) = principal_axes(points);
    if vars[1].is_nan() || vars[1] <= 1e-12 * vars[0].max(f64::MIN_POSITIVE) {
        return None;
    }
    Plane::from_point_normal(&mean, &axes.column(2).into_owned()).map(canonical_sign)
}

/// RANSAC: the plane through 3 random points with the most points within `threshold`,
/// then refit by least squares on those inliers and the inliers collected again (indices
/// ascending). Deterministic for a given `seed`. None if no sample gives a plane.
pub fn ransac_plane(
    points: &[Vector3<f64>],
    threshold: f64,
    iterations: usize,
    seed: u64,
) -> Option<(Plane, Vec<usize>)> {
    let n = points.len();
    if n < 3 {
        return None;
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..iterations.max(1) {
        let i = rng.random_range(0..n);
        let mut j = rng.random_range(0..n - 1);
        if j >= i {
            j += 1;
        }
        let mut k = rng.random_range(0..n - 2);
        for m in [i.min(j), i.max(j)] {
            if k >= m {
                k += 1;
            }
        }
        let Some(plane) = Plane::through(&points[i], &points[j], &points[k]) else {
            continue;
        };
        let count = points
            .iter()
            .filter(|p| plane.distance(p).abs() <= threshold)
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((plane, count));
        }
    }
    let (mut plane, _) = best?;
    let collect = |pl: &Plane| -> Vec<usize> {
        (0..n)
            .filter(|&i| pl.distance(&points[i]).abs() <= threshold)
            .collect()
    };
    let mut inliers = collect(&plane);
    let inlier_points: Vec<Vector3<f64>> = inliers.iter().map(|&i| points[i]).collect();
    if let Some(refit) = fit_least_squares(&inlier_points) {
        let again = collect(&refit);
        if again.len() >= 3 {
            plane = refit;
            inliers = again;
        }
    }
    Some((plane, inliers))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_distance_and_constructors() {
        let p = Plane::from_coefficients([0.0, 0.0, 2.0, -2.0]).unwrap();
        assert_eq!(p.normal, Vector3::z());
        assert_eq!(p.distance(&Vector3::new(5.0, 5.0, 3.0)), 2.0);
        assert_eq!(p.flipped().distance(&Vector3::new(5.0, 5.0, 3.0)), -2.0);
        assert_eq!(
            p.project(&Vector3::new(1.0, 2.0, 7.0)),
            Vector3::new(1.0, 2.0, 1.0)
        );
        assert_eq!(p.coefficients(), [0.0, 0.0, 1.0, -1.0]);
        assert!(p.oriented_towards(&Vector3::zeros()).normal.z < 0.0);
        assert!(Plane::from_coefficients([0.0; 4]).is_none());
        assert!(Plane::through(&Vector3::zeros(), &Vector3::x(), &(Vector3::x() * 2.0)).is_none());
    }

    #[test]
    fn least_squares_fits_a_tilted_plane() {
        let n = Vector3::new(0.2, -0.3, 1.0).normalize();
        let truth = Plane { normal: n, d: -0.7 };
        let u = n.cross(&Vector3::x()).normalize();
        let v = n.cross(&u);
        let pts: Vec<Vector3<f64>> = (0..50)
            .map(|i| {
                let (a, b) = (f64::from(i % 7), f64::from(i / 7));
                truth.project(&Vector3::zeros())
                    + u * a
                    + v * b
                    + n * (if i % 2 == 0 { 1e-3 } else { -1e-3 })
            })
            .collect();
        let fit = fit_least_squares(&pts).unwrap();
        assert!((fit.normal - n).norm() < 1e-3);
        assert!((fit.d - truth.d).abs() < 1e-2);
        for p in &pts {
            assert!(fit.distance(p).abs() < 5e-3);
        }
        assert!(fit_least_squares(&pts[..2]).is_none());
    }

    #[test]
    fn ransac_finds_the_ground_among_outliers_deterministically() {
        let mut rng = StdRng::seed_from_u64(9);
        let mut pts = Vec::new();
        for _ in 0..300 {
            pts.push(Vector3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                0.5 + rng.random_range(-0.005..0.005),
            ));
        }
        for _ in 0..200 {
            pts.push(Vector3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(0.6..3.0),
            ));
        }
        let (plane, inliers) = ransac_plane(&pts, 0.02, 200, 42).unwrap();
        assert!((plane.normal - Vector3::z()).norm() < 1e-2);
        assert!((plane.d + 0.5).abs() < 1e-2);
        assert_eq!(inliers, (0..300).collect::<Vec<_>>());
        let again = ransac_plane(&pts, 0.02, 200, 42).unwrap();
        assert_eq!(again.0, plane);
        assert!(ransac_plane(&pts[..2], 0.1, 10, 0).is_none());
    }
}

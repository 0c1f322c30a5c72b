//! Similarity transforms and their least-squares estimation (Umeyama).

use nalgebra::{Matrix3, Vector3};

use crate::camera::Pose;

/// `x ↦ scale * rotation * x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Maps a point.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p * self.scale + self.translation
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Sim3 {
        let rt = self.rotation.transpose();
        Sim3 {
            scale: 1.0 / self.scale,
            rotation: rt,
            translation: -(rt * self.translation) / self.scale,
        }
    }

    /// `self ∘ other`: applies `other` first.
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.apply(&other.translation),
        }
    }

    /// Maps a world-to-camera pose of the source world into the destination world: the
    /// camera centre goes to `c' = s R c + t`, the rotation becomes `R_cam Rᵀ`, and
    /// `t' = −R' c'`. Camera coordinates of mapped points are scaled by `s`.
    pub fn apply_pose(&self, pose: &Pose) -> Pose {
        let c = self.apply(&pose.center());
        let rotation = pose.rotation * self.rotation.transpose();
        Pose {
            rotation,
            translation: -(rotation * c),
        }
    }
}

/// Least-squares similarity (or rigid, without scale) with `dst ≈ s R src + t` (Umeyama
/// 1991; R is a proper rotation even when the best orthogonal fit would be a reflection).
/// None if the slices differ in length, are empty, or `src` has no spread when a scale is
/// asked for.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], with_scale: bool) -> Option<Sim3> {
    if src.len() != dst.len() || src.is_empty() {
        return None;
    }
    let n = src.len() as f64;
    let ms = src.iter().sum::<Vector3<f64>>() / n;
    let md = dst.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s - ms, d - md);
        cov += b * a.transpose();
        var_s += a.norm_squared();
    }
    cov /= n;
    var_s /= n;
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut signs = Vector3::new(1.0, 1.0, 1.0);
    if (u * v_t).determinant() < 0.0 {
        // nalgebra sorts singular values descending: flip the smallest.
        signs[2] = -1.0;
    }
    let rotation = u * Matrix3::from_diagonal(&signs) * v_t;
    let scale = if with_scale {
        if var_s <= 0.0 {
            return None;
        }
        svd.singular_values.dot(&signs) / var_s
    } else {
        1.0
    };
    Some(Sim3 {
        scale,
        rotation,
        translation: md - rotation * ms * scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn sample() -> Vec<Vector3<f64>> {
        (0..20)
            .map(|i| {
                let t = f64::from(i);
                Vector3::new(t.sin() * 2.0, (t * 0.7).cos(), t * 0.1 - 1.0)
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_similarity() {
        let truth = Sim3 {
            scale: 2.5,
            rotation: *Rotation3::from_euler_angles(0.4, -1.2, 2.0).matrix(),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let src = sample();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let est = umeyama(&src, &dst, true).unwrap();
        assert!((est.scale - 2.5).abs() < 1e-9);
        assert!((est.rotation - truth.rotation).norm() < 1e-9);
        assert!((est.translation - truth.translation).norm() < 1e-9);
        let rigid = umeyama(
            &src,
            &src.iter().map(|p| truth.rotation * p).collect::<Vec<_>>(),
            false,
        )
        .unwrap();
        assert_eq!(rigid.scale, 1.0);
        assert!((rigid.rotation - truth.rotation).norm() < 1e-9);
        let inv = est.inverse();
        for p in &src {
            assert!((inv.apply(&est.apply(p)) - p).norm() < 1e-9);
        }
        let twice = est.compose(&inv);
        assert!((twice.apply(&src[3]) - src[3]).norm() < 1e-9);
        assert!(umeyama(&src, &dst[..3], true).is_none());
    }

    #[test]
    fn umeyama_never_returns_a_reflection() {
        let src = sample();
        let mirrored: Vec<_> = src.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let est = umeyama(&src, &mirrored, true).unwrap();
        assert!((est.rotation.determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn poses_follow_the_world() {
        let s = Sim3 {
            scale: 0.5,
            rotation: *Rotation3::from_euler_angles(0.1, 0.2, 0.3).matrix(),
            translation: Vector3::new(3.0, 0.0, -1.0),
        };
        let pose = Pose::look_at(
            &Vector3::new(2.0, 1.0, 1.0),
            &Vector3::zeros(),
            &Vector3::z(),
        );
        let mapped = s.apply_pose(&pose);
        assert!((mapped.center() - s.apply(&pose.center())).norm() < 1e-12);
        let x = Vector3::new(0.3, -0.2, 0.1);
        // Same pixel: camera coordinates are scaled by s.
        let a = pose.transform(&x);
        let b = mapped.transform(&s.apply(&x));
        assert!((b - a * s.scale).norm() < 1e-12);
        assert!((mapped.rotation.determinant() - 1.0).abs() < 1e-12);
    }
}

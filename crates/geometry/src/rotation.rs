//! Rotation helpers.

use nalgebra::{Matrix3, Vector3};

/// The angle in degrees of the relative rotation `a bᵀ` (0 to 180).
pub fn rotation_angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let r = a * b.transpose();
    let axis = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    // |axis| = 2 sin θ and trace − 1 = 2 cos θ; atan2 is accurate near 0 and 180°.
    let s = axis.norm();
    let c = r.trace() - 1.0;
    s.atan2(c).to_degrees()
}

/// The rotation by `angle` radians about world +z.
pub fn rotation_z(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn angles_of_relative_rotations() {
        let a = *Rotation3::from_euler_angles(0.3, 0.2, -0.4).matrix();
        assert!(rotation_angle_deg(&a, &a) < 1e-6);
        let b = rotation_z(0.5) * a;
        assert!((rotation_angle_deg(&b, &a) - 0.5f64.to_degrees()).abs() < 1e-9);
        let flip = rotation_z(std::f64::consts::PI) * a;
        assert!((rotation_angle_deg(&flip, &a) - 180.0).abs() < 1e-6);
        let tiny = rotation_z(1e-9) * a;
        assert!((rotation_angle_deg(&tiny, &a) - 1e-9f64.to_degrees()).abs() < 1e-12);
    }
}

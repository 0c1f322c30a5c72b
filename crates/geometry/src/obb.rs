//! Oriented 3D boxes.

use nalgebra::{Matrix3, Vector3};

/// A box `center + rotation * (half_extents ⊙ p)` for p in [-1, 1]³; `rotation` is
/// world-from-box (its columns are the box axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub half_extents: Vector3<f64>,
}

/// Corner signs in PyTorch3D's `box3d_overlap` order.
pub const CORNER_SIGNS: [[f64; 3]; 8] = [
    [-1.0, -1.0, -1.0],
    [1.0, -1.0, -1.0],
    [1.0, 1.0, -1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [1.0, -1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, 1.0, 1.0],
];

impl OrientedBox {
    pub fn axis_aligned(min: Vector3<f64>, max: Vector3<f64>) -> Self {
        Self {
            center: (min + max) * 0.5,
            rotation: Matrix3::identity(),
            half_extents: (max - min) * 0.5,
        }
    }

    pub fn corners(&self) -> [Vector3<f64>; 8] {
        CORNER_SIGNS.map(|s| {
            self.center
                + self.rotation * Vector3::new(s[0], s[1], s[2]).component_mul(&self.half_extents)
        })
    }

    pub fn volume(&self) -> f64 {
        8.0 * self.half_extents.x * self.half_extents.y * self.half_extents.z
    }

    /// Coordinates of a world point in the box frame, in units of the half extents.
    pub fn to_local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.rotation.transpose() * (p - self.center)).component_div(&self.half_extents)
    }

    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        let l = self.to_local(p);
        l.x.abs() <= 1.0 && l.y.abs() <= 1.0 && l.z.abs() <= 1.0
    }

    /// The same box with every half extent multiplied by `factor`.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            half_extents: self.half_extents * factor,
            ..*self
        }
    }
}

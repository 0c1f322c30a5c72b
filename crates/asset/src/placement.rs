//! Where the asset stands in the exported files.

use autorecon_geometry::{Matrix3, OrientedBox, Vector3};

/// The map from the object frame (z-up, ground at z = 0) into the exported files' frame:
/// y-up, the object standing on y = 0 with its footprint centred on the origin and its box's
/// sides along the axes (the box's long side along x), every length multiplied by `scale`
/// (metres per object unit when the object's real size is known).
///
/// With (u, v, w) = Rᵀ (p − c), R the box's rotation and c its footprint's centre on the
/// ground: p → s · (u, w, −v), a proper rotation, so windings are kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// The object-frame point that becomes the origin: the footprint's centre on the ground.
    pub origin: Vector3<f64>,
    /// Object frame from box frame; its third column is up.
    pub axes: Matrix3<f64>,
    pub scale: f64,
}

impl Placement {
    /// The placement that stands `obox`'s footprint centre on the origin, its ground (z = 0
    /// in the object frame) at height 0, its sides along x and z.
    pub fn on_footprint(obox: &OrientedBox, scale: f64) -> Self {
        Placement {
            origin: Vector3::new(obox.center.x, obox.center.y, 0.0),
            axes: obox.rotation,
            scale,
        }
    }

    pub fn point(&self, p: &Vector3<f64>) -> [f32; 3] {
        y_up(&(self.axes.transpose() * (p - self.origin) * self.scale))
    }

    pub fn direction(&self, n: &Vector3<f64>) -> [f32; 3] {
        y_up(&(self.axes.transpose() * n))
    }

    /// The object-frame point that [`point`](Self::point) puts at `q`.
    pub fn object_point(&self, q: [f32; 3]) -> Vector3<f64> {
        let [x, y, z] = q.map(f64::from);
        self.origin + self.axes * Vector3::new(x, -z, y) / self.scale
    }

    /// The object-frame direction that [`direction`](Self::direction) turns into `d`.
    pub fn object_direction(&self, d: [f32; 3]) -> Vector3<f64> {
        let [x, y, z] = d.map(f64::from);
        self.axes * Vector3::new(x, -z, y)
    }
}

/// (x, y, z) → (x, z, −y), with no negative zeros.
fn y_up(p: &Vector3<f64>) -> [f32; 3] {
    [p.x as f32 + 0.0, p.z as f32 + 0.0, -p.y as f32 + 0.0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_up_becomes_y_up_on_the_footprint() {
        let placement = Placement {
            origin: Vector3::new(1.0, 2.0, 0.0),
            axes: Matrix3::identity(),
            scale: 2.0,
        };
        assert_eq!(
            placement.point(&Vector3::new(1.0, 2.0, 0.5)),
            [0.0, 1.0, 0.0]
        );
        assert_eq!(
            placement.point(&Vector3::new(2.0, 3.0, 0.0)),
            [2.0, 0.0, -2.0]
        );
        assert_eq!(placement.direction(&Vector3::z()), [0.0, 1.0, 0.0]);
        // x × y = z in both frames: the map is a rotation.
        let x = Vector3::from(placement.direction(&Vector3::x()));
        let y = Vector3::from(placement.direction(&Vector3::y()));
        let z = Vector3::from(placement.direction(&Vector3::z()));
        assert_eq!(x.cross(&y), z);
    }

    #[test]
    fn a_turned_box_comes_out_along_the_axes() {
        let (s, c) = 30f64.to_radians().sin_cos();
        let rotation = Matrix3::from_columns(&[
            Vector3::new(c, s, 0.0),
            Vector3::new(-s, c, 0.0),
            Vector3::z(),
        ]);
        let obox = OrientedBox {
            center: Vector3::new(3.0, -1.0, 0.5),
            rotation,
            half_extents: Vector3::new(2.0, 1.0, 0.5),
        };
        let placement = Placement::on_footprint(&obox, 1.0);
        let corners = obox.corners().map(|c| placement.point(&c));
        for (corner, q) in obox.corners().iter().zip(&corners) {
            assert!((placement.object_point(*q) - corner).norm() < 1e-5);
        }
        for axis in 0..3 {
            let lo = corners.iter().map(|c| c[axis]).fold(f32::MAX, f32::min);
            let hi = corners.iter().map(|c| c[axis]).fold(f32::MIN, f32::max);
            let (want_lo, want_hi) = [(-2.0, 2.0), (0.0, 1.0), (-1.0, 1.0)][axis];
            assert!(
                (lo - want_lo).abs() < 1e-5 && (hi - want_hi).abs() < 1e-5,
                "axis {axis}: {lo}..{hi}"
            );
        }
    }
}

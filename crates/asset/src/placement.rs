//! Where the asset stands in the exported files.

use autorecon_geometry::{OrientedBox, Vector3};

/// The map from the object frame (z-up, ground at z = 0) into the exported files' frame:
/// y-up, the object standing on y = 0 with its footprint centred on the origin, every length
/// multiplied by `scale` (metres per object unit when the object's real size is known).
///
/// (x, y, z) → s · (x − cx, z − cz, −(y − cy)), a proper rotation, so windings are kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// The object-frame point that becomes the origin: the footprint's centre on the ground.
    pub origin: Vector3<f64>,
    pub scale: f64,
}

impl Placement {
    /// The placement that stands `obox`'s footprint centre on the origin, its ground (z = 0
    /// in the object frame) at height 0.
    pub fn on_footprint(obox: &OrientedBox, scale: f64) -> Self {
        Placement {
            origin: Vector3::new(obox.center.x, obox.center.y, 0.0),
            scale,
        }
    }

    pub fn point(&self, p: &Vector3<f64>) -> [f32; 3] {
        y_up(&((p - self.origin) * self.scale))
    }

    pub fn direction(&self, n: &Vector3<f64>) -> [f32; 3] {
        y_up(n)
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
}

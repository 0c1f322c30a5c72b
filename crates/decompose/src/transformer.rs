//! What the segmentation transformer sees and learns from: positions in a frame fixed by the
//! cameras, and the NCut pseudo-labels of paper §4.1 (positives: the object; negatives:
//! background outside the enlarged box and on the ground around the object; the rest
//! ignored).

use autorecon_geometry::{OrientedBox, Plane, Pose, Vector3};

use crate::post::{look_at_point, mean_camera_up};
use crate::{LABEL_BACKGROUND, LABEL_FOREGROUND};

/// Positions in the cameras' frame: origin at the point the optical axes meet (the
/// centroid when they do not), +z along the mean camera up, unit = median camera distance to
/// that origin. The same capture in any SfM frame or scale gives the same positions up to a
/// turn about +z, which is why training augments with such turns only.
pub fn camera_normalized_positions(xyz: &[Vector3<f64>], cameras: &[Pose]) -> Vec<[f32; 3]> {
    let origin = look_at_point(cameras).unwrap_or_else(|| {
        if xyz.is_empty() {
            Vector3::zeros()
        } else {
            xyz.iter().sum::<Vector3<f64>>() / xyz.len() as f64
        }
    });
    let up = mean_camera_up(cameras).unwrap_or_else(Vector3::z);
    let helper = if up.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let ex = (helper - up * up.dot(&helper)).normalize();
    let ey = up.cross(&ex);
    let mut distances: Vec<f64> = cameras
        .iter()
        .map(|c| (c.center() - origin).norm())
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    distances.sort_by(f64::total_cmp);
    let unit = distances.get(distances.len() / 2).copied().unwrap_or(1.0);
    xyz.iter()
        .map(|p| {
            let v = (p - origin) / unit;
            [v.dot(&ex) as f32, v.dot(&ey) as f32, v.dot(&up) as f32]
        })
        .collect()
}

/// Ground points nearer the plane than this fraction of the tight box's height are sure
/// background.
const GROUND_BAND: f64 = 0.05;

/// Training targets from a decomposition's labels: 1 for the object, 0 for background outside
/// `region` and for background on the `ground` plane outside the `tight` box, -1 (ignored)
/// for everything else (filtered points, background inside the region off the ground, where
/// the pseudo-labels are least sure). The paper takes negatives outside the box only; the
/// ground around the object's base is sure background too, and without it no negative lies
/// near the object, so a network could learn "near the middle" instead of what the object
/// looks like.
pub fn training_targets(
    labels: &[u8],
    xyz: &[Vector3<f64>],
    tight: &OrientedBox,
    region: &OrientedBox,
    ground: Option<&Plane>,
) -> Vec<i8> {
    let band = ground.map(|g| {
        let height: f64 = (0..3)
            .map(|k| 2.0 * tight.half_extents[k] * tight.rotation.column(k).dot(&g.normal).abs())
            .sum();
        GROUND_BAND * height
    });
    labels
        .iter()
        .zip(xyz)
        .map(|(&l, p)| match l {
            LABEL_FOREGROUND => 1,
            LABEL_BACKGROUND if !region.contains(p) => 0,
            LABEL_BACKGROUND
                if !tight.contains(p)
                    && ground
                        .zip(band)
                        .is_some_and(|(g, band)| g.distance(p).abs() <= band) =>
            {
                0
            }
            _ => -1,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_frame_ignores_the_sfm_frame() {
        let target = Vector3::new(1.0, 2.0, 0.5);
        let cams: Vec<Pose> = (0..12)
            .map(|k| {
                let th = k as f64 / 12.0 * std::f64::consts::TAU;
                let eye = target + Vector3::new(3.0 * th.cos(), 3.0 * th.sin(), 1.5);
                Pose::look_at(&eye, &target, &Vector3::z())
            })
            .collect();
        let pts = vec![target, target + Vector3::new(0.0, 0.0, 1.0)];
        let a = camera_normalized_positions(&pts, &cams);
        assert!(a[0].iter().all(|c| c.abs() < 1e-6), "{:?}", a[0]);
        let dist = (3.0f64 * 3.0 + 1.5 * 1.5).sqrt() as f32;
        assert!((a[1][2] - 1.0 / dist).abs() < 1e-5, "{:?}", a[1]);
        // The same scene scaled by 2 and shifted gives the same positions.
        let moved: Vec<Pose> = cams
            .iter()
            .map(|c| {
                let eye = c.center() * 2.0 + Vector3::new(5.0, 0.0, 0.0);
                Pose::look_at(
                    &eye,
                    &(target * 2.0 + Vector3::new(5.0, 0.0, 0.0)),
                    &Vector3::z(),
                )
            })
            .collect();
        let pts2: Vec<_> = pts
            .iter()
            .map(|p| p * 2.0 + Vector3::new(5.0, 0.0, 0.0))
            .collect();
        let b = camera_normalized_positions(&pts2, &moved);
        for (x, y) in a.iter().zip(&b) {
            for k in 0..3 {
                assert!((x[k] - y[k]).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn targets_follow_the_paper_and_the_ground() {
        let tight = OrientedBox::axis_aligned(Vector3::new(-0.5, -0.5, 0.0), Vector3::repeat(0.5));
        let region = OrientedBox::axis_aligned(Vector3::new(-1.0, -1.0, 0.0), Vector3::repeat(1.0));
        let ground = Plane::from_point_normal(&Vector3::zeros(), &Vector3::z()).unwrap();
        let xyz = vec![
            Vector3::new(0.0, 0.0, 0.2),
            Vector3::new(0.8, 0.0, 0.5),
            Vector3::new(3.0, 0.0, 0.0),
            Vector3::new(3.0, 0.0, 0.0),
            // On the ground beside the object, and on it under the object.
            Vector3::new(0.8, 0.0, 0.02),
            Vector3::new(0.2, 0.0, 0.02),
        ];
        let fg = LABEL_FOREGROUND;
        let bg = LABEL_BACKGROUND;
        let labels = [fg, bg, bg, 0, bg, bg];
        assert_eq!(
            training_targets(&labels, &xyz, &tight, &region, Some(&ground)),
            vec![1, -1, 0, -1, 0, -1]
        );
        assert_eq!(
            training_targets(&labels, &xyz, &tight, &region, None),
            vec![1, -1, 0, -1, -1, -1]
        );
    }
}

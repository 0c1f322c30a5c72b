//! Camera pose errors of an estimated `cameras.json` against the ground truth, after a
//! similarity alignment of the camera centres (SfM recovers the world only up to one).

use std::collections::HashMap;

use autorecon_geometry::sim3::{Sim3, umeyama};
use autorecon_geometry::{CamerasFile, FrameEntry, Pose, Vector3, rotation_angle_deg};
use serde::Serialize;

use crate::EvalError;

/// Registration and pose accuracy of one estimated camera set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseErrors {
    /// Frames of the ground truth.
    pub frames_total: usize,
    /// Ground-truth frames that the estimate has a pose for.
    pub frames_registered: usize,
    pub median_rotation_deg: f64,
    pub max_rotation_deg: f64,
    /// Centre error in percent of the orbit radius (mean distance of the ground-truth
    /// camera centres from their centroid).
    pub median_translation_pct: f64,
    pub max_translation_pct: f64,
}

/// The similarity taking the estimate's world to the ground truth's, and which frames
/// correspond.
#[derive(Debug, Clone)]
pub struct Alignment {
    /// `x_gt = sim3.apply(x_est)`.
    pub sim3: Sim3,
    /// `(gt frame index, estimated frame index)` pairs, in ground-truth order.
    pub matches: Vec<(usize, usize)>,
}

fn stem(file: &str) -> &str {
    let name = file.rsplit(['/', '\\']).next().unwrap_or(file);
    match name.rfind('.') {
        Some(i) if i > 0 => &name[..i],
        _ => name,
    }
}

fn stem_number(f: &FrameEntry) -> Option<u64> {
    stem(&f.file).parse().ok()
}

/// Pairs of `(gt index, est index)`: by `source_index` when every frame of both files has
/// one; by `source_index` against the numeric file stem of the other side when only one side
/// has them (a scene's video frame i is `images/NNN.png` with NNN = i); else by file stem.
pub fn match_frames(gt: &CamerasFile, est: &CamerasFile) -> Vec<(usize, usize)> {
    let all_src = |c: &CamerasFile| c.frames.iter().all(|f| f.source_index.is_some());
    let all_num = |c: &CamerasFile| c.frames.iter().all(|f| stem_number(f).is_some());
    let key_src = |f: &FrameEntry| f.source_index.map(|s| s.to_string());
    let key_num = |f: &FrameEntry| stem_number(f).map(|s| s.to_string());
    let key_stem = |f: &FrameEntry| Some(stem(&f.file).to_string());
    type Key = fn(&FrameEntry) -> Option<String>;
    let (kg, ke): (Key, Key) = match (all_src(gt), all_src(est)) {
        (true, true) => (key_src, key_src),
        (false, true) if all_num(gt) => (key_num, key_src),
        (true, false) if all_num(est) => (key_src, key_num),
        _ => (key_stem, key_stem),
    };
    let mut by_key: HashMap<String, usize> = HashMap::new();
    for (i, f) in est.frames.iter().enumerate() {
        if let Some(k) = ke(f) {
            by_key.entry(k).or_insert(i);
        }
    }
    gt.frames
        .iter()
        .enumerate()
        .filter_map(|(i, f)| kg(f).and_then(|k| by_key.get(&k)).map(|&j| (i, j)))
        .collect()
}

/// Matches frames ([`match_frames`]) and fits the similarity (Umeyama, with scale) that maps
/// the estimated camera centres onto the ground-truth ones.
pub fn align_cameras(gt: &CamerasFile, est: &CamerasFile) -> Result<Alignment, EvalError> {
    let matches = match_frames(gt, est);
    if matches.len() < 3 {
        return Err(EvalError::TooFewFrames {
            matched: matches.len(),
        });
    }
    let gt_poses = gt.poses();
    let est_poses = est.poses();
    let src: Vec<Vector3<f64>> = matches
        .iter()
        .map(|&(_, j)| est_poses[j].center())
        .collect();
    let dst: Vec<Vector3<f64>> = matches.iter().map(|&(i, _)| gt_poses[i].center()).collect();
    let sim3 = umeyama(&src, &dst, true).ok_or(EvalError::DegenerateAlignment)?;
    if !(sim3.scale.is_finite() && sim3.scale > 0.0) {
        return Err(EvalError::DegenerateAlignment);
    }
    Ok(Alignment { sim3, matches })
}

/// Mean distance of the camera centres from their centroid.
pub fn orbit_radius(poses: &[Pose]) -> f64 {
    if poses.is_empty() {
        return 0.0;
    }
    let centres: Vec<Vector3<f64>> = poses.iter().map(Pose::center).collect();
    let centroid = centres.iter().sum::<Vector3<f64>>() / centres.len() as f64;
    centres.iter().map(|c| (c - centroid).norm()).sum::<f64>() / centres.len() as f64
}

/// Median of a list (mean of the middle two for even lengths); 0 for an empty list.
pub(crate) fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Pose errors of `est` against `gt`: frames are matched ([`match_frames`]), the estimated
/// centres aligned to the ground truth by a similarity ([`align_cameras`]); the rotation
/// error of a frame is the angle between `R_gt` and `R_est · R_align^T`, its translation
/// error the distance between the aligned and ground-truth centres over the orbit radius of
/// the ground truth ([`orbit_radius`]), in percent.
pub fn pose_errors(gt: &CamerasFile, est: &CamerasFile) -> Result<PoseErrors, EvalError> {
    let alignment = align_cameras(gt, est)?;
    Ok(errors_with(gt, est, &alignment))
}

pub(crate) fn errors_with(gt: &CamerasFile, est: &CamerasFile, a: &Alignment) -> PoseErrors {
    let gt_poses = gt.poses();
    let est_poses = est.poses();
    let radius = orbit_radius(&gt_poses);
    let mut rot = Vec::with_capacity(a.matches.len());
    let mut trans = Vec::with_capacity(a.matches.len());
    for &(i, j) in &a.matches {
        let aligned = a.sim3.apply_pose(&est_poses[j]);
        rot.push(rotation_angle_deg(&gt_poses[i].rotation, &aligned.rotation));
        let d = (a.sim3.apply(&est_poses[j].center()) - gt_poses[i].center()).norm();
        trans.push(if radius > 0.0 {
            100.0 * d / radius
        } else {
            0.0
        });
    }
    let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    PoseErrors {
        frames_total: gt.frames.len(),
        frames_registered: a.matches.len(),
        median_rotation_deg: median(&rot),
        max_rotation_deg: max(&rot),
        median_translation_pct: median(&trans),
        max_translation_pct: max(&trans),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use autorecon_geometry::Matrix3;

    /// An orbit of `n` cameras at radius 2 around the origin, looking at it.
    pub(crate) fn orbit(n: usize) -> CamerasFile {
        let frames = (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                let eye = Vector3::new(2.0 * a.cos(), 2.0 * a.sin(), 0.8 + 0.1 * (3.0 * a).sin());
                let pose = Pose::look_at(&eye, &Vector3::new(0.0, 0.0, 0.3), &Vector3::z());
                FrameEntry {
                    file: format!("images/{i:03}.png"),
                    mask: Some(format!("masks/{i:03}.png")),
                    world_to_camera: pose.to_rows(),
                    source_index: None,
                }
            })
            .collect();
        CamerasFile {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
            frames,
        }
    }

    fn rot_z(deg: f64) -> Matrix3<f64> {
        let (s, c) = deg.to_radians().sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }

    /// The same cameras in a world `x_est = s R x_gt + t`.
    pub(crate) fn transformed(
        gt: &CamerasFile,
        s: f64,
        r: Matrix3<f64>,
        t: Vector3<f64>,
    ) -> CamerasFile {
        let mut est = gt.clone();
        for f in &mut est.frames {
            let p = Pose::from_rows(&f.world_to_camera);
            // x_cam = R_c x_gt + t_c, x_gt = R^T (x_est - t) / s; a camera's translation
            // scales with the world.
            let rotation = p.rotation * r.transpose();
            let translation = s * p.translation - rotation * t;
            f.world_to_camera = Pose {
                rotation,
                translation,
            }
            .to_rows();
        }
        est
    }

    #[test]
    fn stems_and_matching() {
        assert_eq!(stem("images/007.png"), "007");
        assert_eq!(stem("a\\b\\frame.1.png"), "frame.1");
        let gt = orbit(6);
        let mut est = gt.clone();
        est.frames.remove(2);
        // By stem.
        assert_eq!(
            match_frames(&gt, &est),
            vec![(0, 0), (1, 1), (3, 2), (4, 3), (5, 4)]
        );
        // Result frames renamed, carrying source_index; the scene has none.
        for (k, f) in est.frames.iter_mut().enumerate() {
            f.source_index = Some(stem_number(f).unwrap());
            f.file = format!("images/{k:03}.png");
        }
        assert_eq!(
            match_frames(&gt, &est),
            vec![(0, 0), (1, 1), (3, 2), (4, 3), (5, 4)]
        );
    }

    #[test]
    fn identical_and_similar_cameras_have_no_error() {
        let gt = orbit(12);
        let e = pose_errors(&gt, &gt).unwrap();
        assert_eq!((e.frames_total, e.frames_registered), (12, 12));
        assert!(
            e.max_rotation_deg < 1e-6 && e.max_translation_pct < 1e-6,
            "{e:?}"
        );
        let est = transformed(&gt, 0.37, rot_z(40.0), Vector3::new(1.0, -2.0, 0.5));
        let e = pose_errors(&gt, &est).unwrap();
        assert!(
            e.max_rotation_deg < 1e-6 && e.max_translation_pct < 1e-6,
            "{e:?}"
        );
    }

    #[test]
    fn perturbed_frame_shows_up_in_the_max() {
        let gt = orbit(12);
        let mut est = transformed(&gt, 2.0, rot_z(-25.0), Vector3::new(0.3, 0.1, -1.0));
        // Turn camera 5 by 3° about its optical axis: its centre stays, its rotation changes.
        let p = Pose::from_rows(&est.frames[5].world_to_camera);
        let turn = rot_z(3.0);
        let rotation = turn * p.rotation;
        let q = Pose {
            rotation,
            translation: -(rotation * p.center()),
        };
        est.frames[5].world_to_camera = q.to_rows();
        est.frames.truncate(10);
        let e = pose_errors(&gt, &est).unwrap();
        assert_eq!((e.frames_total, e.frames_registered), (12, 10));
        assert!((e.max_rotation_deg - 3.0).abs() < 1e-6, "{e:?}");
        assert!(e.median_rotation_deg < 1e-6 && e.max_translation_pct < 1e-6);
    }

    #[test]
    fn too_few_frames_is_an_error() {
        let gt = orbit(6);
        let mut est = gt.clone();
        est.frames.truncate(2);
        assert!(matches!(
            pose_errors(&gt, &est),
            Err(EvalError::TooFewFrames { matched: 2 })
        ));
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), 2.5);
    }
}

//! Runs real COLMAP on a small ray-traced scene (a noise-textured ground plane with two
//! boxes, seen from an arc of cameras) and compares the result with the ground truth.
//! Fails when COLMAP is not installed (scripts/setup.sh installs it).

use std::path::Path;
use std::time::Instant;

use autorecon_geometry::{CamerasFile, FrameEntry, Intrinsics, Pose, Vector3};
use autorecon_sfm::{
    NoProgress, SfmError, SfmOptions, SfmProgress, check_colmap, read_model, run_sfm,
};
use nalgebra::Matrix3;

const W: u32 = 320;
const H: u32 = 240;
const FOCAL: f64 = 280.0;
const VIEWS: usize = 12;

/// Axis-aligned boxes standing on the ground: (min, max).
const BOXES: [([f64; 3], [f64; 3]); 2] = [
    ([-0.5, -0.4, 0.0], [0.5, 0.4, 0.7]),
    ([0.8, -1.3, 0.0], [1.3, -0.7, 0.45]),
];

fn hash(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ seed.wrapping_mul(0x27D4_EB2F_1656_67C5);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn value_noise(p: Vector3<f64>, seed: u64) -> f64 {
    let f = p.map(f64::floor);
    let t = (p - f).map(|v| v * v * (3.0 - 2.0 * v));
    let (ix, iy, iz) = (f.x as i64, f.y as i64, f.z as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { t.x } else { 1.0 - t.x })
                    * (if dy == 1 { t.y } else { 1.0 - t.y })
                    * (if dz == 1 { t.z } else { 1.0 - t.z });
                acc += w * hash(ix + dx, iy + dy, iz + dz, seed);
            }
        }
    }
    acc
}

fn texture(p: Vector3<f64>, material: u64) -> [f64; 3] {
    let mut rgb = [0.0; 3];
    for (c, v) in rgb.iter_mut().enumerate() {
        let mut sum = 0.0;
        let mut amp = 1.0;
        let mut freq = 3.0;
        for octave in 0..4 {
            sum += amp * value_noise(p * freq, material * 16 + c as u64 * 4 + octave);
            amp *= 0.6;
            freq *= 2.0;
        }
        // Steepen the contrast so that SIFT finds blobs.
        let s = (sum / 2.2 - 0.5) * 4.0;
        *v = 1.0 / (1.0 + (-s).exp());
    }
    rgb
}

/// Nearest hit along the ray: (distance, point, material).
fn trace(o: Vector3<f64>, d: Vector3<f64>) -> Option<(f64, Vector3<f64>, u64)> {
    let mut best: Option<(f64, Vector3<f64>, u64)> = None;
    if d.z < -1e-9 {
        let t = -o.z / d.z;
        let p = o + d * t;
        if p.x.abs() < 6.0 && p.y.abs() < 6.0 {
            best = Some((t, p, 0));
        }
    }
    for (i, (lo, hi)) in BOXES.iter().enumerate() {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            if d[a].abs() < 1e-12 {
                if o[a] < lo[a] || o[a] > hi[a] {
                    t0 = f64::INFINITY;
                }
                continue;
            }
            let (mut ta, mut tb) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            t0 = t0.max(ta);
            t1 = t1.min(tb);
        }
        if t0 <= t1 && t0 > 0.0 && best.is_none_or(|b| t0 < b.0) {
            best = Some((t0, o + d * t0, i as u64 + 1));
        }
    }
    best
}

fn intrinsics() -> Intrinsics {
    Intrinsics {
        width: W,
        height: H,
        fx: FOCAL,
        fy: FOCAL,
        cx: W as f64 / 2.0,
        cy: H as f64 / 2.0,
    }
}

fn ground_truth() -> Vec<Pose> {
    (0..VIEWS)
        .map(|i| {
            let a = (i as f64 * 15.0).to_radians();
            let eye = Vector3::new(3.2 * a.cos(), 3.2 * a.sin(), 1.8 + 0.25 * (2.0 * a).sin());
            Pose::look_at(&eye, &Vector3::new(0.2, -0.2, 0.3), &Vector3::z())
        })
        .collect()
}

fn render(pose: &Pose, k: &Intrinsics) -> image::RgbImage {
    let inv = pose.inverse();
    let o = pose.center();
    image::RgbImage::from_fn(k.width, k.height, |x, y| {
        let mut acc = [0.0; 3];
        for sy in 0..2 {
            for sx in 0..2 {
                let u = x as f64 + 0.25 + 0.5 * sx as f64;
                let v = y as f64 + 0.25 + 0.5 * sy as f64;
                let d = (inv.rotation * k.ray(u, v)).normalize();
                let rgb = match trace(o, d) {
                    Some((_, p, m)) => texture(p, m),
                    None => [0.6, 0.7, 0.8],
                };
                for c in 0..3 {
                    acc[c] += rgb[c] / 4.0;
                }
            }
        }
        image::Rgb(acc.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8))
    })
}

fn make_scene(dir: &Path) -> Vec<Pose> {
    std::fs::create_dir_all(dir).unwrap();
    let poses = ground_truth();
    for (i, pose) in poses.iter().enumerate() {
        render(pose, &intrinsics())
            .save(dir.join(format!("{i:03}.png")))
            .unwrap();
    }
    // Not a frame: must be ignored.
    std::fs::write(dir.join("ingest.json"), "{}").unwrap();
    poses
}

/// Panics when COLMAP is missing: these tests never pass without it.
fn require_colmap() {
    match check_colmap() {
        Ok(()) => {}
        Err(SfmError::ColmapMissing) => {
            panic!("colmap is not installed: scripts/setup.sh installs it (debian package colmap)")
        }
        Err(e) => panic!("colmap check failed: {e}"),
    }
}

/// Similarity (s, R, t) with dst ≈ s R src + t (Umeyama 1991).
fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> (f64, Matrix3<f64>, Vector3<f64>) {
    let n = src.len() as f64;
    let ms = src.iter().sum::<Vector3<f64>>() / n;
    let md = dst.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (s, d) in src.iter().zip(dst) {
        cov += (d - md) * (s - ms).transpose();
        var += (s - ms).norm_squared();
    }
    cov /= n;
    var /= n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut sign = Matrix3::identity();
    if (u.determinant() * vt.determinant()) < 0.0 {
        sign[(2, 2)] = -1.0;
    }
    let r = u * sign * vt;
    let scale = (Matrix3::from_diagonal(&svd.singular_values) * sign).trace() / var;
    let t = md - r * ms * scale;
    (scale, r, t)
}

fn rotation_angle_deg(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

struct Recorder {
    fractions: Vec<f64>,
    stop_after: Option<usize>,
}

impl SfmProgress for Recorder {
    fn report(&mut self, fraction: f64, _message: &str) {
        self.fractions.push(fraction);
    }
    fn should_stop(&self) -> bool {
        self.stop_after.is_some_and(|n| self.fractions.len() >= n)
    }
}

#[test]
fn reconstructs_a_synthetic_orbit() {
    require_colmap();
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    let gt = make_scene(&frames);
    let out = tmp.path().join("sfm");
    let sources: Vec<u64> = (0..VIEWS as u64).map(|i| i * 5).collect();
    let opts = SfmOptions {
        threads: Some(2),
        ..SfmOptions::default()
    };
    let mut progress = Recorder {
        fractions: Vec::new(),
        stop_after: None,
    };
    let started = Instant::now();
    let report = run_sfm(&frames, &sources, None, &out, &opts, &mut progress).unwrap();
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "registered {}/{} frames, {} points, {:.3} px mean reprojection error, {:.1} s ({:?})",
        report.frames_registered,
        report.frames_total,
        report.points,
        report.mean_reprojection_error,
        seconds,
        report.timings
    );
    assert_eq!(report.frames_total, VIEWS);
    assert!(report.frames_registered * 10 >= VIEWS * 9, "{report:?}");
    assert!(report.points > 300, "{report:?}");
    assert!(report.mean_reprojection_error < 1.5);
    assert_eq!(report.matching, "exhaustive");
    assert!(
        progress.fractions.windows(2).all(|w| w[1] >= w[0]),
        "{:?}",
        progress.fractions
    );
    assert_eq!(progress.fractions.last(), Some(&1.0));

    // The stage folder.
    for f in [
        "cameras.json",
        "points.ply",
        "report.json",
        "sparse/cameras.bin",
        "sparse/images.bin",
        "sparse/points3D.bin",
        "logs/mapper.log",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(!out.join("work").exists());
    let cams = CamerasFile::read(&out.join("cameras.json")).unwrap();
    assert_eq!(cams.frames.len(), report.frames_registered);
    let model = read_model(&out.join("sparse")).unwrap();
    assert_eq!(model.images.len(), report.frames_registered);
    assert_eq!(model.points.len(), report.points);
    assert!(model.cameras.values().all(|c| c.model_name() == "PINHOLE"));
    let cloud = autorecon_geometry::read_points(&out.join("points.ply")).unwrap();
    assert_eq!(cloud.len(), report.points);
    assert!(cloud.colors.is_some());
    let ids = cloud.scalar("point_id").unwrap();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "points sorted by id");
    let first = model.points.values().next().unwrap();
    assert_eq!(ids[0], first.id as f64);
    assert_eq!(
        cloud.scalar("track_length").unwrap()[0],
        first.track.len() as f64
    );
    assert!((cloud.positions[0] - Vector3::from(first.xyz)).norm() < 1e-4);
    assert!(cloud.scalar("reprojection_error").is_some());
    assert_eq!(
        (cams.width, cams.height),
        (W, H),
        "undistortion keeps the resolution"
    );
    let focal_error = (cams.fx / FOCAL - 1.0).abs();
    assert!(focal_error < 0.03, "focal {} vs {FOCAL}", cams.fx);
    for f in &cams.frames {
        let img = image::open(out.join(&f.file)).unwrap();
        assert_eq!((img.width(), img.height()), (cams.width, cams.height));
    }

    // Poses against the ground truth after a similarity alignment.
    let mut est = Vec::new();
    let mut truth = Vec::new();
    for f in &cams.frames {
        let i: usize = f.file["images/".len()..f.file.len() - 4].parse().unwrap();
        assert_eq!(f.source_index, Some(i as u64 * 5));
        est.push(Pose::from_rows(&f.world_to_camera));
        truth.push(gt[i]);
    }
    let (s, r, t) = umeyama(
        &est.iter().map(Pose::center).collect::<Vec<_>>(),
        &truth.iter().map(Pose::center).collect::<Vec<_>>(),
    );
    let mut worst_pos: f64 = 0.0;
    let mut worst_rot: f64 = 0.0;
    for (e, g) in est.iter().zip(&truth) {
        worst_pos = worst_pos.max((s * r * e.center() + t - g.center()).norm());
        // Camera rotation in the ground-truth frame: R_est Rᵀ.
        worst_rot = worst_rot.max(rotation_angle_deg(
            &(e.rotation * r.transpose() * g.rotation.transpose()),
        ));
    }
    println!(
        "worst camera position error {worst_pos:.4} (orbit radius 3.2), worst rotation error {worst_rot:.3}°"
    );
    assert!(worst_pos < 0.05, "position error {worst_pos}");
    assert!(worst_rot < 1.0, "rotation error {worst_rot}°");
}

/// Distance from p to the scene's surfaces.
fn surface_distance(p: &Vector3<f64>) -> f64 {
    let mut best = p.z.abs();
    for (lo, hi) in BOXES {
        let lo = Vector3::from(lo);
        let hi = Vector3::from(hi);
        let outside = Vector3::from_fn(|a, _| (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0));
        let d = if outside.norm() > 0.0 {
            outside.norm()
        } else {
            (0..3)
                .map(|a| (p[a] - lo[a]).min(hi[a] - p[a]))
                .fold(f64::INFINITY, f64::min)
        };
        best = best.min(d);
    }
    best
}

#[test]
fn triangulates_with_known_poses() {
    require_colmap();
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    let gt = make_scene(&frames);
    let k = intrinsics();
    let frames_known = gt
        .iter()
        .enumerate()
        .map(|(i, p)| FrameEntry {
            file: format!("images/{i:03}.png"),
            mask: None,
            world_to_camera: p.to_rows(),
            source_index: None,
        })
        .collect();
    let known = CamerasFile::new(&k, frames_known);
    let out = tmp.path().join("sfm");
    let opts = SfmOptions {
        threads: Some(2),
        ..SfmOptions::default()
    };
    let report = run_sfm(&frames, &[], Some(&known), &out, &opts, &mut NoProgress).unwrap();
    println!(
        "known poses: {} points, {:.3} px, {:.1} s",
        report.points, report.mean_reprojection_error, report.seconds
    );
    assert!(report.known_poses);
    assert_eq!(report.frames_registered, VIEWS);
    assert!(report.points > 300);
    let cams = CamerasFile::read(&out.join("cameras.json")).unwrap();
    assert_eq!((cams.fx, cams.cx), (FOCAL, 160.0));
    for (f, g) in cams.frames.iter().zip(&gt) {
        let p = Pose::from_rows(&f.world_to_camera);
        assert!(
            (p.rotation - g.rotation).norm() < 1e-9
                && (p.translation - g.translation).norm() < 1e-9
        );
    }
    let model = read_model(&out.join("sparse")).unwrap();
    let mut d: Vec<f64> = model
        .points
        .values()
        .map(|p| surface_distance(&Vector3::from(p.xyz)))
        .collect();
    d.sort_by(f64::total_cmp);
    let median = d[d.len() / 2];
    let p90 = d[d.len() * 9 / 10];
    println!("distance to the true surfaces: median {median:.4}, 90th percentile {p90:.4}");
    assert!(median < 0.01 && p90 < 0.03, "median {median}, p90 {p90}");
}

#[test]
fn cancel_stops_colmap_early() {
    require_colmap();
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let k = intrinsics();
    for (i, pose) in ground_truth().iter().take(4).enumerate() {
        render(pose, &k)
            .save(frames.join(format!("{i:03}.png")))
            .unwrap();
    }
    // Stops right after the first progress report, which comes as extraction starts.
    let mut progress = Recorder {
        fractions: Vec::new(),
        stop_after: Some(1),
    };
    let started = Instant::now();
    let err = run_sfm(
        &frames,
        &[],
        None,
        &tmp.path().join("out"),
        &SfmOptions::default(),
        &mut progress,
    )
    .unwrap_err();
    assert!(matches!(err, SfmError::Canceled), "{err}");
    assert!(started.elapsed().as_secs() < 10);

    let opts = SfmOptions {
        timeout: std::time::Duration::from_millis(1),
        ..SfmOptions::default()
    };
    let err = run_sfm(
        &frames,
        &[],
        None,
        &tmp.path().join("out"),
        &opts,
        &mut NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(&err, SfmError::Timeout { step, .. } if step == "feature_extractor"),
        "{err}"
    );
    assert!(tmp.path().join("out/logs/feature_extractor.log").is_file());

    // The stage clears out/images first, so frames there are refused, not deleted.
    let inside = tmp.path().join("out/images");
    std::fs::create_dir_all(&inside).unwrap();
    for i in 0..4 {
        std::fs::copy(
            frames.join(format!("{i:03}.png")),
            inside.join(format!("{i:03}.png")),
        )
        .unwrap();
    }
    let err = run_sfm(
        &inside,
        &[],
        None,
        &tmp.path().join("out"),
        &SfmOptions::default(),
        &mut NoProgress,
    )
    .unwrap_err();
    assert!(matches!(err, SfmError::Input(_)), "{err}");
    assert!(inside.join("000.png").is_file());
}

#[test]
fn long_clips_match_sequentially_and_close_the_loop() {
    require_colmap();
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    make_scene(&frames);
    let out = tmp.path().join("sfm");
    let opts = SfmOptions {
        threads: Some(2),
        exhaustive_below: 4,
        ..SfmOptions::default()
    };
    let report = run_sfm(&frames, &[], None, &out, &opts, &mut NoProgress).unwrap();
    println!(
        "sequential: {}/{} registered, {:.1} s",
        report.frames_registered, report.frames_total, report.seconds
    );
    assert_eq!(report.matching, "sequential+wraparound");
    assert!(report.frames_registered * 10 >= VIEWS * 9, "{report:?}");
    assert!(out.join("logs/matches_importer.log").is_file());
    assert!(out.join("logs/sequential_matcher.log").is_file());
}

#[test]
fn too_few_frames_is_reported_before_colmap_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for i in 0..2 {
        image::RgbImage::new(8, 8)
            .save(frames.join(format!("{i:03}.png")))
            .unwrap();
    }
    let err = run_sfm(
        &frames,
        &[],
        None,
        &tmp.path().join("out"),
        &SfmOptions::default(),
        &mut NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            SfmError::TooFewFrames {
                found: 2,
                needed: 3
            }
        ),
        "{err}"
    );
}

//! Scene-level tests: determinism, masks against the written ground truth, boxes, cameras and
//! the video.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::Path;

use autorecon_geometry::{BoxFile, CamerasFile};

use super::*;

fn small(seed: u64, frames: usize) -> SceneSpec {
    SceneSpec {
        seed,
        frames,
        width: 160,
        height: 120,
        video: false,
        ..SceneSpec::default()
    }
}

fn read_gray(path: &Path) -> Vec<u8> {
    image::open(path).unwrap().to_luma8().into_raw()
}

fn images_hash(dir: &Path, frames: usize) -> u64 {
    let mut h = DefaultHasher::new();
    for i in 0..frames {
        std::fs::read(dir.join(format!("images/{i:03}.png")))
            .unwrap()
            .hash(&mut h);
    }
    h.finish()
}

#[test]
fn same_seed_same_scene_and_different_seed_different_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    let sa = generate(&small(11, 6), &a).unwrap();
    let sb = generate(&small(11, 6), &b).unwrap();
    generate(&small(12, 6), &c).unwrap();
    assert_eq!(sa, sb);
    let cams = |d: &Path| std::fs::read(d.join("cameras.json")).unwrap();
    assert_eq!(cams(&a), cams(&b));
    assert_eq!(images_hash(&a, 6), images_hash(&b, 6));
    assert_eq!(
        std::fs::read(a.join("object.ply")).unwrap(),
        std::fs::read(b.join("object.ply")).unwrap()
    );
    assert_ne!(cams(&a), cams(&c));
    assert_ne!(images_hash(&a, 6), images_hash(&c, 6));
}

/// Checks one generated scene against its own ground-truth files.
fn check_scene(dir: &Path, summary: &SceneSummary) {
    let cams = CamerasFile::read(&dir.join("cameras.json")).unwrap();
    let k = cams.intrinsics();
    let (w, h) = (k.width as usize, k.height as usize);
    let mesh = autorecon_geometry::ply::read_mesh(&dir.join("object.ply")).unwrap();
    assert_eq!(mesh.faces.len(), summary.object_triangles);
    let mut good = 0;
    for (i, (frame, pose)) in cams.frames.iter().zip(cams.poses()).enumerate() {
        let mask = read_gray(&dir.join(frame.mask.as_ref().unwrap()));
        assert_eq!(mask.len(), w * h);
        assert!(
            mask.iter().all(|&m| m == 0 || m == 255),
            "frame {i}: mask not binary"
        );
        let n = mask.iter().filter(|&&m| m == 255).count();
        assert!(n > 0, "frame {i}: empty mask");
        assert_eq!(n as u64, summary.mask_pixels[i]);
        // Visible silhouette ⊆ silhouette of the object alone.
        let sil = silhouette(&mesh, &k, &pose);
        let mut inter = 0;
        let mut union = 0;
        for (m, s) in mask.iter().zip(&sil) {
            let m = *m == 255;
            assert!(
                !m || *s,
                "frame {i}: mask pixel outside the object's projection"
            );
            inter += usize::from(m && *s);
            union += usize::from(m || *s);
        }
        let iou = inter as f64 / union as f64;
        if iou > 0.9 {
            good += 1;
        }
        // The object stays off the border.
        let border = (0..w)
            .flat_map(|x| [x, (h - 1) * w + x])
            .chain((0..h).flat_map(|y| [y * w, y * w + w - 1]))
            .filter(|&p| mask[p] == 255)
            .count();
        assert!(border <= 3, "frame {i}: {border} mask pixels on the border");
        // The camera looks at the object.
        let (lo, hi) = mesh.bounds().unwrap();
        let (u, v) = k.project(&pose.transform(&((lo + hi) * 0.5))).unwrap();
        assert!(
            k.in_image(u, v),
            "frame {i}: object centre projects to {u},{v}"
        );
        let (du, dv) = (u - k.cx, v - k.cy);
        assert!(du.abs() < 0.3 * k.width as f64 && dv.abs() < 0.3 * k.height as f64);
    }
    assert!(
        good * 10 >= cams.frames.len() * 8,
        "only {good} of {} frames have mask IoU > 0.9",
        cams.frames.len()
    );
}

#[test]
fn masks_match_the_projected_ground_truth_mesh() {
    let tmp = tempfile::tempdir().unwrap();
    for seed in [1u64, 2, 3, 4] {
        let dir = tmp.path().join(format!("s{seed}"));
        let summary = generate(&small(seed, 12), &dir).unwrap();
        check_scene(&dir, &summary);
    }
}

#[test]
fn box_is_the_tight_upright_box_of_the_mesh() {
    let tmp = tempfile::tempdir().unwrap();
    for seed in [5u64, 6] {
        let dir = tmp.path().join(format!("s{seed}"));
        generate(&small(seed, 2), &dir).unwrap();
        let b = BoxFile::read(&dir.join("box.json")).unwrap();
        assert_eq!(b.ground_plane, Some([0.0, 0.0, 1.0, 0.0]));
        let obb = b.to_box();
        let mesh = autorecon_geometry::ply::read_mesh(&dir.join("object.ply")).unwrap();
        assert_eq!(mesh, generate_object_mesh(seed));
        let local: Vec<_> = mesh
            .vertices
            .iter()
            .map(|v| obb.rotation.transpose() * (v - obb.center))
            .collect();
        for axis in 0..3 {
            let he = obb.half_extents[axis];
            let lo = local.iter().map(|p| p[axis]).fold(f64::INFINITY, f64::min);
            let hi = local
                .iter()
                .map(|p| p[axis])
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                lo >= -he - 1e-6 && hi <= he + 1e-6,
                "axis {axis}: vertex outside"
            );
            assert!(
                (lo + he).abs() < 1e-6 && (hi - he).abs() < 1e-6,
                "axis {axis}: loose"
            );
        }
        assert!(obb.half_extents.x >= obb.half_extents.y);
        assert!((obb.rotation.column(2) - Vector3::z()).norm() < 1e-12);
        assert!(obb.rotation[(0, 0)] > -1e-12);
        assert!(
            (obb.center.z - obb.half_extents.z).abs() < 1e-9,
            "box bottom not on z = 0"
        );
        let scene: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("scene.json")).unwrap()).unwrap();
        assert_eq!(scene["seed"], seed);
        assert_eq!(scene["distractors"].as_array().unwrap().len(), 3);
    }
}

#[test]
fn mesh_sources_are_loaded_placed_and_rendered() {
    let tmp = tempfile::tempdir().unwrap();
    // An octahedron as OBJ, z up, 2 units tall.
    let obj = tmp.path().join("octa.obj");
    std::fs::write(
        &obj,
        "v 1 0 0\nv -1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nv 0 0 -1\n\
         f 1 3 5\nf 3 2 5\nf 2 4 5\nf 4 1 5\nf 3 1 6\nf 2 3 6\nf 4 2 6\nf 1 4 6\n",
    )
    .unwrap();
    let spec = SceneSpec {
        object: ObjectSource::Mesh(obj.clone()),
        clutter: 2,
        ..small(9, 8)
    };
    let dir = tmp.path().join("scene");
    let summary = generate(&spec, &dir).unwrap();
    assert_eq!(summary.object_triangles, 8);
    check_scene(&dir, &summary);
    let mesh = autorecon_geometry::ply::read_mesh(&dir.join("object.ply")).unwrap();
    let (lo, hi) = mesh.bounds().unwrap();
    assert!(lo.z.abs() < 1e-9 && (0.3..=0.6).contains(&(hi - lo).max()));
    // And back through PLY.
    let ply_dir = tmp.path().join("from_ply");
    let spec = SceneSpec {
        object: ObjectSource::Mesh(dir.join("object.ply")),
        ..small(10, 3)
    };
    assert_eq!(generate(&spec, &ply_dir).unwrap().object_triangles, 8);
    let missing = SceneSpec {
        object: ObjectSource::Mesh(tmp.path().join("nope.obj")),
        ..small(1, 1)
    };
    let err = generate(&missing, &tmp.path().join("x")).unwrap_err();
    assert!(err.to_string().contains("nope.obj"), "{err}");
}

#[test]
fn bad_specs_are_rejected() {
    let tmp = tempfile::tempdir().unwrap();
    for spec in [
        SceneSpec {
            frames: 0,
            ..small(1, 1)
        },
        SceneSpec {
            clutter: 9,
            ..small(1, 1)
        },
        SceneSpec {
            supersample: 0,
            ..small(1, 1)
        },
        SceneSpec {
            hfov_deg: 179.0,
            ..small(1, 1)
        },
        SceneSpec {
            ground_hues: (0.5, 0.5),
            ..small(1, 1)
        },
    ] {
        assert!(matches!(
            generate(&spec, tmp.path()),
            Err(SynthError::Spec(_))
        ));
    }
}

fn tool_available(name: &str) -> bool {
    Command::new(name).arg("-version").output().is_ok()
}

/// ffprobe's `key=value` lines of the first video stream's `entries`, frames counted.
fn probe_video(video: &Path, entries: &str) -> String {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args(["-show_entries", &format!("stream={entries}")])
        .args(["-of", "default=noprint_wrappers=1"])
        .arg(video)
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn video_has_every_frame() {
    assert!(
        tool_available("ffmpeg") && tool_available("ffprobe"),
        "ffmpeg and ffprobe are needed: scripts/setup.sh installs them (debian package ffmpeg)"
    );
    let tmp = tempfile::tempdir().unwrap();
    let spec = SceneSpec {
        video: true,
        supersample: 1,
        ..small(21, 12)
    };
    generate(&spec, tmp.path()).unwrap();
    let video = tmp.path().join("video.mp4");
    assert!(video.is_file());
    let text = probe_video(&video, "nb_read_frames,width,height");
    assert!(text.contains("nb_read_frames=12"), "{text}");
    assert!(
        text.contains("width=160") && text.contains("height=120"),
        "{text}"
    );
}

/// Hue in turns of an RGB colour (0 for greys).
fn hue_of(c: &[f64]) -> f64 {
    let (r, g, b) = (c[0], c[1], c[2]);
    let max = r.max(g).max(b);
    let d = max - r.min(g).min(b);
    if d <= 0.0 {
        return 0.0;
    }
    let h = if max == r {
        ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        (b - r) / d + 2.0
    } else {
        (r - g) / d + 4.0
    };
    h / 6.0
}

#[test]
fn the_floor_takes_its_hue_from_the_spec() {
    let tmp = tempfile::tempdir().unwrap();
    for (k, hues) in [(0.55, 0.6), (0.8, 0.85)].into_iter().enumerate() {
        let spec = SceneSpec {
            ground_hues: hues,
            ..small(3 + k as u64, 1)
        };
        let dir = tmp.path().join(format!("s{k}"));
        generate(&spec, &dir).unwrap();
        let scene: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("scene.json")).unwrap()).unwrap();
        let palette = scene["ground"]["material"]["palette"].as_array().unwrap();
        for colour in palette {
            let c: Vec<f64> = colour
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            // The palette jitters the hue by up to 0.05 and rounds channels to 1e-3.
            let h = hue_of(&c);
            assert!(
                (hues.0 - 0.07..=hues.1 + 0.07).contains(&h),
                "hue {h} outside {hues:?} ({c:?})"
            );
        }
    }
}

#[test]
fn a_phone_capture_is_a_video_at_its_frame_rate_with_a_mask_per_frame_and_no_images() {
    assert!(
        tool_available("ffmpeg") && tool_available("ffprobe"),
        "ffmpeg and ffprobe are needed: scripts/setup.sh installs them (debian package ffmpeg)"
    );
    let tmp = tempfile::tempdir().unwrap();
    let spec = SceneSpec {
        frames: 24,
        width: 160,
        height: 90,
        ..phone_capture(31)
    };
    let summary = generate(&spec, tmp.path()).unwrap();
    check_scene(tmp.path(), &summary);
    assert!(
        !tmp.path().join("images").exists(),
        "a phone writes no frames"
    );
    let text = probe_video(
        &tmp.path().join("video.mp4"),
        "nb_read_frames,width,height,r_frame_rate,codec_name,profile",
    );
    for expected in [
        "nb_read_frames=24",
        "r_frame_rate=30/1",
        "width=160",
        "height=90",
        "codec_name=h264",
        "profile=High",
    ] {
        assert!(text.contains(expected), "{expected} not in {text}");
    }
    let scene: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("scene.json")).unwrap()).unwrap();
    let gain = &scene["phone"]["gain_range"];
    assert!(
        gain[0].as_f64().unwrap() < gain[1].as_f64().unwrap(),
        "{gain}"
    );
    assert_eq!(scene["phone"]["seconds"].as_f64(), Some(0.8));
}

#[test]
fn a_phone_capture_refuses_edge_views_and_a_shutter_past_the_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let base = SceneSpec {
        frames: 4,
        width: 64,
        height: 48,
        ..phone_capture(1)
    };
    for spec in [
        SceneSpec {
            edge_views: true,
            ..base.clone()
        },
        SceneSpec {
            phone: Some(PhoneCamera {
                shutter: 1.5,
                ..PhoneCamera::default()
            }),
            ..base.clone()
        },
    ] {
        let err = generate(&spec, tmp.path()).unwrap_err();
        assert!(matches!(err, SynthError::Spec(_)), "{err}");
    }
    assert!(
        std::fs::read_dir(tmp.path()).unwrap().next().is_none(),
        "nothing written for a refused spec"
    );
}

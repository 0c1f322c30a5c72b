//! `autorecon eval --dataset` (and through it `autorecon run`'s pipeline) on a dataset of one
//! generated scene: every artifact of a job in the result folder, the paper's table and the
//! single-view baseline's row, which the pipeline beats on mask and boundary IoU.

use std::path::Path;

use serde_json::Value;

use crate::common::{autorecon, autorecon_ok, eval_scores};

#[test]
fn eval_dataset_runs_every_scene_and_prints_both_tables() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    autorecon_ok(&[
        "synth",
        "--out",
        &s(&dataset.join("tiny")),
        "--seed",
        "11",
        "--frames",
        "16",
        "--size",
        "256x192",
    ]);
    let out = dir.path().join("results");
    let json = dir.path().join("scores.json");
    let table = autorecon_ok(&[
        "eval",
        "--dataset",
        &s(&dataset),
        "--out",
        &s(&out),
        "--preset",
        "preview",
        "--iterations",
        "300",
        "--features",
        "color",
        "--json",
        &s(&json),
    ]);
    println!("{table}");
    assert!(table.contains("tiny single-view"), "{table}");
    assert!(
        table.contains("box IoU") && table.contains("boundary IoU"),
        "{table}"
    );
    let result = out.join("tiny");
    for file in [
        "mesh.ply",
        "mesh.glb",
        "mesh.obj",
        "mesh.mtl",
        "mesh.png",
        "mesh.obj.zip",
        "mesh.usdz",
        "box.json",
        "masks.zip",
        "cameras.json",
        "points.ply",
        "report.json",
        "preview.png",
    ] {
        assert!(
            result.join(file).is_file(),
            "{file} missing from the run's result"
        );
    }
    assert!(!result.join(".work").exists(), "the work folder is removed");
    assert!(
        !result.join("frames").exists(),
        "the input frames are not a result"
    );
    let scores: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let scene = &scores["scenes"][0];
    assert_eq!(scene["scene"], "tiny");
    assert!(scene["scores"]["box_iou"].as_f64().is_some(), "{scene}");
    // Every 6th of the 16 frames was left out of the texture and is scored.
    assert!(table.contains("PSNR tex"), "{table}");
    let texture = &scene["scores"]["texture"];
    assert_eq!(texture["frames"], 3, "{scene}");
    for psnr in ["textured_psnr", "vertex_psnr"] {
        let db = texture[psnr].as_f64().unwrap();
        assert!(db > 10.0 && db < 60.0, "{psnr} {db}: {texture}");
    }
    assert!(
        scene["scores"]["export_chamfer"]["chamfer_l2_pct"]
            .as_f64()
            .is_some()
    );
    for metric in ["mask_iou", "boundary_iou"] {
        let ours = scene["scores"][metric].as_f64().unwrap();
        let single = scene["single_view"][metric].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&single), "{metric} {single}");
        assert!(
            ours > single,
            "the pipeline's {metric} {ours:.3} must beat the single-view baseline's {single:.3}"
        );
    }
    assert!(
        scene["single_view"]["box_iou"].is_null(),
        "the baseline has no box"
    );
    let stages = scene["run"]["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 7);
    assert!(stages.iter().all(|s| s["seconds"].as_f64().unwrap() >= 0.0));

    // Scoring again reuses the results.
    let again = autorecon_ok(&[
        "eval",
        "--dataset",
        &s(&dataset),
        "--out",
        &s(&out),
        "--reuse",
        "--preset",
        "preview",
        "--features",
        "color",
    ]);
    assert!(again.contains("tiny single-view"), "{again}");
}

#[test]
fn run_refuses_what_it_cannot_read() {
    let dir = tempfile::tempdir().unwrap();
    let notes = dir.path().join("notes.txt");
    std::fs::write(&notes, "not a video").unwrap();
    let out = dir.path().join("out");
    let output = autorecon(&[
        "run",
        notes.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("neither a video"), "{stderr}");
    let output = autorecon(&[
        "run",
        notes.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--preset",
        "fastest",
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--preset"), "{stderr}");
    assert!(
        !out.join("mesh.ply").exists() && !out.join(".work").exists(),
        "nothing is left behind"
    );
}

/// A capture filmed as a phone films it (motion blur, noise, exposure and white-balance drift,
/// H.264) goes through ingest's frame selection and the whole pipeline, and its masks and box
/// still score.
#[test]
fn a_phone_capture_goes_through_frame_selection_and_the_whole_pipeline() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("phone");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    autorecon_ok(&[
        "synth",
        "--phone",
        "--out",
        &s(&scene),
        "--seed",
        "11",
        "--frames",
        "150",
        "--size",
        "320x180",
    ]);
    assert!(!scene.join("images").exists());
    let result = dir.path().join("result");
    autorecon_ok(&[
        "run",
        &s(&scene.join("video.mp4")),
        "--out",
        &s(&result),
        "--preset",
        "preview",
        "--iterations",
        "300",
        "--max-frames",
        "24",
        "--features",
        "color",
        "--height-m",
        "0.3",
        "--texture-format",
        "jpeg",
    ]);
    crate::exports::the_exports_are_valid(&result, "mesh.jpg");
    crate::exports::blender_opens_them_as_they_are(&result, "mesh.jpg");
    everything_is_in_metres(&result, 0.3);
    let cameras: Value =
        serde_json::from_slice(&std::fs::read(result.join("cameras.json")).unwrap()).unwrap();
    let sources: Vec<u64> = cameras["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["source_index"].as_u64().unwrap())
        .collect();
    assert_eq!(
        sources.len(),
        24,
        "one frame of each of 24 bins: {sources:?}"
    );
    assert!(
        sources.windows(2).all(|w| w[0] < w[1]) && sources[0] < 10 && sources[23] > 140,
        "the kept frames span the clip in order: {sources:?}"
    );
    let scores = eval_scores(&scene, &result, &dir.path().join("scores.json"));
    let mask = scores["mask_iou"].as_f64().unwrap();
    let boxed = scores["box_iou"].as_f64().unwrap();
    eprintln!("phone capture: mask IoU {mask:.3}, box IoU {boxed:.3}");
    assert!(mask > 0.75, "mask IoU {mask:.3} on the phone capture");
    assert!(boxed > 0.5, "box IoU {boxed:.3} on the phone capture");
}

/// Whether a mask pixel lies within [`MASK_SLACK_PX`] of (x, y): the check is that the scaled
/// mesh and the scaled cameras agree, and a preview mask's contour is a few pixels loose, so a
/// vertex on the object's rim may fall just outside it. A scale applied to one and not the
/// other moves the projections by far more.
fn near_mask(mask: &image::GrayImage, x: u32, y: u32) -> bool {
    let (w, h) = mask.dimensions();
    let xs = x.saturating_sub(MASK_SLACK_PX)..=(x + MASK_SLACK_PX).min(w - 1);
    xs.into_iter().any(|u| {
        (y.saturating_sub(MASK_SLACK_PX)..=(y + MASK_SLACK_PX).min(h - 1))
            .any(|v| mask.get_pixel(u, v)[0] > 127)
    })
}

const MASK_SLACK_PX: u32 = 2;

/// With a known height, `report.json` says metres, the box is that tall, and the mesh, the
/// points and the cameras are scaled with it: the mesh's top is the box's, and the scaled
/// mesh seen through the scaled cameras lands on the object's masks.
fn everything_is_in_metres(result: &Path, height: f64) {
    use autorecon_geometry::{BoxFile, CamerasFile, Pose, read_mesh, read_points};
    let report: Value =
        serde_json::from_slice(&std::fs::read(result.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["units"], "metres", "{}", report["units"]);
    assert_eq!(report["reconstruct"]["asset"]["units"], "metres");
    let axes = &report["axes"];
    assert!(axes["z_up"].to_string().contains("box.json"), "{axes}");
    assert!(axes["y_up"].to_string().contains("mesh.glb"), "{axes}");
    let obox = BoxFile::read(&result.join("box.json")).unwrap();
    let tall = 2.0 * obox.half_extents[2];
    assert!(
        (tall - height).abs() < 1e-6,
        "box height {tall}, asked for {height}"
    );
    let mesh = read_mesh(&result.join("mesh.ply")).unwrap();
    let (lo, hi) = mesh.bounds().unwrap();
    assert!(
        (hi.z - height).abs() < 0.01 * height,
        "mesh spans z {lo}..{hi}"
    );
    // The object's points lie in the scaled box and fill most of it.
    let points = read_points(&result.join("points.ply")).unwrap();
    let labels = points.scalar("label").expect("points.ply has labels");
    let frame = obox.to_box();
    let local: Vec<_> = points
        .positions
        .iter()
        .zip(labels)
        .filter(|(_, l)| **l > 0.0)
        .map(|(p, _)| frame.rotation.transpose() * (p - frame.center))
        .collect();
    assert!(!local.is_empty(), "no object points");
    let inside = local
        .iter()
        .filter(|q| (0..3).all(|i| q[i].abs() <= 1.2 * obox.half_extents[i]))
        .count();
    assert!(
        inside * 10 >= local.len() * 8,
        "{inside} of {} object points in the box",
        local.len()
    );
    for i in 0..3 {
        let spread = local.iter().map(|q| q[i]).fold(f64::MIN, f64::max)
            - local.iter().map(|q| q[i]).fold(f64::MAX, f64::min);
        assert!(
            spread >= obox.half_extents[i],
            "the object points span {spread} along axis {i}, the box {}",
            2.0 * obox.half_extents[i]
        );
    }
    let cameras = CamerasFile::read(&result.join("cameras.json")).unwrap();
    let k = cameras.intrinsics();
    let (mut on_mask, mut seen) = (0usize, 0usize);
    for frame in &cameras.frames {
        let mask = image::open(result.join(frame.mask.as_ref().unwrap()))
            .unwrap()
            .to_luma8();
        let k = k.scaled(mask.width(), mask.height());
        let pose = Pose::from_rows(&frame.world_to_camera);
        for v in mesh.vertices.iter().step_by(97) {
            if let Some((x, y)) = k.project(&pose.transform(v))
                && x >= 0.0
                && y >= 0.0
                && x < f64::from(mask.width())
                && y < f64::from(mask.height())
            {
                seen += 1;
                on_mask += usize::from(near_mask(&mask, x as u32, y as u32));
            }
        }
    }
    eprintln!("{on_mask} of {seen} projected mesh vertices within {MASK_SLACK_PX} px of the masks");
    assert!(
        on_mask * 10 >= seen * 9,
        "{on_mask} of {seen} projected mesh vertices on the masks"
    );
}

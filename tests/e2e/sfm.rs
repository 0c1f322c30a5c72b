//! `autorecon synth`, `autorecon sfm` and `autorecon eval` on a generated capture: SfM must
//! recover the ground-truth poses, with and without known cameras.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

fn run(args: &[&str]) -> String {
    crate::common::autorecon_ok(args)
}

fn eval(scene: &Path, result: &Path, json: &Path) -> Value {
    crate::common::eval_scores(scene, result, json)
}

#[test]
fn sfm_recovers_the_poses_of_a_generated_capture() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    run(&[
        "synth",
        "--out",
        scene.to_str().unwrap(),
        "--seed",
        "11",
        "--frames",
        "32",
        "--size",
        "320x240",
    ]);
    let result = dir.path().join("sfm");
    let video = scene.join("video.mp4");
    run(&[
        "sfm",
        video.to_str().unwrap(),
        "--out",
        result.to_str().unwrap(),
    ]);
    for file in [
        "cameras.json",
        "points.ply",
        "report.json",
        "sparse/points3D.bin",
        "images/000.png",
    ] {
        assert!(
            result.join(file).exists(),
            "{file} is missing from the sfm folder"
        );
    }
    let scores = eval(&scene, &result, &dir.path().join("scores.json"));
    let pose = &scores["pose"];
    let total = pose["frames_total"].as_f64().unwrap();
    let registered = pose["frames_registered"].as_f64().unwrap();
    assert!(
        registered >= 0.95 * total,
        "{registered} of {total} frames registered"
    );
    assert!(
        pose["median_rotation_deg"].as_f64().unwrap() <= 0.5,
        "{pose}"
    );
    assert!(
        pose["median_translation_pct"].as_f64().unwrap() <= 1.0,
        "{pose}"
    );

    // With the true cameras given, the poses are kept and points triangulated.
    let known = dir.path().join("known");
    run(&[
        "sfm",
        video.to_str().unwrap(),
        "--out",
        known.to_str().unwrap(),
        "--cameras",
        scene.join("cameras.json").to_str().unwrap(),
    ]);
    let scores = eval(&scene, &known, &dir.path().join("known.json"));
    let pose = &scores["pose"];
    assert_eq!(pose["frames_registered"], pose["frames_total"]);
    assert!(pose["max_rotation_deg"].as_f64().unwrap() < 0.05, "{pose}");
    let report: Value =
        serde_json::from_slice(&std::fs::read(known.join("report.json")).unwrap()).unwrap();
    assert!(report["points"].as_u64().unwrap() > 100, "{report}");
}

#[test]
fn sfm_refuses_a_capture_it_cannot_reconstruct_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let blank = crate::common::make_blank_video(dir.path());
    let output = Command::new(crate::common::BIN)
        .args(["sfm", blank.to_str().unwrap(), "--out"])
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("sfm_failed"), "{stderr}");
    assert!(stderr.contains("frames could be registered"), "{stderr}");
}

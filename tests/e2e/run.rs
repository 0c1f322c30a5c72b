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
    ]);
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
    assert!(mask > 0.75, "mask IoU {mask:.3} on the phone capture");
    assert!(boxed > 0.5, "box IoU {boxed:.3} on the phone capture");
}

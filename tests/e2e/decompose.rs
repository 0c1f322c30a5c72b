//! `autorecon decompose` on generated captures, scored against their exact ground truth:
//! from sfm (estimated poses) to the object's box, with NCut and with the built-in
//! segmentation transformer.

use std::path::Path;

use serde_json::Value;

use crate::common::{autorecon, autorecon_ok as run};

fn scores(scene: &Path, result: &Path) -> Value {
    crate::common::eval_scores(scene, result, &result.with_extension("json"))
}

fn report(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn decompose_finds_the_object_of_a_generated_capture() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    run(&[
        "synth",
        "--out",
        &s(&scene),
        "--seed",
        "7",
        "--frames",
        "36",
        "--size",
        "320x240",
        "--no-video",
    ]);
    let sfm = dir.path().join("sfm");
    run(&["sfm", &s(&scene.join("images")), "--out", &s(&sfm)]);

    for method in ["ncut", "transformer"] {
        let out = dir.path().join(method);
        run(&[
            "decompose",
            &s(&sfm),
            "--out",
            &s(&out),
            "--method",
            method,
            "--features",
            "color",
        ]);
        for file in [
            "box.json",
            "region.json",
            "cameras.json",
            "points.ply",
            "visibility.json",
            "report.json",
        ] {
            assert!(out.join(file).is_file(), "{method}: {file} is missing");
        }
        // Every point is seen by the frames of its track, at least two of them.
        let visibility: Value =
            serde_json::from_slice(&std::fs::read(out.join("visibility.json")).unwrap()).unwrap();
        let frames = visibility["frames"].as_array().unwrap();
        let count = report(&out)["points_total"].as_u64().unwrap() as usize;
        assert_eq!(frames.len(), count, "{method}: one entry per point");
        let n_frames = std::fs::read_dir(out.join("images")).unwrap().count() as u64;
        for seen in frames {
            let seen = seen.as_array().unwrap();
            assert!(seen.len() >= 2, "{method}: a point seen by {seen:?}");
            assert!(seen.iter().all(|f| f.as_u64().unwrap() < n_frames));
        }
        let report = report(&out);
        assert_eq!(report["method"], method);
        assert_eq!(report["backend"], "color");
        let scores = scores(&scene, &out);
        let iou = scores["box_iou"].as_f64().unwrap();
        assert!(iou >= 0.6, "{method}: box IoU {iou}");
        let labels = scores["labels"]["iou"].as_f64().unwrap();
        assert!(labels >= 0.6, "{method}: label IoU {labels}");
        // The region NeuS models is the tight box enlarged, never the tight box itself.
        let tight = report["box_half_extents"].as_array().unwrap();
        let region = report["region_half_extents"].as_array().unwrap();
        for (t, r) in tight.iter().zip(region) {
            assert!(r.as_f64().unwrap() > t.as_f64().unwrap());
        }
    }

    // auto picks the transformer, since this build carries a checkpoint for colour features.
    let auto = dir.path().join("auto");
    run(&[
        "decompose",
        &s(&sfm),
        "--out",
        &s(&auto),
        "--features",
        "color",
    ]);
    assert_eq!(report(&auto)["method"], "transformer");

    // dinov2 without its weights says how to get them.
    let output = autorecon(&[
        "decompose",
        &s(&sfm),
        "--out",
        &s(&dir.path().join("dino")),
        "--features",
        "dinov2",
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("autorecon models fetch"), "{stderr}");
}

#[test]
fn decompose_refuses_bad_requests_with_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let output = autorecon(&["decompose", &s(dir.path()), "--out", &s(&out)]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("is not an sfm folder"), "{stderr}");

    let output = autorecon(&[
        "decompose",
        &s(dir.path()),
        "--out",
        &s(&out),
        "--method",
        "magic",
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("expected auto, ncut or transformer"),
        "{stderr}"
    );
}

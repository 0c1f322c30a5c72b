//! `autorecon reconstruct` on a generated capture, from its own sfm and decompose folders,
//! scored against the capture's exact masks and mesh.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::common::{autorecon, autorecon_ok as run};

/// A generated capture of 24 frames of 320x240 (`synth` with `shape_args`) taken through
/// `sfm` (with the capture's own cameras when `known_cameras`), `decompose --features color`
/// and `reconstruct --preset preview --iterations N` in `dir`; the scene and the reconstruct
/// folder.
fn reconstruct_capture(
    dir: &Path,
    shape_args: &[&str],
    known_cameras: bool,
    iterations: usize,
) -> (PathBuf, PathBuf) {
    let scene = dir.join("scene");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let scene_arg = s(&scene);
    let mut synth = vec!["synth", "--out", &scene_arg];
    synth.extend_from_slice(shape_args);
    synth.extend_from_slice(&["--frames", "24", "--size", "320x240", "--no-video"]);
    run(&synth);
    let sfm = dir.join("sfm");
    let (images, sfm_arg, cameras) = (
        s(&scene.join("images")),
        s(&sfm),
        s(&scene.join("cameras.json")),
    );
    let mut sfm_args = vec!["sfm", &images, "--out", &sfm_arg];
    if known_cameras {
        sfm_args.extend_from_slice(&["--cameras", &cameras]);
    }
    run(&sfm_args);
    let decompose = dir.join("decompose");
    run(&[
        "decompose",
        &s(&sfm),
        "--out",
        &s(&decompose),
        "--features",
        "color",
    ]);
    let out = dir.join("reconstruct");
    run(&[
        "reconstruct",
        &s(&decompose),
        "--out",
        &s(&out),
        "--preset",
        "preview",
        "--iterations",
        &iterations.to_string(),
    ]);
    (scene, out)
}

#[test]
fn reconstruct_renders_masks_and_a_mesh_of_a_generated_capture_and_the_gpu_gives_the_same_masks_and_mesh()
 {
    let dir = tempfile::tempdir().unwrap();
    let (scene, out) = reconstruct_capture(dir.path(), &["--seed", "7"], false, 400);
    for file in [
        "mesh.ply",
        "mesh.glb",
        "mesh.obj",
        "mesh.mtl",
        "mesh.png",
        "mesh.obj.zip",
        "mesh.usdz",
        "cameras.json",
        "box.json",
        "coarse-box.json",
        "points.ply",
        "report.json",
        "model.safetensors",
    ] {
        assert!(out.join(file).is_file(), "{file} is missing");
    }
    let cameras: Value =
        serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    let frames = cameras["frames"].as_array().unwrap();
    assert!(!frames.is_empty());
    for frame in frames {
        let mask = frame["mask"].as_str().expect("every frame names its mask");
        assert!(out.join(mask).is_file(), "{mask} is missing");
    }
    assert!(
        !out.join("checkpoint").exists(),
        "the checkpoint folder is left behind"
    );

    let scores = crate::common::eval_scores(&scene, &out, &dir.path().join("scores.json"));
    let mask_iou = scores["mask_iou"].as_f64().unwrap();
    assert!(mask_iou >= 0.8, "mask IoU {mask_iou}: {scores}");
    let chamfer = scores["chamfer"]["chamfer_l2_pct"].as_f64();
    assert!(chamfer.is_some(), "no chamfer score: {scores}");
    // box.json is now the mesh's box; it must still find the object.
    let box_iou = scores["box_iou"].as_f64().unwrap();
    assert!(box_iou >= 0.5, "mesh box IoU {box_iou}: {scores}");
    crate::exports::the_exports_are_valid(&out, "mesh.png");
    crate::exports::blender_opens_them_as_they_are(&out, "mesh.png");
    the_gpu_gives_the_cpu_s_masks_and_mesh(dir.path(), &out);
}

#[test]
fn reconstruct_refuses_bad_requests_with_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let out = dir.path().join("out");
    let output = autorecon(&["reconstruct", &s(dir.path()), "--out", &s(&out)]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("is not a decompose folder"), "{stderr}");

    let output = autorecon(&[
        "reconstruct",
        &s(dir.path()),
        "--out",
        &s(&out),
        "--preset",
        "ultra",
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--preset"), "{stderr}");
}

/// A cup with a handle, through which the background shows: the masks must keep the
/// background seen through the handle (gap IoU, which is 0 when the handle is filled) while
/// covering the cup.
#[test]
fn the_background_seen_through_a_handle_stays_out_of_the_masks() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, out) = reconstruct_capture(
        dir.path(),
        &["--shape", "handled", "--seed", "105"],
        true,
        400,
    );
    let scores = crate::common::eval_scores(&scene, &out, &dir.path().join("scores.json"));
    let mask_iou = scores["mask_iou"].as_f64().unwrap();
    assert!(mask_iou >= 0.8, "mask IoU {mask_iou}: {scores}");
    let gap_iou = scores["gap_iou"]
        .as_f64()
        .expect("the handle's hole is large enough to be scored");
    assert!(gap_iou >= 0.15, "gap IoU {gap_iou}: {scores}");
}

/// The masks' rays and the mesh's SDF grid evaluated on the GPU path (`AUTORECON_DEVICE=gpu`:
/// lavapipe here) give the CPU's masks and mesh, from the same trained model at the same grid
/// resolution.
fn the_gpu_gives_the_cpu_s_masks_and_mesh(dir: &Path, trained: &Path) {
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let mut meshes = Vec::new();
    let mut masks = Vec::new();
    for device in ["cpu", "gpu"] {
        let out = dir.join(format!("extract-{device}"));
        let output = std::process::Command::new(crate::common::BIN)
            .args([
                "extract",
                &s(trained),
                "--out",
                &s(&out),
                "--mesh-resolution",
                "64",
                "--target-faces",
                "2000",
            ])
            .env("AUTORECON_MODELS_DIR", "/nonexistent-models")
            .env("AUTORECON_DEVICE", device)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "extract on {device}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let report: Value =
            serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        assert_eq!(report["sdf_grid_on"], device, "{report}");
        assert_eq!(report["masks_on"], device, "{report}");
        let mut names: Vec<_> = std::fs::read_dir(out.join("masks"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        assert_eq!(names.len() as u64, report["masks"].as_u64().unwrap());
        masks.push(
            names
                .iter()
                .map(|p| image::open(p).unwrap().to_luma8())
                .collect::<Vec<_>>(),
        );
        let mesh = autorecon_geometry::ply::read_mesh(&out.join("mesh.ply")).unwrap();
        assert!(
            mesh.faces.len() > 500,
            "{device}: {} faces",
            mesh.faces.len()
        );
        meshes.push(mesh);
    }
    // The opacities agree to f32 rounding, so only pixels within a hair of 0.5 may differ.
    let (mut differ, mut pixels, mut foreground) = (0usize, 0usize, 0usize);
    for (cpu, gpu) in masks[0].iter().zip(&masks[1]) {
        assert_eq!(cpu.dimensions(), gpu.dimensions());
        pixels += cpu.len();
        foreground += cpu.pixels().filter(|p| p.0[0] > 127).count();
        differ += cpu
            .pixels()
            .zip(gpu.pixels())
            .filter(|(a, b)| a != b)
            .count();
    }
    assert!(
        foreground > pixels / 100,
        "{foreground} of {pixels} pixels are object"
    );
    assert!(
        differ * 10_000 <= pixels,
        "{differ} of {pixels} mask pixels differ between the cpu and the gpu"
    );
    let (cpu, gpu) = (&meshes[0], &meshes[1]);
    // Marching cubes on values equal to f32 rounding: the same triangles, vertices within a
    // hair of each other.
    let faces = (cpu.faces.len() as f64, gpu.faces.len() as f64);
    assert!(
        (faces.0 - faces.1).abs() <= 0.01 * faces.0,
        "faces: cpu {} gpu {}",
        faces.0,
        faces.1
    );
    let index = autorecon_geometry::TriangleIndex::new(cpu);
    let worst = gpu
        .vertices
        .iter()
        .map(|v| index.distance(v))
        .fold(0f64, f64::max);
    let extent = cpu
        .vertices
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), v| {
            (lo.min(v.x), hi.max(v.x))
        });
    assert!(
        worst <= 1e-3 * (extent.1 - extent.0),
        "a gpu vertex is {worst} from the cpu mesh (extent {extent:?})"
    );
}

//! The texture baked from a generated capture's frames onto its exact mesh, measured where
//! it matters: at frames it was not baked from (every 6th), rendered from `mesh.glb` as a
//! viewer reads it, against the real frames inside the ground-truth mask. The bar is set so
//! that a texture that is missing, shifted by a few pixels or taken from the wrong frames
//! fails it, and each of those is checked to fail.

use std::path::Path;

use autorecon_geometry::{BoxFile, CamerasFile, read_mesh};
use autorecon_pipeline::asset::{ExportOptions, write_assets};
use autorecon_pipeline::{StageError, StageProgress};

/// Mean PSNR in dB at the held-out frames inside the object's mask that the texture must
/// reach (measured: 32.4; shifted by 3 pixels 16.9, baked from the wrong frames 17.3,
/// missing 5.4).
const PSNR_BAR: f64 = 28.0;

struct Quiet;

impl StageProgress for Quiet {
    fn report(&mut self, _fraction: f64, _message: &str) {}
    fn should_stop(&self) -> bool {
        false
    }
}

/// Writes the exports of the scene's exact mesh, baked from `cameras`, into `out`, with the
/// result files the scorer reads; returns the mean textured PSNR at the held-out frames.
fn bake_and_score(scene: &Path, out: &Path, cameras: &CamerasFile, hold_out_every: usize) -> f64 {
    std::fs::create_dir_all(out).unwrap();
    let mesh = read_mesh(&scene.join("object.ply")).unwrap();
    let obox = BoxFile::read(&scene.join("box.json")).unwrap().to_box();
    let options = ExportOptions {
        target_faces: 20_000,
        hold_out_every,
        ..ExportOptions::default()
    };
    let report = write_assets(
        scene,
        out,
        cameras,
        &mesh,
        &obox,
        &options,
        &mut Quiet,
        (0.0, 1.0),
    )
    .map_err(|e: StageError| e.chain())
    .unwrap();
    assert!(report.faces <= 20_000);
    let scene_cameras = CamerasFile::read(&scene.join("cameras.json")).unwrap();
    scene_cameras.write(&out.join("cameras.json")).unwrap();
    std::fs::copy(scene.join("box.json"), out.join("box.json")).unwrap();
    let mut held_out = report.clone();
    if hold_out_every == 1 {
        // Nothing was baked from; score the frames the real run holds out.
        held_out.held_out_frames = (0..cameras.frames.len() as u64).step_by(6).collect();
    }
    std::fs::write(
        out.join("report.json"),
        serde_json::to_vec(&serde_json::json!({ "asset": held_out })).unwrap(),
    )
    .unwrap();
    let scores = autorecon_eval::score_texture(scene, out)
        .unwrap()
        .expect("held-out frames");
    assert_eq!(scores.frames, cameras.frames.len().div_ceil(6));
    scores.textured_psnr
}

#[test]
fn the_texture_matches_frames_it_was_not_baked_from() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    let spec = autorecon_synth::SceneSpec {
        seed: 11,
        frames: 24,
        video: false,
        ..Default::default()
    };
    autorecon_synth::generate(&spec, &scene).unwrap();
    let cameras = CamerasFile::read(&scene.join("cameras.json")).unwrap();

    let good = bake_and_score(&scene, &dir.path().join("good"), &cameras, 6);
    assert!(
        good >= PSNR_BAR,
        "textured PSNR {good:.2} dB, bar {PSNR_BAR}"
    );

    // The same result scored through cameras three pixels off: the texture lands shifted.
    let shifted_dir = dir.path().join("good");
    let mut shifted = cameras.clone();
    shifted.cx += 3.0;
    shifted.cy += 3.0;
    shifted.write(&shifted_dir.join("cameras.json")).unwrap();
    let shifted_psnr = autorecon_eval::score_texture(&scene, &shifted_dir)
        .unwrap()
        .unwrap()
        .textured_psnr;

    // Each frame's colours taken from the next frame's image.
    let mut wrong = cameras.clone();
    let files: Vec<String> = wrong.frames.iter().map(|f| f.file.clone()).collect();
    for (i, frame) in wrong.frames.iter_mut().enumerate() {
        frame.file = files[(i + 1) % files.len()].clone();
    }
    let wrong_psnr = bake_and_score(&scene, &dir.path().join("wrong"), &wrong, 6);

    // No frame to bake from: the texture is the mesh's fallback colour.
    let missing_psnr = bake_and_score(&scene, &dir.path().join("missing"), &cameras, 1);

    eprintln!(
        "textured PSNR at the held-out frames: {good:.2} dB; shifted 3 px {shifted_psnr:.2}, \
         wrong frames {wrong_psnr:.2}, no texture {missing_psnr:.2}"
    );
    for (what, psnr) in [
        ("shifted by 3 pixels", shifted_psnr),
        ("baked from the wrong frames", wrong_psnr),
        ("missing", missing_psnr),
    ] {
        assert!(
            psnr < PSNR_BAR,
            "a texture {what} scores {psnr:.2} dB, over the bar"
        );
    }
}

//! A generated scene's ground truth, handed in as a result, scores perfectly.

use autorecon_eval::score_result;
use autorecon_geometry::CamerasFile;
use autorecon_synth::{SceneSpec, generate};

#[test]
fn a_scene_scored_against_its_own_ground_truth_is_perfect() {
    let scene = tempfile::tempdir().unwrap();
    let spec = SceneSpec {
        seed: 5,
        frames: 8,
        width: 160,
        height: 120,
        video: false,
        supersample: 1,
        ..SceneSpec::default()
    };
    generate(&spec, scene.path()).unwrap();
    let scene = scene.path();

    let result = tempfile::tempdir().unwrap();
    let result = result.path();
    let cams = CamerasFile::read(&scene.join("cameras.json")).unwrap();
    cams.write(&result.join("cameras.json")).unwrap();
    std::fs::copy(scene.join("box.json"), result.join("box.json")).unwrap();
    std::fs::copy(scene.join("object.ply"), result.join("mesh.ply")).unwrap();
    let mut masks = 0;
    for f in &cams.frames {
        if let Some(m) = &f.mask {
            std::fs::create_dir_all(result.join(m).parent().unwrap()).unwrap();
            std::fs::copy(scene.join(m), result.join(m)).unwrap();
            masks += 1;
        }
    }
    assert_eq!(masks, 8);

    let sc = score_result(scene, result).unwrap();
    assert_eq!(sc.missing, vec!["mesh.glb", "points.ply"]);
    let p = sc.pose.unwrap();
    assert_eq!(p.frames_registered, p.frames_total);
    assert!(p.max_rotation_deg < 1e-6 && p.max_translation_pct < 1e-6);
    assert!((sc.box_iou.unwrap() - 1.0).abs() < 1e-6);
    assert_eq!((sc.mask_iou, sc.boundary_iou), (Some(1.0), Some(1.0)));
    assert!(sc.chamfer.unwrap().chamfer_l2_pct < 1e-9);
}

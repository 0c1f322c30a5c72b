//! The textured exports tried the way content tools meet them: the Khronos glTF-Validator
//! on `mesh.glb`, USD's validators on `mesh.usdz`, and Blender importing `mesh.glb` and
//! `mesh.obj` headless. The tools come from `scripts/setup.sh`; a missing one fails.

use std::path::Path;

use serde_json::Value;

const SETUP: &str = "run scripts/setup.sh, which installs the validators and Blender";

fn tools() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/tools")
}

/// `mesh.glb` passes the Khronos glTF-Validator with no error and no warning, `mesh.usdz`
/// every USD validator, and the exports hold at most the default 100,000 faces with a
/// texture (`texture`, beside `mesh.obj`) most of which the frames saw.
pub fn the_exports_are_valid(out: &Path, texture: &str) {
    let glb = std::process::Command::new("node")
        .arg(tools().join("gltf-validate.js"))
        .arg(out.join("mesh.glb"))
        .output()
        .unwrap_or_else(|e| panic!("cannot run node ({e}): {SETUP}"));
    assert!(
        glb.status.success(),
        "the glTF validator failed ({SETUP}): {}",
        String::from_utf8_lossy(&glb.stderr)
    );
    let report: Value = serde_json::from_slice(&glb.stdout).unwrap();
    assert_eq!(report["errors"], 0, "{report}");
    assert_eq!(report["warnings"], 0, "{report}");
    let usd = std::process::Command::new("python3")
        .arg(tools().join("usd-check.py"))
        .arg(out.join("mesh.usdz"))
        .output()
        .unwrap();
    assert!(
        usd.status.success(),
        "mesh.usdz fails USD's validators ({SETUP} if pxr is missing):\n{}{}",
        String::from_utf8_lossy(&usd.stdout),
        String::from_utf8_lossy(&usd.stderr)
    );
    assert!(out.join(texture).is_file(), "{texture} is missing");
    let report: Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let asset = if report["asset"].is_object() {
        &report["asset"]
    } else {
        &report["reconstruct"]["asset"]
    };
    let faces = asset["faces"].as_u64().unwrap();
    assert!(faces > 0 && faces <= 100_000, "{asset}");
    assert!(asset["texels_seen"].as_f64().unwrap() > 0.5, "{asset}");
    assert_eq!(asset["texture_width"], asset["texture_height"], "{asset}");
    assert_eq!(asset["texture_file"], texture, "{asset}");
}

/// What Blender made of `model` (see `tests/tools/blender-import.py`).
fn blender_import(model: &Path) -> Value {
    let output = std::process::Command::new("blender")
        .args(["-b", "--factory-startup", "--python"])
        .arg(tools().join("blender-import.py"))
        .arg("--")
        .arg(model)
        .output()
        .unwrap_or_else(|e| panic!("cannot run blender ({e}): {SETUP}"));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix("import-result "))
        .unwrap_or_else(|| {
            panic!(
                "blender printed no import result for {}:\n{stdout}\n{}",
                model.display(),
                String::from_utf8_lossy(&output.stderr)
            )
        });
    serde_json::from_str(line).unwrap()
}

/// Blender imports `mesh.glb` and `mesh.obj` of `out` as one textured, smoothly shaded
/// object whose bounding box, after the importers' turn from y-up to Blender's z-up, is
/// `box.json`'s (footprint centred on the origin, standing on z = 0) within 1 % of each side.
pub fn blender_opens_them_as_they_are(out: &Path, texture: &str) {
    let obox: Value =
        serde_json::from_slice(&std::fs::read(out.join("box.json")).unwrap()).unwrap();
    let half: Vec<f64> = (0..3)
        .map(|i| obox["half_extents"][i].as_f64().unwrap())
        .collect();
    let want_min = [-half[0], -half[1], 0.0];
    let want_max = [half[0], half[1], 2.0 * half[2]];
    for model in ["mesh.glb", "mesh.obj"] {
        let seen = blender_import(&out.join(model));
        assert_eq!(seen["objects"], 1, "{model}: {seen}");
        for axis in 0..3 {
            let side = 2.0 * half[axis];
            let (lo, hi) = (
                seen["min"][axis].as_f64().unwrap(),
                seen["max"][axis].as_f64().unwrap(),
            );
            assert!(
                (lo - want_min[axis]).abs() <= 0.01 * side
                    && (hi - want_max[axis]).abs() <= 0.01 * side,
                "{model}: axis {axis} spans {lo:.4}..{hi:.4}, box.json {:.4}..{:.4}: {seen}",
                want_min[axis],
                want_max[axis]
            );
        }
        assert!(
            seen["uv_maps"].as_u64().unwrap() >= 1,
            "{model}: no UV map: {seen}"
        );
        let images = seen["images"].as_array().unwrap();
        assert!(
            !images.is_empty(),
            "{model}: no material with an image texture: {seen}"
        );
        if model == "mesh.obj" {
            let name = images[0].as_str().unwrap();
            assert_eq!(name, texture, "{model}: {seen}");
        }
        let faces = seen["faces"].as_u64().unwrap();
        assert!(
            seen["custom_normals"] == true || seen["smooth_faces"].as_u64() == Some(faces),
            "{model}: flat shaded: {seen}"
        );
    }
}

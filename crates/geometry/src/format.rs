//! The capture and result files of `data/FORMAT.md`: `cameras.json` and `box.json`, checked
//! when read: finite numbers, rotations that are rotations, a camera that can form its image,
//! frame files that stay inside their folder, and sizes within documented maxima.

use std::io::Read;
use std::path::{Component, Path};

use serde::{Deserialize, Serialize};

use crate::camera::{Intrinsics, Pose};
use crate::obb::OrientedBox;

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not valid: {message}")]
    Invalid { path: String, message: String },
}

/// The largest JSON file read (64 MiB: `cameras.json` of [`MAX_FRAMES`] frames is under half
/// of it).
pub const MAX_JSON_BYTES: u64 = 64 << 20;
/// The most frames a `cameras.json` may list.
pub const MAX_FRAMES: usize = 100_000;
/// The longest image side a `cameras.json` may give.
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// How far a rotation's `RᵀR` may be from the identity (per entry).
const ROTATION_TOLERANCE: f64 = 1e-3;
/// The largest coordinate a pose, box or plane may hold: far past any capture, small enough
/// that squares and products stay finite.
const MAX_COORDINATE: f64 = 1e9;

/// `cameras.json`: one shared pinhole camera and a pose per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CamerasFile {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub frames: Vec<FrameEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    /// Image path relative to the folder holding the file.
    pub file: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    pub world_to_camera: [[f64; 4]; 4],
    /// Decoded frame number in the source video.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_index: Option<u64>,
}

impl CamerasFile {
    /// Every length multiplied by `s` (the world scaled about its origin): the poses'
    /// translations; rotations and intrinsics stay.
    pub fn scale(&mut self, s: f64) {
        for frame in &mut self.frames {
            for row in frame.world_to_camera.iter_mut().take(3) {
                row[3] *= s;
            }
        }
    }

    pub fn new(k: &Intrinsics, frames: Vec<FrameEntry>) -> Self {
        CamerasFile {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            frames,
        }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    pub fn poses(&self) -> Vec<Pose> {
        self.frames
            .iter()
            .map(|f| Pose::from_rows(&f.world_to_camera))
            .collect()
    }

    /// Reads and [validates](Self::validate) the file.
    pub fn read(path: &Path) -> Result<Self, FormatError> {
        let cameras: Self = read_json(path)?;
        cameras.validate().map_err(|message| FormatError::Invalid {
            path: path.display().to_string(),
            message,
        })?;
        Ok(cameras)
    }

    pub fn write(&self, path: &Path) -> Result<(), FormatError> {
        write_json(path, self)
    }

    /// Whether the camera can form its image and every frame has a rigid pose and a file
    /// inside the folder; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        for (name, side) in [("width", self.width), ("height", self.height)] {
            if side == 0 || side > MAX_IMAGE_SIDE {
                return Err(format!(
                    "{name} is {side}: it must be 1 to {MAX_IMAGE_SIDE} pixels"
                ));
            }
        }
        let longest = f64::from(self.width.max(self.height));
        for (name, f) in [("fx", self.fx), ("fy", self.fy)] {
            if !(f.is_finite() && f > 0.0 && f <= 1000.0 * longest) {
                return Err(format!(
                    "{name} is {f}: a focal length must be positive and at most 1000 image sides"
                ));
            }
        }
        for (name, c, side) in [("cx", self.cx, self.width), ("cy", self.cy, self.height)] {
            if !(c.is_finite() && (0.0..=f64::from(side)).contains(&c)) {
                return Err(format!(
                    "{name} is {c}: the principal point must lie inside the image (0 to {side})"
                ));
            }
        }
        if self.frames.is_empty() {
            return Err("frames is empty: a capture needs at least one frame".into());
        }
        if self.frames.len() > MAX_FRAMES {
            return Err(format!(
                "frames has {} entries, more than the {MAX_FRAMES} allowed",
                self.frames.len()
            ));
        }
        for (i, frame) in self.frames.iter().enumerate() {
            let at = |field: &str| format!("frames[{i}].{field}");
            check_relative_file(&frame.file).map_err(|why| format!("{}: {why}", at("file")))?;
            if let Some(mask) = &frame.mask {
                check_relative_file(mask).map_err(|why| format!("{}: {why}", at("mask")))?;
            }
            check_rigid(&frame.world_to_camera)
                .map_err(|why| format!("{}: {why}", at("world_to_camera")))?;
        }
        Ok(())
    }
}

/// Whether `name` is a plain relative path that stays inside the folder it is joined to: not
/// empty, not absolute, no `..`, `.` or prefix components, no backslashes or NUL.
pub fn check_relative_file(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("the name is empty".into());
    }
    if name.contains('\\') || name.contains('\0') {
        return Err(format!("{name:?} holds a backslash or NUL"));
    }
    let path = Path::new(name);
    for component in path.components() {
        match component {
            Component::Normal(_) => {}
            Component::ParentDir => {
                return Err(format!("{name:?} climbs out of its folder with .."));
            }
            Component::CurDir => return Err(format!("{name:?} holds a . component")),
            Component::RootDir | Component::Prefix(_) => {
                return Err(format!(
                    "{name:?} is absolute: it must be relative to its folder"
                ));
            }
        }
    }
    if name.ends_with('/') {
        return Err(format!("{name:?} names a folder"));
    }
    Ok(())
}

/// Whether a 4 x 4 row-major matrix is a rigid transform: finite, bounded translation, an
/// orthonormal rotation with determinant +1, last row `0 0 0 1`.
fn check_rigid(m: &[[f64; 4]; 4]) -> Result<(), String> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err("a value is not a finite number".into());
    }
    if m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("the last row is {:?}, not [0, 0, 0, 1]", m[3]));
    }
    if (0..3).any(|r| m[r][3].abs() > MAX_COORDINATE) {
        return Err(format!("the translation is beyond {MAX_COORDINATE:e}"));
    }
    let rotation = nalgebra::Matrix3::from_fn(|r, c| m[r][c]);
    check_rotation(&rotation)
}

/// Whether `r` is a rotation: `RᵀR = I` within [`ROTATION_TOLERANCE`] per entry and
/// determinant +1.
fn check_rotation(r: &nalgebra::Matrix3<f64>) -> Result<(), String> {
    if r.iter().any(|v| !v.is_finite()) {
        return Err("a rotation value is not a finite number".into());
    }
    let off = (r.transpose() * r - nalgebra::Matrix3::identity()).amax();
    if off > ROTATION_TOLERANCE {
        return Err(format!(
            "the rotation is not orthonormal (RᵀR is {off:.3e} from the identity)"
        ));
    }
    if r.determinant() < 0.0 {
        return Err("the rotation is a reflection (determinant -1)".into());
    }
    Ok(())
}

/// `box.json`: an oriented box and, optionally, the ground plane `a x + b y + c z + d = 0`
/// with unit normal pointing up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxFile {
    pub center: [f64; 3],
    /// World-from-box; columns are the box axes.
    pub rotation: [[f64; 3]; 3],
    pub half_extents: [f64; 3],
    pub corners: [[f64; 3]; 8],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_plane: Option<[f64; 4]>,
}

impl BoxFile {
    /// The box with every length multiplied by `s` (the world scaled about its origin).
    pub fn scaled(&self, s: f64) -> Self {
        let mut obb = self.to_box();
        obb.center *= s;
        obb.half_extents *= s;
        let plane = self.ground_plane.map(|[a, b, c, d]| [a, b, c, d * s]);
        BoxFile::from_box(&obb, plane)
    }

    pub fn from_box(obb: &OrientedBox, ground_plane: Option<[f64; 4]>) -> Self {
        let mut rotation = [[0.0; 3]; 3];
        for (r, row) in rotation.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = obb.rotation[(r, c)];
            }
        }
        BoxFile {
            center: obb.center.into(),
            rotation,
            half_extents: obb.half_extents.into(),
            corners: obb.corners().map(Into::into),
            ground_plane,
        }
    }

    pub fn to_box(&self) -> OrientedBox {
        OrientedBox {
            center: self.center.into(),
            rotation: nalgebra::Matrix3::from_fn(|r, c| self.rotation[r][c]),
            half_extents: self.half_extents.into(),
        }
    }

    /// Reads and [validates](Self::validate) the file.
    pub fn read(path: &Path) -> Result<Self, FormatError> {
        let file: Self = read_json(path)?;
        file.validate().map_err(|message| FormatError::Invalid {
            path: path.display().to_string(),
            message,
        })?;
        Ok(file)
    }

    pub fn write(&self, path: &Path) -> Result<(), FormatError> {
        write_json(path, self)
    }

    /// Whether the box is a box (finite bounded centre and corners, positive half extents, a
    /// rotation) and the plane, if any, has a finite unit normal; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let bounded = |v: f64| v.is_finite() && v.abs() <= MAX_COORDINATE;
        if !self.center.iter().copied().all(bounded) {
            return Err(format!("center {:?} is not a finite point", self.center));
        }
        if !self.corners.iter().flatten().copied().all(bounded) {
            return Err("corners hold a value that is not a finite coordinate".into());
        }
        if !self.half_extents.iter().all(|h| bounded(*h) && *h > 0.0) {
            return Err(format!(
                "half_extents {:?} must be positive and finite",
                self.half_extents
            ));
        }
        check_rotation(&nalgebra::Matrix3::from_fn(|r, c| self.rotation[r][c]))
            .map_err(|why| format!("rotation: {why}"))?;
        if let Some(plane) = self.ground_plane {
            let norm = (plane[0] * plane[0] + plane[1] * plane[1] + plane[2] * plane[2]).sqrt();
            if !plane.iter().copied().all(bounded) || (norm - 1.0).abs() > ROTATION_TOLERANCE {
                return Err(format!(
                    "ground_plane {plane:?} must be finite with a unit normal"
                ));
            }
        }
        Ok(())
    }
}

/// Reads a JSON file of at most [`MAX_JSON_BYTES`].
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FormatError> {
    let file = std::fs::File::open(path).map_err(|source| FormatError::Read {
        path: path.display().to_string(),
        source,
    })?;
    if file.metadata().is_ok_and(|m| m.len() > MAX_JSON_BYTES) {
        return Err(too_large(path));
    }
    parse_json(file, path)
}

fn too_large(path: &Path) -> FormatError {
    FormatError::Invalid {
        path: path.display().to_string(),
        message: format!("the file is larger than {} MiB", MAX_JSON_BYTES >> 20),
    }
}

/// Parses JSON read from `reader` (for `path`'s messages), refusing more than
/// [`MAX_JSON_BYTES`] before parsing any of it.
fn parse_json<T: serde::de::DeserializeOwned>(
    reader: impl std::io::Read,
    path: &Path,
) -> Result<T, FormatError> {
    let mut bytes = Vec::new();
    reader
        .take(MAX_JSON_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|source| FormatError::Read {
            path: path.display().to_string(),
            source,
        })?;
    if bytes.len() as u64 > MAX_JSON_BYTES {
        return Err(too_large(path));
    }
    serde_json::from_slice(&bytes).map_err(|e| FormatError::Invalid {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Writes pretty JSON through a temporary file, so readers never see half a file.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), FormatError> {
    let err = |source| FormatError::Write {
        path: path.display().to_string(),
        source,
    };
    let json = serde_json::to_vec_pretty(value).map_err(|e| err(std::io::Error::other(e)))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cameras() -> CamerasFile {
        let pose = [
            [1.0, 0.0, 0.0, 0.1],
            [0.0, 0.0, -1.0, 0.2],
            [0.0, 1.0, 0.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        CamerasFile {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
            frames: vec![FrameEntry {
                file: "images/000.png".into(),
                mask: Some("masks/000.png".into()),
                world_to_camera: pose,
                source_index: None,
            }],
        }
    }

    fn refused(edit: impl FnOnce(&mut CamerasFile)) -> String {
        let mut c = cameras();
        edit(&mut c);
        c.validate().expect_err("validated")
    }

    #[test]
    fn scaling_keeps_every_point_where_the_cameras_see_it() {
        use nalgebra::Vector3;
        let mut scaled = cameras();
        scaled.scale(2.5);
        let p = Vector3::new(0.3, -0.2, 0.4);
        let before = Pose::from_rows(&cameras().frames[0].world_to_camera).transform(&p);
        let after = Pose::from_rows(&scaled.frames[0].world_to_camera).transform(&(p * 2.5));
        assert!((after - before * 2.5).norm() < 1e-12);
        let obb =
            OrientedBox::axis_aligned(Vector3::new(1.0, 0.0, 0.0), Vector3::new(3.0, 1.0, 2.0));
        let file = BoxFile::from_box(&obb, Some([0.0, 0.0, 1.0, -0.5])).scaled(2.0);
        assert_eq!(file.half_extents, [2.0, 1.0, 2.0]);
        assert_eq!(file.center, [4.0, 1.0, 2.0]);
        assert_eq!(file.ground_plane, Some([0.0, 0.0, 1.0, -1.0]));
    }

    #[test]
    fn a_sound_capture_passes_and_each_broken_field_is_named() {
        cameras().validate().unwrap();
        assert!(refused(|c| c.width = 0).starts_with("width"));
        assert!(refused(|c| c.height = MAX_IMAGE_SIDE + 1).starts_with("height"));
        assert!(refused(|c| c.fx = 0.0).starts_with("fx"));
        assert!(refused(|c| c.fy = f64::NAN).starts_with("fy"));
        assert!(refused(|c| c.cx = -1.0).starts_with("cx"));
        assert!(refused(|c| c.cy = f64::INFINITY).starts_with("cy"));
        assert!(refused(|c| c.frames.clear()).starts_with("frames"));
        fn pose(c: &mut CamerasFile) -> &mut [[f64; 4]; 4] {
            &mut c.frames[0].world_to_camera
        }
        for broken in [
            refused(|c| pose(c)[0][0] = 1e308),
            refused(|c| *pose(c) = [[0.0; 4]; 4]),
            refused(|c| pose(c)[2][3] = f64::NAN),
            refused(|c| pose(c)[1][3] = 1e12),
            refused(|c| pose(c)[3] = [0.0, 0.0, 1.0, 1.0]),
            refused(|c| pose(c)[0][0] = -1.0),
        ] {
            assert!(broken.starts_with("frames[0].world_to_camera"), "{broken}");
        }
    }

    #[test]
    fn frame_files_must_stay_inside_their_folder() {
        for name in ["images/a.png", "a.png", "deep/er/a.png"] {
            check_relative_file(name).unwrap();
        }
        for name in [
            "",
            "/etc/passwd",
            "../x.png",
            "images/../../x.png",
            "./a.png",
            "a\\..\\b.png",
            "a\0b",
            "images/",
        ] {
            assert!(check_relative_file(name).is_err(), "{name:?} passed");
        }
        let message = refused(|c| c.frames[0].file = "../../../etc/passwd".into());
        assert!(message.starts_with("frames[0].file"), "{message}");
        let message = refused(|c| c.frames[0].mask = Some("/tmp/m.png".into()));
        assert!(message.starts_with("frames[0].mask"), "{message}");
    }

    #[test]
    fn a_box_must_be_a_box() {
        let obb = OrientedBox {
            center: nalgebra::Vector3::new(0.0, 0.0, 0.5),
            rotation: nalgebra::Matrix3::identity(),
            half_extents: nalgebra::Vector3::new(0.3, 0.2, 0.5),
        };
        let good = BoxFile::from_box(&obb, Some([0.0, 0.0, 1.0, 0.0]));
        good.validate().unwrap();
        let mut bad = good.clone();
        bad.half_extents[1] = 0.0;
        assert!(bad.validate().unwrap_err().starts_with("half_extents"));
        let mut bad = good.clone();
        bad.rotation[0][1] = 0.5;
        assert!(bad.validate().unwrap_err().starts_with("rotation"));
        let mut bad = good.clone();
        bad.ground_plane = Some([0.0, 0.0, 0.0, 0.0]);
        assert!(bad.validate().unwrap_err().starts_with("ground_plane"));
        let mut bad = good;
        bad.center[2] = f64::NAN;
        assert!(bad.validate().unwrap_err().starts_with("center"));
    }

    fn hostile_f64() -> impl proptest::strategy::Strategy<Value = f64> {
        proptest::prop_oneof![
            proptest::num::f64::ANY,
            proptest::strategy::Just(1e308),
            proptest::strategy::Just(0.0),
            -2.0f64..2.0,
        ]
    }

    proptest::proptest! {
        /// Any text: an error or a file, never a panic, and validation never panics on
        /// what parses.
        #[test]
        fn any_text_parses_or_fails_cleanly(text in ".{0,512}") {
            if let Ok(cameras) = parse_json::<CamerasFile>(text.as_bytes(), Path::new("cameras.json")) {
                let _ = cameras.validate();
            }
            if let Ok(file) = parse_json::<BoxFile>(text.as_bytes(), Path::new("box.json")) {
                let _ = file.validate();
            }
        }

        /// Well-formed files with hostile values: validation answers, and what it passes
        /// is finite with a rigid pose and relative frame names.
        #[test]
        fn hostile_values_are_judged_without_panicking(
            width in proptest::num::u32::ANY,
            height in 0u32..5000,
            k in proptest::array::uniform4(hostile_f64()),
            pose in proptest::array::uniform16(hostile_f64()),
            file in "[a-z./\\\\]{0,12}",
            extents in proptest::array::uniform3(hostile_f64()),
        ) {
            let mut rows = [[0.0; 4]; 4];
            for (i, v) in pose.iter().enumerate() {
                rows[i / 4][i % 4] = *v;
            }
            let cameras = CamerasFile {
                width,
                height,
                fx: k[0],
                fy: k[1],
                cx: k[2],
                cy: k[3],
                frames: vec![FrameEntry { file: file.clone(), mask: None, world_to_camera: rows, source_index: None }],
            };
            if cameras.validate().is_ok() {
                proptest::prop_assert!(k.iter().all(|v| v.is_finite()));
                proptest::prop_assert!(check_relative_file(&file).is_ok() && !file.contains(".."));
            }
            let file = BoxFile {
                center: [k[0], k[1], k[2]],
                rotation: [[rows[0][0], rows[0][1], rows[0][2]], [rows[1][0], rows[1][1], rows[1][2]], [rows[2][0], rows[2][1], rows[2][2]]],
                half_extents: extents,
                corners: [[0.0; 3]; 8],
                ground_plane: Some(pose[..4].try_into().unwrap()),
            };
            if file.validate().is_ok() {
                proptest::prop_assert!(extents.iter().all(|h| *h > 0.0 && h.is_finite()));
            }
        }
    }

    #[test]
    fn json_past_the_limit_is_refused_before_it_is_parsed() {
        let path = Path::new("cameras.json");
        let big = std::io::repeat(b' ').take(MAX_JSON_BYTES + 10);
        let err = parse_json::<CamerasFile>(big, path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("larger than 64 MiB"), "{err}");
        let err = parse_json::<CamerasFile>(&b"{}"[..], path)
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("cameras.json is not valid"), "{err}");
    }
}

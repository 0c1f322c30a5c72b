//! COLMAP's binary sparse model (`cameras.bin`, `images.bin`, `points3D.bin`), read and
//! written without COLMAP. Little endian throughout; layouts as in COLMAP 3.8
//! `src/base/reconstruction.cc`.

use std::collections::BTreeMap;
use std::io::{BufWriter, Read, Write};
use std::path::Path;

use autorecon_geometry::{Intrinsics, Pose};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::error::{SfmError, io_at};

/// COLMAP's marker for a 2D point without a 3D point.
pub const INVALID_POINT3D_ID: u64 = u64::MAX;

pub const SIMPLE_PINHOLE: i32 = 0;
pub const PINHOLE: i32 = 1;
pub const SIMPLE_RADIAL: i32 = 2;

/// (model id, name, number of parameters, number of leading focal/principal parameters).
const MODELS: &[(i32, &str, usize, usize)] = &[
    (0, "SIMPLE_PINHOLE", 3, 3),
    (1, "PINHOLE", 4, 4),
    (2, "SIMPLE_RADIAL", 4, 3),
    (3, "RADIAL", 5, 3),
    (4, "OPENCV", 8, 4),
    (5, "OPENCV_FISHEYE", 8, 4),
    (6, "FULL_OPENCV", 12, 4),
    (7, "FOV", 5, 4),
    (8, "SIMPLE_RADIAL_FISHEYE", 4, 3),
    (9, "RADIAL_FISHEYE", 5, 3),
    (10, "THIN_PRISM_FISHEYE", 12, 4),
];

fn model_info(model_id: i32) -> Option<(i32, &'static str, usize, usize)> {
    MODELS.iter().copied().find(|m| m.0 == model_id)
}

/// COLMAP's id for a camera model name such as "SIMPLE_RADIAL".
pub fn camera_model_id(name: &str) -> Option<i32> {
    MODELS.iter().find(|m| m.1 == name).map(|m| m.0)
}

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub id: u32,
    pub model_id: i32,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

impl Camera {
    pub fn pinhole(id: u32, k: &Intrinsics) -> Camera {
        Camera {
            id,
            model_id: PINHOLE,
            width: u64::from(k.width),
            height: u64::from(k.height),
            params: vec![k.fx, k.fy, k.cx, k.cy],
        }
    }

    pub fn model_name(&self) -> &'static str {
        model_info(self.model_id).map_or("UNKNOWN", |m| m.1)
    }

    /// The distortion parameters (everything after focal length and principal point).
    pub fn distortion(&self) -> &[f64] {
        let lead = model_info(self.model_id).map_or(self.params.len(), |m| m.3);
        &self.params[lead.min(self.params.len())..]
    }

    /// Whether the camera has a non-zero distortion parameter (or is a fisheye model).
    pub fn has_distortion(&self) -> bool {
        matches!(self.model_id, 5 | 8 | 9 | 10) || self.distortion().iter().any(|&d| d != 0.0)
    }

    /// Focal lengths and principal point, ignoring any distortion.
    pub fn intrinsics(&self) -> Intrinsics {
        let p = &self.params;
        let (fx, fy, cx, cy) = match model_info(self.model_id).map(|m| m.3) {
            Some(3) => (p[0], p[0], p[1], p[2]),
            _ => (p[0], p[1], p[2], p[3]),
        };
        Intrinsics {
            width: self.width as u32,
            height: self.height as u32,
            fx,
            fy,
            cx,
            cy,
        }
    }
}

/// One keypoint of an image and the 3D point it observes, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Pixel position; the centre of the top-left pixel is (0.5, 0.5).
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: u32,
    /// World-to-camera rotation as (w, x, y, z).
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Observation>,
}

impl Image {
    /// World-to-camera pose (COLMAP's convention is ours: OpenCV axes).
    pub fn pose(&self) -> Pose {
        let [w, x, y, z] = self.qvec;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
        Pose {
            rotation: q.to_rotation_matrix().into_inner(),
            translation: Vector3::from(self.tvec),
        }
    }

    pub fn set_pose(&mut self, pose: &Pose) {
        let rot = Rotation3::from_matrix(&pose.rotation);
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        let mut qvec = [q.w, q.i, q.j, q.k];
        if qvec[0] < 0.0 {
            qvec = qvec.map(|v| -v);
        }
        self.qvec = qvec;
        self.tvec = pose.translation.into();
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackElement {
    pub image_id: u32,
    pub point2d_idx: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub color: [u8; 3],
    /// Mean reprojection error over the track, pixels.
    pub error: f64,
    pub track: Vec<TrackElement>,
}

/// A sparse model. Maps keep everything in id order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Model {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    pub points: BTreeMap<u64, Point3D>,
}

impl Model {
    /// Mean reprojection error over all observations (COLMAP's figure), pixels.
    pub fn mean_reprojection_error(&self) -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for p in self.points.values() {
            sum += p.error * p.track.len() as f64;
            n += p.track.len();
        }
        if n == 0 { 0.0 } else { sum / n as f64 }
    }

    pub fn mean_track_length(&self) -> f64 {
        if self.points.is_empty() {
            return 0.0;
        }
        self.points.values().map(|p| p.track.len()).sum::<usize>() as f64 / self.points.len() as f64
    }

    /// Checks that tracks and observations refer to each other consistently.
    pub fn validate(&self) -> Result<(), SfmError> {
        for image in self.images.values() {
            if !self.cameras.contains_key(&image.camera_id) {
                return Err(SfmError::Model(format!(
                    "image {} uses missing camera {}",
                    image.id, image.camera_id
                )));
            }
        }
        for p in self.points.values() {
            for t in &p.track {
                let obs = self
                    .images
                    .get(&t.image_id)
                    .and_then(|im| im.points2d.get(t.point2d_idx as usize));
                match obs {
                    Some(o) if o.point3d_id == Some(p.id) => {}
                    _ => {
                        return Err(SfmError::Model(format!(
                            "point {} has a track element ({}, {}) that does not observe it",
                            p.id, t.image_id, t.point2d_idx
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    file: &'static str,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], SfmError> {
        if self.data.len() - self.pos < n {
            return Err(SfmError::Model(format!(
                "{} ends early at byte {}",
                self.file, self.pos
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, SfmError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, SfmError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn i32(&mut self) -> Result<i32, SfmError> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64, SfmError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64, SfmError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    /// A count that must fit in the rest of the file at `min_size` bytes per item.
    fn count(&mut self, min_size: usize) -> Result<usize, SfmError> {
        let n = self.u64()?;
        let left = (self.data.len() - self.pos) as u64;
        if min_size > 0 && n > left / min_size as u64 {
            return Err(SfmError::Model(format!(
                "{} claims {n} items at byte {} but has only {left} bytes left",
                self.file, self.pos
            )));
        }
        Ok(n as usize)
    }
    fn finish(&self) -> Result<(), SfmError> {
        if self.pos != self.data.len() {
            return Err(SfmError::Model(format!(
                "{} has {} trailing bytes",
                self.file,
                self.data.len() - self.pos
            )));
        }
        Ok(())
    }
}

fn read_file(dir: &Path, name: &str) -> Result<Vec<u8>, SfmError> {
    let path = dir.join(name);
    let mut data = Vec::new();
    std::fs::File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut data))
        .map_err(|e| io_at(&path, e))?;
    Ok(data)
}

pub fn read_cameras(data: &[u8]) -> Result<BTreeMap<u32, Camera>, SfmError> {
    let mut r = Reader {
        data,
        pos: 0,
        file: "cameras.bin",
    };
    let n = r.count(24)?;
    let mut cameras = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32()?;
        let model_id = r.i32()?;
        let width = r.u64()?;
        let height = r.u64()?;
        let (_, _, np, _) = model_info(model_id)
            .ok_or_else(|| SfmError::Model(format!("camera {id} has unknown model {model_id}")))?;
        let params = (0..np).map(|_| r.f64()).collect::<Result<Vec<_>, _>>()?;
        cameras.insert(
            id,
            Camera {
                id,
                model_id,
                width,
                height,
                params,
            },
        );
    }
    r.finish()?;
    Ok(cameras)
}

pub fn read_images(data: &[u8]) -> Result<BTreeMap<u32, Image>, SfmError> {
    let mut r = Reader {
        data,
        pos: 0,
        file: "images.bin",
    };
    let n = r.count(4 + 56 + 4 + 1 + 8)?;
    let mut images = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32()?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = r.f64()?;
        }
        let mut tvec = [0.0; 3];
        for t in &mut tvec {
            *t = r.f64()?;
        }
        let camera_id = r.u32()?;
        let mut name = Vec::new();
        loop {
            match r.u8()? {
                0 => break,
                c => name.push(c),
            }
        }
        let name = String::from_utf8(name)
            .map_err(|_| SfmError::Model(format!("image {id} has a name that is not UTF-8")))?;
        let np = r.count(24)?;
        let mut points2d = Vec::with_capacity(np);
        for _ in 0..np {
            let x = r.f64()?;
            let y = r.f64()?;
            let pid = r.u64()?;
            points2d.push(Observation {
                xy: [x, y],
                point3d_id: (pid != INVALID_POINT3D_ID).then_some(pid),
            });
        }
        images.insert(
            id,
            Image {
                id,
                qvec,
                tvec,
                camera_id,
                name,
                points2d,
            },
        );
    }
    r.finish()?;
    Ok(images)
}

pub fn read_points(data: &[u8]) -> Result<BTreeMap<u64, Point3D>, SfmError> {
    let mut r = Reader {
        data,
        pos: 0,
        file: "points3D.bin",
    };
    let n = r.count(8 + 24 + 3 + 8 + 8)?;
    let mut points = BTreeMap::new();
    for _ in 0..n {
        let id = r.u64()?;
        let xyz = [r.f64()?, r.f64()?, r.f64()?];
        let color = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let nt = r.count(8)?;
        let track = (0..nt)
            .map(|_| {
                Ok(TrackElement {
                    image_id: r.u32()?,
                    point2d_idx: r.u32()?,
                })
            })
            .collect::<Result<Vec<_>, SfmError>>()?;
        points.insert(
            id,
            Point3D {
                id,
                xyz,
                color,
                error,
                track,
            },
        );
    }
    r.finish()?;
    Ok(points)
}

/// Reads `cameras.bin`, `images.bin` and `points3D.bin` from `dir` and checks their
/// cross references.
pub fn read_model(dir: &Path) -> Result<Model, SfmError> {
    let model = Model {
        cameras: read_cameras(&read_file(dir, "cameras.bin")?)?,
        images: read_images(&read_file(dir, "images.bin")?)?,
        points: read_points(&read_file(dir, "points3D.bin")?)?,
    };
    model.validate()?;
    Ok(model)
}

pub fn encode_cameras(cameras: &BTreeMap<u32, Camera>) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((cameras.len() as u64).to_le_bytes());
    for c in cameras.values() {
        b.extend(c.id.to_le_bytes());
        b.extend(c.model_id.to_le_bytes());
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        for p in &c.params {
            b.extend(p.to_le_bytes());
        }
    }
    b
}

pub fn encode_images(images: &BTreeMap<u32, Image>) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((images.len() as u64).to_le_bytes());
    for im in images.values() {
        b.extend(im.id.to_le_bytes());
        for q in im.qvec {
            b.extend(q.to_le_bytes());
        }
        for t in im.tvec {
            b.extend(t.to_le_bytes());
        }
        b.extend(im.camera_id.to_le_bytes());
        b.extend(im.name.as_bytes());
        b.push(0);
        b.extend((im.points2d.len() as u64).to_le_bytes());
        for o in &im.points2d {
            b.extend(o.xy[0].to_le_bytes());
            b.extend(o.xy[1].to_le_bytes());
            b.extend(o.point3d_id.unwrap_or(INVALID_POINT3D_ID).to_le_bytes());
        }
    }
    b
}

pub fn encode_points(points: &BTreeMap<u64, Point3D>) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((points.len() as u64).to_le_bytes());
    for p in points.values() {
        b.extend(p.id.to_le_bytes());
        for x in p.xyz {
            b.extend(x.to_le_bytes());
        }
        b.extend(p.color);
        b.extend(p.error.to_le_bytes());
        b.extend((p.track.len() as u64).to_le_bytes());
        for t in &p.track {
            b.extend(t.image_id.to_le_bytes());
            b.extend(t.point2d_idx.to_le_bytes());
        }
    }
    b
}

/// Writes the model as COLMAP binary files into `dir` (created if missing).
pub fn write_model(dir: &Path, model: &Model) -> Result<(), SfmError> {
    if model.images.values().any(|im| im.name.contains('\0')) {
        return Err(SfmError::Model("an image name contains a NUL byte".into()));
    }
    std::fs::create_dir_all(dir).map_err(|e| io_at(dir, e))?;
    for (name, bytes) in [
        ("cameras.bin", encode_cameras(&model.cameras)),
        ("images.bin", encode_images(&model.images)),
        ("points3D.bin", encode_points(&model.points)),
    ] {
        let path = dir.join(name);
        let mut f = BufWriter::new(std::fs::File::create(&path).map_err(|e| io_at(&path, e))?);
        f.write_all(&bytes)
            .and_then(|_| f.flush())
            .map_err(|e| io_at(&path, e))?;
    }
    Ok(())
}

/// A rotation matrix as a COLMAP (w, x, y, z) quaternion.
pub fn rotation_to_qvec(r: &Matrix3<f64>) -> [f64; 4] {
    let mut im = Image {
        id: 0,
        qvec: [1.0, 0.0, 0.0, 0.0],
        tvec: [0.0; 3],
        camera_id: 0,
        name: String::new(),
        points2d: Vec::new(),
    };
    im.set_pose(&Pose {
        rotation: *r,
        translation: Vector3::zeros(),
    });
    im.qvec
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        /// Any bytes, or a count followed by any bytes: each reader gives an error or a
        /// model, never a panic or an allocation past what the data holds.
        #[test]
        fn colmap_readers_fail_cleanly_on_any_bytes(
            count in proptest::num::u64::ANY,
            bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..2048),
        ) {
            let mut counted = count.to_le_bytes().to_vec();
            counted.extend_from_slice(&bytes);
            for data in [&bytes[..], &counted[..]] {
                let _ = read_cameras(data);
                let _ = read_images(data);
                let _ = read_points(data);
            }
        }
    }

    pub(crate) fn tiny_model() -> Model {
        let mut model = Model::default();
        model.cameras.insert(
            1,
            Camera {
                id: 1,
                model_id: SIMPLE_RADIAL,
                width: 320,
                height: 240,
                params: vec![280.0, 160.0, 120.0, -0.01],
            },
        );
        let pose = Pose::look_at(
            &Vector3::new(3.0, 0.5, 2.0),
            &Vector3::zeros(),
            &Vector3::z(),
        );
        let mut a = Image {
            id: 1,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            camera_id: 1,
            name: "000.png".into(),
            points2d: vec![
                Observation {
                    xy: [10.5, 20.25],
                    point3d_id: Some(7),
                },
                Observation {
                    xy: [30.0, 40.0],
                    point3d_id: None,
                },
            ],
        };
        let b = Image {
            id: 3,
            name: "001.png".into(),
            points2d: vec![Observation {
                xy: [1.0, 2.0],
                point3d_id: Some(7),
            }],
            ..a.clone()
        };
        a.set_pose(&pose);
        model.images.insert(1, a);
        model.images.insert(3, b);
        model.points.insert(
            7,
            Point3D {
                id: 7,
                xyz: [0.1, -0.2, 0.3],
                color: [255, 128, 0],
                error: 0.42,
                track: vec![
                    TrackElement {
                        image_id: 1,
                        point2d_idx: 0,
                    },
                    TrackElement {
                        image_id: 3,
                        point2d_idx: 0,
                    },
                ],
            },
        );
        model
    }

    #[test]
    fn binary_model_round_trips() {
        let model = tiny_model();
        let dir = tempfile::tempdir().unwrap();
        write_model(dir.path(), &model).unwrap();
        let back = read_model(dir.path()).unwrap();
        assert_eq!(back, model);
        assert!(back.cameras[&1].has_distortion());
        assert_eq!(back.cameras[&1].model_name(), "SIMPLE_RADIAL");
        let k = back.cameras[&1].intrinsics();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (280.0, 280.0, 160.0, 120.0));
        assert!((back.mean_reprojection_error() - 0.42).abs() < 1e-12);
    }

    #[test]
    fn layout_matches_colmap_byte_for_byte() {
        let model = tiny_model();
        let cams = encode_cameras(&model.cameras);
        // count + id + model + width + height + 4 params
        assert_eq!(cams.len(), 8 + 4 + 4 + 8 + 8 + 32);
        assert_eq!(&cams[12..16], &SIMPLE_RADIAL.to_le_bytes());
        let images = encode_images(&model.images);
        let first = 8 + 4 + 56 + 4 + 8 + 8 + 2 * 24;
        assert_eq!(images[first - 8 - 2 * 24 - 1], 0, "NUL after the name");
        assert_eq!(&images[first - 8..first], &INVALID_POINT3D_ID.to_le_bytes());
        let points = encode_points(&model.points);
        assert_eq!(points.len(), 8 + 8 + 24 + 3 + 8 + 8 + 2 * 8);
    }

    #[test]
    fn pose_and_quaternion_agree() {
        let model = tiny_model();
        let im = &model.images[&1];
        let pose = im.pose();
        let expected = Pose::look_at(
            &Vector3::new(3.0, 0.5, 2.0),
            &Vector3::zeros(),
            &Vector3::z(),
        );
        assert!((pose.rotation - expected.rotation).norm() < 1e-12);
        assert!((pose.translation - expected.translation).norm() < 1e-12);
        assert!(im.qvec[0] >= 0.0);
        // Identity and a 180° turn.
        assert_eq!(rotation_to_qvec(&Matrix3::identity()), [1.0, 0.0, 0.0, 0.0]);
        let flip = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let q = rotation_to_qvec(&flip);
        assert!((q[1].abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn corrupt_models_are_rejected() {
        let model = tiny_model();
        let images = encode_images(&model.images);
        assert!(matches!(
            read_images(&images[..images.len() - 3]),
            Err(SfmError::Model(_))
        ));
        let mut huge = images.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(read_images(&huge), Err(SfmError::Model(_))));
        let mut extra = encode_points(&model.points);
        extra.push(1);
        assert!(matches!(read_points(&extra), Err(SfmError::Model(_))));
        let mut bad = model.clone();
        bad.points.get_mut(&7).unwrap().track[1].point2d_idx = 5;
        assert!(bad.validate().is_err());
        let mut cams = encode_cameras(&model.cameras);
        cams[12..16].copy_from_slice(&99i32.to_le_bytes());
        assert!(read_cameras(&cams).is_err());
    }
}

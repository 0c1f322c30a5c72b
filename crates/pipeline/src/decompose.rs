//! `decompose`: point features, NCut and post-processing on an sfm folder, then everything
//! moved into the object frame (DESIGN §4–5).
//!
//! The output folder holds, all in the object frame (origin at the centre of the tight
//! box's bottom face, +z along the ground normal, +x along the box's longest horizontal
//! side, the input's scale):
//!
//! - `images/` (hard links to the sfm folder's frames, copies where linking fails) and
//!   `cameras.json` (same frames, intrinsics and `source_index`, poses mapped);
//! - `points.ply`: every sfm point in the sfm file's order, colours kept, scalars
//!   `point_id`, `track_length`, `reprojection_error`, `label` (1 on the object, 0 not, so
//!   that `label > 0` is the object: the foreground, plus points inside the segmentation's
//!   region whose features side with the foreground, see `autorecon_decompose::object_points`,
//!   and the points there among them, `join_adjacent`) and `state` (0 filtered, 1 background, 2 foreground; the PLY writer stores it as a float);
//! - `box.json`: the tight box of the `label > 0` points before `join_adjacent` (what is scored), ground plane
//!   `[0, 0, 1, 0]`;
//! - `visibility.json`: the frames that observe each point of `points.ply`;
//! - `region.json`: the enlarged box NeuS models as foreground, same format;
//! - `ingest.json` and `sfm-report.json` (the sfm folder's report), when the sfm folder has
//!   them, and `report.json`.

use std::path::Path;
use std::time::Instant;

use autorecon_api::{ErrorCode, FeatureBackend};
use autorecon_decompose::{
    DecomposeError, DecomposeParams, LABEL_FILTERED, LABEL_FOREGROUND, Method, decompose_points,
    join_adjacent, object_frame, object_points, refit_box,
};
use autorecon_features::PointFeatures;
use autorecon_geometry::{BoxFile, CamerasFile, FrameEntry, OrientedBox, PointCloud, Sim3, ply};
use serde::{Deserialize, Serialize};

use crate::ingest::INGEST_FILE;
use autorecon_api::Stage;

use crate::features::{feature_error, point_features};
use crate::files::{
    REPORT_FILE, SFM_REPORT_FILE, link_or_copy, read_cameras, read_points, write_report,
};
use crate::visibility::{VISIBILITY_FILE, Visibility};
use crate::{Published, StageContext, StageError, StageOutput, StageProgress};

/// The tight box, in the object frame.
pub const BOX_FILE: &str = "box.json";
/// The enlarged NeuS region, in the object frame.
pub const REGION_FILE: &str = "region.json";

/// Seconds spent in one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepSeconds {
    pub step: String,
    pub seconds: f64,
}

/// `report.json` of the decompose folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecomposeReport {
    /// Feature backend that ran (`color`, `dinov2`).
    pub backend: String,
    /// Segmentation method (`ncut`).
    pub method: String,
    pub points_total: usize,
    pub points_filtered: usize,
    pub points_background: usize,
    pub points_foreground: usize,
    /// Points with `label` 1: the foreground plus filtered points inside the tight box.
    pub points_labelled_object: usize,
    /// Generalised eigenvalue of the NCut bipartition.
    pub ncut_eigenvalue: Option<f64>,
    /// Points the segmentation transformer called foreground, when it ran (also when NCut
    /// replaced its result: `method` then says so).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transformer_foreground: Option<usize>,
    /// True when no ground plane was found and the cameras' mean up was used instead.
    pub ground_fallback: bool,
    pub ground_inliers: usize,
    /// Half extents of the tight box (x ≥ y along the object frame's axes, z up).
    pub box_half_extents: [f64; 3],
    pub region_half_extents: [f64; 3],
    /// World (sfm frame) → object frame.
    pub object_frame: ObjectFrame,
    /// How `points.ply` encodes labels.
    pub labels: String,
    pub seconds: f64,
    pub timings: Vec<StepSeconds>,
}

/// A similarity `x ↦ scale * rotation * x + translation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectFrame {
    pub scale: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl From<&Sim3> for ObjectFrame {
    fn from(s: &Sim3) -> Self {
        let r = &s.rotation;
        Self {
            scale: s.scale,
            rotation: [
                [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
                [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
                [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            ],
            translation: [s.translation.x, s.translation.y, s.translation.z],
        }
    }
}

const LABELS_DOC: &str = "label: 1 object (foreground, or inside the region with features closer to the foreground's than to the background's, or within two median spacings of such points), 0 otherwise; state: 0 filtered, 1 background, 2 foreground";

fn internal(what: &str, err: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> StageError {
    StageError::internal(what, err)
}

fn decompose_error(err: DecomposeError) -> StageError {
    match err {
        DecomposeError::NoObject(_) | DecomposeError::NoPlane => StageError::Input {
            code: ErrorCode::NoObjectFound,
            message: format!(
                "{err}: film the object so that it fills a good part of the frames, from all sides"
            ),
        },
        DecomposeError::InvalidInput(m) => StageError::unexpected(format!("decompose: {m}")),
        DecomposeError::Transformer(e) => StageError::internal("decompose", e),
    }
}

fn scalar<'a>(cloud: &'a PointCloud, name: &str, path: &Path) -> Result<&'a [f64], StageError> {
    cloud
        .scalar(name)
        .ok_or_else(|| StageError::unexpected(format!("{} has no {name} scalar", path.display())))
}

/// Whether the sfm folder's points are finite and their ids distinct whole numbers: the cut
/// and the box fits are numerical solvers that must not see anything else.
fn check_points(cloud: &PointCloud, ids: &[f64], path: &Path) -> Result<(), StageError> {
    let invalid = |message: String| StageError::Input {
        code: ErrorCode::InvalidInput,
        message: format!("{} is not valid: {message}", path.display()),
    };
    if let Some(i) = cloud
        .positions
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite() && v.abs() < 1e9))
    {
        return Err(invalid(format!("point {i} is not a finite position")));
    }
    let mut seen = std::collections::HashSet::with_capacity(ids.len());
    for (i, &id) in ids.iter().enumerate() {
        if !(id >= 0.0 && id.fract() == 0.0 && id < 2f64.powi(53)) {
            return Err(invalid(format!(
                "point {i} has point_id {id}, not a whole number"
            )));
        }
        if !seen.insert(id as u64) {
            return Err(invalid(format!("point_id {id} appears more than once")));
        }
    }
    Ok(())
}

fn map_box(frame: &Sim3, b: &OrientedBox) -> OrientedBox {
    OrientedBox {
        center: frame.apply(&b.center),
        rotation: frame.rotation * b.rotation,
        half_extents: b.half_extents * frame.scale,
    }
}

/// The box in canonical form: axis 2 along +z, axis 0 the longer horizontal side.
fn canonical(b: &OrientedBox) -> OrientedBox {
    let mut cols = [
        b.rotation.column(0).into_owned(),
        b.rotation.column(1).into_owned(),
        b.rotation.column(2).into_owned(),
    ];
    let mut h = [b.half_extents.x, b.half_extents.y, b.half_extents.z];
    // The axis closest to +z is the vertical one.
    let up = (0..3)
        .max_by(|&i, &j| cols[i].z.abs().total_cmp(&cols[j].z.abs()))
        .unwrap_or(2);
    cols.swap(up, 2);
    h.swap(up, 2);
    if cols[2].z < 0.0 {
        cols[2] = -cols[2];
    }
    if h[1] > h[0] {
        cols.swap(0, 1);
        h.swap(0, 1);
    }
    if cols[0].x < 0.0 {
        cols[0] = -cols[0];
    }
    cols[1] = cols[2].cross(&cols[0]);
    OrientedBox {
        center: b.center,
        rotation: autorecon_geometry::Matrix3::from_columns(&cols),
        half_extents: autorecon_geometry::Vector3::new(h[0], h[1], h[2]),
    }
}

/// The service's `decompose` stage: reads the `features` folder (the sfm folder with the
/// point features), writes `dir`.
pub(crate) fn run(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let features_dir = ctx.stage_dir(Stage::Features);
    let (features, backend) =
        crate::features::read_features(&features_dir.join(crate::features::FEATURES_FILE))?;
    let segmenter = choose_segmenter(MethodChoice::Auto, &backend, features.dim(), ctx.models_dir)?;
    let method = match &segmenter {
        Some(model) => Method::Transformer(model),
        None => Method::Ncut,
    };
    let mut rescaled = crate::Rescaled {
        inner: progress,
        from: 0.6,
        to: 1.0,
    };
    let mut report = decompose_with_features(
        &features_dir,
        dir,
        &features,
        method,
        &DecomposeParams::default(),
        &mut rescaled,
    )?;
    report.backend = backend;
    write_report(dir, &report)?;
    tracing::info!(
        job_id = ctx.job_id,
        backend = %report.backend,
        method = %report.method,
        foreground = report.points_foreground,
        points = report.points_total,
        "decompose finished"
    );
    let publish = |name: &str| Published {
        name: name.into(),
        file: name.into(),
        content_type: crate::content_type_for(name).into(),
    };
    Ok(StageOutput {
        published: vec![
            publish("cameras.json"),
            publish("points.ply"),
            publish(BOX_FILE),
            publish(REGION_FILE),
        ],
    })
}

/// Which segmentation a decomposition runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MethodChoice {
    /// The transformer when a checkpoint for the feature backend is available, else NCut.
    #[default]
    Auto,
    Ncut,
    Transformer,
}

impl std::str::FromStr for MethodChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "ncut" => Ok(Self::Ncut),
            "transformer" => Ok(Self::Transformer),
            other => Err(format!(
                "unknown method {other:?}: expected auto, ncut or transformer"
            )),
        }
    }
}

/// What [`run_decompose`] runs with.
#[derive(Debug, Clone)]
pub struct DecomposeOptions {
    pub backend: FeatureBackend,
    pub method: MethodChoice,
    /// Where model weights live (`dinov2_vits14.safetensors`, `segmenter-<backend>.safetensors`).
    pub models_dir: std::path::PathBuf,
    pub params: DecomposeParams,
}

impl Default for DecomposeOptions {
    fn default() -> Self {
        Self {
            backend: FeatureBackend::Auto,
            method: MethodChoice::Auto,
            models_dir: std::path::PathBuf::from("models"),
            params: DecomposeParams::default(),
        }
    }
}

/// The segmentation transformer for features of `backend`: `models_dir/segmenter-<backend>.safetensors`
/// when present, else the checkpoint built into this binary (trained for `color`), if any.
pub fn segmenter_for(
    backend: &str,
    input_dim: usize,
    models_dir: &Path,
) -> Result<Option<autorecon_decompose::Segmenter>, StageError> {
    let path = models_dir.join(format!("segmenter-{backend}.safetensors"));
    let device = autorecon_segmenter::Device::Cpu;
    if path.is_file() {
        return autorecon_segmenter::Segmenter::load(&path, input_dim, &device)
            .map(Some)
            .map_err(|e| StageError::Input {
                code: ErrorCode::InvalidInput,
                message: format!(
                    "cannot use the segmenter checkpoint {}: {e}",
                    path.display()
                ),
            });
    }
    match crate::models::builtin_segmenter(backend) {
        Some(bytes) => autorecon_segmenter::Segmenter::from_bytes(bytes, input_dim, &device)
            .map(Some)
            .map_err(|e| internal("the built-in segmenter checkpoint", e)),
        None => Ok(None),
    }
}

/// The transformer `method` asks for (`None`: NCut); `Transformer` without a checkpoint for
/// `backend` is an input error.
pub fn choose_segmenter(
    method: MethodChoice,
    backend: &str,
    input_dim: usize,
    models_dir: &Path,
) -> Result<Option<autorecon_decompose::Segmenter>, StageError> {
    let segmenter = match method {
        MethodChoice::Ncut => None,
        MethodChoice::Auto | MethodChoice::Transformer => {
            segmenter_for(backend, input_dim, models_dir)?
        }
    };
    if method == MethodChoice::Transformer && segmenter.is_none() {
        return Err(StageError::Input {
            code: ErrorCode::InvalidInput,
            message: format!(
                "no segmentation transformer for {backend} features: put segmenter-{backend}.safetensors in {} (autorecon train-segmenter) or use the ncut method",
                models_dir.display()
            ),
        });
    }
    Ok(segmenter)
}

/// Runs the decompose stage on an sfm folder, writing the decompose folder `out_dir`.
pub fn run_decompose(
    sfm_dir: &Path,
    out_dir: &Path,
    options: &DecomposeOptions,
    progress: &mut dyn StageProgress,
) -> Result<DecomposeReport, StageError> {
    let started = Instant::now();
    let t = Instant::now();
    let backend = autorecon_dinov2::select_backend(options.backend, &options.models_dir)
        .map_err(feature_error)?;
    let features = point_features(sfm_dir, backend.as_ref(), progress)?;
    let features_s = t.elapsed().as_secs_f64();
    let segmenter = choose_segmenter(
        options.method,
        backend.name(),
        features.dim(),
        &options.models_dir,
    )?;
    let method = match &segmenter {
        Some(model) => Method::Transformer(model),
        None => Method::Ncut,
    };
    let mut report = decompose_with_features(
        sfm_dir,
        out_dir,
        &features,
        method,
        &options.params,
        progress,
    )?;
    report.backend = backend.name().into();
    report.timings.insert(
        0,
        StepSeconds {
            step: "features".into(),
            seconds: features_s,
        },
    );
    report.seconds = started.elapsed().as_secs_f64();
    write_report(out_dir, &report)?;
    Ok(report)
}

/// The decomposition from precomputed point features (progress 0.6–1); writes the
/// whole output folder, `report.json` included (its backend is the features').
pub fn decompose_with_features(
    sfm_dir: &Path,
    out_dir: &Path,
    features: &PointFeatures,
    method: Method<'_>,
    params: &DecomposeParams,
    progress: &mut dyn StageProgress,
) -> Result<DecomposeReport, StageError> {
    let started = Instant::now();
    let mut timings = Vec::new();
    let mut step = |name: &str, since: Instant| {
        timings.push(StepSeconds {
            step: name.into(),
            seconds: since.elapsed().as_secs_f64(),
        });
    };

    // Inputs, aligned with the features by point id.
    let t = Instant::now();
    let points_path = sfm_dir.join("points.ply");
    let cloud = read_points(&points_path)?;
    let ids = scalar(&cloud, "point_id", &points_path)?;
    let track = scalar(&cloud, "track_length", &points_path)?;
    let reproj = scalar(&cloud, "reprojection_error", &points_path)?;
    check_points(&cloud, ids, &points_path)?;
    let n = cloud.len();
    let dim = features.dim();
    let mut feats = vec![0.0f32; n * dim];
    let mut matched = 0usize;
    let ordered = ids.windows(2).all(|w| w[0] < w[1]);
    for (i, &id) in ids.iter().enumerate() {
        let row = if ordered && features.point_ids.get(i) == Some(&(id as u64)) {
            Some(features.row(i))
        } else {
            features.get(id as u64)
        };
        if let Some(row) = row {
            feats[i * dim..(i + 1) * dim].copy_from_slice(row);
            matched += 1;
        }
    }
    if matched != n || features.len() != n {
        return Err(StageError::unexpected(format!(
            "points.ply has {n} points, the sparse model {}, and {matched} ids match",
            features.len()
        )));
    }
    let track_len: Vec<u32> = track.iter().map(|&t| t.max(0.0) as u32).collect();
    let cams_path = sfm_dir.join("cameras.json");
    let cameras = read_cameras(&cams_path)?;
    let poses = cameras.poses();
    step("read", t);

    // Decomposition (0.6–0.9).
    let t = Instant::now();
    progress.report(0.6, &format!("decompose: {} on {n} points", method.name()));
    let (labels, d) = decompose_points(
        &cloud.positions,
        &track_len,
        reproj,
        &feats,
        features.heads,
        features.head_dim,
        &features.prototype,
        &poses,
        method,
        params,
    )
    .map_err(decompose_error)?;
    let object = object_points(
        &cloud.positions,
        &feats,
        features.heads,
        features.head_dim,
        &labels,
        &d,
    );
    let d = refit_box(&cloud.positions, &object, &d, &params.post);
    let object = join_adjacent(&cloud.positions, object, &d);
    step("decompose", t);
    if progress.should_stop() {
        return Err(StageError::Stopped);
    }
    progress.report(0.9, "decompose: writing the object frame");

    // Everything into the object frame.
    let t = Instant::now();
    let frame = object_frame(&d);
    std::fs::create_dir_all(out_dir.join("images"))?;
    let mut frames = Vec::with_capacity(cameras.frames.len());
    for f in &cameras.frames {
        let src = sfm_dir.join(&f.file);
        let dst = out_dir.join(&f.file);
        if let Some(parent) = dst.parent() {
            std::fs::create_dir_all(parent)?;
        }
        link_or_copy(&src, &dst)?;
        let pose = frame.apply_pose(&autorecon_geometry::Pose::from_rows(&f.world_to_camera));
        frames.push(FrameEntry {
            file: f.file.clone(),
            mask: None,
            world_to_camera: pose.to_rows(),
            source_index: f.source_index,
        });
    }
    CamerasFile::new(&cameras.intrinsics(), frames)
        .write(&out_dir.join("cameras.json"))
        .map_err(|e| internal("cannot write cameras.json", e))?;

    let positions: Vec<_> = cloud.positions.iter().map(|p| frame.apply(p)).collect();
    let tight = canonical(&map_box(&frame, &d.tight_box));
    let region = canonical(&map_box(&frame, &d.region));
    let mut out_cloud = PointCloud::new(positions);
    if let Some(c) = &cloud.colors {
        out_cloud = out_cloud.with_colors(c.clone());
    }
    let out_cloud = out_cloud
        .with_scalar("point_id", ids.to_vec())
        .with_scalar("track_length", track.to_vec())
        .with_scalar("reprojection_error", reproj.to_vec())
        .with_scalar(
            "label",
            object.iter().map(|&o| f64::from(u8::from(o))).collect(),
        )
        .with_scalar("state", labels.iter().map(|&l| f64::from(l)).collect());
    ply::write_points(&out_dir.join("points.ply"), &out_cloud, true)
        .map_err(|e| internal("cannot write points.ply", e))?;
    Visibility::from_model(&sfm_dir.join("sparse"), ids, &cameras)?
        .write(&out_dir.join(VISIBILITY_FILE))?;

    let ground = Some([0.0, 0.0, 1.0, 0.0]);
    BoxFile::from_box(&tight, ground)
        .write(&out_dir.join(BOX_FILE))
        .map_err(|e| internal("cannot write box.json", e))?;
    BoxFile::from_box(&region, ground)
        .write(&out_dir.join(REGION_FILE))
        .map_err(|e| internal("cannot write region.json", e))?;
    let ingest = sfm_dir.join(INGEST_FILE);
    if ingest.is_file() {
        std::fs::copy(&ingest, out_dir.join(INGEST_FILE))?;
    }
    let carried = sfm_dir.join(SFM_REPORT_FILE);
    let sfm_report = if carried.is_file() {
        carried
    } else {
        sfm_dir.join(REPORT_FILE)
    };
    if sfm_report.is_file() {
        std::fs::copy(&sfm_report, out_dir.join(SFM_REPORT_FILE))?;
    }
    step("write", t);

    let count = |v: u8| labels.iter().filter(|&&l| l == v).count();
    let report = DecomposeReport {
        backend: String::new(),
        method: d.method.into(),
        points_total: n,
        points_filtered: count(LABEL_FILTERED),
        points_background: count(autorecon_decompose::LABEL_BACKGROUND),
        points_foreground: count(LABEL_FOREGROUND),
        points_labelled_object: object.iter().filter(|&&o| o).count(),
        ncut_eigenvalue: d.ncut_eigenvalue,
        transformer_foreground: d.transformer_foreground,
        ground_fallback: d.ground_fallback,
        ground_inliers: d.ground_inliers,
        box_half_extents: tight.half_extents.into(),
        region_half_extents: region.half_extents.into(),
        object_frame: ObjectFrame::from(&frame),
        labels: LABELS_DOC.into(),
        seconds: started.elapsed().as_secs_f64(),
        timings,
    };
    write_report(out_dir, &report)?;
    progress.report(
        1.0,
        &format!(
            "decompose: {} of {n} points on the object",
            report.points_foreground
        ),
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use autorecon_geometry::Vector3;

    use super::*;

    #[test]
    fn points_must_be_finite_with_distinct_whole_ids() {
        let path = Path::new("sfm/points.ply");
        let cloud = |positions: Vec<Vector3<f64>>| PointCloud::new(positions);
        let two = vec![Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0)];
        check_points(&cloud(two.clone()), &[3.0, 7.0], path).unwrap();
        let message = |r: Result<(), StageError>| match r {
            Err(StageError::Input { code, message }) => {
                assert_eq!(code, ErrorCode::InvalidInput);
                message
            }
            other => panic!("{other:?}"),
        };
        let dup = message(check_points(&cloud(two.clone()), &[3.0, 3.0], path));
        assert!(
            dup.contains("sfm/points.ply") && dup.contains("more than once"),
            "{dup}"
        );
        let frac = message(check_points(&cloud(two.clone()), &[3.5, 4.0], path));
        assert!(frac.contains("whole number"), "{frac}");
        let mut far = two;
        far[1].y = f64::NAN;
        let nan = message(check_points(&cloud(far), &[1.0, 2.0], path));
        assert!(nan.contains("point 1"), "{nan}");
    }
}

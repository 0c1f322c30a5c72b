//! `reconstruct` and `extract`: NeuS in the object's region on a decompose folder (paper
//! §4.2), then a mask per frame and the object's mesh.
//!
//! The reconstruct folder holds everything of the decompose folder that later stages need
//! (`images/`, `cameras.json`, `box.json`, `region.json`, `points.ply`, `ingest.json`), the
//! trained weights `model.safetensors` with `model.json`, and `report.json`. The extract folder
//! carries the same files but the weights, and adds, in the same object frame:
//!
//! - `masks/NNN.png` for every frame (`NNN` its `source_index`), at the input's resolution:
//!   foreground opacity above 0.5; `cameras.json`'s frames name their mask;
//! - `mesh.ply` (binary, vertex colours and the SDF's normals): the SDF's zero level inside
//!   the region, largest connected component;
//! - `box.json`: the mesh's tight upright box; the decompose stage's is `coarse-box.json`;
//!
//! and, y-up on the box's footprint, the textured exports of [`crate::asset`].

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use autorecon_api::{ErrorCode, Preset};
use autorecon_geometry::knn::PointIndex;
use autorecon_geometry::{
    BoxFile, CamerasFile, OrientedBox, Plane, PointCloud, Pose, Vector3, ply, snap_to_plane,
    tight_upright_box_near,
};
use autorecon_neus::{
    Device, Domain, FieldConfig, FreeSegment, HashGridConfig, MaskRefinement, NeusError,
    PointPrior, Priors, RenderConfig, TrainConfig, Trainer, TrainingImage, View, extract_mesh,
    extract_mesh_with, load_model, render_opacity, render_opacity_with,
};
use autorecon_neus_gpu::SdfField;
use serde::{Deserialize, Serialize};

use crate::asset::{ALL_ASSET_FILES, AssetReport, ExportOptions, write_assets};
use crate::decompose::{BOX_FILE, REGION_FILE};
use crate::files::{
    DECOMPOSE_REPORT_FILE, REPORT_FILE, SFM_REPORT_FILE, link_or_copy, read_box, read_cameras,
    read_points, write_report,
};
use crate::ingest::INGEST_FILE;
use crate::visibility::Visibility;
use crate::{
    Compute, DeviceReport, Published, StageContext, StageError, StageOutput, StageProgress,
};
use autorecon_api::Stage;

pub const MODEL_FILE: &str = "model.safetensors";
pub const MESH_PLY: &str = "mesh.ply";
pub const MASKS_DIR: &str = "masks";
/// The decompose stage's box, beside the mesh's own `box.json`.
pub const COARSE_BOX_FILE: &str = "coarse-box.json";

/// Files of the decompose folder that travel on (and the coarse box, when the folder is a
/// reconstruct folder extracted before, whose `box.json` is then the mesh's).
/// Points of the SDF grid evaluated per dispatch on a GPU.
const SDF_BATCH: usize = 65_536;

const CARRIED: &[&str] = &[
    "cameras.json",
    "points.ply",
    BOX_FILE,
    COARSE_BOX_FILE,
    REGION_FILE,
    INGEST_FILE,
    SFM_REPORT_FILE,
    DECOMPOSE_REPORT_FILE,
];

#[derive(Debug, Clone)]
pub struct ReconstructOptions {
    pub preset: Preset,
    /// Overrides the preset's iteration count (tests, quick looks).
    pub iterations: Option<usize>,
    pub seed: u64,
    /// Training settings to use instead of the preset's (`iterations` and `seed` still
    /// apply).
    pub train_config: Option<TrainConfig>,
    /// Where checkpoints go while training; a checkpoint found there with the same settings
    /// is resumed.
    pub checkpoint_dir: Option<PathBuf>,
    /// Wall time between checkpoints.
    pub checkpoint_interval: Duration,
    /// How the textured models are made.
    pub export: ExportOptions,
    /// The device the worker opened, for the report.
    pub device: Option<DeviceReport>,
    /// Where the SDF grid for the mesh is evaluated.
    pub compute: Compute,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        Self {
            preset: Preset::default(),
            iterations: None,
            seed: 0,
            train_config: None,
            checkpoint_dir: None,
            checkpoint_interval: crate::DEFAULT_CHECKPOINT_INTERVAL,
            device: None,
            compute: Compute::Cpu,
            export: ExportOptions::default(),
        }
    }
}

impl ReconstructOptions {
    pub fn train_config(&self) -> TrainConfig {
        let mut config = self
            .train_config
            .clone()
            .unwrap_or_else(|| train_config(self.preset));
        if let Some(n) = self.iterations {
            config.iterations = n;
        }
        config.seed = self.seed;
        config
    }
}

/// The training settings of a preset.
pub fn train_config(preset: Preset) -> TrainConfig {
    let base = TrainConfig::default();
    match preset {
        // The surface starts inside the object and grows out: a free inv_s climbs past
        // 100 in a sixth of preview's steps and the surface stops short of the object's
        // top, so it is held under a cap that rises to 300 over 60 % of training.
        Preset::Preview => TrainConfig {
            field: field_at_finest_1024(17),
            inv_s_cap_start: 20.0,
            inv_s_cap_end: 300.0,
            inv_s_cap_ramp: 0.6,
            ..base
        },
        // Five times preview's rays, sized to stay inside 45 minutes on a 2-core CPU, with
        // preview's cap on inv_s (free, inv_s passes 10⁴ and the mesh keeps stray surface:
        // duck's chamfer 0.79 % against 0.56 % capped).
        Preset::Standard => TrainConfig {
            iterations: 5000,
            rays_per_batch: 1024,
            field: field_at_finest_1024(18),
            mesh_resolution: 256,
            inv_s_cap_start: 20.0,
            inv_s_cap_end: 300.0,
            inv_s_cap_ramp: 0.6,
            ..base
        },
        Preset::High => TrainConfig {
            iterations: 20000,
            rays_per_batch: 2048,
            render: RenderConfig {
                foreground_samples: 96,
                ..RenderConfig::default()
            },
            mesh_resolution: 384,
            ..base
        },
    }
}

/// The default field with a hash grid whose finest level is 1024 cells across, enough for
/// frames of a few hundred pixels, and a table of `2^log2_table_size` entries per level.
fn field_at_finest_1024(log2_table_size: u32) -> FieldConfig {
    FieldConfig {
        grid: HashGridConfig {
            log2_table_size,
            finest_resolution: 1024,
            ..HashGridConfig::default()
        },
        ..FieldConfig::default()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReconstructReport {
    pub preset: String,
    pub iterations: usize,
    pub resumed_from_step: usize,
    pub rays_per_batch: usize,
    pub frames: usize,
    pub foreground_priors: usize,
    pub ground_priors: usize,
    /// Lines of sight from `visibility.json` (used when the free-space term has a weight).
    #[serde(default)]
    pub free_space_segments: usize,
    pub final_psnr: f32,
    pub final_inv_s: f32,
    pub train_seconds: f64,
    /// The device the worker opened for the job (`AUTORECON_DEVICE`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<DeviceReport>,
    /// Where the training ran: `cpu` (the trainer's steps run on the CPU on every device).
    #[serde(default)]
    pub trained_on: String,
    /// Where the mesh's SDF grid was evaluated: `cpu` or `gpu`.
    #[serde(default)]
    pub sdf_grid_on: String,
    /// Where the masks' rays were rendered: `cpu` or `gpu`.
    #[serde(default)]
    pub masks_on: String,
    pub masks: usize,
    pub mesh_vertices: usize,
    pub mesh_faces: usize,
    pub extract_seconds: f64,
    /// The footprint orientations that fitted the mesh within [`BOX_YAW_TOLERANCE`] of the
    /// smallest area; `box.json` took the one nearest the coarse box's.
    #[serde(default)]
    pub box_yaw_candidates: Vec<BoxYawCandidate>,
    /// The exported, textured model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub asset: Option<AssetReport>,
}

/// One footprint orientation of the mesh's box, in `report.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BoxYawCandidate {
    /// The long side's angle from the object frame's +x, degrees in (−90, 90].
    pub yaw_deg: f64,
    /// Footprint area over the smallest one.
    pub area_ratio: f64,
    /// Whether `box.json` uses it.
    pub chosen: bool,
}

/// How much larger than the smallest footprint a box may be and still be chosen for being
/// nearer the coarse box's orientation. A trained mesh's hull differs from the object's at its
/// extremities by enough to move two near-equal footprints' areas apart by a few percent
/// (armadillo: 1.3 % apart on the true mesh, 3 % the other way on a preview mesh).
pub const BOX_YAW_TOLERANCE: f64 = 0.05;

fn internal(what: &str, err: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> StageError {
    StageError::internal(what, err)
}

fn neus_error(err: NeusError) -> StageError {
    match err {
        NeusError::Diverged(m) => StageError::Input {
            code: ErrorCode::ReconstructionDiverged,
            message: format!(
                "reconstruction diverged ({m}): the capture may be too short, blurred or poorly lit; film the object again from all sides"
            ),
        },
        NeusError::RegionNotSeen => StageError::Input {
            code: ErrorCode::NoObjectFound,
            message: "no frame sees the object's region: film the object so that it stays in view"
                .into(),
        },
        other => StageError::internal("reconstruct", other),
    }
}

/// Carries the decompose folder's files and frames into `out_dir` (no-op when they are the same).
fn carry(from: &Path, out_dir: &Path, cameras: &CamerasFile) -> Result<(), StageError> {
    if from == out_dir {
        return Ok(());
    }
    for name in CARRIED {
        let src = from.join(name);
        if src.is_file() {
            link_or_copy(&src, &out_dir.join(name))?;
        } else if *name == COARSE_BOX_FILE && out_dir.join(name).is_file() {
            // The box carried is the coarse one; an earlier extract's copy would stand for it.
            std::fs::remove_file(out_dir.join(name))?;
        }
    }
    for frame in &cameras.frames {
        let src = from.join(&frame.file);
        if !src.is_file() {
            return Err(StageError::Input {
                code: ErrorCode::InvalidInput,
                message: format!(
                    "frame {} listed in {} is not a file",
                    frame.file,
                    from.join("cameras.json").display()
                ),
            });
        }
        let dst = out_dir.join(&frame.file);
        if let Some(parent) = dst.parent() {
            std::fs::create_dir_all(parent)?;
        }
        link_or_copy(&src, &dst)?;
    }
    Ok(())
}

/// The foreground domain: the region's bounds in the object frame, floor raised to the ground.
fn domain_of(dir: &Path) -> Result<Domain, StageError> {
    let region = read_box(&dir.join(REGION_FILE))?;
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for c in &region.corners {
        let c = Vector3::from(*c);
        lo = lo.inf(&c);
        hi = hi.sup(&c);
    }
    // The object frame's ground is z = 0; below it is the background's.
    lo.z = lo.z.max(0.0);
    if !(hi - lo).iter().all(|v| *v > 0.0 && v.is_finite()) {
        return Err(StageError::Input {
            code: ErrorCode::NoObjectFound,
            message: "the object's region is empty".into(),
        });
    }
    Ok(Domain::from_bounds(lo, hi))
}

fn load_images(dir: &Path, cameras: &CamerasFile) -> Result<Vec<TrainingImage>, StageError> {
    let k = cameras.intrinsics();
    cameras
        .frames
        .iter()
        .map(|frame| {
            let path = dir.join(&frame.file);
            let img = image::open(&path)
                .map_err(|e| StageError::Input {
                    code: ErrorCode::InvalidInput,
                    message: format!("frame {} is not a readable image: {e}", path.display()),
                })?
                .to_rgb8();
            let intrinsics = k.scaled(img.width(), img.height());
            let rgb = img.as_raw().iter().map(|v| f32::from(*v) / 255.0).collect();
            Ok(TrainingImage {
                view: View {
                    intrinsics,
                    pose: autorecon_geometry::Pose::from_rows(&frame.world_to_camera),
                },
                width: img.width(),
                height: img.height(),
                rgb,
            })
        })
        .collect()
}

/// `μ + λσ` of each point's distances to its `k` nearest neighbours among `points`.
fn neighbour_thresholds(points: &[Vector3<f64>], k: usize, lambda: f64) -> Vec<f64> {
    if points.len() < 2 {
        return vec![0.0; points.len()];
    }
    let index = PointIndex::new(points);
    points
        .iter()
        .map(|p| {
            let d: Vec<f64> = index
                .k_nearest(p, k + 1)
                .into_iter()
                .map(|(_, d)| d)
                .filter(|d| *d > 0.0)
                .collect();
            if d.is_empty() {
                return 0.0;
            }
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64;
            mean + lambda * var.sqrt()
        })
        .collect()
}

/// The paper's point priors: object points inside the domain (eq. 6) and ground points under
/// and around it (eq. 5), with thresholds from their 8 nearest neighbours (λ = 1).
///
/// A ground point's `|sdf| ≥ θ` must not contradict the object points: the SDF there is at
/// most its distance `d` to the nearest object point, so θ is capped at `d / 2`, and a ground
/// point within that object point's own threshold τ (indistinguishable from the object's
/// surface, as at its base) is left out. Sparse ground has θ of a tenth of the object's height,
/// which would otherwise carve the bottom off the object.
fn priors_of(dir: &Path, domain: &Domain, cameras: &CamerasFile) -> Result<Priors, StageError> {
    let path = dir.join("points.ply");
    let cloud: PointCloud = read_points(&path)?;
    let labels = cloud
        .scalar("label")
        .ok_or_else(|| internal("points.ply", "no label scalar"))?;
    let box_file = read_box(&dir.join(BOX_FILE))?;
    let height = 2.0 * box_file.half_extents[2];
    let lo = domain.center - domain.half_extents;
    let hi = domain.center + domain.half_extents;
    let mut fg = Vec::new();
    let mut ground = Vec::new();
    for (p, label) in cloud.positions.iter().zip(labels) {
        let inside_xy = p.x >= lo.x && p.x <= hi.x && p.y >= lo.y && p.y <= hi.y;
        if *label > 0.0 {
            if inside_xy && p.z >= lo.z && p.z <= hi.z {
                fg.push(*p);
            }
        } else if inside_xy && p.z.abs() <= 0.02 * height {
            ground.push(*p);
        }
    }
    let free_space = match Visibility::read(dir)? {
        Some(visibility) => free_segments(&cloud, &visibility, cameras, domain),
        None => Vec::new(),
    };
    let fg_thresholds = neighbour_thresholds(&fg, 8, 1.0);
    let ground_thresholds = ground_clearances(&ground, &fg, &fg_thresholds);
    let to_prior = |p: &Vector3<f64>, t: f64| PointPrior {
        position: domain.to_normalized(p),
        threshold: (t / domain.scale) as f32,
    };
    Ok(Priors {
        foreground: fg
            .iter()
            .zip(fg_thresholds)
            .map(|(p, t)| to_prior(p, t))
            .collect(),
        ground: ground
            .iter()
            .zip(ground_thresholds)
            .filter_map(|(p, t)| t.map(|t| to_prior(p, t)))
            .collect(),
        free_space,
        object_box: Some(normalized_box(&box_file.to_box(), domain)),
    })
}

fn normalized_box(b: &OrientedBox, domain: &Domain) -> OrientedBox {
    OrientedBox {
        center: (b.center - domain.center) / domain.scale,
        rotation: b.rotation,
        half_extents: b.half_extents / domain.scale,
    }
}

/// Points seen by fewer frames, or reprojected worse (pixels), say nothing about free space.
const FREE_SPACE_MIN_TRACK: usize = 3;
const FREE_SPACE_MAX_ERROR: f64 = 2.0;
/// How far short of its point (normalised units) a line of sight stops.
const FREE_SPACE_STANDOFF: f32 = 0.05;

/// The lines of sight inside the domain from each frame to each point it observes, stopped
/// short of the point: whatever the point's label, nothing stands between a camera and a
/// point it sees.
fn free_segments(
    cloud: &PointCloud,
    visibility: &Visibility,
    cameras: &CamerasFile,
    domain: &Domain,
) -> Vec<FreeSegment> {
    let centers: Vec<[f32; 3]> = cameras
        .frames
        .iter()
        .map(|f| domain.to_normalized(&Pose::from_rows(&f.world_to_camera).center()))
        .collect();
    let errors = cloud.scalar("reprojection_error");
    let mut segments = Vec::new();
    for (i, (p, frames)) in cloud.positions.iter().zip(&visibility.frames).enumerate() {
        let error = errors.map_or(0.0, |e| e[i]);
        if frames.len() < FREE_SPACE_MIN_TRACK || error > FREE_SPACE_MAX_ERROR {
            continue;
        }
        let p = domain.to_normalized(p);
        for &f in frames {
            let Some(&c) = centers.get(f as usize) else {
                continue;
            };
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let length = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if length <= FREE_SPACE_STANDOFF {
                continue;
            }
            let d = d.map(|v| v / length);
            let Some((enter, leave)) = domain.intersect(c, d) else {
                continue;
            };
            let leave = leave.min(length - FREE_SPACE_STANDOFF);
            if leave > enter {
                let at = |t: f32| [c[0] + t * d[0], c[1] + t * d[1], c[2] + t * d[2]];
                segments.push(FreeSegment {
                    from: at(enter),
                    to: at(leave),
                });
            }
        }
    }
    segments
}

/// Each ground point's threshold θ (8 neighbours, λ = 1) capped at half its distance to the
/// nearest object point, or `None` where it lies within that object point's threshold.
fn ground_clearances(
    ground: &[Vector3<f64>],
    objects: &[Vector3<f64>],
    object_thresholds: &[f64],
) -> Vec<Option<f64>> {
    let thresholds = neighbour_thresholds(ground, 8, 1.0);
    if objects.is_empty() {
        return thresholds.into_iter().map(Some).collect();
    }
    let index = PointIndex::new(objects);
    ground
        .iter()
        .zip(thresholds)
        .map(|(p, theta)| {
            let (j, d) = index.nearest(p);
            (d > object_thresholds[j]).then_some(theta.min(d / 2.0))
        })
        .collect()
}

/// Trains the model on the decompose folder `input`, writing the reconstruct folder `out_dir`
/// (progress 0–1 of this stage).
pub fn run_train(
    input: &Path,
    out_dir: &Path,
    options: &ReconstructOptions,
    progress: &mut dyn StageProgress,
) -> Result<ReconstructReport, StageError> {
    let started = Instant::now();
    let cameras = read_cameras(&input.join("cameras.json"))?;
    std::fs::create_dir_all(out_dir)?;
    carry(input, out_dir, &cameras)?;
    let decompose_report = input.join(REPORT_FILE);
    if decompose_report.is_file() && !input.join(DECOMPOSE_REPORT_FILE).is_file() {
        link_or_copy(&decompose_report, &out_dir.join(DECOMPOSE_REPORT_FILE))?;
    }
    let domain = domain_of(input)?;
    let priors = priors_of(input, &domain, &cameras)?;
    progress.report(0.0, "reconstruct: loading frames");
    let images = load_images(input, &cameras)?;
    let config = options.train_config();
    let mut trainer = Trainer::new(images, domain, priors.clone(), config.clone(), &Device::Cpu)
        .map_err(neus_error)?;
    let checkpoint = options
        .checkpoint_dir
        .as_ref()
        .map(|d| d.join("reconstruct.safetensors"));
    let mut resumed_from = 0;
    if let Some(path) = &checkpoint
        && path.is_file()
    {
        match trainer.load_checkpoint(path) {
            Ok(resume) => {
                resumed_from = resume.step;
                tracing::info!(
                    step = resume.step,
                    moments_restored = resume.moments_restored,
                    "reconstruct resumed from its checkpoint"
                );
            }
            Err(err) => tracing::warn!(error = %err, "ignoring the checkpoint"),
        }
    }
    let mut last = None;
    let mut checkpointed_at = Instant::now();
    while !trainer.is_done() {
        if progress.should_stop() {
            return Err(StageError::Stopped);
        }
        let stats = trainer.train_step().map_err(neus_error)?;
        let step = stats.step;
        if step % 25 == 0 || step == config.iterations {
            progress.report(
                step as f64 / config.iterations as f64,
                &format!(
                    "reconstruct: step {step}/{}, psnr {:.1}, inv_s {:.0}",
                    config.iterations, stats.psnr, stats.inv_s
                ),
            );
        }
        if let Some(path) = &checkpoint
            && checkpointed_at.elapsed() >= options.checkpoint_interval
            && step < config.iterations
        {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            trainer.save_checkpoint(path).map_err(neus_error)?;
            let files = Trainer::checkpoint_files(path);
            progress.checkpoint(&files.each_ref().map(PathBuf::as_path))?;
            checkpointed_at = Instant::now();
        }
        last = Some(stats);
    }
    trainer.check_surface().map_err(neus_error)?;
    trainer
        .save_weights(&out_dir.join(MODEL_FILE))
        .map_err(neus_error)?;
    let last = last.unwrap_or_default();
    let report = ReconstructReport {
        preset: options.preset.as_str().into(),
        iterations: config.iterations,
        resumed_from_step: resumed_from,
        rays_per_batch: config.rays_per_batch,
        frames: cameras.frames.len(),
        foreground_priors: priors.foreground.len(),
        ground_priors: priors.ground.len(),
        free_space_segments: priors.free_space.len(),
        final_psnr: last.psnr,
        final_inv_s: last.inv_s,
        train_seconds: started.elapsed().as_secs_f64(),
        device: options.device.clone(),
        trained_on: "cpu".into(),
        sdf_grid_on: String::new(),
        masks_on: String::new(),
        masks: 0,
        mesh_vertices: 0,
        mesh_faces: 0,
        extract_seconds: 0.0,
        box_yaw_candidates: Vec::new(),
        asset: None,
    };
    write_report(out_dir, &report)?;
    if let Some(path) = &checkpoint {
        for file in Trainer::checkpoint_files(path) {
            let _ = std::fs::remove_file(file);
        }
    }
    Ok(report)
}

/// Masks and meshes from a reconstruct folder `input`, into `out_dir` (may be `input`), the
/// masks refined as the model's settings say unless `refinement` says otherwise, the mesh
/// from an SDF grid of the model's resolution unless `mesh_resolution` says otherwise
/// (evaluated on `compute`'s GPU when it has one), the exported models with at most
/// `target_faces` faces.
pub fn run_extract(
    input: &Path,
    out_dir: &Path,
    refinement: Option<MaskRefinement>,
    mesh_resolution: Option<usize>,
    export: &ExportOptions,
    compute: &Compute,
    progress: &mut dyn StageProgress,
) -> Result<ReconstructReport, StageError> {
    let started = Instant::now();
    let mut cameras = read_cameras(&input.join("cameras.json"))?;
    std::fs::create_dir_all(out_dir)?;
    carry(input, out_dir, &cameras)?;
    let mut report: ReconstructReport =
        serde_json::from_slice(&std::fs::read(input.join(REPORT_FILE))?)
            .map_err(|e| internal("report.json", e))?;
    let (model, occupancy, meta) =
        load_model(&input.join(MODEL_FILE), &Device::Cpu).map_err(neus_error)?;
    let ingest = crate::sfm::read_ingest(input).ok();
    let (mask_w, mask_h) = ingest
        .as_ref()
        .map_or((cameras.width, cameras.height), |i| {
            (i.source_width, i.source_height)
        });
    let k = cameras.intrinsics().scaled(mask_w, mask_h);
    let masks_dir = out_dir.join(MASKS_DIR);
    std::fs::create_dir_all(&masks_dir)?;
    let n = cameras.frames.len();
    let on_gpu = match compute.gpu() {
        Some(gpu) => Some((
            gpu,
            SdfField::new(gpu, &model.foreground).map_err(|e| internal("the sdf on the gpu", e))?,
        )),
        None => None,
    };
    let inv_s = model
        .foreground
        .inv_s()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| neus_error(e.into()))?[0];
    let opacity_samples = model.render.foreground_samples + 1;
    for (i, frame) in cameras.frames.iter_mut().enumerate() {
        if progress.should_stop() {
            return Err(StageError::Stopped);
        }
        let view = View {
            intrinsics: k,
            pose: autorecon_geometry::Pose::from_rows(&frame.world_to_camera),
        };
        let opacity = match &on_gpu {
            Some((gpu, field)) => render_opacity_with(&model, &occupancy, &view, 4, &mut |rays| {
                field
                    .opacity(
                        gpu,
                        &model.opacity_points(rays),
                        opacity_samples,
                        inv_s,
                        SDF_BATCH,
                    )
                    .map_err(candle_core::Error::wrap)
            }),
            None => render_opacity(&model, &occupancy, &view, 4),
        }
        .map_err(|e| neus_error(e.into()))?;
        let refinement = refinement.unwrap_or(meta.config.mask_refinement);
        let opacity = match guide_colours(input, &frame.file, mask_w, mask_h, &refinement) {
            Some(rgb) => refinement.apply(&opacity, &rgb, mask_w as usize, mask_h as usize),
            None => opacity,
        };
        let mask: Vec<bool> = opacity.iter().map(|&o| o > 0.5).collect();
        let index = frame.source_index.unwrap_or(i as u64);
        let name = format!("{MASKS_DIR}/{index:03}.png");
        let img = image::GrayImage::from_fn(mask_w, mask_h, |x, y| {
            image::Luma([if mask[(y * mask_w + x) as usize] {
                255
            } else {
                0
            }])
        });
        img.save_with_format(out_dir.join(&name), image::ImageFormat::Png)
            .map_err(|e| internal(&name, e))?;
        frame.mask = Some(name);
        progress.report(
            0.6 * (i + 1) as f64 / n as f64,
            &format!("extract: mask {}/{n}", i + 1),
        );
    }
    let cameras_path = out_dir.join("cameras.json");
    if cameras_path.exists() {
        std::fs::remove_file(&cameras_path)?;
    }
    cameras
        .write(&cameras_path)
        .map_err(|e| internal("cameras.json", e))?;
    progress.report(0.6, "extract: mesh");
    let resolution = mesh_resolution.unwrap_or(meta.config.mesh_resolution);
    let mesh = match &on_gpu {
        Some((gpu, field)) => extract_mesh_with(&model, resolution, |points| {
            field
                .values(gpu, points, SDF_BATCH)
                .map_err(candle_core::Error::wrap)
        }),
        None => extract_mesh(&model, resolution),
    }
    .map_err(|e| neus_error(e.into()))?;
    let ran_on = if on_gpu.is_some() { "gpu" } else { "cpu" };
    report.sdf_grid_on = ran_on.into();
    report.masks_on = ran_on.into();
    if mesh.faces.is_empty() {
        return Err(neus_error(NeusError::Diverged("the mesh is empty".into())));
    }
    report.box_yaw_candidates = write_mesh_box(out_dir, &mesh)?;
    ply::write_mesh(&out_dir.join(MESH_PLY), &mesh, true).map_err(|e| internal(MESH_PLY, e))?;
    let obox = read_box(&out_dir.join(BOX_FILE))?.to_box();
    report.asset = Some(write_assets(
        input,
        out_dir,
        &cameras,
        &mesh,
        &obox,
        export,
        progress,
        (0.7, 1.0),
    )?);
    report.masks = n;
    report.mesh_vertices = mesh.vertices.len();
    report.mesh_faces = mesh.faces.len();
    report.extract_seconds = started.elapsed().as_secs_f64();
    write_report(out_dir, &report)?;
    progress.report(1.0, "extract: done");
    Ok(report)
}

/// The colours in `[0, 1]` of frame `file` of `dir` at `width × height`, the guide of its
/// mask's refinement; None when the refinement is off or the frame cannot be read (its mask
/// is then left as rendered).
fn guide_colours(
    dir: &Path,
    file: &str,
    width: u32,
    height: u32,
    refinement: &MaskRefinement,
) -> Option<Vec<f32>> {
    if refinement.radius == 0 {
        return None;
    }
    let path = dir.join(file);
    let image = match image::open(&path) {
        Ok(image) => image.to_rgb8(),
        Err(error) => {
            tracing::warn!(frame = %path.display(), %error, "mask left unrefined: cannot read its frame");
            return None;
        }
    };
    let image = if image.dimensions() == (width, height) {
        image
    } else {
        image::imageops::resize(&image, width, height, image::imageops::FilterType::Triangle)
    };
    Some(
        image
            .into_raw()
            .into_iter()
            .map(|v| f32::from(v) / 255.0)
            .collect(),
    )
}

/// Both: `autorecon reconstruct DECOMPOSE_DIR --out DIR`. On failure the outputs written so
/// far (weights, masks, meshes, report) are removed; checkpoints stay for a rerun.
pub fn run_reconstruct(
    input: &Path,
    out_dir: &Path,
    options: &ReconstructOptions,
    progress: &mut dyn StageProgress,
) -> Result<ReconstructReport, StageError> {
    let result = run_train(input, out_dir, options, progress).and_then(|_| {
        run_extract(
            out_dir,
            out_dir,
            None,
            None,
            &options.export,
            &options.compute,
            progress,
        )
    });
    if result.is_err() {
        for name in [MODEL_FILE, "model.json", MESH_PLY, REPORT_FILE]
            .iter()
            .chain(ALL_ASSET_FILES)
        {
            let _ = std::fs::remove_file(out_dir.join(name));
        }
        let _ = std::fs::remove_dir_all(out_dir.join(MASKS_DIR));
    }
    result
}

/// The service's `reconstruct` stage: trains on the `decompose` folder. Checkpoints go to
/// `<work dir>/checkpoints/`, outside the stage folder, so that a run cut short resumes.
pub(crate) fn run_train_stage(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let options = ReconstructOptions {
        preset: ctx.options.preset,
        iterations: ctx.options.iterations.map(|n| n as usize),
        checkpoint_dir: Some(ctx.checkpoint_dir()),
        checkpoint_interval: ctx.checkpoint_interval,
        device: Some(ctx.device.clone()),
        ..ReconstructOptions::default()
    };
    let report = run_train(&ctx.stage_dir(Stage::Decompose), dir, &options, progress)?;
    tracing::info!(
        job_id = ctx.job_id,
        preset = %report.preset,
        iterations = report.iterations,
        resumed_from_step = report.resumed_from_step,
        psnr = report.final_psnr,
        seconds = report.train_seconds,
        "reconstruct finished"
    );
    Ok(StageOutput::default())
}

/// The device the worker opened, opened again in this stage's process; the CPU, with a
/// warning, when it cannot be (the stage's results do not depend on it).
fn stage_compute(device: &DeviceReport) -> Compute {
    if device.device != "gpu" {
        return Compute::Cpu;
    }
    match Compute::select(device.requested) {
        Ok(compute) => compute,
        Err(err) => {
            tracing::warn!(error = %err, "the worker's gpu does not open in the stage: using the cpu");
            Compute::Cpu
        }
    }
}

/// The service's `extract` stage: masks and meshes from the `reconstruct` folder.
pub(crate) fn run_extract_stage(
    ctx: &StageContext<'_>,
    dir: &Path,
    progress: &mut dyn StageProgress,
) -> Result<StageOutput, StageError> {
    let export = ExportOptions {
        hold_out_every: ctx.hold_out_every,
        ..ExportOptions::for_job(ctx.options)?
    };
    let compute = stage_compute(ctx.device);
    let report = run_extract(
        &ctx.stage_dir(Stage::Reconstruct),
        dir,
        None,
        None,
        &export,
        &compute,
        progress,
    )?;
    let cameras = read_cameras(&dir.join("cameras.json"))?;
    let publish = |name: &str| Published {
        name: name.into(),
        file: name.into(),
        content_type: crate::content_type_for(name).into(),
    };
    let mut published: Vec<Published> = cameras
        .frames
        .iter()
        .filter_map(|f| f.mask.as_deref())
        .map(publish)
        .collect();
    published.push(publish(MESH_PLY));
    published.extend(export.files().iter().map(|name| publish(name)));
    if dir.join(crate::asset::PREVIEW_FILE).is_file() {
        published.push(publish(crate::asset::PREVIEW_FILE));
    }
    tracing::info!(
        job_id = ctx.job_id,
        masks = report.masks,
        faces = report.mesh_faces,
        seconds = report.extract_seconds,
        "extract finished"
    );
    Ok(StageOutput { published })
}

/// `box.json` becomes the tight upright box of the mesh (FORMAT.md's definition, on the
/// ground `z = 0`), a better estimate than the coarse box from the sparse cloud, which is
/// kept as `coarse-box.json`. Where footprints of several orientations fit the mesh almost
/// equally well, the one nearest the coarse box's orientation wins, so that a nearly square
/// object does not turn by a quarter between the two boxes.
fn write_mesh_box(
    out_dir: &Path,
    mesh: &autorecon_geometry::TriMesh,
) -> Result<Vec<BoxYawCandidate>, StageError> {
    let ground = Plane::from_coefficients([0.0, 0.0, 1.0, 0.0]).expect("z = 0 is a plane");
    let box_path = out_dir.join(BOX_FILE);
    let coarse_path = out_dir.join(COARSE_BOX_FILE);
    let coarse_file = if coarse_path.exists() {
        &coarse_path
    } else {
        &box_path
    };
    let coarse = read_box(coarse_file)?.to_box();
    let (fitted, candidates) =
        tight_upright_box_near(&mesh.vertices, &ground, &coarse, BOX_YAW_TOLERANCE);
    let fitted = snap_to_plane(&fitted, &ground);
    let chosen_yaw = fitted.rotation[(1, 0)]
        .atan2(fitted.rotation[(0, 0)])
        .to_degrees();
    let candidates = candidates
        .into_iter()
        .map(|c| BoxYawCandidate {
            yaw_deg: (c.yaw_deg * 1e3).round() / 1e3,
            area_ratio: (c.area_ratio * 1e5).round() / 1e5,
            chosen: (c.yaw_deg - chosen_yaw).abs() < 1e-6,
        })
        .collect();
    if !coarse_path.exists() {
        std::fs::rename(&box_path, &coarse_path)?;
    } else if box_path.exists() {
        std::fs::remove_file(&box_path)?;
    }
    BoxFile::from_box(&fitted, Some(ground.coefficients()))
        .write(&box_path)
        .map_err(|e| internal(BOX_FILE, e))?;
    Ok(candidates)
}

#[cfg(test)]
mod tests {
    use autorecon_geometry::FrameEntry;

    use super::*;

    #[test]
    fn extracting_an_extracted_folder_again_keeps_its_coarse_box() {
        let dir = tempfile::tempdir().unwrap();
        let (from, out) = (dir.path().join("reconstruct"), dir.path().join("again"));
        std::fs::create_dir_all(from.join("images")).unwrap();
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(from.join("images/000.png"), b"frame").unwrap();
        std::fs::write(from.join(BOX_FILE), b"mesh box").unwrap();
        std::fs::write(from.join(COARSE_BOX_FILE), b"coarse box").unwrap();
        let cameras = CamerasFile {
            width: 4,
            height: 4,
            fx: 1.0,
            fy: 1.0,
            cx: 2.0,
            cy: 2.0,
            frames: vec![FrameEntry {
                file: "images/000.png".into(),
                mask: None,
                world_to_camera: [[0.0; 4]; 4],
                source_index: None,
            }],
        };
        carry(&from, &out, &cameras).unwrap();
        assert_eq!(
            std::fs::read(out.join(COARSE_BOX_FILE)).unwrap(),
            b"coarse box"
        );
        assert_eq!(std::fs::read(out.join("images/000.png")).unwrap(), b"frame");
        // From a folder trained but never extracted, its box is the coarse one: a coarse box
        // left in `out` by an earlier run must not stand in for it.
        std::fs::remove_file(from.join(COARSE_BOX_FILE)).unwrap();
        carry(&from, &out, &cameras).unwrap();
        assert!(!out.join(COARSE_BOX_FILE).exists());
        assert_eq!(std::fs::read(out.join(BOX_FILE)).unwrap(), b"mesh box");
    }

    #[test]
    fn ground_next_to_the_object_asks_for_no_more_clearance_than_it_has() {
        // A 10 × 10 ground grid of spacing 0.1 on z = 0 and one object point above (0, 0).
        let ground: Vec<Vector3<f64>> = (0..100)
            .map(|i| Vector3::new((i % 10) as f64 * 0.1, (i / 10) as f64 * 0.1, 0.0))
            .collect();
        let object = [Vector3::new(0.0, 0.0, 0.05)];
        let free = neighbour_thresholds(&ground, 8, 1.0);
        let capped = ground_clearances(&ground, &object, &[0.06]);
        assert!(capped[0].is_none(), "the point under the object is dropped");
        for (i, (c, f)) in capped.iter().zip(&free).enumerate().skip(1) {
            let d = (ground[i] - object[0]).norm();
            let c = c.expect("points beyond the object's threshold are kept");
            assert!(
                c <= d / 2.0 + 1e-12 && c <= *f + 1e-12,
                "point {i}: {c} vs {d}, {f}"
            );
        }
        let far = capped[99].unwrap();
        assert!(
            (far - free[99]).abs() < 1e-12,
            "far points keep their threshold"
        );
    }

    #[test]
    fn lines_of_sight_stay_in_the_domain_and_stop_short_of_their_point() {
        let domain =
            Domain::from_bounds(Vector3::new(-1.0, -1.0, 0.0), Vector3::new(1.0, 1.0, 2.0));
        let eye = Vector3::new(0.0, -5.0, 1.0);
        let pose = Pose::look_at(&eye, &Vector3::new(0.0, 0.0, 1.0), &Vector3::z());
        let k = autorecon_geometry::Intrinsics {
            width: 100,
            height: 100,
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 50.0,
        };
        let frame = |file: &str| FrameEntry {
            file: file.into(),
            mask: None,
            world_to_camera: pose.to_rows(),
            source_index: None,
        };
        let cameras = CamerasFile::new(&k, vec![frame("a.png"), frame("b.png"), frame("c.png")]);
        let points = vec![
            Vector3::new(0.0, 0.5, 1.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 9.0, 1.0),
        ];
        let cloud = PointCloud::new(points).with_scalar("reprojection_error", vec![0.5, 0.5, 9.0]);
        let visibility = Visibility {
            frames: vec![vec![0, 1, 2], vec![0, 1], vec![0, 1, 2]],
        };
        let segments = free_segments(&cloud, &visibility, &cameras, &domain);
        assert_eq!(segments.len(), 3, "one point, seen three times, qualifies");
        let end = domain.to_normalized(&Vector3::new(0.0, 0.5, 1.0));
        for s in &segments {
            assert!(
                (s.from[1] - -1.0).abs() < 1e-5,
                "enters at the domain's face: {s:?}"
            );
            assert!(
                (end[1] - s.to[1] - FREE_SPACE_STANDOFF).abs() < 1e-5,
                "{s:?}"
            );
            assert!(s.from[0].abs() < 1e-5 && s.to[2].abs() < 1e-5);
        }
    }
}

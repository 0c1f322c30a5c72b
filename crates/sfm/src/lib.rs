//! The SfM stage on COLMAP 3.8 (CPU): feature extraction, matching (exhaustive for short
//! clips, sequential plus wrap-around pairs for long ones), incremental mapping, and
//! undistortion to a pinhole model; or, with known poses, triangulation only.
//!
//! Blocking. Every COLMAP call runs in its own process group under a time limit, with its
//! output in `logs/<command>.log`, and is killed (with its group) on timeout or cancel.
//!
//! The stage folder written by [`run_sfm`] (DESIGN.md section 5):
//! `images/NNN.png`, `cameras.json`, `points.ply`, `sparse/` (COLMAP binary, pinhole) and
//! `report.json`, plus `logs/`.

mod db;
mod error;
pub mod model;
mod parse;
pub mod ply;
mod process;

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use autorecon_geometry::{CamerasFile, FrameEntry, Intrinsics, Pose};
use serde::{Deserialize, Serialize};

pub use error::SfmError;
pub use model::{
    Camera, Image, Model, Observation, Point3D, TrackElement, read_model, write_model,
};
pub use parse::{StepKind, pairs_file, parse_progress, wraparound_pairs};

use error::io_at;
use process::{Step, run_step};

/// Fewer frames than this cannot make a model.
pub const MIN_FRAMES: usize = 3;
/// Sequential matching window for long clips (also the wrap-around depth).
pub const SEQUENTIAL_OVERLAP: usize = 10;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SfmOptions {
    /// SIFT features per image.
    pub max_features: u32,
    /// Up to this many frames match exhaustively; above, sequentially plus wrap-around pairs.
    pub exhaustive_below: usize,
    /// Limit for each COLMAP call.
    #[serde(with = "secs")]
    pub timeout: Duration,
    /// COLMAP camera model for the single shared camera (ignored with known poses).
    pub camera_model: String,
    /// Fewer registered frames than this fraction of all frames fails the stage.
    pub min_registered_fraction: f64,
    /// Threads per COLMAP call; None lets COLMAP use every core.
    pub threads: Option<usize>,
    /// Keep `work/` (database, raw models) after success, for debugging.
    pub keep_work: bool,
}

impl Default for SfmOptions {
    fn default() -> Self {
        Self {
            max_features: 4096,
            exhaustive_below: 32,
            timeout: Duration::from_secs(3600),
            camera_model: "SIMPLE_RADIAL".into(),
            min_registered_fraction: 0.5,
            threads: None,
            keep_work: false,
        }
    }
}

mod secs {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::Duration;
    pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let v = f64::deserialize(d)?;
        Duration::try_from_secs_f64(v).map_err(serde::de::Error::custom)
    }
}

/// Progress sink and cancel flag for [`run_sfm`]. `report` gets an overall fraction in
/// 0..=1 (extraction 0–0.2, matching 0.2–0.6, mapping 0.6–0.95, undistortion 0.95–1).
pub trait SfmProgress {
    fn report(&mut self, fraction: f64, message: &str);
    fn should_stop(&self) -> bool;
}

/// Progress that goes nowhere and never stops.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl SfmProgress for NoProgress {
    fn report(&mut self, _fraction: f64, _message: &str) {}
    fn should_stop(&self) -> bool {
        false
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTiming {
    pub step: String,
    pub seconds: f64,
}

/// `report.json` of the stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SfmReport {
    pub frames_total: usize,
    pub frames_registered: usize,
    /// File names of frames that are not in the model.
    pub unregistered: Vec<String>,
    pub points: usize,
    /// Mean over all observations, pixels.
    pub mean_reprojection_error: f64,
    pub mean_track_length: f64,
    /// Wall time of the whole stage.
    pub seconds: f64,
    pub timings: Vec<StepTiming>,
    /// "exhaustive" or "sequential+wraparound".
    pub matching: String,
    pub known_poses: bool,
    /// COLMAP's camera before undistortion (model name and parameters).
    pub camera_model: String,
    pub camera_params: Vec<f64>,
    pub undistorted: bool,
    /// Final pinhole camera (what `cameras.json` holds).
    pub intrinsics: Intrinsics,
    /// Models the mapper produced, and which one was kept (most registered frames).
    pub models_found: usize,
    pub model_index: usize,
    pub options: SfmOptions,
    pub colmap_version: String,
}

/// Checks that COLMAP can be started.
pub fn check_colmap() -> Result<(), SfmError> {
    process::colmap_version(Duration::from_secs(30)).map(|_| ())
}

/// The frames of `dir`: PNG and JPEG files, sorted by name.
pub fn list_frames(dir: &Path) -> Result<Vec<String>, SfmError> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| io_at(dir, e))? {
        let entry = entry.map_err(|e| io_at(dir, e))?;
        if !entry.file_type().map_err(|e| io_at(dir, e))?.is_file() && !entry.path().is_file() {
            continue;
        }
        let Some(name) = entry.file_name().to_str().map(str::to_string) else {
            continue;
        };
        let lower = name.to_ascii_lowercase();
        if [".png", ".jpg", ".jpeg"].iter().any(|e| lower.ends_with(e)) {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Keeps reported fractions in 0..=1 and never lets them go back.
struct Monotone<'a> {
    inner: &'a mut dyn SfmProgress,
    last: f64,
}

impl SfmProgress for Monotone<'_> {
    fn report(&mut self, fraction: f64, message: &str) {
        let f = fraction.clamp(0.0, 1.0).max(self.last);
        self.last = f;
        self.inner.report(f, message);
    }
    fn should_stop(&self) -> bool {
        self.inner.should_stop()
    }
}

struct Run<'a> {
    opts: &'a SfmOptions,
    progress: &'a mut dyn SfmProgress,
    logs: PathBuf,
    timings: Vec<StepTiming>,
    frames: usize,
    threads: String,
}

impl Run<'_> {
    fn step(
        &mut self,
        command: &'static str,
        args: Vec<OsString>,
        kind: StepKind,
        range: (f64, f64),
        label: &str,
    ) -> Result<(), SfmError> {
        let started = Instant::now();
        let mut args = args;
        args.extend(["--log_to_stderr".into(), "1".into()]);
        let step = Step {
            command,
            args,
            kind,
            range,
            label,
            frames: self.frames,
        };
        let result = run_step(&step, &self.logs, self.opts.timeout, self.progress);
        self.timings.push(StepTiming {
            step: command.to_string(),
            seconds: started.elapsed().as_secs_f64(),
        });
        result
    }

    /// Matches features; returns the strategy's name.
    fn matching(
        &mut self,
        db: &Path,
        work: &Path,
        names: &[String],
    ) -> Result<&'static str, SfmError> {
        let gpu = ["--SiftMatching.use_gpu".into(), "0".into()];
        let threads = [
            "--SiftMatching.num_threads".into(),
            self.threads.clone().into(),
        ];
        let n = names.len();
        if n <= self.opts.exhaustive_below {
            let block = n.div_ceil(5).clamp(10, 50);
            let mut args = args(&[("--database_path", db.as_os_str())]);
            args.extend(gpu);
            args.extend(threads);
            args.extend([
                "--ExhaustiveMatching.block_size".into(),
                block.to_string().into(),
            ]);
            self.step(
                "exhaustive_matcher",
                args,
                StepKind::Matching,
                (0.2, 0.6),
                "matching features",
            )?;
            Ok("exhaustive")
        } else {
            let mut a = args(&[("--database_path", db.as_os_str())]);
            a.extend(gpu.clone());
            a.extend(threads.clone());
            a.extend([
                "--SequentialMatching.overlap".into(),
                SEQUENTIAL_OVERLAP.to_string().into(),
                "--SequentialMatching.loop_detection".into(),
                "0".into(),
            ]);
            self.step(
                "sequential_matcher",
                a,
                StepKind::Matching,
                (0.2, 0.5),
                "matching neighbouring frames",
            )?;
            let pairs = wraparound_pairs(n, SEQUENTIAL_OVERLAP, SEQUENTIAL_OVERLAP);
            let list = work.join("pairs.txt");
            std::fs::write(&list, pairs_file(names, &pairs)).map_err(|e| io_at(&list, e))?;
            let mut args = args(&[
                ("--database_path", db.as_os_str()),
                ("--match_list_path", list.as_os_str()),
            ]);
            args.extend(["--match_type".into(), "pairs".into()]);
            args.extend(gpu);
            args.extend(threads);
            self.step(
                "matches_importer",
                args,
                StepKind::Matching,
                (0.5, 0.6),
                "matching the loop closure",
            )?;
            Ok("sequential+wraparound")
        }
    }
}

fn args(pairs: &[(&str, &std::ffi::OsStr)]) -> Vec<OsString> {
    pairs
        .iter()
        .flat_map(|(k, v)| [OsString::from(k), v.to_os_string()])
        .collect()
}

fn link_or_copy(from: &Path, to: &Path) -> Result<(), SfmError> {
    if std::fs::hard_link(from, to).is_ok() {
        return Ok(());
    }
    std::fs::copy(from, to)
        .map(|_| ())
        .map_err(|e| io_at(from, e))
}

fn move_or_copy(from: &Path, to: &Path) -> Result<(), SfmError> {
    if std::fs::rename(from, to).is_ok() {
        return Ok(());
    }
    std::fs::copy(from, to)
        .map(|_| ())
        .map_err(|e| io_at(from, e))
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(path: &Path) -> Option<(u32, u32)> {
    use std::io::Read;
    let mut head = [0u8; 24];
    std::fs::File::open(path).ok()?.read_exact(&mut head).ok()?;
    if &head[..8] != b"\x89PNG\r\n\x1a\n" || &head[12..16] != b"IHDR" {
        return None;
    }
    let w = u32::from_be_bytes(head[16..20].try_into().ok()?);
    let h = u32::from_be_bytes(head[20..24].try_into().ok()?);
    Some((w, h))
}

fn remove_if_exists(path: &Path) -> Result<(), SfmError> {
    let result = if path.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    };
    match result {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_at(path, e)),
        _ => Ok(()),
    }
}

fn format_error(e: autorecon_geometry::FormatError) -> SfmError {
    SfmError::Io(std::io::Error::other(e.to_string()))
}

fn failed_message(registered: usize, total: usize) -> String {
    format!(
        "only {registered} of {total} frames could be registered: the object needs more texture or the video more overlap"
    )
}

/// Known poses for each frame, matched by file name, else by order.
fn known_poses(known: &CamerasFile, names: &[String]) -> Result<Vec<Pose>, SfmError> {
    let by_name: BTreeMap<&str, &FrameEntry> = known
        .frames
        .iter()
        .filter_map(|f| Path::new(&f.file).file_name()?.to_str().map(|n| (n, f)))
        .collect();
    if names.iter().all(|n| by_name.contains_key(n.as_str())) {
        return Ok(names
            .iter()
            .map(|n| Pose::from_rows(&by_name[n.as_str()].world_to_camera))
            .collect());
    }
    if known.frames.len() == names.len() {
        return Ok(known.poses());
    }
    Err(SfmError::Input(format!(
        "the known cameras have {} frames whose names do not match the {} images",
        known.frames.len(),
        names.len()
    )))
}

/// Runs SfM on the frames in `images_dir` and writes the stage folder into `out_dir`.
///
/// `source_indices` gives each frame's decoded frame number, in sorted file-name order (or
/// is empty). With `known`, its intrinsics and poses are kept and points are triangulated.
pub fn run_sfm(
    images_dir: &Path,
    source_indices: &[u64],
    known: Option<&CamerasFile>,
    out_dir: &Path,
    opts: &SfmOptions,
    progress: &mut dyn SfmProgress,
) -> Result<SfmReport, SfmError> {
    let started = Instant::now();
    if progress.should_stop() {
        return Err(SfmError::Canceled);
    }
    let names = list_frames(images_dir)?;
    let total = names.len();
    if total < MIN_FRAMES {
        return Err(SfmError::TooFewFrames {
            found: total,
            needed: MIN_FRAMES,
        });
    }
    if !source_indices.is_empty() && source_indices.len() != total {
        return Err(SfmError::Input(format!(
            "{} source indices for {total} frames",
            source_indices.len()
        )));
    }
    if model::camera_model_id(&opts.camera_model).is_none() {
        return Err(SfmError::Input(format!(
            "unknown camera model {}",
            opts.camera_model
        )));
    }
    let colmap_version = process::colmap_version(Duration::from_secs(30))?;
    let images_dir = std::path::absolute(images_dir).map_err(|e| io_at(images_dir, e))?;

    std::fs::create_dir_all(out_dir).map_err(|e| io_at(out_dir, e))?;
    // The stage clears its own folders first: the input must not be one of them.
    let out_abs = std::fs::canonicalize(out_dir).map_err(|e| io_at(out_dir, e))?;
    let in_abs = std::fs::canonicalize(&images_dir).map_err(|e| io_at(&images_dir, e))?;
    if ["images", "work", "sparse", "logs"]
        .iter()
        .any(|d| in_abs.starts_with(out_abs.join(d)))
    {
        return Err(SfmError::Input(format!(
            "the frames folder {} lies inside the output folder's own folders",
            images_dir.display()
        )));
    }
    for name in [
        "images",
        "sparse",
        "work",
        "logs",
        "cameras.json",
        "points.ply",
        "report.json",
    ] {
        remove_if_exists(&out_dir.join(name))?;
    }
    let work = out_dir.join("work");
    let logs = out_dir.join("logs");
    for dir in [&work, &logs, &out_dir.join("images")] {
        std::fs::create_dir_all(dir).map_err(|e| io_at(dir, e))?;
    }
    let list = work.join("image_list.txt");
    std::fs::write(&list, names.join("\n") + "\n").map_err(|e| io_at(&list, e))?;
    let db = work.join("database.db");

    let mut monotone = Monotone {
        inner: progress,
        last: 0.0,
    };
    let mut run = Run {
        opts,
        progress: &mut monotone,
        logs,
        timings: Vec::new(),
        frames: total,
        threads: opts
            .threads
            .map_or("-1".to_string(), |t| t.max(1).to_string()),
    };

    // Feature extraction.
    let known_setup = match known {
        Some(k) => {
            let poses = known_poses(k, &names)?;
            let mut intr = k.intrinsics();
            if let Some((w, h)) = png_size(&images_dir.join(&names[0]))
                && (w, h) != (intr.width, intr.height)
            {
                intr = intr.scaled(w, h);
            }
            Some((intr, poses))
        }
        None => None,
    };
    let mut fe = args(&[
        ("--database_path", db.as_os_str()),
        ("--image_path", images_dir.as_os_str()),
        ("--image_list_path", list.as_os_str()),
    ]);
    fe.extend(["--ImageReader.single_camera".into(), "1".into()]);
    match &known_setup {
        Some((k, _)) => fe.extend([
            "--ImageReader.camera_model".into(),
            "PINHOLE".into(),
            "--ImageReader.camera_params".into(),
            format!("{},{},{},{}", k.fx, k.fy, k.cx, k.cy).into(),
        ]),
        None => fe.extend([
            "--ImageReader.camera_model".into(),
            opts.camera_model.clone().into(),
        ]),
    }
    fe.extend([
        "--SiftExtraction.use_gpu".into(),
        "0".into(),
        "--SiftExtraction.max_num_features".into(),
        opts.max_features.to_string().into(),
        "--SiftExtraction.num_threads".into(),
        run.threads.clone().into(),
    ]);
    run.step(
        "feature_extractor",
        fe,
        StepKind::Extraction,
        (0.0, 0.2),
        "extracting features",
    )?;

    let matching = run.matching(&db, &work, &names)?;

    let (final_model, raw_camera, undistorted, models_found, model_index) = match &known_setup {
        Some((intr, poses)) => {
            let ids = db::read_images(&db)?;
            let mut known_model = Model::default();
            for (name, pose) in names.iter().zip(poses) {
                let entry = ids.get(name).ok_or_else(|| SfmError::Tool {
                    step: "feature_extractor".into(),
                    message: format!("{name} is missing from the database"),
                })?;
                known_model
                    .cameras
                    .entry(entry.camera_id)
                    .or_insert_with(|| Camera::pinhole(entry.camera_id, intr));
                let mut image = Image {
                    id: entry.image_id,
                    qvec: [1.0, 0.0, 0.0, 0.0],
                    tvec: [0.0; 3],
                    camera_id: entry.camera_id,
                    name: name.clone(),
                    points2d: Vec::new(),
                };
                image.set_pose(pose);
                known_model.images.insert(image.id, image);
            }
            let input = work.join("known");
            write_model(&input, &known_model)?;
            let tri = work.join("tri");
            std::fs::create_dir_all(&tri).map_err(|e| io_at(&tri, e))?;
            let mut pt = args(&[
                ("--database_path", db.as_os_str()),
                ("--image_path", images_dir.as_os_str()),
                ("--input_path", input.as_os_str()),
                ("--output_path", tri.as_os_str()),
            ]);
            pt.extend([
                "--Mapper.ba_refine_focal_length".into(),
                "0".into(),
                "--Mapper.ba_refine_principal_point".into(),
                "0".into(),
                "--Mapper.ba_refine_extra_params".into(),
                "0".into(),
                "--Mapper.num_threads".into(),
                run.threads.clone().into(),
            ]);
            run.step(
                "point_triangulator",
                pt,
                StepKind::Mapping,
                (0.6, 0.95),
                "triangulating points",
            )?;
            let m = read_model(&tri)?;
            if m.points.is_empty() {
                return Err(SfmError::Failed {
                    registered: m.images.len(),
                    total,
                    message: "no 3D points could be triangulated from the known poses: the object needs more texture or the video more overlap".into(),
                });
            }
            let cam = m
                .cameras
                .values()
                .next()
                .cloned()
                .ok_or_else(|| SfmError::Model("no camera".into()))?;
            (m, cam, false, 1, 0)
        }
        None => {
            let raw = work.join("sparse_raw");
            std::fs::create_dir_all(&raw).map_err(|e| io_at(&raw, e))?;
            let mut mp = args(&[
                ("--database_path", db.as_os_str()),
                ("--image_path", images_dir.as_os_str()),
                ("--output_path", raw.as_os_str()),
            ]);
            mp.extend([
                "--Mapper.num_threads".into(),
                run.threads.clone().into(),
                "--Mapper.min_model_size".into(),
                MIN_FRAMES.to_string().into(),
            ]);
            match run.step(
                "mapper",
                mp,
                StepKind::Mapping,
                (0.6, 0.95),
                "registering frames",
            ) {
                Ok(_) => {}
                // COLMAP's mapper exits with an error when no two frames share matches.
                Err(SfmError::Exited { log_tail, .. })
                    if log_tail.iter().any(|line| {
                        line.contains("No images with matches")
                            || line.contains("failed to create sparse model")
                    }) =>
                {
                    return Err(SfmError::Failed {
                        registered: 0,
                        total,
                        message: failed_message(0, total),
                    });
                }
                Err(err) => return Err(err),
            }
            let mut indices: Vec<usize> = std::fs::read_dir(&raw)
                .map_err(|e| io_at(&raw, e))?
                .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
                .collect();
            indices.sort_unstable();
            let mut best: Option<(usize, Model)> = None;
            for &i in &indices {
                let m = read_model(&raw.join(i.to_string()))?;
                if best
                    .as_ref()
                    .is_none_or(|(_, b)| m.images.len() > b.images.len())
                {
                    best = Some((i, m));
                }
            }
            let registered = best.as_ref().map_or(0, |(_, m)| m.images.len());
            if best.is_none()
                || registered < 2
                || (registered as f64) < opts.min_registered_fraction * total as f64
            {
                return Err(SfmError::Failed {
                    registered,
                    total,
                    message: failed_message(registered, total),
                });
            }
            let (index, raw_model) = best.expect("checked");
            let cam = raw_model
                .cameras
                .values()
                .next()
                .cloned()
                .ok_or_else(|| SfmError::Model("the model has no camera".into()))?;
            if raw_model.cameras.values().any(|c| c.has_distortion()) {
                let undist = work.join("undist");
                let ua = args(&[
                    ("--image_path", images_dir.as_os_str()),
                    ("--input_path", raw.join(index.to_string()).as_os_str()),
                    ("--output_path", undist.as_os_str()),
                ]);
                let mut ua = ua;
                // Keep the working resolution (masks and later stages rely on it): a scale of
                // exactly 1 keeps width and height; border pixels with no source are black.
                ua.extend([
                    "--output_type".into(),
                    "COLMAP".into(),
                    "--min_scale".into(),
                    "1".into(),
                    "--max_scale".into(),
                    "1".into(),
                ]);
                run.step(
                    "image_undistorter",
                    ua,
                    StepKind::Undistortion,
                    (0.95, 0.99),
                    "undistorting frames",
                )?;
                let sparse = undist.join("sparse");
                if !sparse.join("cameras.bin").exists() && sparse.join("cameras.txt").exists() {
                    let conv = args(&[
                        ("--input_path", sparse.as_os_str()),
                        ("--output_path", sparse.as_os_str()),
                    ]);
                    let mut conv = conv;
                    conv.extend(["--output_type".into(), "BIN".into()]);
                    run.step(
                        "model_converter",
                        conv,
                        StepKind::Undistortion,
                        (0.99, 0.99),
                        "converting the model",
                    )?;
                }
                let m = read_model(&sparse)?;
                for image in m.images.values() {
                    move_or_copy(
                        &undist.join("images").join(&image.name),
                        &out_dir.join("images").join(&image.name),
                    )?;
                }
                (m, cam, true, indices.len(), index)
            } else {
                let mut m = raw_model;
                for c in m.cameras.values_mut() {
                    *c = Camera::pinhole(c.id, &c.intrinsics());
                }
                (m, cam, false, indices.len(), index)
            }
        }
    };
    // Undistorted frames were moved in above; otherwise link the originals.
    if !undistorted {
        for image in final_model.images.values() {
            link_or_copy(
                &images_dir.join(&image.name),
                &out_dir.join("images").join(&image.name),
            )?;
        }
    }
    run.progress.report(0.99, "writing the model");

    // The stage folder.
    let write_started = Instant::now();
    let camera = final_model
        .cameras
        .values()
        .next()
        .ok_or_else(|| SfmError::Model("the model has no camera".into()))?;
    if final_model
        .cameras
        .values()
        .any(|c| c.params != camera.params || c.model_id != camera.model_id)
    {
        tracing::warn!("the model has several different cameras; cameras.json keeps the first");
    }
    let intrinsics = camera.intrinsics();
    write_model(&out_dir.join("sparse"), &final_model)?;
    let source_of: BTreeMap<&str, u64> = names
        .iter()
        .map(String::as_str)
        .zip(source_indices.iter().copied())
        .collect();
    let mut frames: Vec<&Image> = final_model.images.values().collect();
    frames.sort_by(|a, b| a.name.cmp(&b.name));
    let cameras = CamerasFile {
        width: intrinsics.width,
        height: intrinsics.height,
        fx: intrinsics.fx,
        fy: intrinsics.fy,
        cx: intrinsics.cx,
        cy: intrinsics.cy,
        frames: frames
            .iter()
            .map(|im| FrameEntry {
                file: format!("images/{}", im.name),
                mask: None,
                world_to_camera: im.pose().to_rows(),
                source_index: source_of.get(im.name.as_str()).copied(),
            })
            .collect(),
    };
    cameras
        .write(&out_dir.join("cameras.json"))
        .map_err(format_error)?;
    ply::write_points_ply(&out_dir.join("points.ply"), &final_model)?;
    run.timings.push(StepTiming {
        step: "write".into(),
        seconds: write_started.elapsed().as_secs_f64(),
    });

    let registered: std::collections::BTreeSet<&str> = final_model
        .images
        .values()
        .map(|im| im.name.as_str())
        .collect();
    let report = SfmReport {
        frames_total: total,
        frames_registered: final_model.images.len(),
        unregistered: names
            .iter()
            .filter(|n| !registered.contains(n.as_str()))
            .cloned()
            .collect(),
        points: final_model.points.len(),
        mean_reprojection_error: final_model.mean_reprojection_error(),
        mean_track_length: final_model.mean_track_length(),
        seconds: started.elapsed().as_secs_f64(),
        timings: run.timings,
        matching: matching.to_string(),
        known_poses: known.is_some(),
        camera_model: raw_camera.model_name().to_string(),
        camera_params: raw_camera.params.clone(),
        undistorted,
        intrinsics,
        models_found,
        model_index,
        options: opts.clone(),
        colmap_version,
    };
    autorecon_geometry::format::write_json(&out_dir.join("report.json"), &report)
        .map_err(format_error)?;
    if !opts.keep_work {
        remove_if_exists(&work)?;
    }
    run.progress.report(1.0, "done");
    Ok(report)
}

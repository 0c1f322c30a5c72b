//! The whole pipeline on local folders, without a server: `autorecon run`,
//! `autorecon eval --dataset` and `autorecon bench`. They run exactly the stages a worker runs
//! (`autorecon_pipeline::run_stage`), in a work folder, and publish the same artifacts.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use serde::Serialize;

use autorecon_api::{InputKind, JobOptions, Stage};
use autorecon_eval::SceneScores;
use autorecon_pipeline::{self as pipeline, StageError, StageProgress, StageTiming};

use crate::science::TerminalProgress;

/// One stage of a run.
#[derive(Debug, Clone, Serialize)]
pub struct StageRecord {
    pub stage: Stage,
    pub seconds: f64,
    /// Peak resident memory of this process during the stage (Linux), MiB; external tools
    /// (ffmpeg, COLMAP) run in their own processes and are not counted.
    pub peak_rss_mib: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub stages: Vec<StageRecord>,
    pub seconds: f64,
    /// Artifact names written to the result folder.
    pub artifacts: Vec<String>,
}

/// Where a run reports: overall progress 0–1 and the stage's message.
pub trait RunProgress {
    fn report(&mut self, overall: f64, message: &str);
}

struct StageAdapter<'a> {
    stage: Stage,
    sink: &'a mut dyn RunProgress,
}

impl StageProgress for StageAdapter<'_> {
    fn report(&mut self, fraction: f64, message: &str) {
        self.sink
            .report(pipeline::job_progress(self.stage, fraction), message);
    }

    fn should_stop(&self) -> bool {
        false
    }
}

/// A progress bar on a terminal, [`TerminalProgress`]'s lines otherwise.
pub struct ProgressBar {
    bar: Option<indicatif::ProgressBar>,
    lines: TerminalProgress,
}

impl ProgressBar {
    pub fn new() -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(1000);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:32.cyan/blue}] {percent:>3}%  {msg}",
                )
                .expect("a valid template")
                .progress_chars("=> "),
            );
            bar
        });
        Self {
            bar,
            lines: TerminalProgress::new(),
        }
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

impl RunProgress for ProgressBar {
    fn report(&mut self, overall: f64, message: &str) {
        match &self.bar {
            Some(bar) => {
                bar.set_position((overall * 1000.0).round() as u64);
                bar.set_message(message.to_string());
            }
            None => StageProgress::report(&mut self.lines, overall, message),
        }
    }
}

/// Resets the kernel's peak-RSS counter of this process (Linux; elsewhere a no-op).
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// `VmHWM` of this process, MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn input_kind(input: &Path, work: &Path) -> anyhow::Result<(InputKind, PathBuf)> {
    if input.is_dir() {
        let zip = work.join("input").join("frames.zip");
        std::fs::create_dir_all(zip.parent().expect("a parent"))?;
        crate::science::zip_folder(input, &zip)?;
        return Ok((InputKind::Images, zip));
    }
    if !input.is_file() {
        bail!("{} does not exist", input.display());
    }
    if crate::science::is_video(input) {
        Ok((InputKind::Video, input.to_path_buf()))
    } else if input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("zip"))
    {
        Ok((InputKind::Images, input.to_path_buf()))
    } else {
        bail!(
            "{} is neither a video (mp4, mov, mkv, webm, avi), a zip of images nor a folder",
            input.display()
        )
    }
}

fn stage_failure(stage: Stage, err: StageError) -> anyhow::Error {
    match err {
        StageError::Input { code, message } => {
            anyhow::anyhow!("{} failed: {}: {message}", stage.as_str(), code.as_str())
        }
        other => anyhow::anyhow!("{} failed: {}", stage.as_str(), other.chain()),
    }
}

/// Runs every stage on `input` (a video, a zip of frames or a folder of frames) and writes the
/// job's artifacts (FORMAT.md's result folder, plus `masks.zip`, `preview.png` and
/// `report.json`) to `out`. The work folder `out/.work` is removed afterwards unless
/// `keep_work`; nothing is written to `out` itself unless every stage succeeded. Every
/// `hold_out_every`-th frame is left out of the texture, for measuring it (0: none).
pub fn run_pipeline(
    input: &Path,
    out: &Path,
    options: &JobOptions,
    models_dir: &Path,
    (keep_work, hold_out_every): (bool, usize),
    progress: &mut dyn RunProgress,
) -> anyhow::Result<RunSummary> {
    options
        .validate()
        .map_err(|m| anyhow::anyhow!("invalid options: {m}"))?;
    autorecon_media::check_tools().context("the pipeline decodes videos with ffmpeg")?;
    autorecon_sfm::check_colmap()?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let work = out.join(".work");
    if work.exists() {
        std::fs::remove_dir_all(&work)
            .with_context(|| format!("cannot clear {}", work.display()))?;
    }
    std::fs::create_dir_all(&work)?;
    let result = run_stages(
        input,
        out,
        &work,
        options,
        models_dir,
        hold_out_every,
        progress,
    );
    if !keep_work {
        let _ = std::fs::remove_dir_all(&work);
    }
    result
}

fn run_stages(
    input: &Path,
    out: &Path,
    work: &Path,
    options: &JobOptions,
    models_dir: &Path,
    hold_out_every: usize,
    progress: &mut dyn RunProgress,
) -> anyhow::Result<RunSummary> {
    let started = Instant::now();
    let device = crate::open_device(pipeline::DeviceChoice::from_env()?)?;
    let (kind, input) = input_kind(input, work)?;
    let job_id = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let limits = pipeline::Limits::default();
    let mut timings: Vec<StageTiming> = Vec::new();
    let mut records = Vec::new();
    // Later stages publish final versions under the names earlier ones used.
    let mut published: BTreeMap<String, PathBuf> = BTreeMap::new();
    for &stage in pipeline::STAGES {
        let ctx = pipeline::StageContext {
            job_id: &job_id,
            input_kind: kind,
            input: &input,
            options,
            work_dir: work,
            timings: &timings,
            limits: &limits,
            known_cameras: None,
            models_dir,
            checkpoint_interval: pipeline::DEFAULT_CHECKPOINT_INTERVAL,
            device: &device,
            hold_out_every,
        };
        let measured = reset_peak_rss();
        let t = Instant::now();
        let output = pipeline::run_stage(
            stage,
            &ctx,
            &mut StageAdapter {
                stage,
                sink: progress,
            },
        )
        .map_err(|e| stage_failure(stage, e))?;
        let seconds = t.elapsed().as_secs_f64();
        records.push(StageRecord {
            stage,
            seconds,
            peak_rss_mib: if measured { peak_rss_mib() } else { None },
        });
        timings.push(StageTiming { stage, seconds });
        let dir = pipeline::stage_dir(work, stage);
        for p in output.published {
            published.insert(p.name, dir.join(p.file));
        }
    }
    // The frames are the input's, not a result.
    published.retain(|name, _| !name.starts_with("frames/"));
    let masks = out.join(pipeline::reconstruct::MASKS_DIR);
    if masks.exists() {
        std::fs::remove_dir_all(&masks)?;
    }
    for (name, file) in &published {
        let to = out.join(name);
        if let Some(parent) = to.parent() {
            std::fs::create_dir_all(parent)?;
        }
        pipeline::link_or_copy(file, &to)
            .with_context(|| format!("cannot write {} into {}", name, out.display()))?;
    }
    progress.report(1.0, "done");
    Ok(RunSummary {
        stages: records,
        seconds: started.elapsed().as_secs_f64(),
        artifacts: published.into_keys().collect(),
    })
}

/// `autorecon run INPUT --out DIR`.
pub fn run_command(
    input: &Path,
    out: &Path,
    options: &JobOptions,
    models_dir: &Path,
    keep_work: bool,
) -> anyhow::Result<()> {
    let mut bar = ProgressBar::new();
    let summary = run_pipeline(input, out, options, models_dir, (keep_work, 0), &mut bar);
    bar.finish();
    let summary = summary?;
    print!("{}", stage_table(&summary));
    println!(
        "wrote {} artifacts to {} in {}",
        summary.artifacts.len(),
        out.display(),
        minutes(summary.seconds)
    );
    Ok(())
}

fn minutes(seconds: f64) -> String {
    let s = seconds.round() as u64;
    format!("{}:{:02}", s / 60, s % 60)
}

fn mib(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.0}"))
}

/// Per-stage wall time and peak memory.
pub fn stage_table(summary: &RunSummary) -> String {
    let mut s = format!("{:<12} {:>10} {:>14}\n", "stage", "seconds", "peak RSS MiB");
    for r in &summary.stages {
        s += &format!(
            "{:<12} {:>10.1} {:>14}\n",
            r.stage.as_str(),
            r.seconds,
            mib(r.peak_rss_mib)
        );
    }
    let peak = summary
        .stages
        .iter()
        .filter_map(|r| r.peak_rss_mib)
        .fold(None, |a: Option<f64>, v| Some(a.map_or(v, |a| a.max(v))));
    s += &format!(
        "{:<12} {:>10.1} {:>14}\n",
        "total",
        summary.seconds,
        mib(peak)
    );
    s += "(peak RSS of this process; ffmpeg and COLMAP run as their own processes)\n";
    s
}

/// Writes the single-view baseline's masks for every frame of `scene` into `out/masks/`.
fn single_view_masks(
    scene: &Path,
    out: &Path,
    backend: &dyn autorecon_features::FeatureBackend,
) -> anyhow::Result<()> {
    let cameras = autorecon_geometry::CamerasFile::read(&scene.join("cameras.json"))
        .with_context(|| format!("{}/cameras.json", scene.display()))?;
    let masks = out.join("masks");
    if masks.exists() {
        std::fs::remove_dir_all(&masks)?;
    }
    std::fs::create_dir_all(&masks)?;
    let params = autorecon_decompose::SingleViewParams::default();
    for (i, frame) in cameras.frames.iter().enumerate() {
        let path = scene.join(&frame.file);
        let image = image::open(&path)
            .with_context(|| format!("cannot read {}", path.display()))?
            .to_rgb8();
        let map = backend.extract(&image)?;
        let (w, h) = image.dimensions();
        let mask = autorecon_decompose::segment_frame(&map, w, h, &params, i as u64);
        let index = frame.source_index.unwrap_or(i as u64);
        let png = image::GrayImage::from_fn(w, h, |x, y| {
            image::Luma([if mask[(y * w + x) as usize] { 255 } else { 0 }])
        });
        png.save_with_format(
            masks.join(format!("{index:03}.png")),
            image::ImageFormat::Png,
        )?;
    }
    Ok(())
}

/// Whether every frame of the scene's `cameras.json` is on disk.
fn has_frames(scene: &Path) -> anyhow::Result<bool> {
    let cameras = autorecon_geometry::CamerasFile::read(&scene.join("cameras.json"))
        .with_context(|| format!("{}/cameras.json", scene.display()))?;
    Ok(cameras.frames.iter().all(|f| scene.join(&f.file).is_file()))
}

#[derive(Serialize)]
struct DatasetScene {
    scene: String,
    scores: SceneScores,
    /// None for a scene without its frames (`images/`).
    single_view: Option<SceneScores>,
    run: Option<RunSummary>,
}

/// `autorecon eval --dataset DIR...`: every scene folder of the datasets through the
/// pipeline (from its `video.mp4`, else its `images/`), scored against its ground truth,
/// beside the single-view baseline.
/// `eval --dataset` and `bench` leave every 6th frame out of the texture, to score it there.
const HOLD_OUT_EVERY: usize = 6;

pub fn eval_dataset(
    datasets: &[PathBuf],
    out: &Path,
    options: &JobOptions,
    models_dir: &Path,
    reuse: bool,
    json: Option<&Path>,
) -> anyhow::Result<()> {
    let scenes = dataset_scenes(datasets)?;
    let backend = autorecon_dinov2::select_backend(options.features, models_dir)?;
    let mut rows = Vec::new();
    for scene in &scenes {
        let name = scene
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let result = out.join(&name);
        let run = if reuse && result.join("report.json").is_file() {
            eprintln!("{name}: reusing the result in {}", result.display());
            None
        } else {
            let input = if scene.join("video.mp4").is_file() {
                scene.join("video.mp4")
            } else {
                scene.join("images")
            };
            eprintln!("{name}: running the pipeline on {}", input.display());
            let mut bar = ProgressBar::new();
            let summary = run_pipeline(
                &input,
                &result,
                options,
                models_dir,
                (false, HOLD_OUT_EVERY),
                &mut bar,
            );
            bar.finish();
            let summary = summary.with_context(|| format!("scene {name}"))?;
            eprintln!("{name}: done in {}", minutes(summary.seconds));
            Some(summary)
        };
        let scores = autorecon_eval::score_result(scene, &result)
            .with_context(|| format!("cannot score {name}"))?;
        let single_view = if has_frames(scene)? {
            let baseline_dir = out.join(format!("{name}.single-view"));
            single_view_masks(scene, &baseline_dir, backend.as_ref())?;
            let mut scores = autorecon_eval::score_result(scene, &baseline_dir)?;
            scores.scene = format!("{name} single-view");
            Some(scores)
        } else {
            eprintln!("{name}: no images/ folder, so no single-view baseline");
            None
        };
        rows.push(DatasetScene {
            scene: name,
            scores,
            single_view,
            run,
        });
    }
    println!(
        "preset {}, features {}:",
        options.preset.as_str(),
        backend.name()
    );
    let ours: Vec<SceneScores> = rows.iter().map(|r| r.scores.clone()).collect();
    print!("{}", autorecon_eval::format_table(&ours));
    let exports = autorecon_eval::format_export_table(&ours);
    if !exports.is_empty() {
        println!("\nexports (mesh.glb against mesh.ply; PSNR and SSIM at the held-out frames):");
        print!("{exports}");
    }
    let single: Vec<SceneScores> = rows.iter().filter_map(|r| r.single_view.clone()).collect();
    if !single.is_empty() {
        println!("\nsingle-view baseline (each frame segmented on its own, same features):");
        print!("{}", autorecon_eval::format_table(&single));
    }
    let timed: Vec<&DatasetScene> = rows.iter().filter(|r| r.run.is_some()).collect();
    if !timed.is_empty() {
        println!("\nwall time per scene:");
        for r in timed {
            let run = r.run.as_ref().expect("filtered");
            println!("  {:<12} {}", r.scene, minutes(run.seconds));
        }
    }
    if let Some(path) = json {
        let doc = serde_json::json!({
            "preset": options.preset.as_str(),
            "features": backend.name(),
            "scenes": rows,
        });
        std::fs::write(path, serde_json::to_vec_pretty(&doc)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// The scene folders of `datasets` (each needs cameras.json and box.json), sorted by name
/// within each dataset, datasets in the order given; scene names must differ, since each
/// names its result folder.
fn dataset_scenes(datasets: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut all: Vec<PathBuf> = Vec::new();
    for dataset in datasets {
        let mut scenes: Vec<PathBuf> = std::fs::read_dir(dataset)
            .with_context(|| format!("cannot read {}", dataset.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("cameras.json").is_file() && p.join("box.json").is_file())
            .collect();
        scenes.sort();
        if scenes.is_empty() {
            bail!(
                "{} holds no scene folders (each needs cameras.json, box.json and video.mp4 or images/)",
                dataset.display()
            );
        }
        for scene in scenes {
            if let Some(same) = all.iter().find(|s| s.file_name() == scene.file_name()) {
                bail!(
                    "two scenes are named {:?} ({} and {}): rename one, since the name is its result folder",
                    scene.file_name().unwrap_or_default(),
                    same.display(),
                    scene.display()
                );
            }
            all.push(scene);
        }
    }
    Ok(all)
}

/// `autorecon bench`: a generated capture through every stage, per-stage wall time and
/// peak memory.
pub fn bench(
    work: &Path,
    seed: u64,
    frames: usize,
    size: &str,
    options: &JobOptions,
    models_dir: &Path,
) -> anyhow::Result<()> {
    let (width, height) = crate::science::parse_size(size)?;
    let capture = work.join("capture");
    if !capture.join("video.mp4").is_file() {
        let spec = autorecon_synth::SceneSpec {
            seed,
            frames,
            width,
            height,
            video: true,
            ..Default::default()
        };
        autorecon_synth::generate(&spec, &capture)?;
    }
    let mut bar = ProgressBar::new();
    let summary = run_pipeline(
        &capture.join("video.mp4"),
        &work.join("result"),
        options,
        models_dir,
        (false, HOLD_OUT_EVERY),
        &mut bar,
    );
    bar.finish();
    let summary = summary?;
    println!(
        "bench: synth seed {seed}, {frames} frames {width}x{height}, preset {}{}, {} cores",
        options.preset.as_str(),
        options
            .iterations
            .map(|n| format!(" ({n} steps)"))
            .unwrap_or_default(),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    print!("{}", stage_table(&summary));
    let scores = autorecon_eval::score_result(&capture, &work.join("result"))?;
    print!(
        "{}{}",
        autorecon_eval::format_table(std::slice::from_ref(&scores)),
        autorecon_eval::format_export_table(std::slice::from_ref(&scores))
    );
    Ok(())
}

//! `autorecon`: the service's one binary. `serve` runs the embedded default (API and an
//! in-process worker on SQLite and local files); `server` and `worker` run the two roles
//! apart for scale; `keys` manages API keys.

mod config;
#[cfg(feature = "worker")]
mod models;
#[cfg(feature = "worker")]
mod run;
#[cfg(feature = "worker")]
mod science;
#[cfg(feature = "worker")]
mod train;

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use tokio_util::sync::CancellationToken;

use autorecon_artifacts::ArtifactStore;

// The pipeline allocates and frees large buffers at every training step; glibc's allocator
// hands them back to the kernel and faults them in again, mimalloc keeps them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use autorecon_jobs::{JobStore, KeyLimits};
use autorecon_server::{AppState, ServerConfig};
use autorecon_webhooks::Backoff;

use config::{Config, LogFormat, Overrides};

#[derive(Debug, Parser)]
#[command(
    name = "autorecon",
    version,
    about = "A casual video of an object in, its clean 3D model out"
)]
struct Cli {
    /// TOML configuration file (also AUTORECON_CONFIG).
    #[arg(long, global = true, env = "AUTORECON_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Args, Default)]
struct Common {
    /// Home of the embedded default (database, artifacts, scratch).
    #[arg(long, global = true)]
    data_dir: Option<PathBuf>,
    /// Database url: sqlite://PATH or postgres://...
    #[arg(long, global = true)]
    database_url: Option<String>,
    /// Artifact store url: file:///DIR or s3://bucket/prefix.
    #[arg(long, global = true)]
    store_url: Option<String>,
}

/// Flags of the commands that serve the API.
#[derive(Debug, Args)]
struct ServeArgs {
    #[command(flatten)]
    common: Common,
    /// Address to listen on, e.g. 127.0.0.1:8080 (port 0 picks a free one).
    #[arg(long)]
    bind: Option<String>,
    /// Accept requests without an API key; only allowed on a loopback address.
    #[arg(long)]
    no_auth: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// API and an in-process worker, on SQLite and local files by default.
    Serve(ServeArgs),
    /// The HTTP API alone, for deployments with separate workers.
    Server(ServeArgs),
    /// A job runner; start as many as there are machines for them.
    Worker {
        #[command(flatten)]
        common: Common,
        /// Local scratch space for jobs in progress.
        #[arg(long)]
        work_dir: Option<PathBuf>,
    },
    /// One stage of a job for a worker, which sends the request on stdin and reads messages
    /// from stdout.
    #[cfg(feature = "worker")]
    #[command(hide = true)]
    RunStage {
        #[arg(long, value_enum, default_value = "text")]
        log_format: LogFormat,
    },
    /// Manage API keys.
    Keys {
        #[command(flatten)]
        common: Common,
        #[command(subcommand)]
        command: KeysCommand,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Calibrated cameras and a sparse point cloud from a video, a zip or a folder of images.
    #[cfg(feature = "worker")]
    Sfm {
        /// A video (mp4, mov, mkv, webm, avi), a zip of frames or a folder of frames.
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Known intrinsics and poses (cameras.json): triangulate instead of estimating poses.
        #[arg(long)]
        cameras: Option<PathBuf>,
        /// Frames kept from a longer clip (the sharpest of each time bin).
        #[arg(long, default_value_t = autorecon_api::DEFAULT_MAX_FRAMES as usize)]
        max_frames: usize,
    },
    /// Separate the object from its surroundings in an sfm folder (NCut on point features)
    /// and move everything into the object frame.
    #[cfg(feature = "worker")]
    Decompose {
        /// A folder written by `autorecon sfm`.
        sfm_dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Segmentation method: `auto` (the transformer when a checkpoint for the features is
        /// present, else NCut), `ncut` or `transformer`.
        #[arg(long, default_value = "auto")]
        method: String,
        /// Point features (`auto`: dinov2 when its weights are present, else color).
        #[arg(long, value_enum, default_value_t = autorecon_api::FeatureBackend::default())]
        features: autorecon_api::FeatureBackend,
        /// Model weights folder.
        #[arg(long, env = "AUTORECON_MODELS_DIR", default_value = "data/models")]
        models_dir: PathBuf,
    },
    /// Reconstruct the object of a decompose folder (NeuS in its region), then render a mask
    /// per frame and extract its mesh.
    #[cfg(feature = "worker")]
    Reconstruct {
        /// A folder written by `autorecon decompose`.
        decompose_dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// The reconstruction's quality/speed trade-off.
        #[arg(long, value_enum, default_value_t = autorecon_api::Preset::default())]
        preset: autorecon_api::Preset,
        /// Training steps instead of the preset's.
        #[arg(long)]
        iterations: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A JSON file of training settings that replace the preset's, field by field (the
        /// names of `config` in the model's `.json` file; for tuning).
        #[arg(long)]
        train_config: Option<PathBuf>,
    },
    /// Model weights: fetch or import the DINOv2 checkpoint, list what is present.
    /// Masks and meshes again from a reconstruct folder's trained model, into OUT (which may
    /// be the folder itself), e.g. with another mask refinement.
    #[cfg(feature = "worker")]
    Extract {
        /// A folder written by `autorecon reconstruct`.
        reconstruct_dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Half side in pixels of the window in which a mask's contour follows its frame's
        /// colour edges (0: the rendered contour); the model's setting by default.
        #[arg(long)]
        mask_refine_radius: Option<usize>,
        /// Cells of the SDF grid across the domain (16 to 1024); the model's setting by
        /// default.
        #[arg(long, value_parser = clap::value_parser!(u16).range(16..=1024))]
        mesh_resolution: Option<u16>,
        /// Most faces of the exported models (mesh.glb, mesh.obj, mesh.usdz).
        #[arg(long, default_value_t = autorecon_pipeline::asset::DEFAULT_TARGET_FACES)]
        target_faces: usize,
        /// The texture's image format.
        #[arg(long, value_enum, default_value_t = autorecon_api::TextureFormat::default())]
        texture_format: autorecon_api::TextureFormat,
        /// Leave every N-th frame out of the texture (the first, the (N+1)-th, ...), to
        /// measure the texture against frames it was not baked from (`eval`); 0 keeps all.
        #[arg(long, default_value_t = 0)]
        hold_out_every: usize,
    },
    #[cfg(feature = "worker")]
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
        /// Model weights folder.
        #[arg(
            long,
            global = true,
            env = "AUTORECON_MODELS_DIR",
            default_value = "data/models"
        )]
        models_dir: PathBuf,
    },
    /// Train the segmentation transformer on NCut pseudo-labels of generated scenes.
    #[cfg(feature = "worker")]
    TrainSegmenter {
        /// Checkpoint to write (models/segmenter-color.safetensors is the built-in one).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 10)]
        scenes: usize,
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        #[arg(long, default_value_t = 36)]
        frames: usize,
        #[arg(long, default_value = "320x240")]
        size: String,
        #[arg(long, default_value_t = 300)]
        epochs: usize,
        /// Scratch folder for the scenes and their sfm and decompose folders (kept, reused).
        #[arg(long, default_value = "data/train-segmenter")]
        work: PathBuf,
        /// Standardise the features with each scene's statistics before the network.
        #[arg(long)]
        standardise_features: bool,
    },
    /// The whole pipeline on a video, a zip of frames or a folder of frames, without a server:
    /// writes the job's artifacts (mesh, masks, box, cameras, points, preview, report) to OUT.
    #[cfg(feature = "worker")]
    Run {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        pipeline: PipelineArgs,
        /// Keep the stage folders in OUT/.work.
        #[arg(long)]
        keep_work: bool,
    },
    /// Score a result folder against a scene with ground truth (`--scene`, `--result`), or run
    /// every scene of a dataset and print the paper's tables beside a single-view baseline
    /// (`--dataset`).
    #[cfg(feature = "worker")]
    Eval {
        #[arg(long, conflicts_with = "dataset", requires = "result")]
        scene: Option<PathBuf>,
        #[arg(long, conflicts_with = "dataset", requires = "scene")]
        result: Option<PathBuf>,
        /// A folder of scene folders (data/FORMAT.md), each run through the pipeline; give it
        /// more than once to put several side by side (scene names must differ).
        #[arg(long, required_unless_present = "scene")]
        dataset: Vec<PathBuf>,
        /// Where the dataset's results go, one folder per scene.
        #[arg(long, default_value = "data/eval")]
        out: PathBuf,
        /// Score results already in OUT instead of running the pipeline again.
        #[arg(long)]
        reuse: bool,
        #[command(flatten)]
        pipeline: PipelineArgs,
        /// Also write the scores as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Per-stage wall time and peak memory of the whole pipeline on a generated capture.
    #[cfg(feature = "worker")]
    Bench {
        /// Scratch folder (the capture is kept and reused).
        #[arg(long, default_value = "data/bench")]
        work: PathBuf,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        #[arg(long, default_value_t = 36)]
        frames: usize,
        #[arg(long, default_value = "480x360")]
        size: String,
        #[command(flatten)]
        pipeline: PipelineArgs,
    },
    /// Generate a test scene with exact ground truth.
    #[cfg(feature = "worker")]
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 48)]
        frames: usize,
        #[arg(long, default_value = "320x240")]
        size: String,
        /// Use this PLY or OBJ mesh as the salient object instead of a procedural one.
        #[arg(long, conflicts_with = "shape")]
        mesh: Option<PathBuf>,
        /// The procedural object's kind (blob, bottle, stack, knot, legged, biped, pedestal,
        /// handled, stool); a random compact one by default.
        #[arg(long)]
        shape: Option<autorecon_synth::ShapeKind>,
        /// Make the object's lower third dark and nearly untextured.
        #[arg(long)]
        dark_base: bool,
        /// Bring a quarter of the orbit so close that the object crosses the frame's edge.
        #[arg(long)]
        edge_views: bool,
        /// Write the fixed set of hard scenes (legs, a stem, a handle, a dark base, edge
        /// views) as folders of --out instead of one scene; the other scene flags are ignored.
        #[arg(long)]
        hard_set: bool,
        /// With --hard-set, write only the scenes of these names (comma-separated, e.g.
        /// `phone,biped`).
        #[arg(long, requires = "hard_set", value_delimiter = ',')]
        only: Vec<String>,
        /// Skip encoding video.mp4.
        #[arg(long, conflicts_with = "phone")]
        no_video: bool,
        /// Film it as a phone does: --frames video frames at 30 fps with motion blur, sensor
        /// noise, auto-exposure and white-balance drift, H.264 at 16 Mbit/s; writes video.mp4
        /// and a mask per video frame, no images/ (1080p and 900 frames make the 30 s clip of
        /// the hard set).
        #[arg(long)]
        phone: bool,
    },
}

/// Settings of a pipeline run, as a job's options.
#[cfg(feature = "worker")]
#[derive(Debug, Args)]
struct PipelineArgs {
    /// The reconstruction's quality/speed trade-off.
    #[arg(long, value_enum, default_value_t = autorecon_api::Preset::default())]
    preset: autorecon_api::Preset,
    /// Reconstruction steps instead of the preset's.
    #[arg(long)]
    iterations: Option<u32>,
    /// Point features (`auto`: dinov2 when its weights are present, else color).
    #[arg(long, value_enum, default_value_t = autorecon_api::FeatureBackend::default())]
    features: autorecon_api::FeatureBackend,
    /// Frames kept from the video (default 120).
    #[arg(long)]
    max_frames: Option<u32>,
    /// Most faces of the exported models (default 100000).
    #[arg(long)]
    target_faces: Option<u32>,
    /// The texture's image format.
    #[arg(long, value_enum, default_value_t = autorecon_api::TextureFormat::default())]
    texture_format: autorecon_api::TextureFormat,
    /// The object's real height in metres: every geometric file comes out in metres.
    #[arg(long, conflicts_with = "longest_side_m")]
    height_m: Option<f64>,
    /// The real length of the object's box's longest side in metres, instead of its height.
    #[arg(long)]
    longest_side_m: Option<f64>,
    /// Model weights folder.
    #[arg(long, env = "AUTORECON_MODELS_DIR", default_value = "data/models")]
    models_dir: PathBuf,
}

#[cfg(feature = "worker")]
impl PipelineArgs {
    fn options(&self) -> anyhow::Result<autorecon_api::JobOptions> {
        let scale = (self.height_m.is_some() || self.longest_side_m.is_some()).then_some(
            autorecon_api::KnownSize {
                height_m: self.height_m,
                longest_side_m: self.longest_side_m,
            },
        );
        let options = autorecon_api::JobOptions {
            preset: self.preset,
            features: self.features,
            iterations: self.iterations,
            max_frames: self.max_frames,
            target_faces: self.target_faces,
            texture_format: self.texture_format,
            scale,
            webhook_url: None,
            webhook_events: Vec::new(),
        };
        options.validate().map_err(anyhow::Error::msg)?;
        Ok(options)
    }
}

#[cfg(feature = "worker")]
#[derive(Debug, Subcommand)]
enum ModelsCommand {
    /// Download the official DINOv2 ViT-S/14 checkpoint and convert it.
    Fetch {
        #[arg(long, default_value = autorecon_dinov2::WEIGHTS_URL)]
        url: String,
    },
    /// Convert a downloaded checkpoint (Hugging Face `facebook/dinov2-small` model.safetensors,
    /// or official torch-hub names in safetensors).
    Import { file: PathBuf },
    /// Show which weights are present.
    List,
}

#[derive(Debug, Subcommand)]
enum KeysCommand {
    /// Create a key; prints its webhook secret, then the key alone on the last line.
    Create {
        #[arg(long)]
        name: String,
        /// Requests per second (0: unlimited).
        #[arg(long, default_value_t = KeyLimits::default().rate_per_second)]
        rate: u32,
        /// Jobs queued or running at once (0: unlimited).
        #[arg(long, default_value_t = KeyLimits::default().max_active_jobs)]
        max_active_jobs: u32,
    },
    /// List keys (never their secrets).
    List,
    /// Revoke a key by id or name.
    Revoke { key: String },
    /// Replace a key's webhook signing secret and print the new one.
    RotateSecret { key: String },
}

fn main() -> anyhow::Result<()> {
    set_default_rayon_threads();
    let cli = Cli::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(run(cli))
}

/// Sets `RAYON_NUM_THREADS` to rayon's own default when it is unset: candle otherwise counts
/// the physical cores by parsing `/proc/cpuinfo` before every matrix product, a few percent of
/// a training step spent on one thread.
#[allow(unsafe_code)]
fn set_default_rayon_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return;
    }
    let threads = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    // SAFETY: no other thread exists yet, so nothing reads the environment concurrently.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    let file = cli.config.as_deref();
    match cli.command {
        Command::Serve(args) => serve_command(file, args, true).await,
        Command::Server(args) => serve_command(file, args, false).await,
        Command::Worker { common, work_dir } => {
            let config = load(file, &common, None, None, work_dir)?;
            init_logging(&config);
            worker(config).await
        }
        #[cfg(feature = "worker")]
        Command::RunStage { log_format } => {
            init_logging_as(log_format);
            autorecon_worker::isolation::die_with_parent().context("the stage process")?;
            tokio::task::spawn_blocking(|| {
                autorecon_worker::isolation::serve_stage(
                    std::io::BufReader::new(std::io::stdin()),
                    std::io::stdout().lock(),
                )
            })
            .await?
            .context("the stage process")
        }
        Command::Keys { common, command } => {
            let config = load(file, &common, None, None, None)?;
            keys(config, command).await
        }
        Command::Openapi => {
            println!("{}", autorecon_server::openapi_json());
            Ok(())
        }
        #[cfg(feature = "worker")]
        Command::Sfm {
            input,
            out,
            cameras,
            max_frames,
        } => {
            init_cli_logging();
            tokio::task::spawn_blocking(move || {
                science::sfm(&input, &out, cameras.as_deref(), max_frames)
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Decompose {
            sfm_dir,
            out,
            method,
            features,
            models_dir,
        } => {
            init_cli_logging();
            tokio::task::spawn_blocking(move || {
                science::decompose(&sfm_dir, &out, &method, features, &models_dir)
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Reconstruct {
            decompose_dir,
            out,
            preset,
            iterations,
            seed,
            train_config,
        } => {
            init_cli_logging();
            tokio::task::spawn_blocking(move || {
                science::reconstruct(
                    &decompose_dir,
                    &out,
                    preset,
                    iterations,
                    seed,
                    train_config.as_deref(),
                )
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Extract {
            reconstruct_dir,
            out,
            mask_refine_radius,
            mesh_resolution,
            target_faces,
            texture_format,
            hold_out_every,
        } => {
            init_cli_logging();
            let export = autorecon_pipeline::asset::ExportOptions {
                target_faces,
                texture_format,
                known_size: None,
                hold_out_every,
            };
            tokio::task::spawn_blocking(move || {
                science::extract(
                    &reconstruct_dir,
                    &out,
                    mask_refine_radius,
                    mesh_resolution.map(usize::from),
                    &export,
                )
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Models {
            command,
            models_dir,
        } => match command {
            ModelsCommand::Fetch { url } => models::fetch(&models_dir, &url).await,
            ModelsCommand::Import { file } => {
                tokio::task::spawn_blocking(move || models::import(&file, &models_dir)).await?
            }
            ModelsCommand::List => {
                tokio::task::spawn_blocking(move || models::list(&models_dir)).await?
            }
        },
        #[cfg(feature = "worker")]
        Command::TrainSegmenter {
            out,
            scenes,
            seed,
            frames,
            size,
            epochs,
            work,
            standardise_features,
        } => {
            init_cli_logging();
            let (width, height) = science::parse_size(&size)?;
            let args = train::TrainArgs {
                out,
                scenes,
                seed,
                frames,
                width,
                height,
                epochs,
                work,
                standardise_features,
            };
            tokio::task::spawn_blocking(move || train::train_segmenter(&args)).await?
        }
        #[cfg(feature = "worker")]
        Command::Run {
            input,
            out,
            pipeline,
            keep_work,
        } => {
            init_cli_logging();
            let options = pipeline.options()?;
            tokio::task::spawn_blocking(move || {
                run::run_command(&input, &out, &options, &pipeline.models_dir, keep_work)
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Eval {
            scene,
            result,
            dataset,
            out,
            reuse,
            pipeline,
            json,
        } => {
            init_cli_logging();
            tokio::task::spawn_blocking(move || match (dataset, scene, result) {
                (datasets, _, _) if !datasets.is_empty() => run::eval_dataset(
                    &datasets,
                    &out,
                    &pipeline.options()?,
                    &pipeline.models_dir,
                    reuse,
                    json.as_deref(),
                ),
                (_, Some(scene), Some(result)) => science::eval(&scene, &result, json.as_deref()),
                _ => bail!("eval needs --dataset, or --scene and --result"),
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Bench {
            work,
            seed,
            frames,
            size,
            pipeline,
        } => {
            init_cli_logging();
            let options = pipeline.options()?;
            tokio::task::spawn_blocking(move || {
                run::bench(&work, seed, frames, &size, &options, &pipeline.models_dir)
            })
            .await?
        }
        #[cfg(feature = "worker")]
        Command::Synth {
            out,
            seed,
            frames,
            size,
            mesh,
            shape,
            dark_base,
            edge_views,
            hard_set,
            only,
            no_video,
            phone,
        } => {
            tokio::task::spawn_blocking(move || {
                if hard_set {
                    return science::synth_hard_set(&out, &only, !no_video);
                }
                let object = match (mesh, shape) {
                    (Some(path), _) => autorecon_synth::ObjectSource::Mesh(path),
                    (None, Some(kind)) => autorecon_synth::ObjectSource::Shape(kind),
                    (None, None) => autorecon_synth::ObjectSource::Procedural,
                };
                let (width, height) = science::parse_size(&size)?;
                let base = if phone {
                    autorecon_synth::phone_capture(seed)
                } else {
                    autorecon_synth::SceneSpec::default()
                };
                let spec = autorecon_synth::SceneSpec {
                    seed,
                    frames,
                    width,
                    height,
                    object,
                    dark_base,
                    edge_views,
                    video: !no_video,
                    ..base
                };
                science::synth(&out, &spec)
            })
            .await?
        }
    }
}

async fn serve_command(
    file: Option<&std::path::Path>,
    args: ServeArgs,
    with_worker: bool,
) -> anyhow::Result<()> {
    let config = load(
        file,
        &args.common,
        args.bind,
        args.no_auth.then_some(false),
        None,
    )?;
    init_logging(&config);
    serve(config, with_worker).await
}

fn load(
    file: Option<&std::path::Path>,
    common: &Common,
    bind: Option<String>,
    auth: Option<bool>,
    work_dir: Option<PathBuf>,
) -> anyhow::Result<Config> {
    Config::load(
        file,
        &Overrides {
            data_dir: common.data_dir.clone(),
            bind,
            database_url: common.database_url.clone(),
            store_url: common.store_url.clone(),
            auth,
            work_dir,
        },
    )
}

fn init_logging(config: &Config) {
    init_logging_as(config.log_format);
}

fn init_logging_as(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("AUTORECON_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,sqlx=warn"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Json => builder.json().init(),
        LogFormat::Text => builder.init(),
    }
}

/// Warnings and errors only, for the one-shot commands that print their own progress.
#[cfg(feature = "worker")]
fn init_cli_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("AUTORECON_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

async fn open_stores(config: &Config) -> anyhow::Result<(JobStore, ArtifactStore)> {
    let store_url = config.store_url()?;
    let artifacts = ArtifactStore::from_url(&store_url)
        .with_context(|| format!("cannot open the artifact store {store_url}"))?;
    let store = open_database(config, &artifacts).await?;
    Ok((store, artifacts))
}

/// Written into the artifact store once it has a SQLite database beside it, so that a start
/// whose database file has vanished stops instead of creating an empty one over the jobs the
/// store still holds.
const DATABASE_MARKER: &str = "database.json";

async fn open_database(config: &Config, artifacts: &ArtifactStore) -> anyhow::Result<JobStore> {
    let database_url = config.database_url()?;
    let sqlite = autorecon_jobs::sqlite_path(&database_url);
    let marked = match &sqlite {
        Some(_) => artifacts
            .head(DATABASE_MARKER)
            .await
            .context("cannot read the artifact store")?
            .is_some(),
        None => false,
    };
    if let Some(path) = &sqlite
        && marked
        && !path.exists()
    {
        bail!(
            "the database {} does not exist, but the artifact store {} holds the jobs of one that did: \
             restore the database from a backup (README: backups) and start again, or remove {DATABASE_MARKER} \
             from the store to start with an empty database on purpose",
            path.display(),
            config.store_url()?
        );
    }
    let store = JobStore::connect(&database_url)
        .await
        .with_context(|| format!("cannot open the database {}", redact(&database_url)))?;
    if let Some(path) = &sqlite
        && !marked
    {
        let body = serde_json::json!({ "database": path.display().to_string() });
        artifacts
            .put_bytes(DATABASE_MARKER, body.to_string().into())
            .await
            .context("cannot write to the artifact store")?;
    }
    Ok(store)
}

fn redact(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut parsed) if parsed.password().is_some() => {
            let _ = parsed.set_password(Some("***"));
            parsed.to_string()
        }
        _ => url.to_string(),
    }
}

/// Fires on SIGTERM or Ctrl-C.
fn shutdown_signal() -> CancellationToken {
    let token = CancellationToken::new();
    let fire = token.clone();
    tokio::spawn(async move {
        let ctrl_c = tokio::signal::ctrl_c();
        #[cfg(unix)]
        {
            let mut term =
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                    Ok(term) => term,
                    Err(err) => {
                        tracing::error!(error = %err, "cannot listen for SIGTERM");
                        let _ = ctrl_c.await;
                        fire.cancel();
                        return;
                    }
                };
            tokio::select! {
                _ = ctrl_c => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = ctrl_c.await;
        tracing::info!("shutting down");
        fire.cancel();
    });
    token
}

fn server_config(config: &Config) -> anyhow::Result<ServerConfig> {
    let mut server = ServerConfig::new(config.data_dir.join("spool"));
    server.max_upload_bytes = config.max_upload_bytes;
    server.auth = config.auth;
    server.webhook_allow = config.webhook_allow();
    server.webhook_backoff = Backoff::parse(&config.webhook_backoff)
        .with_context(|| format!("invalid webhook_backoff {:?}", config.webhook_backoff))?;
    server.webhook_timeout = Config::seconds(config.webhook_timeout_seconds);
    server.poll_interval = Config::seconds(config.poll_seconds);
    server.max_attempts = config.max_attempts;
    server.retention = Config::seconds(config.retention_hours * 3600.0);
    server.key_cache_ttl = Config::seconds(config.key_cache_seconds);
    server.connections = autorecon_server::ConnectionLimits {
        header_read_timeout: Config::seconds(config.header_timeout_seconds),
        max_connections: connection_cap(config.max_connections),
    };
    server.body_idle_timeout = Config::seconds(config.body_idle_seconds);
    server.min_body_rate = autorecon_server::MinimumRate {
        bytes_per_second: config.min_body_bytes_per_second,
        window: server.body_idle_timeout * 2,
    };
    server.metrics_token = config.metrics_token.clone().filter(|t| !t.is_empty());
    server.cors_origins = autorecon_server::CorsOrigins::parse(&config.cors_origins)
        .context("invalid cors_origins")?;
    server.link_lifetime = Config::seconds(config.link_seconds);
    server.presigned_links = config.presigned_links;
    Ok(server)
}

/// Descriptors kept for what is not a connection: the database, the store, spool files,
/// tools' pipes.
const RESERVED_DESCRIPTORS: u64 = 128;

/// `wanted` connections, fewer where the descriptor limit (raised to its hard maximum first)
/// leaves less room.
fn connection_cap(wanted: usize) -> usize {
    let descriptors = match rlimit::increase_nofile_limit(u64::MAX) {
        Ok(limit) => limit,
        Err(err) => {
            tracing::warn!(error = %err, "cannot read the descriptor limit");
            return wanted;
        }
    };
    let room = usize::try_from(descriptors.saturating_sub(RESERVED_DESCRIPTORS).max(1))
        .unwrap_or(usize::MAX);
    if room < wanted {
        tracing::warn!(
            wanted,
            allowed = room,
            descriptors,
            "max_connections lowered to fit the descriptor limit"
        );
        return room;
    }
    wanted
}

async fn serve(config: Config, with_worker: bool) -> anyhow::Result<()> {
    autorecon_media::check_tools().context("the server checks uploads with ffprobe")?;
    let bind: SocketAddr = config
        .bind
        .parse()
        .with_context(|| format!("invalid bind address {:?}", config.bind))?;
    if !config.auth && !bind.ip().is_loopback() {
        bail!(
            "authentication can only be turned off on a loopback address, not {bind}: bind 127.0.0.1 or keep auth on"
        );
    }
    let (store, artifacts) = open_stores(&config).await?;
    let state = AppState::new(store.clone(), artifacts.clone(), server_config(&config)?).await?;
    let listener = tokio::net::TcpListener::bind(bind)
        .await
        .with_context(|| format!("cannot listen on {bind}"))?;
    let local = listener.local_addr()?;
    let shutdown = shutdown_signal();
    let mut workers = Vec::new();
    if with_worker {
        workers = spawn_workers(&config, store.clone(), artifacts.clone(), &shutdown).await?;
    }
    tracing::info!(address = %local, auth = config.auth, workers = workers.len(), "listening");
    println!("listening on http://{local}");
    let served = autorecon_server::serve(state, listener, shutdown.clone()).await;
    shutdown.cancel();
    for worker in workers {
        worker.await.context("worker task")??;
    }
    store.close().await;
    served
}

/// The external tools the pipeline runs, checked before any job is claimed.
#[cfg(feature = "worker")]
fn check_worker_tools() -> anyhow::Result<()> {
    autorecon_media::check_tools().context("the worker decodes videos with ffmpeg")?;
    autorecon_sfm::check_colmap().context("the worker runs structure from motion with colmap")?;
    Ok(())
}

/// Opens the device `choice` asks for and says which it is: `auto` without a GPU is the CPU,
/// `gpu` without any adapter an error.
#[cfg(feature = "worker")]
fn open_device(
    choice: autorecon_pipeline::DeviceChoice,
) -> anyhow::Result<autorecon_pipeline::DeviceReport> {
    let compute = autorecon_pipeline::Compute::select(choice)
        .with_context(|| format!("cannot open the device AUTORECON_DEVICE={choice} asks for"))?;
    Ok(compute.report(choice))
}

/// [`open_device`] off the async runtime: opening a Vulkan device blocks.
#[cfg(feature = "worker")]
async fn open_worker_device(
    choice: autorecon_pipeline::DeviceChoice,
) -> anyhow::Result<autorecon_pipeline::DeviceReport> {
    tokio::task::spawn_blocking(move || open_device(choice)).await?
}

/// Each stage runs in a child process of this binary (`autorecon run-stage`), so that cancel,
/// shutdown and the stage time limit can stop it wherever it is.
#[cfg(feature = "worker")]
fn worker_config(
    config: &Config,
    device: &autorecon_pipeline::DeviceReport,
) -> anyhow::Result<autorecon_worker::WorkerConfig> {
    let mut worker = autorecon_worker::WorkerConfig::new(config.work_dir());
    worker.lease = Config::seconds(config.lease_seconds);
    worker.heartbeat = Config::seconds(config.heartbeat_seconds);
    worker.poll_interval = Config::seconds(config.poll_seconds);
    worker.checkpoint_interval = Config::seconds(config.checkpoint_seconds);
    worker.stage_timeout = Config::seconds(config.stage_timeout_seconds);
    worker.models_dir = config.models_dir();
    worker.device = device.clone();
    let program = std::env::current_exe().context("cannot find this program to run stages")?;
    let log_format = match config.log_format {
        LogFormat::Json => "json",
        LogFormat::Text => "text",
    };
    worker.runner = autorecon_worker::StageRunner::Child {
        program,
        args: vec!["run-stage".into(), "--log-format".into(), log_format.into()],
    };
    Ok(worker)
}

#[cfg(feature = "worker")]
async fn spawn_workers(
    config: &Config,
    store: JobStore,
    artifacts: ArtifactStore,
    shutdown: &CancellationToken,
) -> anyhow::Result<Vec<tokio::task::JoinHandle<anyhow::Result<()>>>> {
    check_worker_tools()?;
    let device = open_worker_device(config.device).await?;
    let mut handles = Vec::new();
    for _ in 0..config.workers.max(1) {
        let worker = autorecon_worker::Worker::new(
            store.clone(),
            artifacts.clone(),
            worker_config(config, &device)?,
        );
        let shutdown = shutdown.clone();
        handles.push(tokio::spawn(async move { worker.run(shutdown).await }));
    }
    Ok(handles)
}

#[cfg(not(feature = "worker"))]
async fn spawn_workers(
    _config: &Config,
    _store: JobStore,
    _artifacts: ArtifactStore,
    _shutdown: &CancellationToken,
) -> anyhow::Result<Vec<tokio::task::JoinHandle<anyhow::Result<()>>>> {
    bail!("this build has no worker: run `autorecon server` and separate workers")
}

#[cfg(feature = "worker")]
async fn worker(config: Config) -> anyhow::Result<()> {
    check_worker_tools()?;
    let (store, artifacts) = open_stores(&config).await?;
    let shutdown = shutdown_signal();
    let device = open_worker_device(config.device).await?;
    let worker =
        autorecon_worker::Worker::new(store.clone(), artifacts, worker_config(&config, &device)?);
    let result = worker.run(shutdown).await;
    store.close().await;
    result
}

#[cfg(not(feature = "worker"))]
async fn worker(_config: Config) -> anyhow::Result<()> {
    bail!("this build has no worker: build autorecon with the worker feature")
}

async fn keys(config: Config, command: KeysCommand) -> anyhow::Result<()> {
    let (store, _) = open_stores(&config).await?;
    match command {
        KeysCommand::Create {
            name,
            rate,
            max_active_jobs,
        } => {
            let created = store
                .create_key(
                    &name,
                    KeyLimits {
                        rate_per_second: rate,
                        max_active_jobs,
                    },
                )
                .await?;
            eprintln!(
                "created key {} ({}); the key is shown once: keep it",
                created.key.name, created.key.id
            );
            println!("webhook_secret: {}", created.key.webhook_secret);
            println!("{}", created.secret);
        }
        KeysCommand::List => {
            println!("id\tname\tprefix\trate\tmax_active_jobs\tcreated\trevoked");
            for key in store.list_keys().await? {
                println!(
                    "{}\t{}\t{}…\t{}\t{}\t{}\t{}",
                    key.id,
                    key.name,
                    key.key_prefix,
                    key.limits.rate_per_second,
                    key.limits.max_active_jobs,
                    autorecon_jobs::format_time(key.created_at),
                    key.revoked_at
                        .map(autorecon_jobs::format_time)
                        .unwrap_or_else(|| "-".into())
                );
            }
        }
        KeysCommand::Revoke { key } => {
            let revoked = store.revoke_key(&key).await?;
            println!("revoked {} ({})", revoked.name, revoked.id);
        }
        KeysCommand::RotateSecret { key } => {
            let rotated = store.rotate_webhook_secret(&key).await?;
            println!("webhook_secret: {}", rotated.webhook_secret);
        }
    }
    store.close().await;
    Ok(())
}

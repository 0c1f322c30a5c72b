//! Media ingest for AutoRecon: checks uploaded videos (with ffprobe) and zips of frames
//! before any work starts, then turns them into the pipeline's working-resolution frames,
//! keeping the sharpest frame of each time bin when there are too many.
//!
//! Everything here is blocking and runs ffmpeg and ffprobe as child processes under a time
//! limit; a child is killed and reaped on timeout, on cancel and on error.

mod archive;
mod error;
mod frames;
mod ingest;
mod probe;
mod process;

pub use archive::{ZipInfo, ZipLimits, inspect_zip};
pub use error::MediaError;
pub use frames::{variance_of_laplacian, working_size};
pub use ingest::{
    IngestOptions, IngestReport, IngestedFrame, NoProgress, Progress, ingest_images_zip,
    ingest_images_zip_with_limits, ingest_video,
};
pub use probe::{MIN_FRAME_SIDE, ProbeLimits, VideoInfo, probe_video};
pub use process::check_tools;

//! DINOv2 ViT-S/14 on candle: the network ([`Dinov2`]), its weight files ([`import`]) and
//! the `dinov2` feature backend ([`Dinov2Backend`]), whose descriptors are the last
//! block's attention keys (6 heads × 64) and whose global prototype is the CLS token's key.
//!
//! [`select_backend`] builds the backend a job asks for, `dinov2` included; it lives here rather
//! than in `autorecon-features` because this crate depends on that one.

mod backend;
mod error;
pub mod import;
mod model;
mod posembed;

use std::path::Path;

use autorecon_api::FeatureBackend as BackendChoice;
use autorecon_features::{ColorBackend, FeatureBackend, FeatureError};

pub use backend::{Dinov2Backend, Dinov2Options, InputLayout, default_device};
pub use error::Dinov2Error;
pub use import::{WEIGHTS_URL, check_weights, default_weights_path, import_weights};
pub use model::{Activation, Dinov2, Dinov2Config, Dinov2Output, PosEmbedResize};

/// The backend a choice names, with default [`Dinov2Options`]:
/// `color`; `dinov2`, which needs the weights at [`default_weights_path`]; or `auto`,
/// which is `dinov2` when those weights exist and pass [`check_weights`], else `color`.
pub fn select_backend(
    choice: BackendChoice,
    models_dir: &Path,
) -> Result<Box<dyn FeatureBackend>, FeatureError> {
    select_backend_with(choice, models_dir, &Dinov2Options::default())
}

/// [`select_backend`] with explicit options for the `dinov2` backend.
pub fn select_backend_with(
    choice: BackendChoice,
    models_dir: &Path,
    options: &Dinov2Options,
) -> Result<Box<dyn FeatureBackend>, FeatureError> {
    let path = default_weights_path(models_dir);
    match choice {
        BackendChoice::Color => Ok(Box::new(ColorBackend)),
        BackendChoice::Auto => {
            if !path.is_file() {
                return Ok(Box::new(ColorBackend));
            }
            match check_weights(&path) {
                Ok(()) => Ok(Box::new(Dinov2Backend::load(&path, options.clone())?)),
                Err(e) => {
                    tracing::warn!(
                        path = %path.display(),
                        error = %e,
                        "dinov2 weights unusable, using the color backend"
                    );
                    Ok(Box::new(ColorBackend))
                }
            }
        }
        BackendChoice::Dinov2 => {
            if !path.is_file() {
                return Err(FeatureError::Unavailable(format!(
                    "the dinov2 backend needs weights at {}: run `autorecon models fetch` to \
                     download them, or `autorecon models import <model.safetensors>` to convert \
                     a file you have",
                    path.display()
                )));
            }
            if let Err(e) = check_weights(&path) {
                return Err(FeatureError::Unavailable(format!(
                    "the dinov2 weights at {} are unusable ({e}): fetch them again with \
                     `autorecon models fetch` or `autorecon models import <model.safetensors>`",
                    path.display()
                )));
            }
            Ok(Box::new(Dinov2Backend::load(&path, options.clone())?))
        }
    }
}

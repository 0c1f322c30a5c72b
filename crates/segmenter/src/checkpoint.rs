//! Checkpoints: one safetensors file, weights in f32, the configuration as JSON in the
//! file's metadata under `config` (with `format` = `autorecon-segmenter` and `version` = 1).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::{Segmenter, SegmenterConfig, SegmenterError};

const FORMAT: &str = "autorecon-segmenter";
const VERSION: &str = "1";

impl Segmenter {
    /// Writes the weights (as f32) and the configuration to one safetensors file. The file is
    /// written beside `path` and renamed into place.
    pub fn save(&self, path: &Path) -> Result<(), SegmenterError> {
        let config = serde_json::to_string(&self.config)
            .map_err(|e| SegmenterError::Config(format!("cannot serialise config: {e}")))?;
        let metadata = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("version".to_string(), VERSION.to_string()),
            ("config".to_string(), config),
        ]);
        let tensors: Vec<(String, Tensor)> = {
            let data = self.varmap.data().lock().expect("varmap lock poisoned");
            let mut named: Vec<(String, Tensor)> = data
                .iter()
                .map(|(name, var)| Ok((name.clone(), var.as_tensor().to_dtype(DType::F32)?)))
                .collect::<candle_core::Result<_>>()?;
            named.sort_by(|a, b| a.0.cmp(&b.0));
            named
        };
        let bytes =
            safetensors::serialize(tensors, Some(metadata)).map_err(candle_core::Error::from)?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".partial");
        let tmp = std::path::PathBuf::from(tmp);
        let io = |source| SegmenterError::Io {
            path: path.to_path_buf(),
            source,
        };
        std::fs::write(&tmp, bytes).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Loads a checkpoint written by [`Segmenter::save`] onto `device` (as f32). Fails with
    /// [`SegmenterError::CheckpointInputDim`] when it was trained on features of another
    /// dimension than `input_dim`.
    pub fn load(path: &Path, input_dim: usize, device: &Device) -> Result<Self, SegmenterError> {
        let bytes = std::fs::read(path).map_err(|source| SegmenterError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&bytes, path, input_dim, device)
    }

    /// [`Segmenter::load`] from the bytes of a checkpoint file (for example one built into the
    /// binary); errors name the source `<memory>`.
    pub fn from_bytes(
        bytes: &[u8],
        input_dim: usize,
        device: &Device,
    ) -> Result<Self, SegmenterError> {
        Self::parse(bytes, Path::new("<memory>"), input_dim, device)
    }

    fn parse(
        bytes: &[u8],
        path: &Path,
        input_dim: usize,
        device: &Device,
    ) -> Result<Self, SegmenterError> {
        let invalid = |reason: String| SegmenterError::Checkpoint {
            path: path.to_path_buf(),
            reason,
        };
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| invalid(format!("not a safetensors file: {e}")))?;
        let metadata = header
            .metadata()
            .as_ref()
            .ok_or_else(|| invalid("no metadata".into()))?;
        if metadata.get("format").map(String::as_str) != Some(FORMAT) {
            return Err(invalid(format!("metadata format is not {FORMAT}")));
        }
        if metadata.get("version").map(String::as_str) != Some(VERSION) {
            return Err(invalid(format!(
                "unsupported version {:?}",
                metadata.get("version")
            )));
        }
        let config: SegmenterConfig = serde_json::from_str(
            metadata
                .get("config")
                .ok_or_else(|| invalid("no config in metadata".into()))?,
        )
        .map_err(|e| invalid(format!("bad config: {e}")))?;
        if config.input_dim != input_dim {
            return Err(SegmenterError::CheckpointInputDim {
                path: path.to_path_buf(),
                expected: input_dim,
                found: config.input_dim,
            });
        }
        config
            .validate()
            .map_err(|e| invalid(format!("bad config: {e}")))?;
        let mut tensors = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| invalid(format!("cannot read tensors: {e}")))?;
        let model = Segmenter::new(config, device, 0)?;
        {
            let data = model.varmap.data().lock().expect("varmap lock poisoned");
            for (name, var) in data.iter() {
                let tensor = tensors
                    .remove(name)
                    .ok_or_else(|| invalid(format!("missing tensor {name}")))?;
                if tensor.dims() != var.dims() {
                    return Err(invalid(format!(
                        "tensor {name} has shape {:?}, expected {:?}",
                        tensor.dims(),
                        var.dims()
                    )));
                }
                var.set(&tensor.to_dtype(var.dtype())?)?;
            }
        }
        if let Some(name) = tensors.keys().min() {
            return Err(invalid(format!("unexpected tensor {name}")));
        }
        Ok(model)
    }
}

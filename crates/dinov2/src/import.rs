//! Weight files: where they live, how to check them, and converting the Hugging Face
//! `facebook/dinov2-small` checkpoint into the official names the model loads.
//!
//! The model reads one safetensors file in the official torch-hub naming (`pos_embed`,
//! `blocks.{i}.attn.qkv.weight`, ...), stored as f32 at [`default_weights_path`]. The
//! Hugging Face file at [`WEIGHTS_URL`] has other names and separate query, key and value
//! projections; [`import_weights`] fuses them into `qkv` and writes our file. A downloader
//! saves the Hugging Face file anywhere, then calls [`import_weights`] with the default path
//! as destination.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::error::Dinov2Error;
use crate::model::Dinov2Config;

/// Where the Hugging Face ViT-S/14 weights can be downloaded (Apache-2.0, about 88 MB).
pub const WEIGHTS_URL: &str =
    "https://huggingface.co/facebook/dinov2-small/resolve/main/model.safetensors";

/// File name of the converted weights inside the models directory.
pub const WEIGHTS_FILE: &str = "dinov2_vits14.safetensors";

/// The download URL of the weights [`import_weights`] converts.
pub fn fetch_url() -> &'static str {
    WEIGHTS_URL
}

/// Where the converted ViT-S/14 weights are expected: `models_dir/dinov2_vits14.safetensors`.
pub fn default_weights_path(models_dir: &Path) -> PathBuf {
    models_dir.join(WEIGHTS_FILE)
}

/// The naming scheme of a weight file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// The official torch-hub names, which the model loads.
    Official,
    /// The Hugging Face transformers names (`embeddings.*`, `encoder.layer.*`).
    HuggingFace,
}

/// Every tensor the model needs in official naming, with its shape.
pub fn expected_shapes(cfg: &Dinov2Config) -> Vec<(String, Vec<usize>)> {
    let d = cfg.embed_dim;
    let h = d * cfg.mlp_ratio;
    let p = cfg.patch_size;
    let mut v = vec![
        ("cls_token".to_string(), vec![1, 1, d]),
        (
            "pos_embed".to_string(),
            vec![1, cfg.pos_grid * cfg.pos_grid + 1, d],
        ),
        ("patch_embed.proj.weight".to_string(), vec![d, 3, p, p]),
        ("patch_embed.proj.bias".to_string(), vec![d]),
        ("norm.weight".to_string(), vec![d]),
        ("norm.bias".to_string(), vec![d]),
    ];
    for i in 0..cfg.depth {
        let b = format!("blocks.{i}");
        for (name, shape) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attn.qkv.weight", vec![3 * d, d]),
            ("attn.qkv.bias", vec![3 * d]),
            ("attn.proj.weight", vec![d, d]),
            ("attn.proj.bias", vec![d]),
            ("ls1.gamma", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![h, d]),
            ("mlp.fc1.bias", vec![h]),
            ("mlp.fc2.weight", vec![d, h]),
            ("mlp.fc2.bias", vec![d]),
            ("ls2.gamma", vec![d]),
        ] {
            v.push((format!("{b}.{name}"), shape));
        }
    }
    v
}

/// Shape of the optional `mask_token` (loaded by the official code, unused here).
fn mask_token_shape(cfg: &Dinov2Config) -> Vec<usize> {
    vec![1, cfg.embed_dim]
}

/// Tells the naming of a set of tensor names, if it is one of the two known ones.
pub fn detect_naming<'a>(names: impl IntoIterator<Item = &'a str>) -> Option<Naming> {
    for n in names {
        if n == "pos_embed" || n.starts_with("blocks.") {
            return Some(Naming::Official);
        }
        let n = n.strip_prefix("dinov2.").unwrap_or(n);
        if n.starts_with("embeddings.") || n.starts_with("encoder.layer.") {
            return Some(Naming::HuggingFace);
        }
    }
    None
}

fn is_float(dtype: safetensors::Dtype) -> bool {
    use safetensors::Dtype::*;
    matches!(dtype, F16 | BF16 | F32 | F64)
}

fn read(path: &Path) -> Result<Vec<u8>, Dinov2Error> {
    std::fs::read(path).map_err(|source| Dinov2Error::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// Checks that `path` is a complete safetensors file in official naming with every tensor
/// of ViT-S/14 at the right shape and a floating-point dtype.
pub fn check_weights(path: &Path) -> Result<(), Dinov2Error> {
    check_weights_for(path, &Dinov2Config::vit_small())
}

/// [`check_weights`] for another architecture.
pub fn check_weights_for(path: &Path, cfg: &Dinov2Config) -> Result<(), Dinov2Error> {
    let bytes = read(path)?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|source| Dinov2Error::Format {
            path: path.to_path_buf(),
            source,
        })?;
    let tensors = meta.tensors();
    let mut infos: HashMap<&str, (Vec<usize>, safetensors::Dtype)> = tensors
        .iter()
        .map(|(k, v)| (k.as_str(), (v.shape.clone(), v.dtype)))
        .collect();
    if detect_naming(infos.keys().copied()) == Some(Naming::HuggingFace) {
        return Err(Dinov2Error::NeedsImport(path.to_path_buf()));
    }
    let mut expected = expected_shapes(cfg);
    if infos.contains_key("mask_token") {
        expected.push(("mask_token".into(), mask_token_shape(cfg)));
    }
    for (name, shape) in expected {
        let Some((found, dtype)) = infos.remove(name.as_str()) else {
            return Err(Dinov2Error::MissingTensor(name));
        };
        if found != shape {
            return Err(Dinov2Error::Shape {
                name,
                expected: shape,
                found,
            });
        }
        if !is_float(dtype) {
            return Err(Dinov2Error::Dtype {
                name,
                dtype: format!("{dtype:?}"),
            });
        }
    }
    Ok(())
}

/// Checks tensors already in official naming and returns them as f32, dropping tensors the
/// model does not use (a classification head, for instance).
pub fn validate_official(
    mut tensors: HashMap<String, Tensor>,
    cfg: &Dinov2Config,
) -> Result<HashMap<String, Tensor>, Dinov2Error> {
    let mut expected = expected_shapes(cfg);
    if tensors.contains_key("mask_token") {
        expected.push(("mask_token".into(), mask_token_shape(cfg)));
    }
    let mut out = HashMap::with_capacity(expected.len());
    for (name, shape) in expected {
        let t = tensors
            .remove(&name)
            .ok_or_else(|| Dinov2Error::MissingTensor(name.clone()))?;
        if t.dims() != shape.as_slice() {
            return Err(Dinov2Error::Shape {
                name,
                expected: shape,
                found: t.dims().to_vec(),
            });
        }
        if !t.dtype().is_float() {
            return Err(Dinov2Error::Dtype {
                name,
                dtype: t.dtype().as_str().to_string(),
            });
        }
        out.insert(name, t.to_dtype(DType::F32)?);
    }
    Ok(out)
}

/// Renames Hugging Face tensors to official names, fusing query, key and value into `qkv`,
/// then validates them like [`validate_official`].
pub fn convert_hf(
    tensors: HashMap<String, Tensor>,
    cfg: &Dinov2Config,
) -> Result<HashMap<String, Tensor>, Dinov2Error> {
    let mut hf: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| match k.strip_prefix("dinov2.") {
            Some(rest) => (rest.to_string(), v),
            None => (k, v),
        })
        .collect();
    let mut take = |name: &str| {
        hf.remove(name)
            .ok_or_else(|| Dinov2Error::MissingTensor(name.to_string()))
    };
    let mut out = HashMap::new();
    for (ours, theirs) in [
        ("cls_token", "embeddings.cls_token"),
        ("pos_embed", "embeddings.position_embeddings"),
        (
            "patch_embed.proj.weight",
            "embeddings.patch_embeddings.projection.weight",
        ),
        (
            "patch_embed.proj.bias",
            "embeddings.patch_embeddings.projection.bias",
        ),
        ("norm.weight", "layernorm.weight"),
        ("norm.bias", "layernorm.bias"),
    ] {
        out.insert(ours.to_string(), take(theirs)?);
    }
    if let Ok(mask) = take("embeddings.mask_token") {
        out.insert("mask_token".to_string(), mask);
    }
    for i in 0..cfg.depth {
        let l = format!("encoder.layer.{i}");
        let b = format!("blocks.{i}");
        for kind in ["weight", "bias"] {
            let q = take(&format!("{l}.attention.attention.query.{kind}"))?;
            let k = take(&format!("{l}.attention.attention.key.{kind}"))?;
            let v = take(&format!("{l}.attention.attention.value.{kind}"))?;
            let qkv = Tensor::cat(&[&q, &k, &v], 0)?;
            out.insert(format!("{b}.attn.qkv.{kind}"), qkv);
            for (ours, theirs) in [
                ("attn.proj", "attention.output.dense"),
                ("norm1", "norm1"),
                ("norm2", "norm2"),
                ("mlp.fc1", "mlp.fc1"),
                ("mlp.fc2", "mlp.fc2"),
            ] {
                out.insert(
                    format!("{b}.{ours}.{kind}"),
                    take(&format!("{l}.{theirs}.{kind}"))?,
                );
            }
        }
        out.insert(
            format!("{b}.ls1.gamma"),
            take(&format!("{l}.layer_scale1.lambda1"))?,
        );
        out.insert(
            format!("{b}.ls2.gamma"),
            take(&format!("{l}.layer_scale2.lambda1"))?,
        );
    }
    validate_official(out, cfg)
}

/// Converts the safetensors file `src` (Hugging Face or official naming) to a validated
/// f32 file in official naming at `dst`, written through a temporary file and renamed, so a
/// failed import never leaves a partial `dst`. Returns the naming `src` had.
pub fn import_weights(src: &Path, dst: &Path) -> Result<Naming, Dinov2Error> {
    import_weights_for(src, dst, &Dinov2Config::vit_small())
}

/// [`import_weights`] for another architecture.
pub fn import_weights_for(
    src: &Path,
    dst: &Path,
    cfg: &Dinov2Config,
) -> Result<Naming, Dinov2Error> {
    let bytes = read(src)?;
    safetensors::SafeTensors::read_metadata(&bytes).map_err(|source| Dinov2Error::Format {
        path: src.to_path_buf(),
        source,
    })?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    drop(bytes);
    let naming =
        detect_naming(tensors.keys().map(String::as_str)).ok_or(Dinov2Error::UnknownNaming)?;
    let ours = match naming {
        Naming::Official => validate_official(tensors, cfg)?,
        Naming::HuggingFace => convert_hf(tensors, cfg)?,
    };
    save(&ours, dst)?;
    Ok(naming)
}

/// Writes tensors to `dst` through a temporary file in the same folder.
pub fn save(tensors: &HashMap<String, Tensor>, dst: &Path) -> Result<(), Dinov2Error> {
    let write_err = |source| Dinov2Error::Write {
        path: dst.to_path_buf(),
        source,
    };
    if let Some(dir) = dst.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(write_err)?;
    }
    let mut tmp = dst.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    if let Err(e) = candle_core::safetensors::save(tensors, &tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.into());
    }
    std::fs::rename(&tmp, dst).map_err(write_err)
}

/// Random weights with the names and shapes of `cfg` in official naming, for tests and
/// benchmarks: unit-scale LayerNorms, small projections, LayerScale around 0.1.
pub fn random_weights(
    cfg: &Dinov2Config,
    device: &Device,
) -> Result<HashMap<String, Tensor>, Dinov2Error> {
    let mut out = HashMap::new();
    for (name, shape) in expected_shapes(cfg) {
        let fan_in = if shape.len() >= 2 {
            shape[1..].iter().product::<usize>()
        } else {
            1
        };
        let t = if name.ends_with("norm1.weight")
            || name.ends_with("norm2.weight")
            || name == "norm.weight"
        {
            (Tensor::randn(0f32, 0.1, shape, device)? + 1.0)?
        } else if name.ends_with(".gamma") {
            (Tensor::randn(0f32, 0.05, shape, device)? + 0.1)?
        } else if name.ends_with(".weight") {
            Tensor::randn(0f32, 1.0 / (fan_in as f32).sqrt(), shape, device)?
        } else if name.ends_with(".bias") {
            Tensor::randn(0f32, 0.02, shape, device)?
        } else {
            // cls_token, pos_embed
            Tensor::randn(0f32, 0.5, shape, device)?
        };
        out.insert(name, t);
    }
    out.insert(
        "mask_token".into(),
        Tensor::zeros(mask_token_shape(cfg), DType::F32, device)?,
    );
    Ok(out)
}

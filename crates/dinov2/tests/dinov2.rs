//! The DINOv2 module against candle-transformers' implementation, its shapes, batching and
//! position-embedding resize, weight import and checks, the backend's geometry and
//! `select_backend`. All weights are random and generated here.

use std::collections::HashMap;
use std::path::Path;

use autorecon_api::FeatureBackend as BackendChoice;
use autorecon_dinov2::import::{self, Naming, check_weights_for, import_weights_for};
use autorecon_dinov2::{
    Activation, Dinov2, Dinov2Backend, Dinov2Config, Dinov2Error, Dinov2Options, PosEmbedResize,
    check_weights, default_weights_path, import_weights, select_backend,
};
use autorecon_features::{FeatureBackend, FeatureError};
use candle_core::{D, DType, Device, IndexOp, Module, Tensor};
use candle_nn::VarBuilder;
use image::{Rgb, RgbImage};

const CPU: Device = Device::Cpu;

/// A small network with the ViT-S layout of names (6 heads of 4, 2 blocks).
fn tiny() -> Dinov2Config {
    Dinov2Config {
        embed_dim: 24,
        depth: 2,
        ..Dinov2Config::vit_small()
    }
}

fn model(cfg: &Dinov2Config, weights: &HashMap<String, Tensor>) -> Dinov2 {
    let vb = VarBuilder::from_tensors(weights.clone(), DType::F32, &CPU);
    Dinov2::new(cfg.clone(), vb).unwrap()
}

/// max |a - b| / max |b|.
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let scale = b.abs().unwrap().max_all().unwrap();
    diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap()
}

fn random_image(w: u32, h: u32, seed: u32) -> RgbImage {
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    RgbImage::from_fn(w, h, |x, y| {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        // Smooth structure plus noise.
        let v = |k: u32| (((x * k + y * (k + 3)) / 7 + (s >> 24)) % 256) as u8;
        Rgb([v(3), v(5), v(11)])
    })
}

/// The Hugging Face names for official-named tensors (the inverse of the import).
fn to_hf(ours: &HashMap<String, Tensor>, depth: usize) -> HashMap<String, Tensor> {
    let mut hf = HashMap::new();
    let get = |n: &str| ours[n].clone();
    hf.insert("embeddings.cls_token".into(), get("cls_token"));
    hf.insert("embeddings.mask_token".into(), get("mask_token"));
    hf.insert("embeddings.position_embeddings".into(), get("pos_embed"));
    for kind in ["weight", "bias"] {
        hf.insert(
            format!("embeddings.patch_embeddings.projection.{kind}"),
            get(&format!("patch_embed.proj.{kind}")),
        );
        hf.insert(format!("layernorm.{kind}"), get(&format!("norm.{kind}")));
        for i in 0..depth {
            let (l, b) = (format!("encoder.layer.{i}"), format!("blocks.{i}"));
            let qkv = get(&format!("{b}.attn.qkv.{kind}"));
            let d = qkv.dim(0).unwrap() / 3;
            for (j, n) in ["query", "key", "value"].iter().enumerate() {
                hf.insert(
                    format!("{l}.attention.attention.{n}.{kind}"),
                    qkv.narrow(0, j * d, d).unwrap().contiguous().unwrap(),
                );
            }
            for (theirs, ours) in [
                ("attention.output.dense", "attn.proj"),
                ("norm1", "norm1"),
                ("norm2", "norm2"),
                ("mlp.fc1", "mlp.fc1"),
                ("mlp.fc2", "mlp.fc2"),
            ] {
                hf.insert(
                    format!("{l}.{theirs}.{kind}"),
                    get(&format!("{b}.{ours}.{kind}")),
                );
            }
        }
    }
    for i in 0..depth {
        let (l, b) = (format!("encoder.layer.{i}"), format!("blocks.{i}"));
        hf.insert(
            format!("{l}.layer_scale1.lambda1"),
            get(&format!("{b}.ls1.gamma")),
        );
        hf.insert(
            format!("{l}.layer_scale2.lambda1"),
            get(&format!("{b}.ls2.gamma")),
        );
    }
    hf
}

#[test]
fn matches_candle_transformers_at_518() {
    let cfg = Dinov2Config::vit_small().candle_transformers_compatible();
    let mut w = import::random_weights(&cfg, &CPU).unwrap();
    w.insert(
        "head.weight".into(),
        Tensor::randn(0f32, 0.03, (1000, 768), &CPU).unwrap(),
    );
    w.insert(
        "head.bias".into(),
        Tensor::randn(0f32, 0.03, 1000, &CPU).unwrap(),
    );
    let vb = VarBuilder::from_tensors(w.clone(), DType::F32, &CPU);
    let oracle = candle_transformers::models::dinov2::vit_small(vb).unwrap();
    let ours = model(&cfg, &w);
    let xs = Tensor::randn(0f32, 1.0, (1, 3, 518, 518), &CPU).unwrap();

    let out = ours.forward(&xs).unwrap();
    assert_eq!(out.grid, (37, 37));
    // The oracle's raw outputs of blocks 10 and 11 (patch tokens; it does not return the
    // CLS token there) and its classification head, the only way it exposes CLS.
    let raw = oracle
        .get_intermediate_layers(&xs, &[10, 11], false, false, false)
        .unwrap();
    let (x10, x11) = (raw.i(0).unwrap(), raw.i(1).unwrap());
    let ln = |name: &str| {
        candle_nn::LayerNorm::new(
            w[&format!("{name}.weight")].clone(),
            w[&format!("{name}.bias")].clone(),
            1e-5,
        )
    };
    // Final normalised patch tokens.
    let theirs = ln("norm").forward(&x11).unwrap();
    let patches = out.tokens.i((.., 1..)).unwrap();
    let r = rel_diff(&patches, &theirs);
    assert!(r < 1e-4, "patch tokens differ by {r}");
    // The CLS token through the head: head(cat(cls, mean of patch tokens)).
    let head = candle_nn::Linear::new(w["head.weight"].clone(), Some(w["head.bias"].clone()));
    let feats = Tensor::cat(
        &[out.tokens.i((.., 0)).unwrap(), patches.mean(1).unwrap()],
        D::Minus1,
    )
    .unwrap();
    let r = rel_diff(
        &head.forward(&feats).unwrap(),
        &oracle.forward(&xs).unwrap(),
    );
    assert!(r < 1e-4, "head outputs differ by {r}");
    // Keys of the last block: its norm1 and the key rows of qkv on the block-10 output.
    let k = candle_nn::Linear::new(
        w["blocks.11.attn.qkv.weight"].narrow(0, 384, 384).unwrap(),
        Some(w["blocks.11.attn.qkv.bias"].narrow(0, 384, 384).unwrap()),
    );
    let expected = k
        .forward(&ln("blocks.11.norm1").forward(&x10).unwrap())
        .unwrap();
    let keys = out.keys.i((.., 1..)).unwrap().flatten_from(2).unwrap();
    let r = rel_diff(&keys, &expected);
    assert!(r < 1e-4, "keys differ by {r}");
}

#[test]
fn official_numerics_differ_from_the_oracle_settings() {
    // Same weights and resize: the exact GELU is close to, not the same as, the tanh one.
    let tanh = Dinov2Config::vit_small().candle_transformers_compatible();
    let erf = Dinov2Config {
        activation: Activation::GeluErf,
        ..tanh.clone()
    };
    let w = import::random_weights(&tanh, &CPU).unwrap();
    let xs = Tensor::randn(0f32, 1.0, (1, 3, 56, 70), &CPU).unwrap();
    let a = model(&erf, &w).forward(&xs).unwrap().tokens;
    let b = model(&tanh, &w).forward(&xs).unwrap().tokens;
    let r = rel_diff(&a, &b);
    assert!(r > 1e-6 && r < 0.05, "relative difference {r}");
    // The bicubic resize of the official code is not the nearest-neighbour one.
    let bicubic = Dinov2Config {
        pos_resize: PosEmbedResize::Bicubic,
        ..tanh.clone()
    };
    let c = model(&bicubic, &w).forward(&xs).unwrap().tokens;
    assert!(rel_diff(&c, &b) > 1e-3);
}

#[test]
fn keys_have_six_heads_of_64() {
    let cfg = Dinov2Config::vit_small();
    let m = model(&cfg, &import::random_weights(&cfg, &CPU).unwrap());
    // 50 x 40 pads to 56 x 42: a 4 x 3 grid.
    let xs = Tensor::randn(0f32, 1.0, (1, 3, 40, 50), &CPU).unwrap();
    let out = m.forward(&xs).unwrap();
    assert_eq!(out.grid, (3, 4));
    assert_eq!(out.keys.dims(), &[1, 13, 6, 64]);
    assert_eq!(out.tokens.dims(), &[1, 13, 384]);
    // The keys-only path agrees with the full forward pass.
    let (fast, grid) = m.forward_keys(&xs).unwrap();
    assert_eq!(grid, (3, 4));
    assert!(rel_diff(&fast, &out.keys) < 1e-5);
    let b = Dinov2Backend::from_model(m, Dinov2Options::default()).unwrap();
    assert_eq!((b.name(), b.heads(), b.head_dim()), ("dinov2", 6, 64));
}

#[test]
fn grid_of_480x360_at_stride_14_and_7() {
    let cfg = tiny();
    let w = import::random_weights(&cfg, &CPU).unwrap();
    let image = random_image(480, 360, 1);
    for (stride, grid, canvas) in [(14, (35, 26), (490, 364)), (7, (69, 51), (490, 364))] {
        assert_eq!(
            cfg.clone().with_stride(stride).grid(360, 480),
            (grid.1, grid.0)
        );
        let options = Dinov2Options {
            stride,
            ..Default::default()
        };
        let b = Dinov2Backend::from_model(model(&cfg, &w), options).unwrap();
        let l = b.layout(480, 360);
        assert_eq!((l.canvas_width, l.canvas_height), canvas);
        assert_eq!((l.grid_width, l.grid_height), grid);
        assert_eq!((l.scale, l.stride), (1.0, stride as f64));
        let map = b.extract(&image).unwrap();
        assert_eq!((map.grid_width, map.grid_height), grid);
        assert_eq!(map.stride, stride as f64);
        assert_eq!((map.heads, map.head_dim), (6, 4));
        assert_eq!(map.data.len(), grid.0 * grid.1 * 24);
        assert_eq!(map.prototype.len(), 24);
    }
    // A larger frame is scaled to a 480 long side; the stride is in original pixels.
    let b = Dinov2Backend::from_model(model(&cfg, &w), Dinov2Options::default()).unwrap();
    let l = b.layout(960, 720);
    assert_eq!((l.scale, l.stride), (0.5, 28.0));
    assert_eq!((l.grid_width, l.grid_height), (35, 26));
}

#[test]
fn preprocessing_places_pixels_at_the_layout_offset() {
    let cfg = tiny();
    let w = import::random_weights(&cfg, &CPU).unwrap();
    // A white column at x = 100 on black, 200 x 150 (long side kept).
    let image = RgbImage::from_fn(
        200,
        150,
        |x, _| {
            if x == 100 { Rgb([255; 3]) } else { Rgb([0; 3]) }
        },
    );
    let white = (1.0 - 0.485) / 0.229;
    let black = -0.485 / 0.229;
    // (stride, [(canvas column, share of the white pixel)])
    for (stride, expect) in [(14, vec![(100, 1.0)]), (7, vec![(103, 0.5), (104, 0.5)])] {
        let options = Dinov2Options {
            stride,
            long_side: 200,
            ..Default::default()
        };
        let b = Dinov2Backend::from_model(model(&cfg, &w), options).unwrap();
        let (data, l) = b.preprocess(&image).unwrap();
        let row = &data[20 * l.canvas_width..21 * l.canvas_width]; // red, canvas row 20
        for (x, v) in expect {
            let v = black + v * (white - black);
            assert!(
                (row[x] - v).abs() < 1e-4,
                "stride {stride} column {x}: {}",
                row[x]
            );
        }
        // Padding is zero: right of the image and, at stride 7, left of it.
        assert_eq!(row[l.canvas_width - 1], 0.0);
        if stride == 7 {
            assert_eq!(row[2], 0.0);
            assert!((row[3] - black).abs() < 1e-4);
        }
        // Cell g's centre maps back to original (g + 0.5) * stride: the white column
        // (centre 100.5) falls in the cell whose centre is nearest.
        let g = (100.5 / l.stride - 0.5).round() as usize;
        let centre = (g * stride) as f64 + 7.0 - l.offset;
        assert!((centre - (g as f64 + 0.5) * l.stride).abs() < 1e-9);
    }
}

#[test]
fn batching_equals_one_by_one() {
    let cfg = Dinov2Config::vit_small();
    let w = import::random_weights(&cfg, &CPU).unwrap();
    let m = model(&cfg, &w);
    let a = Tensor::randn(0f32, 1.0, (1, 3, 42, 56), &CPU).unwrap();
    let b = Tensor::randn(0f32, 1.0, (1, 3, 42, 56), &CPU).unwrap();
    let both = m.forward(&Tensor::cat(&[&a, &b], 0).unwrap()).unwrap();
    for (i, x) in [a, b].iter().enumerate() {
        let one = m.forward(x).unwrap();
        assert!(rel_diff(&both.tokens.i(i..i + 1).unwrap(), &one.tokens) < 1e-5);
        assert!(rel_diff(&both.keys.i(i..i + 1).unwrap(), &one.keys) < 1e-5);
    }
    // Through the backend, with a third image of another size in between.
    let options = Dinov2Options {
        long_side: 70,
        ..Default::default()
    };
    let backend = Dinov2Backend::from_model(m, options).unwrap();
    let images = [
        random_image(70, 50, 1),
        random_image(70, 50, 2),
        random_image(50, 70, 3),
    ];
    let maps = backend.extract_batch(&images).unwrap();
    assert_eq!(maps.len(), 3);
    for (im, map) in images.iter().zip(&maps) {
        let one = backend.extract(im).unwrap();
        assert_eq!(
            (one.grid_width, one.grid_height),
            (map.grid_width, map.grid_height)
        );
        let diff = one
            .data
            .iter()
            .zip(&map.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        let scale = one.data.iter().map(|x| x.abs()).fold(0.0, f32::max);
        assert!(diff <= 1e-5 * scale, "{diff} vs {scale}");
        assert_eq!(one.prototype.len(), 384);
    }
    assert_eq!((maps[2].grid_width, maps[2].grid_height), (4, 5));
}

#[test]
fn pos_embed_resize() {
    let cfg = tiny();
    let mut w = import::random_weights(&cfg, &CPU).unwrap();
    for resize in [PosEmbedResize::Bicubic, PosEmbedResize::Nearest] {
        let c = Dinov2Config {
            pos_resize: resize,
            ..cfg.clone()
        };
        let m = model(&c, &w);
        let same = m.interpolate_pos_embed(37, 37).unwrap();
        assert_eq!(rel_diff(&same, &w["pos_embed"]), 0.0);
        assert_eq!(
            m.interpolate_pos_embed(26, 35).unwrap().dims(),
            &[1, 26 * 35 + 1, 24]
        );
    }
    // A constant field stays constant (bicubic weights sum to one), CLS is kept.
    let mut pos = Tensor::full(0.25f32, (1, 37 * 37 + 1, 24), &CPU).unwrap();
    pos = pos
        .slice_assign(
            &[0..1, 0..1, 0..24],
            &Tensor::full(3.0f32, (1, 1, 24), &CPU).unwrap(),
        )
        .unwrap();
    w.insert("pos_embed".into(), pos);
    let m = model(&cfg, &w);
    let p = m.interpolate_pos_embed(51, 69).unwrap();
    let cls = p.i((0, 0)).unwrap().to_vec1::<f32>().unwrap();
    assert!(cls.iter().all(|&v| v == 3.0));
    let rest = p
        .i((0, 1..))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(rest.iter().all(|v| (v - 0.25).abs() < 1e-6));
}

fn write(weights: &HashMap<String, Tensor>, path: &Path) {
    candle_core::safetensors::save(weights, path).unwrap();
}

#[test]
fn hugging_face_import_gives_the_same_model() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Dinov2Config::vit_small();
    let w = import::random_weights(&cfg, &CPU).unwrap();
    let official = dir.path().join("official.safetensors");
    let hf = dir.path().join("model.safetensors");
    write(&w, &official);
    write(&to_hf(&w, cfg.depth), &hf);
    check_weights(&official).unwrap();
    assert!(
        check_weights(&hf)
            .unwrap_err()
            .to_string()
            .contains("hugging face naming")
    );

    let models = dir.path().join("models");
    let dst = default_weights_path(&models);
    assert_eq!(dst, models.join("dinov2_vits14.safetensors"));
    assert_eq!(import_weights(&hf, &dst).unwrap(), Naming::HuggingFace);
    check_weights(&dst).unwrap();
    let passed = dir.path().join("passed.safetensors");
    assert_eq!(
        import_weights(&official, &passed).unwrap(),
        Naming::Official
    );

    let xs = Tensor::randn(0f32, 1.0, (1, 3, 42, 56), &CPU).unwrap();
    let reference = model(&cfg, &w).forward(&xs).unwrap();
    for path in [&dst, &passed] {
        let loaded = candle_core::safetensors::load(path, &CPU).unwrap();
        let out = model(&cfg, &loaded).forward(&xs).unwrap();
        assert_eq!(rel_diff(&out.tokens, &reference.tokens), 0.0);
        assert_eq!(rel_diff(&out.keys, &reference.keys), 0.0);
    }
    // With the weights in place, auto and dinov2 pick the network.
    assert_eq!(
        select_backend(BackendChoice::Auto, &models).unwrap().name(),
        "dinov2"
    );
    let b = select_backend(BackendChoice::Dinov2, &models).unwrap();
    let map = b.extract(&random_image(480, 360, 7)).unwrap();
    assert_eq!((map.grid_width, map.grid_height, map.dim()), (35, 26, 384));
}

#[test]
fn import_and_check_reject_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny();
    let w = import::random_weights(&cfg, &CPU).unwrap();
    let good = dir.path().join("good.safetensors");
    write(&w, &good);
    check_weights_for(&good, &cfg).unwrap();
    // The tiny file is not ViT-S/14.
    assert!(matches!(
        check_weights(&good),
        Err(Dinov2Error::Shape { .. })
    ));

    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).unwrap();
    assert!(matches!(
        check_weights_for(&truncated, &cfg),
        Err(Dinov2Error::Format { .. })
    ));

    let mut missing = w.clone();
    missing.remove("blocks.1.ls2.gamma");
    let path = dir.path().join("missing.safetensors");
    write(&missing, &path);
    let e = check_weights_for(&path, &cfg).unwrap_err();
    assert_eq!(e.to_string(), "the weights lack tensor blocks.1.ls2.gamma");

    let mut odd = HashMap::new();
    odd.insert(
        "something.else".to_string(),
        Tensor::zeros(3, DType::F32, &CPU).unwrap(),
    );
    let path = dir.path().join("odd.safetensors");
    write(&odd, &path);
    let dst = dir.path().join("out.safetensors");
    assert!(matches!(
        import_weights_for(&path, &dst, &cfg),
        Err(Dinov2Error::UnknownNaming)
    ));
    assert!(!dst.exists());
    let mut hf = to_hf(&w, cfg.depth);
    hf.remove("encoder.layer.1.attention.attention.value.bias");
    write(&hf, &path);
    let e = import_weights_for(&path, &dst, &cfg).unwrap_err();
    assert!(
        e.to_string()
            .contains("encoder.layer.1.attention.attention.value.bias"),
        "{e}"
    );
    assert!(!dst.exists());
}

#[test]
fn select_backend_falls_back_to_color_and_explains_missing_weights() {
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(
        select_backend(BackendChoice::Auto, dir.path())
            .unwrap()
            .name(),
        "color"
    );
    assert_eq!(
        select_backend(BackendChoice::Color, dir.path())
            .unwrap()
            .name(),
        "color"
    );
    let e = select_backend(BackendChoice::Dinov2, dir.path())
        .err()
        .unwrap();
    let msg = e.to_string();
    let path = default_weights_path(dir.path());
    assert!(matches!(e, FeatureError::Unavailable(_)));
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    assert!(msg.contains("autorecon models fetch"), "{msg}");
    assert!(msg.contains("autorecon models import"), "{msg}");

    // A broken file: auto still works, dinov2 says why.
    std::fs::write(&path, b"not a safetensors file").unwrap();
    assert_eq!(
        select_backend(BackendChoice::Auto, dir.path())
            .unwrap()
            .name(),
        "color"
    );
    let msg = select_backend(BackendChoice::Dinov2, dir.path())
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("unusable") && msg.contains("autorecon models fetch"),
        "{msg}"
    );
}

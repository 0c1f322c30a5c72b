//! The network (linear layers, LayerNorm, linear attention, blocks) and inference.

use candle_core::{D, DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::fused;
use crate::{SegmenterConfig, SegmenterError, normalise_positions, standardise_features};

/// Points whose probability is above this are foreground.
pub const FOREGROUND_THRESHOLD: f32 = 0.5;

/// Foreground labels (`probability > FOREGROUND_THRESHOLD`).
pub fn foreground_labels(probabilities: &[f32]) -> Vec<bool> {
    probabilities
        .iter()
        .map(|&p| p > FOREGROUND_THRESHOLD)
        .collect()
}

pub(crate) struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> candle_core::Result<Self> {
        // Weights get their seeded values in `init_weights`.
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Const(0.0))?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    /// `x`: (batch, tokens, in) → (batch, tokens, out).
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t, i) = x.dims3()?;
        let out = self.weight.dim(0)?;
        x.reshape((b * t, i))?
            .matmul(&self.weight.t()?)?
            .broadcast_add(&self.bias)?
            .reshape((b, t, out))
    }

    /// Like [`Linear::forward`] (then the erf GELU when `gelu` is set), with the bias added in
    /// place by one parallel pass on the CPU.
    fn infer(&self, x: &Tensor, gelu: bool) -> candle_core::Result<Tensor> {
        if !fused::applies(x) {
            let y = self.forward(x)?;
            return if gelu { y.gelu_erf() } else { Ok(y) };
        }
        let (b, t, i) = x.dims3()?;
        let out = self.weight.dim(0)?;
        let y = x.reshape((b * t, i))?.matmul(&self.weight.t()?)?;
        fused::add_bias(y, &self.bias, gelu)?.reshape((b, t, out))
    }

    fn detached(&self) -> Self {
        Self {
            weight: self.weight.detach(),
            bias: self.bias.detach(),
        }
    }
}

pub(crate) struct LayerNorm {
    gamma: Tensor,
    beta: Tensor,
    eps: f64,
}

impl LayerNorm {
    // Written with plain tensor ops: candle_nn's fused layer norm has no backward pass.
    fn new(vb: VarBuilder, dim: usize, eps: f64) -> candle_core::Result<Self> {
        let gamma = vb.get_with_hints(dim, "gamma", Init::Const(1.0))?;
        let beta = vb.get_with_hints(dim, "beta", Init::Const(0.0))?;
        Ok(Self { gamma, beta, eps })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let variance = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred
            .broadcast_div(&(variance + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.gamma)?
            .broadcast_add(&self.beta)
    }

    fn infer(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if fused::applies(x) {
            fused::layer_norm(x, &self.gamma, &self.beta, self.eps)
        } else {
            self.forward(x)
        }
    }

    fn detached(&self) -> Self {
        Self {
            gamma: self.gamma.detach(),
            beta: self.beta.detach(),
            eps: self.eps,
        }
    }
}

/// Linear attention with the feature map `phi(x) = elu(x) + 1`, per head:
/// `out_i = phi(q_i)^T (sum_j phi(k_j) v_j^T) / (phi(q_i)^T sum_j phi(k_j) + eps)`.
/// `q`, `k`, `v`: (batch, tokens, heads * head_dim). O(tokens) time and memory.
pub(crate) fn linear_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let (b, t, c) = q.dims3()?;
    let d = c / heads;
    let split = |x: &Tensor| x.reshape((b, t, heads, d))?.transpose(1, 2)?.contiguous();
    let phi = |x: &Tensor| x.elu(1.0)? + 1.0;
    let q = phi(&split(q)?)?;
    let k = phi(&split(k)?)?;
    let v = split(v)?;
    let kv = k.transpose(2, 3)?.matmul(&v)?; // (b, h, d, d)
    let numerator = q.matmul(&kv)?; // (b, h, t, d)
    let k_sum = k.sum_keepdim(2)?.transpose(2, 3)?; // (b, h, d, 1)
    let denominator = (q.matmul(&k_sum)? + eps)?; // (b, h, t, 1)
    numerator
        .broadcast_div(&denominator)?
        .transpose(1, 2)?
        .reshape((b, t, c))
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
    eps: f64,
}

impl Attention {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.attend(x, |linear, x| linear.forward(x))
    }

    fn infer(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.attend(x, |linear, x| linear.infer(x, false))
    }

    /// Projections through `linear`, the training or the inference form of [`Linear`].
    fn attend(
        &self,
        x: &Tensor,
        linear: impl Fn(&Linear, &Tensor) -> candle_core::Result<Tensor>,
    ) -> candle_core::Result<Tensor> {
        let c = x.dim(2)?;
        let qkv = linear(&self.qkv, x)?;
        let out = linear_attention(
            &qkv.narrow(2, 0, c)?,
            &qkv.narrow(2, c, c)?,
            &qkv.narrow(2, 2 * c, c)?,
            self.heads,
            self.eps,
        )?;
        linear(&self.proj, &out)
    }

    fn detached(&self) -> Self {
        Self {
            qkv: self.qkv.detached(),
            proj: self.proj.detached(),
            heads: self.heads,
            eps: self.eps,
        }
    }
}

struct Block {
    norm1: LayerNorm,
    attention: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Block {
    fn new(vb: VarBuilder, config: &SegmenterConfig) -> candle_core::Result<Self> {
        let c = config.model_dim;
        let hidden = c * config.mlp_ratio;
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), c, config.layer_norm_eps)?,
            attention: Attention {
                qkv: Linear::new(vb.pp("attention.qkv"), c, 3 * c)?,
                proj: Linear::new(vb.pp("attention.proj"), c, c)?,
                heads: config.heads,
                eps: config.attention_eps,
            },
            norm2: LayerNorm::new(vb.pp("norm2"), c, config.layer_norm_eps)?,
            fc1: Linear::new(vb.pp("mlp.fc1"), c, hidden)?,
            fc2: Linear::new(vb.pp("mlp.fc2"), hidden, c)?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = (x + self.attention.forward(&self.norm1.forward(x)?)?)?;
        let hidden = self.fc1.forward(&self.norm2.forward(&x)?)?.gelu_erf()?;
        x + self.fc2.forward(&hidden)?
    }

    /// [`Block::forward`] for inference: takes the residual stream and adds to it in place.
    fn infer(&self, x: Tensor) -> candle_core::Result<Tensor> {
        let residual = |x: Tensor, y: &Tensor| {
            if fused::applies(&x) {
                fused::add_assign(x, y)
            } else {
                x + y
            }
        };
        let attended = self.attention.infer(&self.norm1.infer(&x)?)?;
        let x = residual(x, &attended)?;
        let hidden = self.fc1.infer(&self.norm2.infer(&x)?, true)?;
        let mlp = self.fc2.infer(&hidden, false)?;
        residual(x, &mlp)
    }

    fn detached(&self) -> Self {
        Self {
            norm1: self.norm1.detached(),
            attention: self.attention.detached(),
            norm2: self.norm2.detached(),
            fc1: self.fc1.detached(),
            fc2: self.fc2.detached(),
        }
    }
}

pub(crate) struct Network {
    input: Linear,
    position: Linear,
    blocks: Vec<Block>,
    norm: LayerNorm,
    frequencies: Vec<f64>,
    model_dim: usize,
}

impl Network {
    fn new(vb: VarBuilder, config: &SegmenterConfig) -> candle_core::Result<Self> {
        let c = config.model_dim;
        Ok(Self {
            input: Linear::new(vb.pp("input"), config.input_dim, c)?,
            position: Linear::new(vb.pp("position"), config.pe_dim(), c)?,
            blocks: (0..config.blocks)
                .map(|i| Block::new(vb.pp(format!("blocks.{i}")), config))
                .collect::<candle_core::Result<_>>()?,
            norm: LayerNorm::new(vb.pp("norm"), c, config.layer_norm_eps)?,
            frequencies: (0..config.pe_frequencies)
                .map(|k| std::f64::consts::FRAC_PI_2 * f64::from(1u32 << k))
                .collect(),
            model_dim: c,
        })
    }

    /// `[p, sin(w_k p), cos(w_k p)]` for normalised positions (batch, points, 3).
    fn encode_positions(&self, positions: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, _) = positions.dims3()?;
        let f = self.frequencies.len();
        if f == 0 {
            return Ok(positions.clone());
        }
        let w = Tensor::new(self.frequencies.as_slice(), positions.device())?
            .to_dtype(positions.dtype())?
            .reshape((1, 1, 1, f))?;
        let angles = positions
            .unsqueeze(3)?
            .broadcast_mul(&w)?
            .reshape((b, n, 3 * f))?;
        Tensor::cat(&[positions, &angles.sin()?, &angles.cos()?], 2)
    }

    /// Logits (batch, points) for features (batch, points, input_dim), normalised positions
    /// (batch, points, 3) and prototypes (batch, 1, input_dim).
    pub(crate) fn forward(
        &self,
        features: &Tensor,
        positions: &Tensor,
        prototype: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let n = features.dim(1)?;
        let points = (self.input.forward(features)?
            + self.position.forward(&self.encode_positions(positions)?)?)?;
        let cls = self.input.forward(prototype)?;
        let mut x = Tensor::cat(&[&cls, &points], 1)?;
        for block in &self.blocks {
            x = block.forward(&x)?;
        }
        let x = self.norm.forward(&x)?;
        let cls = x.narrow(1, 0, 1)?;
        let points = x.narrow(1, 1, n)?;
        points.matmul(&cls.transpose(1, 2)?)?.squeeze(2)? / (self.model_dim as f64).sqrt()
    }

    /// The same logits as [`Network::forward`], computed without recording a graph (the
    /// weights are detached, so every intermediate is freed as soon as it is used) and, on the
    /// CPU, with the element-wise passes fused and spread over threads.
    pub(crate) fn infer(
        &self,
        features: &Tensor,
        positions: &Tensor,
        prototype: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let n = features.dim(1)?;
        let net = self.detached();
        let tokens = net.input.infer(features, false)?;
        let position = net
            .position
            .infer(&net.encode_positions(positions)?, false)?;
        let points = if fused::applies(&tokens) {
            fused::add_assign(tokens, &position)?
        } else {
            (tokens + position)?
        };
        let cls = net.input.infer(prototype, false)?;
        let mut x = Tensor::cat(&[&cls, &points], 1)?;
        drop(points);
        for block in &net.blocks {
            x = block.infer(x)?;
        }
        let x = net.norm.infer(&x)?;
        let cls = x.narrow(1, 0, 1)?;
        let points = x.narrow(1, 1, n)?;
        points.matmul(&cls.transpose(1, 2)?)?.squeeze(2)? / (self.model_dim as f64).sqrt()
    }

    fn detached(&self) -> Self {
        Self {
            input: self.input.detached(),
            position: self.position.detached(),
            blocks: self.blocks.iter().map(Block::detached).collect(),
            norm: self.norm.detached(),
            frequencies: self.frequencies.clone(),
            model_dim: self.model_dim,
        }
    }
}

/// A segmentation transformer with its weights.
pub struct Segmenter {
    pub(crate) config: SegmenterConfig,
    pub(crate) varmap: VarMap,
    pub(crate) network: Network,
    pub(crate) device: Device,
    pub(crate) dtype: DType,
}

impl std::fmt::Debug for Segmenter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segmenter")
            .field("config", &self.config)
            .field("device", &self.device)
            .field("dtype", &self.dtype)
            .finish_non_exhaustive()
    }
}

impl Segmenter {
    /// A freshly initialised f32 model; the same seed gives the same weights.
    pub fn new(
        config: SegmenterConfig,
        device: &Device,
        seed: u64,
    ) -> Result<Self, SegmenterError> {
        Self::with_dtype(config, DType::F32, device, seed)
    }

    /// Like [`Segmenter::new`] in another float type (`F32` or `F64`).
    pub fn with_dtype(
        config: SegmenterConfig,
        dtype: DType,
        device: &Device,
        seed: u64,
    ) -> Result<Self, SegmenterError> {
        config.validate()?;
        if !matches!(dtype, DType::F32 | DType::F64) {
            return Err(SegmenterError::Config(format!(
                "dtype must be f32 or f64, not {dtype:?}"
            )));
        }
        let varmap = VarMap::new();
        let network = Network::new(VarBuilder::from_varmap(&varmap, dtype, device), &config)?;
        init_weights(&varmap, seed)?;
        Ok(Self {
            config,
            varmap,
            network,
            device: device.clone(),
            dtype,
        })
    }

    pub fn config(&self) -> &SegmenterConfig {
        &self.config
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The trainable variables, by name.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Foreground probability of each point. `features` is `n x input_dim` row-major,
    /// `positions` raw SfM coordinates (normalised here), `prototype` has `input_dim` values.
    /// Runs on the whole set at once.
    pub fn predict(
        &self,
        features: &[f32],
        positions: &[[f32; 3]],
        prototype: &[f32],
    ) -> Result<Vec<f32>, SegmenterError> {
        let logits = self.predict_logits(features, positions, prototype)?;
        Ok(logits.iter().map(|&x| sigmoid(x)).collect())
    }

    /// Like [`Segmenter::predict`], before the sigmoid.
    pub fn predict_logits(
        &self,
        features: &[f32],
        positions: &[[f32; 3]],
        prototype: &[f32],
    ) -> Result<Vec<f32>, SegmenterError> {
        let n = positions.len();
        check_inputs(self.config.input_dim, n, features, prototype)?;
        if n == 0 {
            return Ok(Vec::new());
        }
        let positions = normalise_positions(positions)?;
        let standardised;
        let (features, prototype) = if self.config.standardise_features {
            standardised = standardise_features(features, prototype, self.config.input_dim);
            (standardised.0.as_slice(), standardised.1.as_slice())
        } else {
            (features, prototype)
        };
        let (f, p, c) = self.tensors(features, &positions, prototype)?;
        let logits = self.network.infer(&f, &p, &c)?;
        Ok(logits.squeeze(0)?.to_dtype(DType::F32)?.to_vec1()?)
    }

    /// Batch-of-one tensors on the model's device and dtype; `positions` already normalised.
    pub(crate) fn tensors(
        &self,
        features: &[f32],
        positions: &[[f32; 3]],
        prototype: &[f32],
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let n = positions.len();
        let d = self.config.input_dim;
        let flat: Vec<f32> = positions.iter().flatten().copied().collect();
        let on = |t: Tensor| t.to_device(&self.device)?.to_dtype(self.dtype);
        Ok((
            on(Tensor::from_slice(features, (1, n, d), &Device::Cpu)?)?,
            on(Tensor::from_vec(flat, (1, n, 3), &Device::Cpu)?)?,
            on(Tensor::from_slice(prototype, (1, 1, d), &Device::Cpu)?)?,
        ))
    }
}

pub(crate) fn check_inputs(
    input_dim: usize,
    n: usize,
    features: &[f32],
    prototype: &[f32],
) -> Result<(), SegmenterError> {
    if features.len() != n * input_dim {
        return Err(SegmenterError::Input(format!(
            "{} feature values for {n} points of dimension {input_dim}",
            features.len()
        )));
    }
    if prototype.len() != input_dim {
        return Err(SegmenterError::Input(format!(
            "prototype has {} values, expected {input_dim}",
            prototype.len()
        )));
    }
    if features.iter().chain(prototype).any(|v| !v.is_finite()) {
        return Err(SegmenterError::Input(
            "features or prototype contain a non-finite value".into(),
        ));
    }
    Ok(())
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Seeded Glorot-uniform values for every matrix; vectors keep their constant initialisation.
fn init_weights(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    let data = varmap.data().lock().expect("varmap lock poisoned");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = StdRng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        if let &[out, inp] = var.dims() {
            let bound = (6.0 / (out + inp) as f64).sqrt();
            let values: Vec<f64> = (0..out * inp)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let t = Tensor::from_vec(values, (out, inp), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
        }
    }
    Ok(())
}

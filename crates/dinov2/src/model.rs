//! The DINOv2 vision transformer on candle-nn, with the tensor names of the official
//! checkpoint, an interpolated position embedding, a configurable patch stride and the last
//! block's attention keys exposed.
//!
//! The forward pass follows `dinov2/models/vision_transformer.py` of the official code:
//! patch embedding (a convolution with kernel `patch_size`), the CLS token prepended, the
//! position embedding added, pre-norm blocks with LayerScale, a final LayerNorm. Register
//! tokens and masking are not implemented (`mask_token` is loaded when present but unused).

use candle_core::{D, DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, LayerNorm, Linear, VarBuilder};

use crate::posembed;

/// The MLP activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    /// Exact GELU, `x Φ(x)` with the error function: what the official weights were
    /// trained with (`nn.GELU()`).
    #[default]
    GeluErf,
    /// The tanh approximation of GELU, which `candle_transformers::models::dinov2` uses.
    GeluTanh,
}

/// How the position embedding grid is resized to the token grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PosEmbedResize {
    /// Bicubic (a = −0.75, clamped borders, no antialiasing) with the scale factor
    /// `(grid + 0.1) / 37`, as `interpolate_pos_encoding` of the official code.
    #[default]
    Bicubic,
    /// Nearest neighbour, as `candle_transformers::models::dinov2`.
    Nearest,
}

/// Architecture and inference settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Dinov2Config {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// Hidden width of the MLP as a multiple of `embed_dim`.
    pub mlp_ratio: usize,
    pub patch_size: usize,
    /// Side of the square grid the position embedding was trained at (518 / 14 = 37).
    pub pos_grid: usize,
    /// Stride of the patch-embedding convolution: `patch_size`, or a divisor of it for
    /// overlapping patches (a denser token grid).
    pub stride: usize,
    pub layer_norm_eps: f64,
    pub activation: Activation,
    pub pos_resize: PosEmbedResize,
}

impl Default for Dinov2Config {
    fn default() -> Self {
        Self::vit_small()
    }
}

impl Dinov2Config {
    /// ViT-S/14 as released: 384 wide, 12 blocks, 6 heads of 64, LayerNorm eps 1e-6.
    pub fn vit_small() -> Self {
        Self {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_ratio: 4,
            patch_size: 14,
            pos_grid: 37,
            stride: 14,
            layer_norm_eps: 1e-6,
            activation: Activation::GeluErf,
            pos_resize: PosEmbedResize::Bicubic,
        }
    }

    /// The same network with another patch stride.
    pub fn with_stride(mut self, stride: usize) -> Self {
        self.stride = stride;
        self
    }

    /// The numerics of `candle_transformers::models::dinov2`: tanh GELU, nearest-neighbour
    /// position-embedding resize and LayerNorm eps 1e-5 (the official model uses 1e-6).
    pub fn candle_transformers_compatible(mut self) -> Self {
        self.activation = Activation::GeluTanh;
        self.pos_resize = PosEmbedResize::Nearest;
        self.layer_norm_eps = 1e-5;
        self
    }

    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads.max(1)
    }

    /// Checks that the settings describe a network this module can run.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.embed_dim == 0
            || self.num_heads == 0
            || !self.embed_dim.is_multiple_of(self.num_heads)
        {
            return Err(format!(
                "embed_dim {} is not a positive multiple of num_heads {}",
                self.embed_dim, self.num_heads
            ));
        }
        if self.depth == 0 || self.mlp_ratio == 0 || self.pos_grid == 0 {
            return Err("depth, mlp_ratio and pos_grid must be positive".into());
        }
        if self.patch_size == 0
            || self.stride == 0
            || self.stride > self.patch_size
            || !self.patch_size.is_multiple_of(self.stride)
        {
            return Err(format!(
                "stride {} must divide patch_size {}",
                self.stride, self.patch_size
            ));
        }
        Ok(())
    }

    /// The input size after padding: each side rounded up to a multiple of `patch_size`.
    pub fn padded_size(&self, height: usize, width: usize) -> (usize, usize) {
        let p = self.patch_size;
        (height.max(1).div_ceil(p) * p, width.max(1).div_ceil(p) * p)
    }

    /// Token grid `(rows, columns)` for an input of this size (padded first):
    /// `(padded - patch_size) / stride + 1` along each axis.
    pub fn grid(&self, height: usize, width: usize) -> (usize, usize) {
        let (h, w) = self.padded_size(height, width);
        (
            (h - self.patch_size) / self.stride + 1,
            (w - self.patch_size) / self.stride + 1,
        )
    }
}

/// What [`Dinov2::forward`] returns for a batch.
#[derive(Debug, Clone)]
pub struct Dinov2Output {
    /// Final normalised tokens, `(batch, 1 + rows * columns, embed_dim)`; token 0 is CLS,
    /// the patch tokens follow row by row.
    pub tokens: Tensor,
    /// Keys of the last block's attention, `(batch, 1 + rows * columns, num_heads,
    /// head_dim)`, same token order; the bias of the qkv projection is included.
    pub keys: Tensor,
    /// Token grid `(rows, columns)`.
    pub grid: (usize, usize),
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn new(vb: VarBuilder, dim: usize, num_heads: usize) -> Result<Self> {
        Ok(Self {
            qkv: candle_nn::linear(dim, 3 * dim, vb.pp("qkv"))?,
            proj: candle_nn::linear(dim, dim, vb.pp("proj"))?,
            num_heads,
            scale: 1.0 / ((dim / num_heads) as f64).sqrt(),
        })
    }

    /// The attention output and the keys `(batch, tokens, dim)`, heads side by side.
    fn forward(&self, xs: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, n, c) = xs.dims3()?;
        let hd = c / self.num_heads;
        let qkv = self.qkv.forward(xs)?;
        let keys = qkv.narrow(D::Minus1, c, c)?;
        let qkv = qkv
            .reshape((b, n, 3, self.num_heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.i(0)?.contiguous()? * self.scale)?;
        let k = qkv.i(1)?.contiguous()?;
        let v = qkv.i(2)?.contiguous()?;
        let attn = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?;
        Ok((self.proj.forward(&out)?, keys))
    }

    /// Only the keys, skipping the attention itself.
    fn keys(&self, xs: &Tensor) -> Result<Tensor> {
        let c = xs.dim(D::Minus1)?;
        // Project with the key rows of the qkv weight only.
        let w = self.qkv.weight().narrow(0, c, c)?;
        let b = self.qkv.bias().map(|b| b.narrow(0, c, c)).transpose()?;
        Linear::new(w, b).forward(xs)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Tensor,
    activation: Activation,
}

impl Block {
    fn new(vb: VarBuilder, cfg: &Dinov2Config) -> Result<Self> {
        let dim = cfg.embed_dim;
        let hidden = dim * cfg.mlp_ratio;
        let eps = cfg.layer_norm_eps;
        Ok(Self {
            norm1: candle_nn::layer_norm(dim, eps, vb.pp("norm1"))?,
            attn: Attention::new(vb.pp("attn"), dim, cfg.num_heads)?,
            ls1: vb.get(dim, "ls1.gamma")?,
            norm2: candle_nn::layer_norm(dim, eps, vb.pp("norm2"))?,
            fc1: candle_nn::linear(dim, hidden, vb.pp("mlp.fc1"))?,
            fc2: candle_nn::linear(hidden, dim, vb.pp("mlp.fc2"))?,
            ls2: vb.get(dim, "ls2.gamma")?,
            activation: cfg.activation,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<(Tensor, Tensor)> {
        let (a, keys) = self.attn.forward(&self.norm1.forward(xs)?)?;
        let xs = (xs + a.broadcast_mul(&self.ls1)?)?;
        let h = self.fc1.forward(&self.norm2.forward(&xs)?)?;
        let h = match self.activation {
            Activation::GeluErf => h.gelu_erf()?,
            Activation::GeluTanh => h.gelu()?,
        };
        let m = self.fc2.forward(&h)?;
        let xs = (xs + m.broadcast_mul(&self.ls2)?)?;
        Ok((xs, keys))
    }
}

/// DINOv2 ViT with the official checkpoint's tensor names.
pub struct Dinov2 {
    cfg: Dinov2Config,
    patch_weight: Tensor,
    patch_bias: Tensor,
    patch_embed: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    device: Device,
}

impl std::fmt::Debug for Dinov2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dinov2")
            .field("cfg", &self.cfg)
            .field("device", &self.device)
            .finish_non_exhaustive()
    }
}

impl Dinov2 {
    /// Builds the network from `vb`, whose root holds `cls_token`, `pos_embed`,
    /// `patch_embed.proj.*`, `blocks.{i}.*` and `norm.*`.
    pub fn new(cfg: Dinov2Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let dim = cfg.embed_dim;
        let p = cfg.patch_size;
        let patch_weight = vb.get((dim, 3, p, p), "patch_embed.proj.weight")?;
        let patch_bias = vb.get(dim, "patch_embed.proj.bias")?;
        let cls_token = vb.get((1, 1, dim), "cls_token")?;
        let pos_embed = vb.get((1, cfg.pos_grid * cfg.pos_grid + 1, dim), "pos_embed")?;
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(vb.pp(format!("blocks.{i}")), &cfg))
            .collect::<Result<Vec<_>>>()?;
        let norm = candle_nn::layer_norm(dim, cfg.layer_norm_eps, vb.pp("norm"))?;
        let patch_embed = conv(&patch_weight, &patch_bias, cfg.stride);
        Ok(Self {
            device: vb.device().clone(),
            cfg,
            patch_weight,
            patch_bias,
            patch_embed,
            cls_token,
            pos_embed,
            blocks,
            norm,
        })
    }

    /// The same weights with another patch stride (a divisor of the patch size).
    pub fn with_stride(mut self, stride: usize) -> Result<Self> {
        let cfg = self.cfg.clone().with_stride(stride);
        cfg.validate().map_err(candle_core::Error::Msg)?;
        self.patch_embed = conv(&self.patch_weight, &self.patch_bias, stride);
        self.cfg = cfg;
        Ok(self)
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The position embedding for a `(rows, columns)` token grid, `(1, 1 + rows * columns,
    /// embed_dim)`, CLS first. The trained grid is returned unchanged.
    pub fn interpolate_pos_embed(&self, rows: usize, cols: usize) -> Result<Tensor> {
        let m = self.cfg.pos_grid;
        if rows == m && cols == m {
            return Ok(self.pos_embed.clone());
        }
        let dim = self.cfg.embed_dim;
        let class_pos = self.pos_embed.i((.., ..1))?;
        let patch_pos = self.pos_embed.i((0, 1..))?; // (m * m, dim)
        let patch_pos = match self.cfg.pos_resize {
            PosEmbedResize::Bicubic => {
                let ry = posembed::bicubic_matrix(m, rows, (rows as f64 + 0.1) / m as f64);
                let rx = posembed::bicubic_matrix(m, cols, (cols as f64 + 0.1) / m as f64);
                let dtype = patch_pos.dtype();
                let ry = Tensor::from_vec(ry, (rows, m), &self.device)?.to_dtype(dtype)?;
                let rx = Tensor::from_vec(rx, (1, cols, m), &self.device)?.to_dtype(dtype)?;
                // out[y, x] = sum_i sum_j ry[y, i] rx[x, j] p[i, j]
                let t = ry.matmul(&patch_pos.reshape((m, m * dim))?)?; // (rows, m * dim)
                let t = t.reshape((rows, m, dim))?;
                rx.broadcast_as((rows, cols, m))?.contiguous()?.matmul(&t)? // (rows, cols, dim)
            }
            PosEmbedResize::Nearest => patch_pos
                .reshape((1, m, m, dim))?
                .permute((0, 3, 1, 2))?
                .contiguous()?
                .upsample_nearest2d(rows, cols)?
                .permute((0, 2, 3, 1))?,
        };
        let patch_pos = patch_pos.reshape((1, rows * cols, dim))?;
        Tensor::cat(&[&class_pos, &patch_pos], 1)
    }

    /// Patch tokens with CLS and position embedding, and the token grid.
    fn prepare_tokens(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (b, c, h, w) = pixels.dims4()?;
        if c != 3 {
            candle_core::bail!("expected 3 colour channels, got {c}");
        }
        let (ph, pw) = self.cfg.padded_size(h, w);
        let mut xs = pixels.to_dtype(self.pos_embed.dtype())?;
        if ph > h {
            xs = xs.pad_with_zeros(2, 0, ph - h)?;
        }
        if pw > w {
            xs = xs.pad_with_zeros(3, 0, pw - w)?;
        }
        let xs = self.patch_embed.forward(&xs)?;
        let (_, dim, rows, cols) = xs.dims4()?;
        let xs = xs.flatten_from(2)?.transpose(1, 2)?; // (b, rows * cols, dim)
        let cls = self.cls_token.broadcast_as((b, 1, dim))?;
        let xs = Tensor::cat(&[&cls, &xs], 1)?;
        let xs = xs.broadcast_add(&self.interpolate_pos_embed(rows, cols)?)?;
        Ok((xs, (rows, cols)))
    }

    /// Runs images `(batch, 3, height, width)`, already normalised; a side that is not a
    /// multiple of the patch size is padded with zeros at the bottom or right.
    pub fn forward(&self, pixels: &Tensor) -> Result<Dinov2Output> {
        let (mut xs, grid) = self.prepare_tokens(pixels)?;
        let mut keys = None;
        for block in &self.blocks {
            let (next, k) = block.forward(&xs)?;
            xs = next;
            keys = Some(k);
        }
        let tokens = self.norm.forward(&xs)?;
        let keys = keys.expect("depth is positive");
        let (b, n, _) = keys.dims3()?;
        let keys = keys.reshape((b, n, self.cfg.num_heads, self.cfg.head_dim()))?;
        Ok(Dinov2Output { tokens, keys, grid })
    }

    /// The last block's attention keys only, `(batch, 1 + rows * columns, num_heads,
    /// head_dim)`, and the grid; cheaper than [`Dinov2::forward`] as the last block's
    /// attention and MLP are skipped.
    pub fn forward_keys(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (mut xs, grid) = self.prepare_tokens(pixels)?;
        let (last, rest) = self.blocks.split_last().expect("depth is positive");
        for block in rest {
            xs = block.forward(&xs)?.0;
        }
        let keys = last.attn.keys(&last.norm1.forward(&xs)?)?;
        let (b, n, _) = keys.dims3()?;
        let keys = keys.reshape((b, n, self.cfg.num_heads, self.cfg.head_dim()))?;
        Ok((keys, grid))
    }

    /// The dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.pos_embed.dtype()
    }
}

fn conv(weight: &Tensor, bias: &Tensor, stride: usize) -> Conv2d {
    let config = Conv2dConfig {
        stride,
        ..Default::default()
    };
    Conv2d::new(weight.clone(), Some(bias.clone()), config)
}

//! The networks: the foreground SDF with its colour, the background NeRF, and the small ground
//! NeRF over the bottom of the foreground domain.
//!
//! Coordinates are normalised: the foreground domain (the region, floor at the ground) is
//! centred at the origin and scaled by its largest half extent, so it lies in `[-1, 1]³`.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr_normal::normal;
use serde::{Deserialize, Serialize};

use crate::hashgrid::{GridLayout, HashGrid, HashGridConfig};
use crate::ops::{linear, linear_relu};

/// Registers a tensor as a named trainable variable of `varmap`.
pub(crate) fn register(varmap: &VarMap, name: &str, value: Tensor) -> candle_core::Result<Tensor> {
    let var = Var::from_tensor(&value)?;
    let tensor = var.as_tensor().clone();
    varmap
        .data()
        .lock()
        .expect("varmap lock poisoned")
        .insert(name.to_string(), var);
    Ok(tensor)
}

/// A hash grid whose table is registered as `name`, seeded uniform in ±1e-4.
fn seeded_grid(
    config: &HashGridConfig,
    varmap: &VarMap,
    name: &str,
    device: &Device,
    rng: &mut StdRng,
) -> candle_core::Result<HashGrid> {
    let layout = GridLayout::new(config);
    let f = config.features_per_level;
    let table: Vec<f32> = (0..layout.entries() * f)
        .map(|_| rng.random_range(-1e-4f32..1e-4))
        .collect();
    let table = register(
        varmap,
        name,
        Tensor::from_vec(table, (layout.entries(), f), device)?,
    )?;
    HashGrid::from_table(config, table)
}

/// Box–Muller, so that initialisation is seeded without another dependency.
mod rand_distr_normal {
    use rand::Rng;

    pub fn normal(rng: &mut impl Rng, mean: f64, std: f64) -> f32 {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// A linear layer `y = x W + b`, `W` stored `(inputs, outputs)`.
#[derive(Debug, Clone)]
pub struct Dense {
    weight: Tensor,
    bias: Tensor,
}

impl Dense {
    /// `weight` is row-major `(outputs, inputs)` as `shape` says.
    fn new(
        varmap: &VarMap,
        name: &str,
        weight: Vec<f32>,
        bias: Vec<f32>,
        shape: (usize, usize),
        device: &Device,
    ) -> candle_core::Result<Self> {
        let w = Tensor::from_vec(weight, shape, device)?.t()?.contiguous()?;
        let weight = register(varmap, &format!("{name}.weight"), w)?;
        let bias = register(
            varmap,
            &format!("{name}.bias"),
            Tensor::from_vec(bias, shape.0, device)?,
        )?;
        Ok(Self { weight, bias })
    }

    /// Glorot-uniform weights, zero bias.
    fn glorot(
        varmap: &VarMap,
        name: &str,
        inputs: usize,
        outputs: usize,
        rng: &mut StdRng,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let bound = (6.0 / (inputs + outputs) as f64).sqrt();
        let w = (0..inputs * outputs)
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        Self::new(
            varmap,
            name,
            w,
            vec![0.0; outputs],
            (outputs, inputs),
            device,
        )
    }

    /// `W`, `(inputs, outputs)`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn forward(&self, x: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
        if relu {
            linear_relu(x, &self.weight, &self.bias)
        } else {
            linear(x, &self.weight, &self.bias)
        }
    }
}

fn mlp(layers: &[Dense], x: &Tensor) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (i, layer) in layers.iter().enumerate() {
        h = layer.forward(&h, i + 1 < layers.len())?;
    }
    Ok(h)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldConfig {
    pub grid: HashGridConfig,
    pub hidden: usize,
    /// Hidden layers of the SDF network.
    pub sdf_layers: usize,
    pub geometry_features: usize,
    pub color_hidden: usize,
    pub background_grid: HashGridConfig,
    pub background_hidden: usize,
    /// Radius of the sphere the SDF starts as (normalised units).
    pub init_radius: f32,
    /// The ground field; none in models written before it existed.
    #[serde(default)]
    pub ground: Option<GroundConfig>,
}

/// A small NeRF over a thin slab at the floor of the foreground domain: the ground plane and
/// `height_fraction` of the domain's height above it. It overlaps the object's base and,
/// converging faster than the SDF, takes the ground's surface and shading near the object, so
/// that the object's surface need not; it is thin because whatever of the object lies inside
/// the slab (legs, feet, a stand) the ground field can take too.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundConfig {
    pub grid: HashGridConfig,
    pub hidden: usize,
    pub height_fraction: f32,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            grid: HashGridConfig {
                levels: 8,
                features_per_level: 2,
                log2_table_size: 15,
                base_resolution: 16,
                finest_resolution: 512,
                smoothstep: false,
            },
            hidden: 32,
            height_fraction: 0.05,
        }
    }
}

impl Default for FieldConfig {
    fn default() -> Self {
        Self {
            grid: HashGridConfig::default(),
            hidden: 64,
            sdf_layers: 1,
            geometry_features: 15,
            color_hidden: 64,
            background_grid: HashGridConfig {
                levels: 12,
                features_per_level: 2,
                log2_table_size: 17,
                base_resolution: 16,
                finest_resolution: 1024,
                smoothstep: false,
            },
            background_hidden: 64,
            init_radius: 0.5,
            ground: Some(GroundConfig::default()),
        }
    }
}

/// Real spherical harmonics of degree < 4 (16 values) of unit directions `(n, 3)`.
pub fn spherical_harmonics(directions: &[[f32; 3]]) -> Vec<f32> {
    let mut out = Vec::with_capacity(directions.len() * 16);
    for d in directions {
        let [x, y, z] = *d;
        let (xx, yy, zz) = (x * x, y * y, z * z);
        out.extend_from_slice(&[
            0.282_094_8,
            -0.488_602_5 * y,
            0.488_602_5 * z,
            -0.488_602_5 * x,
            1.092_548_4 * x * y,
            -1.092_548_4 * y * z,
            0.315_391_57 * (3.0 * zz - 1.0),
            -1.092_548_4 * x * z,
            0.546_274_2 * (xx - yy),
            -0.590_043_6 * y * (3.0 * xx - yy),
            2.890_611_4 * x * y * z,
            -0.457_045_8 * y * (5.0 * zz - 1.0),
            0.373_176_33 * z * (5.0 * zz - 3.0),
            -0.457_045_8 * x * (5.0 * zz - 1.0),
            1.445_305_7 * z * (xx - yy),
            -0.590_043_6 * x * (xx - 3.0 * yy),
        ]);
    }
    out
}

pub const SH_DIM: usize = 16;

/// The foreground: SDF network on the hash grid plus raw position, colour network on the
/// geometry feature and the view direction, and NeuS's learned inverse variance.
#[derive(Debug, Clone)]
pub struct ForegroundField {
    grid: HashGrid,
    sdf_layers: Vec<Dense>,
    color_layers: Vec<Dense>,
    /// `inv_s = exp(10 · variance)`.
    variance: Tensor,
    features: usize,
    active_levels: Option<usize>,
    inv_s_cap: Option<f32>,
    view_independent: bool,
}

impl ForegroundField {
    pub fn new(
        config: &FieldConfig,
        varmap: &VarMap,
        device: &Device,
        rng: &mut StdRng,
    ) -> candle_core::Result<Self> {
        let grid = seeded_grid(&config.grid, varmap, "fg.grid.table", device, rng)?;
        let h = config.hidden;
        let input = 3 + grid.output_dim();
        let out = 1 + config.geometry_features;
        // Geometric initialisation (SAL): the network starts as the SDF of a sphere; the hash
        // features start switched off so that the sphere is exact.
        let std_hidden = (2.0 / h as f64).sqrt();
        let mut w0 = vec![0f32; h * input];
        for r in 0..h {
            for c in 0..3 {
                w0[r * input + c] = normal(rng, 0.0, std_hidden);
            }
        }
        let l0 = Dense::new(varmap, "fg.sdf.0", w0, vec![0.0; h], (h, input), device)?;
        let mut sdf_layers = vec![l0];
        for i in 1..config.sdf_layers.max(1) {
            let w = (0..h * h).map(|_| normal(rng, 0.0, std_hidden)).collect();
            sdf_layers.push(Dense::new(
                varmap,
                &format!("fg.sdf.{i}"),
                w,
                vec![0.0; h],
                (h, h),
                device,
            )?);
        }
        let mean = (std::f64::consts::PI / h as f64).sqrt();
        let mut w2 = vec![0f32; out * h];
        for (i, w) in w2.iter_mut().enumerate() {
            *w = if i < h {
                normal(rng, mean, 1e-4)
            } else {
                normal(rng, 0.0, 1e-2)
            };
        }
        let mut b2 = vec![0f32; out];
        b2[0] = -config.init_radius;
        let last = format!("fg.sdf.{}", config.sdf_layers.max(1));
        sdf_layers.push(Dense::new(varmap, &last, w2, b2, (out, h), device)?);
        let ch = config.color_hidden;
        let color_in = config.geometry_features + SH_DIM;
        let color_layers = vec![
            Dense::glorot(varmap, "fg.color.0", color_in, ch, rng, device)?,
            Dense::glorot(varmap, "fg.color.1", ch, ch, rng, device)?,
            Dense::glorot(varmap, "fg.color.2", ch, 3, rng, device)?,
        ];
        let variance = register(varmap, "fg.variance", Tensor::new(&[0.3f32], device)?)?;
        Ok(Self {
            grid,
            sdf_layers,
            color_layers,
            variance,
            features: config.geometry_features,
            active_levels: None,
            inv_s_cap: None,
            view_independent: false,
        })
    }

    /// SDF `(n,)` and geometry feature `(n, F)` at normalised positions `(n, 3)`.
    pub fn geometry(&self, positions: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let unit = ((positions + 1.0)? * 0.5)?;
        let mut grid = self.grid.forward(&unit)?;
        if let Some(k) = self.active_levels {
            let width = grid.dim(1)?;
            let on = k * width / self.grid.levels();
            let mask: Vec<f32> = (0..width).map(|i| f32::from(u8::from(i < on))).collect();
            grid = grid.broadcast_mul(&Tensor::from_vec(mask, (1, width), grid.device())?)?;
        }
        let encoded = Tensor::cat(&[positions, &grid], 1)?;
        let h = mlp(&self.sdf_layers, &encoded)?;
        let sdf = h.narrow(1, 0, 1)?.squeeze(1)?;
        let feature = h.narrow(1, 1, self.features)?;
        Ok((sdf, feature))
    }

    pub fn sdf(&self, positions: &Tensor) -> candle_core::Result<Tensor> {
        Ok(self.geometry(positions)?.0)
    }

    /// The hash grid the SDF network reads, at `(positions + 1) / 2`.
    pub fn grid(&self) -> &HashGrid {
        &self.grid
    }

    /// The SDF network's layers, input first: `[xyz, encoding]` in, `[sdf, feature]` out, a
    /// ReLU after every layer but the last.
    pub fn sdf_layers(&self) -> &[Dense] {
        &self.sdf_layers
    }

    /// The colour network's layers, input first: `[feature, direction encoding]` in, the
    /// colour before its sigmoid out.
    pub fn color_layers(&self) -> &[Dense] {
        &self.color_layers
    }

    /// The learned variance, `(1,)`: `inv_s = exp(10 · variance)`.
    pub fn variance(&self) -> &Tensor {
        &self.variance
    }

    /// The cap [`Self::set_inv_s_cap`] holds the inverse deviation under.
    pub fn inv_s_cap(&self) -> Option<f32> {
        self.inv_s_cap
    }

    /// Encoding levels switched on, when coarse to fine holds some off.
    pub fn active_levels(&self) -> Option<usize> {
        self.active_levels
    }

    /// Colour `(n, 3)` in [0, 1] from geometry features `(n, F)` and direction encodings `(n, 16)`.
    /// While [`Self::set_view_independent`] holds, only the constant term of the encoding
    /// reaches the network.
    pub fn color(&self, feature: &Tensor, directions: &Tensor) -> candle_core::Result<Tensor> {
        let x = if self.view_independent {
            let constant = directions.narrow(1, 0, 1)?;
            let rest = constant
                .zeros_like()?
                .broadcast_as((constant.dim(0)?, SH_DIM - 1))?;
            Tensor::cat(&[feature, &constant, &rest.contiguous()?], 1)?
        } else {
            Tensor::cat(&[feature, directions], 1)?
        };
        candle_nn::ops::sigmoid(&mlp(&self.color_layers, &x)?)
    }

    /// NeuS's inverse standard deviation, `(1,)`.
    pub fn inv_s(&self) -> candle_core::Result<Tensor> {
        let cap = self.inv_s_cap.unwrap_or(1e5).min(1e5);
        (&self.variance * 10.0)?.exp()?.clamp(1.0, cap)
    }

    /// Holds the inverse standard deviation at or below `cap` (`None`: only the fixed bound);
    /// a capped value passes no gradient to the learned variance.
    pub fn set_inv_s_cap(&mut self, cap: Option<f32>) {
        self.inv_s_cap = cap;
    }

    /// Colours that do not change with the view direction, so that the surface cannot take
    /// the look of whatever lies behind it from every view.
    pub fn set_view_independent(&mut self, on: bool) {
        self.view_independent = on;
    }

    /// The SDF's gradient by central differences of step `h`, `(n, 3)`.
    pub fn sdf_gradient(&self, positions: &Tensor, h: f32) -> candle_core::Result<Tensor> {
        Ok(self.sdf_derivatives(positions, h, false)?.0)
    }

    /// The SDF's gradient `(n, 3)` by central differences of step `h` and, when `laplacian`
    /// is asked for, its Laplacian `(n,)` from the same six samples and one at the centre.
    pub fn sdf_derivatives(
        &self,
        positions: &Tensor,
        h: f32,
        laplacian: bool,
    ) -> candle_core::Result<(Tensor, Option<Tensor>)> {
        let n = positions.dim(0)?;
        let sdf = self.sdf(&difference_points(positions, h, laplacian)?)?;
        derivatives_from(&sdf, n, h, laplacian)
    }

    pub(crate) fn grid_mut(&mut self) -> &mut HashGrid {
        &mut self.grid
    }

    /// Encoding levels in use: the finer ones are switched off while training is coarse to
    /// fine (`None`: all).
    pub fn set_active_levels(&mut self, levels: Option<usize>) {
        self.active_levels = levels.filter(|&k| k < self.grid.levels());
    }
}

/// The points whose SDF [`derivatives_from`] takes for the derivatives at `positions`
/// `(n, 3)`: the six shifted by `±h` along each axis, in blocks of `n`, and with `laplacian`
/// the positions themselves after them.
pub fn difference_points(
    positions: &Tensor,
    h: f32,
    laplacian: bool,
) -> candle_core::Result<Tensor> {
    let n = positions.dim(0)?;
    let mut offsets = Vec::with_capacity(7 * 3);
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            let mut o = [0f32; 3];
            o[axis] = sign * h;
            offsets.extend_from_slice(&o);
        }
    }
    let shifts = difference_shifts(laplacian);
    offsets.resize(shifts * 3, 0.0);
    let offsets = Tensor::from_vec(offsets, (shifts, 1, 3), positions.device())?;
    positions
        .unsqueeze(0)?
        .broadcast_add(&offsets)?
        .reshape((shifts * n, 3))
}

/// How many points [`difference_points`] gives per position.
pub fn difference_shifts(laplacian: bool) -> usize {
    if laplacian { 7 } else { 6 }
}

/// The gradient `(n, 3)` and, with `laplacian`, the Laplacian `(n,)` from the SDF at the
/// points of [`difference_points`] for `n` positions and step `h`.
pub fn derivatives_from(
    sdf: &Tensor,
    n: usize,
    h: f32,
    laplacian: bool,
) -> candle_core::Result<(Tensor, Option<Tensor>)> {
    let s = sdf.narrow(0, 0, 6 * n)?.reshape((3, 2, n))?;
    let plus = s.narrow(1, 0, 1)?.squeeze(1)?;
    let minus = s.narrow(1, 1, 1)?.squeeze(1)?;
    let gradient = ((&plus - &minus)? / (2.0 * h as f64))?.t()?;
    let laplacian = if laplacian {
        let centre = sdf.narrow(0, 6 * n, n)?;
        let sum = (plus + minus)?.sum(0)?;
        Some(((sum - (centre * 6.0)?)? / (h as f64 * h as f64))?)
    } else {
        None
    };
    Ok((gradient, laplacian))
}

/// A NeRF on a hash grid over `[0, 1]³`: a density network whose output also carries a
/// feature, and a colour network on that feature and the view direction. Its variables are
/// named `<prefix>.grid.table`, `<prefix>.density.*` and `<prefix>.color.*`.
#[derive(Debug, Clone)]
struct Nerf {
    grid: HashGrid,
    density_layers: Vec<Dense>,
    color_layers: Vec<Dense>,
    features: usize,
}

impl Nerf {
    fn new(
        prefix: &str,
        grid: &HashGridConfig,
        hidden: usize,
        features: usize,
        varmap: &VarMap,
        device: &Device,
        rng: &mut StdRng,
    ) -> candle_core::Result<Self> {
        let grid = seeded_grid(grid, varmap, &format!("{prefix}.grid.table"), device, rng)?;
        let name = |part: &str| format!("{prefix}.{part}");
        let density_layers = vec![
            Dense::glorot(
                varmap,
                &name("density.0"),
                grid.output_dim(),
                hidden,
                rng,
                device,
            )?,
            Dense::glorot(
                varmap,
                &name("density.1"),
                hidden,
                1 + features,
                rng,
                device,
            )?,
        ];
        let color_layers = vec![
            Dense::glorot(
                varmap,
                &name("color.0"),
                features + SH_DIM,
                hidden,
                rng,
                device,
            )?,
            Dense::glorot(varmap, &name("color.1"), hidden, 3, rng, device)?,
        ];
        Ok(Self {
            grid,
            density_layers,
            color_layers,
            features,
        })
    }

    fn density_and_feature(&self, unit: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let h = mlp(&self.density_layers, &self.grid.forward(unit)?)?;
        // Truncated exponential, shifted so that density starts small.
        let density = (h.narrow(1, 0, 1)?.squeeze(1)? - 1.0)?
            .clamp(-15.0, 15.0)?
            .exp()?;
        Ok((density, h.narrow(1, 1, self.features)?))
    }

    fn forward(&self, unit: &Tensor, directions: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (density, feature) = self.density_and_feature(unit)?;
        let x = Tensor::cat(&[&feature, directions], 1)?;
        let color = candle_nn::ops::sigmoid(&mlp(&self.color_layers, &x)?)?;
        Ok((density, color))
    }
}

/// The background NeRF over the contracted space outside the foreground domain.
#[derive(Debug, Clone)]
pub struct BackgroundField(Nerf);

impl BackgroundField {
    pub(crate) fn grid_mut(&mut self) -> &mut HashGrid {
        &mut self.0.grid
    }

    /// The hash grid over `contracted / 4 + 1/2`.
    pub fn grid(&self) -> &HashGrid {
        &self.0.grid
    }

    /// The density network's layers: the encoding in, `[density before its activation,
    /// feature]` out.
    pub fn density_layers(&self) -> &[Dense] {
        &self.0.density_layers
    }

    /// The colour network's layers: `[feature, direction encoding]` in, the colour before its
    /// sigmoid out.
    pub fn color_layers(&self) -> &[Dense] {
        &self.0.color_layers
    }

    pub fn new(
        config: &FieldConfig,
        varmap: &VarMap,
        device: &Device,
        rng: &mut StdRng,
    ) -> candle_core::Result<Self> {
        let grid = &config.background_grid;
        Nerf::new(
            "bg",
            grid,
            config.background_hidden,
            15,
            varmap,
            device,
            rng,
        )
        .map(Self)
    }

    /// Density `(n,)` and colour `(n, 3)` at contracted positions `(n, 3)` in `[-2, 2]³`, with
    /// direction encodings `(n, 16)`.
    pub fn forward(
        &self,
        contracted: &Tensor,
        directions: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        self.0.forward(&((contracted * 0.25)? + 0.5)?, directions)
    }
}

/// The ground NeRF: density and colour at positions of its slab mapped to `[0, 1]³`.
#[derive(Debug, Clone)]
pub struct GroundField(Nerf);

impl GroundField {
    pub(crate) fn grid_mut(&mut self) -> &mut HashGrid {
        &mut self.0.grid
    }

    /// The hash grid over the slab's unit cube.
    pub fn grid(&self) -> &HashGrid {
        &self.0.grid
    }

    /// The density network's layers: the encoding in, `[density before its activation,
    /// feature]` out.
    pub fn density_layers(&self) -> &[Dense] {
        &self.0.density_layers
    }

    /// The colour network's layers: `[feature, direction encoding]` in, the colour before its
    /// sigmoid out.
    pub fn color_layers(&self) -> &[Dense] {
        &self.0.color_layers
    }

    pub fn new(
        config: &GroundConfig,
        varmap: &VarMap,
        device: &Device,
        rng: &mut StdRng,
    ) -> candle_core::Result<Self> {
        Nerf::new(
            "ground",
            &config.grid,
            config.hidden,
            7,
            varmap,
            device,
            rng,
        )
        .map(Self)
    }

    /// Density `(n,)` alone, for regularisers.
    pub fn density(&self, unit: &Tensor) -> candle_core::Result<Tensor> {
        Ok(self.0.density_and_feature(unit)?.0)
    }

    /// Density `(n,)` and colour `(n, 3)` at slab positions `(n, 3)` in `[0, 1]³`, with
    /// direction encodings `(n, 16)`.
    pub fn forward(
        &self,
        unit: &Tensor,
        directions: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        self.0.forward(unit, directions)
    }
}

/// Seeded RNG for a model's initialisation.
pub fn init_rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

/// Whether every value of `t` is finite.
pub fn all_finite(t: &Tensor) -> candle_core::Result<bool> {
    let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
    Ok(v.iter().all(|x| x.is_finite()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> FieldConfig {
        FieldConfig {
            grid: HashGridConfig {
                levels: 4,
                log2_table_size: 12,
                base_resolution: 8,
                finest_resolution: 64,
                ..HashGridConfig::default()
            },
            background_grid: HashGridConfig {
                levels: 4,
                log2_table_size: 12,
                base_resolution: 8,
                finest_resolution: 64,
                ..HashGridConfig::default()
            },
            ..FieldConfig::default()
        }
    }

    #[test]
    fn the_sdf_starts_as_a_sphere_with_unit_gradient() {
        let varmap = VarMap::new();
        let mut rng = init_rng(1);
        let field = ForegroundField::new(&small(), &varmap, &Device::Cpu, &mut rng).unwrap();
        let points = Tensor::new(
            &[
                [0.0f32, 0.0, 0.0],
                [0.8, 0.0, 0.0],
                [0.0, -0.6, 0.3],
                [0.4, 0.4, 0.4],
            ],
            &Device::Cpu,
        )
        .unwrap();
        let sdf: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        let grads: Vec<Vec<f32>> = field
            .sdf_gradient(&points, 1e-3)
            .unwrap()
            .to_vec2()
            .unwrap();
        // A random ReLU network is only roughly a sphere: check sign and slope.
        assert!(sdf[0] < 0.0 && sdf[1] > 0.0, "{sdf:?}");
        for g in &grads[1..] {
            let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            assert!((0.5..1.6).contains(&norm), "{grads:?}");
        }
    }

    #[test]
    fn the_laplacian_is_the_seven_point_stencil_of_the_sdf() {
        let varmap = VarMap::new();
        let mut rng = init_rng(2);
        let field = ForegroundField::new(&small(), &varmap, &Device::Cpu, &mut rng).unwrap();
        let w0 = varmap.data().lock().unwrap()["fg.sdf.0.weight"].clone();
        let (rows, cols) = w0.as_tensor().dims2().unwrap();
        let values: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-0.3f32..0.3))
            .collect();
        w0.set(&Tensor::from_vec(values, (rows, cols), &Device::Cpu).unwrap())
            .unwrap();
        let table = varmap.data().lock().unwrap()["fg.grid.table"].clone();
        let (rows, cols) = table.as_tensor().dims2().unwrap();
        let noise: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-0.05f32..0.05))
            .collect();
        table
            .set(&Tensor::from_vec(noise, (rows, cols), &Device::Cpu).unwrap())
            .unwrap();
        let p = [[0.31f32, -0.12, 0.45], [-0.5, 0.2, 0.1]];
        let h = 0.01f32;
        let points = Tensor::new(&p, &Device::Cpu).unwrap();
        let (grad, lap) = field.sdf_derivatives(&points, h, true).unwrap();
        let grad: Vec<Vec<f32>> = grad.to_vec2().unwrap();
        let lap: Vec<f32> = lap.unwrap().to_vec1().unwrap();
        let sdf_at = |q: [f32; 3]| -> f32 {
            let t = Tensor::new(&[q], &Device::Cpu).unwrap();
            field.sdf(&t).unwrap().to_vec1::<f32>().unwrap()[0]
        };
        for (i, q) in p.iter().enumerate() {
            let mut expected_lap = -6.0 * sdf_at(*q);
            for axis in 0..3 {
                let (mut plus, mut minus) = (*q, *q);
                plus[axis] += h;
                minus[axis] -= h;
                let (fp, fm) = (sdf_at(plus), sdf_at(minus));
                expected_lap += fp + fm;
                let g = (fp - fm) / (2.0 * h);
                assert!((grad[i][axis] - g).abs() < 1e-3, "{grad:?} {g}");
            }
            expected_lap /= h * h;
            assert!(
                (lap[i] - expected_lap).abs() < 1e-2 * expected_lap.abs().max(1.0),
                "{lap:?} {expected_lap}"
            );
        }
        let (_, none) = field.sdf_derivatives(&points, h, false).unwrap();
        assert!(none.is_none());
    }

    #[test]
    fn switched_off_levels_do_not_reach_the_sdf() {
        let varmap = VarMap::new();
        let mut rng = init_rng(3);
        let mut field = ForegroundField::new(&small(), &varmap, &Device::Cpu, &mut rng).unwrap();
        // The encoding's weights start at zero: give them values so that the grid counts.
        let w0 = varmap.data().lock().unwrap()["fg.sdf.0.weight"].clone();
        let (rows, cols) = w0.as_tensor().dims2().unwrap();
        let values: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-0.3f32..0.3))
            .collect();
        w0.set(&Tensor::from_vec(values, (rows, cols), &Device::Cpu).unwrap())
            .unwrap();
        let points = Tensor::new(&[[0.2f32, 0.1, -0.3], [0.7, -0.4, 0.0]], &Device::Cpu).unwrap();
        let before: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        let table = varmap.data().lock().unwrap()["fg.grid.table"].clone();
        let (rows, cols) = table.as_tensor().dims2().unwrap();
        table
            .set(&Tensor::ones((rows, cols), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let all: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        field.set_active_levels(Some(0));
        let none: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        field.set_active_levels(Some(2));
        let coarse: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        for i in 0..2 {
            // The seeded table is within ±1e-4 of zero: switching every level off is close to
            // the untrained field, whatever the table holds now.
            assert!((none[i] - before[i]).abs() < 1e-2, "{none:?} {before:?}");
            assert!((all[i] - before[i]).abs() > 1e-2, "{all:?} {before:?}");
            assert!((coarse[i] - all[i]).abs() > 1e-4 && (coarse[i] - none[i]).abs() > 1e-4);
        }
        field.set_active_levels(Some(field.grid.levels()));
        let again: Vec<f32> = field.sdf(&points).unwrap().to_vec1().unwrap();
        assert_eq!(again, all);
    }

    #[test]
    fn a_view_independent_colour_is_the_same_from_every_direction() {
        let varmap = VarMap::new();
        let mut rng = init_rng(5);
        let mut field = ForegroundField::new(&small(), &varmap, &Device::Cpu, &mut rng).unwrap();
        let features = small().geometry_features;
        let feature: Vec<f32> = (0..2 * features)
            .map(|_| rng.random_range(-1f32..1.0))
            .collect();
        let feature = Tensor::from_vec(feature, (2, features), &Device::Cpu).unwrap();
        let directions = [[0.0f32, 0.0, 1.0], [0.6, -0.8, 0.0]];
        let sh =
            Tensor::from_vec(spherical_harmonics(&directions), (2, SH_DIM), &Device::Cpu).unwrap();
        let first = feature.narrow(0, 0, 1).unwrap();
        let same_point = Tensor::cat(&[&first, &first], 0).unwrap();
        let colours = |field: &ForegroundField| -> Vec<Vec<f32>> {
            field.color(&same_point, &sh).unwrap().to_vec2().unwrap()
        };
        let dependent = colours(&field);
        let spread = |c: &[Vec<f32>]| (0..3).map(|k| (c[0][k] - c[1][k]).abs()).sum::<f32>();
        assert!(spread(&dependent) > 1e-4, "{dependent:?}");
        field.set_view_independent(true);
        let independent = colours(&field);
        assert!(spread(&independent) < 1e-7, "{independent:?}");
        field.set_view_independent(false);
        assert_eq!(colours(&field), dependent);
    }

    #[test]
    fn spherical_harmonics_have_the_right_size_and_constant_term() {
        let sh = spherical_harmonics(&[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
        assert_eq!(sh.len(), 32);
        assert!((sh[0] - 0.282_094_8).abs() < 1e-6);
        assert!((sh[2] - 0.488_602_5).abs() < 1e-6);
    }
}

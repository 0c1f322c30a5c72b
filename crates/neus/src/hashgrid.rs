//! Multiresolution hash encoding (Instant-NGP) as a candle custom op.
//!
//! Positions are in the unit cube. Each level has its own slice of one table of shape
//! `(entries, features_per_level)`: coarse levels whose vertex grid fits are indexed densely,
//! finer ones through the spatial hash. The op's forward and backward run on the CPU with rayon;
//! the backward gives the table's gradient (positions get none: normals and the eikonal term
//! come from finite differences of the field).
//!
//! While training, a grid can collect its table's gradient in a [`TableGradient`] instead:
//! every encoding of a step scatters into that one buffer, which the optimiser takes and
//! clears, rather than candle's backward allocating, zeroing and adding a table-sized tensor
//! for each encoding (tens of megabytes a step, on one thread).

use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cpu::{contiguous_f32, par_filled};

/// Points per rayon task in the forward pass.
const CHUNK: usize = 512;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HashGridConfig {
    pub levels: usize,
    pub features_per_level: usize,
    pub log2_table_size: u32,
    pub base_resolution: u32,
    pub finest_resolution: u32,
    /// Smoothstep instead of linear interpolation weights inside a cell.
    pub smoothstep: bool,
}

impl Default for HashGridConfig {
    fn default() -> Self {
        Self {
            levels: 16,
            features_per_level: 2,
            log2_table_size: 19,
            base_resolution: 16,
            finest_resolution: 2048,
            smoothstep: false,
        }
    }
}

/// One level's slice of the table: `size` rows from `offset`, indexed densely when its
/// vertex grid fits (`dense`), through the spatial hash otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Level {
    pub resolution: u32,
    pub offset: usize,
    pub size: usize,
    pub dense: bool,
}

/// Where each level lives in the table.
#[derive(Debug)]
pub struct GridLayout {
    levels: Vec<Level>,
    features: usize,
    smoothstep: bool,
    entries: usize,
}

impl GridLayout {
    pub fn new(config: &HashGridConfig) -> Self {
        let table = 1usize << config.log2_table_size;
        let base = config.base_resolution.max(1) as f64;
        let finest = (config.finest_resolution as f64).max(base);
        let growth = if config.levels > 1 {
            ((finest.ln() - base.ln()) / (config.levels - 1) as f64).exp()
        } else {
            1.0
        };
        let mut offset = 0;
        let levels = (0..config.levels)
            .map(|l| {
                let resolution = ((base * growth.powi(l as i32)) + 1e-6).floor().max(1.0) as u32;
                let vertices = (resolution as u64 + 1).pow(3);
                let dense = vertices <= table as u64;
                let size = if dense { vertices as usize } else { table };
                let level = Level {
                    resolution,
                    offset,
                    size,
                    dense,
                };
                offset += size;
                level
            })
            .collect();
        Self {
            levels,
            features: config.features_per_level,
            smoothstep: config.smoothstep,
            entries: offset,
        }
    }

    /// Rows of the table.
    pub fn entries(&self) -> usize {
        self.entries
    }

    /// Width of the encoding: levels × features per level.
    pub fn output_dim(&self) -> usize {
        self.levels.len() * self.features
    }

    pub fn levels(&self) -> &[Level] {
        &self.levels
    }

    pub fn features_per_level(&self) -> usize {
        self.features
    }

    pub fn smoothstep(&self) -> bool {
        self.smoothstep
    }

    pub fn resolutions(&self) -> Vec<u32> {
        self.levels.iter().map(|l| l.resolution).collect()
    }

    /// The encoding of one point, written into `out` (length `output_dim`).
    fn encode_point(&self, table: &[f32], position: [f32; 3], out: &mut [f32]) {
        let position = clamp_to_unit(position);
        match self.features {
            1 => self.encode_fixed::<1>(table, position, out),
            2 => self.encode_fixed::<2>(table, position, out),
            4 => self.encode_fixed::<4>(table, position, out),
            f => {
                let mut corners = [(0usize, 0f32); 8];
                for (level, dst) in self.levels.iter().zip(out.chunks_exact_mut(f)) {
                    level_corners(level, position, self.smoothstep, &mut corners);
                    dst.fill(0.0);
                    for &(index, weight) in &corners {
                        let src = &table[index * f..(index + 1) * f];
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d += weight * s;
                        }
                    }
                }
            }
        }
    }

    /// [`GridLayout::encode_point`] for `F` features per level: the sums stay in registers.
    #[inline(always)]
    fn encode_fixed<const F: usize>(&self, table: &[f32], position: [f32; 3], out: &mut [f32]) {
        let mut corners = [(0usize, 0f32); 8];
        for (level, dst) in self.levels.iter().zip(out.chunks_exact_mut(F)) {
            level_corners(level, position, self.smoothstep, &mut corners);
            let mut sum = [0f32; F];
            for &(index, weight) in &corners {
                let src = &table[index * F..(index + 1) * F];
                for k in 0..F {
                    sum[k] += weight * src[k];
                }
            }
            dst.copy_from_slice(&sum);
        }
    }
}

/// The position clamped to the unit cube, a coordinate that is not finite set to 0.
#[inline]
fn clamp_to_unit(position: [f32; 3]) -> [f32; 3] {
    position.map(|p| {
        if p.is_finite() {
            p.clamp(0.0, 1.0)
        } else {
            0.0
        }
    })
}

#[inline]
fn corner_index(level: &Level, c: [u32; 3]) -> usize {
    if level.dense {
        let r = level.resolution as usize + 1;
        c[0] as usize + r * (c[1] as usize + r * c[2] as usize)
    } else {
        let h = c[0] ^ c[1].wrapping_mul(2_654_435_761) ^ c[2].wrapping_mul(805_459_861);
        (h as usize) & (level.size - 1)
    }
}

/// Table rows (absolute) and interpolation weights of the 8 corners around `position`, which
/// [`clamp_to_unit`] has clamped.
#[inline(always)]
fn level_corners(level: &Level, position: [f32; 3], smoothstep: bool, out: &mut [(usize, f32); 8]) {
    let r = level.resolution as f32;
    let mut cell = [0u32; 3];
    let mut t = [0f32; 3];
    for a in 0..3 {
        // Not negative, so truncation is the floor (without a libm call on baseline x86-64).
        let x = position[a] * r;
        let c = (x as u32).min(level.resolution - 1);
        let mut frac = x - c as f32;
        if smoothstep {
            frac = frac * frac * (3.0 - 2.0 * frac);
        }
        cell[a] = c;
        t[a] = frac;
    }
    for (k, slot) in out.iter_mut().enumerate() {
        let mut weight = 1.0;
        let mut c = [0u32; 3];
        for a in 0..3 {
            let bit = ((k >> a) & 1) as u32;
            c[a] = cell[a] + bit;
            weight *= if bit == 1 { t[a] } else { 1.0 - t[a] };
        }
        *slot = (level.offset + corner_index(level, c), weight);
    }
}

fn positions_of<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
) -> candle_core::Result<(&'a [f32], usize)> {
    let (n, three) = layout.shape().dims2()?;
    if three != 3 {
        candle_core::bail!(
            "hash grid: positions must be (n, 3), got {:?}",
            layout.shape()
        )
    }
    Ok((contiguous_f32(storage, layout, "hash grid: positions")?, n))
}

struct Encode {
    layout: Arc<GridLayout>,
    sink: Option<Arc<TableGradient>>,
}

impl CustomOp2 for Encode {
    fn name(&self) -> &'static str {
        "hash-grid-encode"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (positions, n) = positions_of(s1, l1)?;
        let (entries, features) = l2.shape().dims2()?;
        if entries != self.layout.entries || features != self.layout.features {
            candle_core::bail!(
                "hash grid: table must be ({}, {}), got {:?}",
                self.layout.entries,
                self.layout.features,
                l2.shape()
            )
        }
        let table = contiguous_f32(s2, l2, "hash grid: table")?;
        let width = self.layout.output_dim();
        let out = par_filled(n * width, width * CHUNK, |chunk, rows| {
            let points = &positions[chunk * CHUNK * 3..];
            for (row, p) in rows.chunks_mut(width).zip(points.chunks_exact(3)) {
                self.layout.encode_point(table, [p[0], p[1], p[2]], row);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((n, width))))
    }

    fn bwd(
        &self,
        positions: &Tensor,
        _table: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        if let Some(sink) = &self.sink {
            let positions = positions.contiguous()?;
            let grad_res = grad_res.contiguous()?;
            let (p_storage, p_layout) = positions.storage_and_layout();
            let (g_storage, g_layout) = grad_res.storage_and_layout();
            let (Storage::Cpu(p), Storage::Cpu(g)) = (&*p_storage, &*g_storage) else {
                candle_core::bail!("hash grid: a table gradient is collected on the cpu only")
            };
            let (points, n) = positions_of(p, p_layout)?;
            let grad_out = grad_out_of(g, g_layout, n, &self.layout)?;
            scatter_gradient(&self.layout, points, grad_out, &mut sink.lock());
            return Ok((None, None));
        }
        let grad_table = positions.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &EncodeBackward {
                layout: self.layout.clone(),
            },
        )?;
        Ok((None, Some(grad_table)))
    }
}

/// The output gradient `(n, width)` as a slice.
fn grad_out_of<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    n: usize,
    grid: &GridLayout,
) -> candle_core::Result<&'a [f32]> {
    let width = grid.output_dim();
    if layout.shape().dims2()? != (n, width) {
        candle_core::bail!(
            "hash grid: output gradient must be ({n}, {width}), got {:?}",
            layout.shape()
        )
    }
    contiguous_f32(storage, layout, "hash grid: output gradient")
}

/// Adds the table's gradient from the output's to `grad` (the table's size): each level
/// scatters into its own slice, so levels run in parallel without atomics.
fn scatter_gradient(layout: &GridLayout, positions: &[f32], grad_out: &[f32], grad: &mut [f32]) {
    let f = layout.features;
    let width = layout.output_dim();
    let mut slices = Vec::with_capacity(layout.levels.len());
    let mut rest = grad;
    for level in &layout.levels {
        let (head, tail) = rest.split_at_mut(level.size * f);
        slices.push(head);
        rest = tail;
    }
    slices
        .into_par_iter()
        .zip(layout.levels.par_iter())
        .enumerate()
        .for_each(|(li, (slice, level))| {
            let level = LevelGradient {
                level,
                column: li * f,
                width,
                smoothstep: layout.smoothstep,
            };
            match f {
                1 => level.scatter_fixed::<1>(positions, grad_out, slice),
                2 => level.scatter_fixed::<2>(positions, grad_out, slice),
                4 => level.scatter_fixed::<4>(positions, grad_out, slice),
                _ => level.scatter(f, positions, grad_out, slice),
            }
        });
}

/// One level's share of [`scatter_gradient`]: its columns of the output gradient go to its
/// slice of the table's.
struct LevelGradient<'a> {
    level: &'a Level,
    column: usize,
    width: usize,
    smoothstep: bool,
}

impl LevelGradient<'_> {
    fn scatter(&self, f: usize, positions: &[f32], grad_out: &[f32], slice: &mut [f32]) {
        let mut corners = [(0usize, 0f32); 8];
        for (p, row) in positions
            .chunks_exact(3)
            .zip(grad_out.chunks_exact(self.width))
        {
            let g = &row[self.column..self.column + f];
            if g.iter().all(|v| *v == 0.0) {
                continue;
            }
            let p = clamp_to_unit([p[0], p[1], p[2]]);
            level_corners(self.level, p, self.smoothstep, &mut corners);
            for &(index, weight) in &corners {
                let local = index - self.level.offset;
                let dst = &mut slice[local * f..(local + 1) * f];
                for (d, gv) in dst.iter_mut().zip(g) {
                    *d += weight * gv;
                }
            }
        }
    }

    fn scatter_fixed<const F: usize>(
        &self,
        positions: &[f32],
        grad_out: &[f32],
        slice: &mut [f32],
    ) {
        let mut corners = [(0usize, 0f32); 8];
        for (p, row) in positions
            .chunks_exact(3)
            .zip(grad_out.chunks_exact(self.width))
        {
            let g: [f32; F] = row[self.column..self.column + F]
                .try_into()
                .expect("a level's columns");
            if g.iter().all(|v| *v == 0.0) {
                continue;
            }
            let p = clamp_to_unit([p[0], p[1], p[2]]);
            level_corners(self.level, p, self.smoothstep, &mut corners);
            for &(index, weight) in &corners {
                let local = index - self.level.offset;
                let dst = &mut slice[local * F..(local + 1) * F];
                for k in 0..F {
                    dst[k] += weight * g[k];
                }
            }
        }
    }
}

/// The table's gradient from the output's, as a new tensor.
struct EncodeBackward {
    layout: Arc<GridLayout>,
}

impl CustomOp2 for EncodeBackward {
    fn name(&self) -> &'static str {
        "hash-grid-encode-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (positions, n) = positions_of(s1, l1)?;
        let grad_out = grad_out_of(s2, l2, n, &self.layout)?;
        let f = self.layout.features;
        let mut grad = vec![0f32; self.layout.entries * f];
        scatter_gradient(&self.layout, positions, grad_out, &mut grad);
        Ok((CpuStorage::F32(grad), Shape::from((self.layout.entries, f))))
    }
}

/// A table's gradient collected over a training step's encodings, outside candle's backward.
#[derive(Debug)]
pub struct TableGradient {
    values: Mutex<Vec<f32>>,
}

impl TableGradient {
    fn new(len: usize) -> Self {
        Self {
            values: Mutex::new(vec![0.0; len]),
        }
    }

    /// The gradient so far, the table's size, row-major; whoever takes it clears what it used.
    pub fn lock(&self) -> MutexGuard<'_, Vec<f32>> {
        self.values
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// A hash-grid encoding whose table is a trainable variable.
#[derive(Debug, Clone)]
pub struct HashGrid {
    layout: Arc<GridLayout>,
    table: Tensor,
    sink: Option<Arc<TableGradient>>,
}

impl HashGrid {
    pub fn from_table(config: &HashGridConfig, table: Tensor) -> candle_core::Result<Self> {
        let layout = Arc::new(GridLayout::new(config));
        if table.dims() != [layout.entries, layout.features] || table.dtype() != DType::F32 {
            candle_core::bail!(
                "hash grid: table must be f32 ({}, {}), got {:?} {:?}",
                layout.entries,
                layout.features,
                table.dtype(),
                table.dims()
            )
        }
        Ok(Self {
            layout,
            table,
            sink: None,
        })
    }

    pub fn layout(&self) -> &GridLayout {
        &self.layout
    }

    pub fn table(&self) -> &Tensor {
        &self.table
    }

    pub fn output_dim(&self) -> usize {
        self.layout.output_dim()
    }

    pub fn levels(&self) -> usize {
        self.layout.levels.len()
    }

    /// From now on the table's gradient goes to the returned buffer, not to candle's
    /// backward (which then gives the table none); calling it again gives the same buffer.
    pub fn collect_gradient(&mut self) -> Arc<TableGradient> {
        let len = self.layout.entries * self.layout.features;
        self.sink
            .get_or_insert_with(|| Arc::new(TableGradient::new(len)))
            .clone()
    }

    /// Encodes `(n, 3)` positions in the unit cube (clamped) into `(n, levels × features)`.
    pub fn forward(&self, positions: &Tensor) -> candle_core::Result<Tensor> {
        positions.contiguous()?.apply_op2(
            &self.table,
            Encode {
                layout: self.layout.clone(),
                sink: self.sink.clone(),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn small_config() -> HashGridConfig {
        HashGridConfig {
            levels: 4,
            features_per_level: 2,
            log2_table_size: 10,
            base_resolution: 4,
            finest_resolution: 32,
            smoothstep: false,
        }
    }

    fn random_grid(config: &HashGridConfig, seed: u64) -> (Var, HashGrid) {
        let layout = GridLayout::new(config);
        let mut rng = StdRng::seed_from_u64(seed);
        let values: Vec<f32> = (0..layout.entries() * config.features_per_level)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let var = Var::from_vec(
            values,
            (layout.entries(), config.features_per_level),
            &Device::Cpu,
        )
        .unwrap();
        let grid = HashGrid::from_table(config, var.as_tensor().clone()).unwrap();
        (var, grid)
    }

    #[test]
    fn levels_grow_geometrically_and_coarse_ones_are_dense() {
        let layout = GridLayout::new(&HashGridConfig::default());
        let res = layout.resolutions();
        assert_eq!(res.len(), 16);
        assert_eq!(res[0], 16);
        assert!((2040..=2048).contains(&res[15]), "{res:?}");
        assert!(res.windows(2).all(|w| w[1] > w[0]));
        assert!(layout.levels[0].dense && !layout.levels[15].dense);
        assert!(layout.levels.iter().all(|l| l.size <= 1 << 19));
        assert_eq!(layout.output_dim(), 32);
    }

    #[test]
    fn a_vertex_reads_its_table_row_and_interpolation_is_continuous() {
        let config = HashGridConfig {
            levels: 1,
            base_resolution: 4,
            finest_resolution: 4,
            ..small_config()
        };
        let (var, grid) = random_grid(&config, 1);
        let table: Vec<Vec<f32>> = var.as_tensor().to_vec2().unwrap();
        // Vertex (1, 2, 3) of a 5³ dense grid sits at (0.25, 0.5, 0.75).
        let at = Tensor::new(&[[0.25f32, 0.5, 0.75]], &Device::Cpu).unwrap();
        let out: Vec<Vec<f32>> = grid.forward(&at).unwrap().to_vec2().unwrap();
        let row = &table[1 + 5 * (2 + 5 * 3)];
        assert!((out[0][0] - row[0]).abs() < 1e-5 && (out[0][1] - row[1]).abs() < 1e-5);
        let eps = 1e-4f32;
        let pair = Tensor::new(
            &[[0.5 - eps, 0.3, 0.6], [0.5 + eps, 0.3, 0.6]],
            &Device::Cpu,
        )
        .unwrap();
        let out: Vec<Vec<f32>> = grid.forward(&pair).unwrap().to_vec2().unwrap();
        assert!((out[0][0] - out[1][0]).abs() < 1e-2);
    }

    #[test]
    fn table_gradient_matches_finite_differences() {
        // Two features per level and the other widths, the generic one (3) among them.
        for (smoothstep, features_per_level) in [(false, 2), (true, 2), (false, 1), (true, 3)] {
            let config = HashGridConfig {
                smoothstep,
                features_per_level,
                ..small_config()
            };
            let (var, grid) = random_grid(&config, 2);
            let mut rng = StdRng::seed_from_u64(3);
            let n = 64;
            let points: Vec<f32> = (0..n * 3).map(|_| rng.random_range(0.0..1.0)).collect();
            let positions = Tensor::from_vec(points, (n, 3), &Device::Cpu).unwrap();
            let width = grid.output_dim();
            let weights: Vec<f32> = (0..n * width)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let weights = Tensor::from_vec(weights, (n, width), &Device::Cpu).unwrap();
            let loss = |g: &HashGrid| {
                g.forward(&positions)
                    .unwrap()
                    .mul(&weights)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
            };
            let loss_f64 = |g: &HashGrid| -> f64 {
                let out: Vec<f32> = g
                    .forward(&positions)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let w: Vec<f32> = weights.flatten_all().unwrap().to_vec1().unwrap();
                out.iter()
                    .zip(&w)
                    .map(|(o, w)| (*o as f64 * *w as f64).powi(2))
                    .sum()
            };
            let grads = loss(&grid).backward().unwrap();
            let analytic: Vec<Vec<f32>> = grads.get(var.as_tensor()).unwrap().to_vec2().unwrap();
            let table: Vec<Vec<f32>> = var.as_tensor().to_vec2().unwrap();
            let entries = table.len();
            let mut checked = 0;
            for row in (0..entries).step_by(entries / 97 + 1) {
                for col in 0..features_per_level {
                    let h = 1e-2f32;
                    let mut shifted = table.clone();
                    shifted[row][col] += h;
                    let plus = grid_with(&config, &shifted);
                    shifted[row][col] -= 2.0 * h;
                    let minus = grid_with(&config, &shifted);
                    let numeric = ((loss_f64(&plus) - loss_f64(&minus)) / (2.0 * h as f64)) as f32;
                    let a = analytic[row][col];
                    assert!(
                        (numeric - a).abs() <= 1e-3 * (1.0 + a.abs()),
                        "smoothstep {smoothstep}, {features_per_level} features, row {row} col {col}: \
                         {a} vs {numeric}"
                    );
                    checked += usize::from(a != 0.0);
                }
            }
            assert!(checked > 10, "too few touched rows checked: {checked}");
        }
    }

    #[test]
    fn a_collected_gradient_is_the_backward_one_summed_over_encodings() {
        let config = small_config();
        let (var, grid) = random_grid(&config, 4);
        let mut rng = StdRng::seed_from_u64(5);
        let batch = |rng: &mut StdRng, n: usize| {
            let points: Vec<f32> = (0..n * 3).map(|_| rng.random_range(0.0..1.0)).collect();
            Tensor::from_vec(points, (n, 3), &Device::Cpu).unwrap()
        };
        let (a, b) = (batch(&mut rng, 50), batch(&mut rng, 30));
        let loss = |g: &HashGrid| {
            let first = g.forward(&a).unwrap().sqr().unwrap().sum_all().unwrap();
            let second = (g.forward(&b).unwrap() * 3.0).unwrap().sum_all().unwrap();
            (first + second).unwrap()
        };
        let expected: Vec<f32> = loss(&grid)
            .backward()
            .unwrap()
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();

        let mut collecting = grid.clone();
        let sink = collecting.collect_gradient();
        assert!(Arc::ptr_eq(&sink, &collecting.collect_gradient()));
        let grads = loss(&collecting).backward().unwrap();
        assert!(
            grads.get(var.as_tensor()).is_none(),
            "the backward gives none"
        );
        let collected = sink.lock().clone();
        assert_eq!(collected.len(), expected.len());
        assert!(expected.iter().any(|g| *g != 0.0));
        for (i, (c, e)) in collected.iter().zip(&expected).enumerate() {
            assert!(
                (c - e).abs() <= 1e-5 * (1.0 + e.abs()),
                "entry {i}: {c} vs {e}"
            );
        }
        // The grid it was cloned from still gives its gradient to the backward.
        assert!(
            loss(&grid)
                .backward()
                .unwrap()
                .get(var.as_tensor())
                .is_some()
        );
    }

    fn grid_with(config: &HashGridConfig, table: &[Vec<f32>]) -> HashGrid {
        let flat: Vec<f32> = table.iter().flatten().copied().collect();
        let t = Tensor::from_vec(flat, (table.len(), table[0].len()), &Device::Cpu).unwrap();
        HashGrid::from_table(config, t).unwrap()
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let config = small_config();
        let (_, grid) = random_grid(&config, 4);
        let bad = Tensor::zeros((5, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(grid.forward(&bad).is_err());
        let wrong_table = Tensor::zeros((7, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(HashGrid::from_table(&config, wrong_table).is_err());
        let out_of_cube = Tensor::new(&[[-3.0f32, 2.0, f32::NAN]], &Device::Cpu).unwrap();
        let v: Vec<Vec<f32>> = grid.forward(&out_of_cube).unwrap().to_vec2().unwrap();
        assert!(v[0].iter().all(|x| x.is_finite()));
    }
}

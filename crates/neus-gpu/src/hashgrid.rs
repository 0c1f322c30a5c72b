//! The hash encoding of [`autorecon_neus::hashgrid`] on the device: the same levels, hash,
//! clamping and interpolation, so that a table trained on either side reads the same.

use autorecon_neus::hashgrid::GridLayout;

use crate::device::Gpu;
use crate::error::GpuError;
use crate::kernel::{Buffer, Kernel, PRELUDE};

const SHADER: &str = include_str!("shaders/hashgrid.wgsl");

const ATOMIC_ADD: &str = "
fn add_gradient(index: u32, value: f32) {
    atomicAdd(&grad_table[index], value);
}";

const CAS_ADD: &str = "
fn add_gradient(index: u32, value: f32) {
    var old = atomicLoad(&grad_table[index]);
    loop {
        let swapped = atomicCompareExchangeWeak(
            &grad_table[index], old, bitcast<u32>(bitcast<f32>(old) + value));
        if (swapped.exchanged) {
            break;
        }
        old = swapped.old_value;
    }
}";

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    levels: u32,
    width: u32,
    smoothstep: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LevelRecord {
    resolution: u32,
    offset: u32,
    size: u32,
    dense: u32,
}

/// One grid's encoding and its table's gradient.
#[derive(Debug)]
pub struct HashEncoding {
    levels: Buffer,
    level_count: usize,
    features: usize,
    entries: usize,
    smoothstep: bool,
    encode: Kernel,
    scatter: Kernel,
}

/// The shader with its `#ifdef` section for `section` kept and the others dropped.
pub(crate) fn specialise(source: &str, section: &str) -> String {
    let mut out = String::from(PRELUDE);
    let mut keep = true;
    for line in source.lines() {
        if let Some(name) = line.strip_prefix("#ifdef ") {
            keep = name.trim() == section;
        } else if line.starts_with("#endif") {
            keep = true;
        } else if keep {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// The encoding's and the scatter's WGSL for `features` per level, the scatter adding with
/// float atomics or with compare-and-swap.
pub(crate) fn sources(features: usize, float_atomics: bool) -> (String, String) {
    let source = SHADER.replace("FEATURES_PER_LEVEL", &features.to_string());
    let (element, add) = if float_atomics {
        ("atomic<f32>", ATOMIC_ADD)
    } else {
        ("atomic<u32>", CAS_ADD)
    };
    let backward = specialise(&source, "BACKWARD")
        .replace("GRADIENT_ELEMENT", element)
        .replace("ADD_GRADIENT", add);
    (specialise(&source, "FORWARD"), backward)
}

impl HashEncoding {
    /// The encoding of `layout`, its backward with float atomics when the adapter has them.
    pub fn new(gpu: &Gpu, layout: &GridLayout) -> Result<Self, GpuError> {
        Self::with_atomics(gpu, layout, gpu.float_atomics())
    }

    /// [`HashEncoding::new`] with the backward's atomic add chosen: `float_atomics` false
    /// loops on compare-and-swap, which every adapter has.
    pub fn with_atomics(
        gpu: &Gpu,
        layout: &GridLayout,
        float_atomics: bool,
    ) -> Result<Self, GpuError> {
        if float_atomics && !gpu.float_atomics() {
            return Err(GpuError::Shape(format!(
                "hash grid: {} has no float atomics",
                gpu.info()
            )));
        }
        let features = layout.features_per_level();
        if !(1..=8).contains(&features) {
            return Err(GpuError::Shape(format!(
                "hash grid: 1 to 8 features per level on the gpu, not {features}"
            )));
        }
        let records: Vec<LevelRecord> = layout
            .levels()
            .iter()
            .map(|level| LevelRecord {
                resolution: level.resolution,
                offset: level.offset as u32,
                size: level.size as u32,
                dense: level.dense as u32,
            })
            .collect();
        let levels = gpu.upload_u32(bytemuck::cast_slice(&records));
        let (forward, backward) = sources(features, float_atomics);
        let encode = Kernel::new(gpu, "hash-grid-encode", &forward, "encode");
        let scatter = Kernel::new(gpu, "hash-grid-scatter", &backward, "scatter");
        Ok(Self {
            levels,
            level_count: records.len(),
            features,
            entries: layout.entries(),
            smoothstep: layout.smoothstep(),
            encode,
            scatter,
        })
    }

    /// Width of an encoded point.
    pub fn output_dim(&self) -> usize {
        self.level_count * self.features
    }

    /// Values of the table: rows × features per level.
    pub fn table_len(&self) -> usize {
        self.entries * self.features
    }

    fn params(&self, points: usize) -> Params {
        Params {
            points: points as u32,
            levels: self.level_count as u32,
            width: self.output_dim() as u32,
            smoothstep: self.smoothstep as u32,
        }
    }

    fn check(&self, positions: &Buffer, table: &Buffer) -> Result<usize, GpuError> {
        if !positions.len().is_multiple_of(3) || table.len() != self.table_len() {
            return Err(GpuError::Shape(format!(
                "hash grid: positions must be (n, 3) and the table {} values, got {} and {}",
                self.table_len(),
                positions.len(),
                table.len()
            )));
        }
        Ok(positions.len() / 3)
    }

    /// Encodes `(n, 3)` positions into `(n, output_dim)`, recorded into `encoder`.
    pub fn encode(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        positions: &Buffer,
        table: &Buffer,
        encoded: &Buffer,
    ) -> Result<(), GpuError> {
        let points = self.check(positions, table)?;
        if encoded.len() != points * self.output_dim() {
            return Err(GpuError::Shape(format!(
                "hash grid: the encoding needs {} values, got {}",
                points * self.output_dim(),
                encoded.len()
            )));
        }
        let params = gpu.uniform(&self.params(points));
        self.encode.dispatch(
            gpu,
            encoder,
            &params,
            &[&self.levels, positions, table, encoded],
            points * self.level_count,
        );
        Ok(())
    }

    /// Adds the table's gradient from the encoding's, `grad_encoded` `(n, output_dim)`, to
    /// `grad_table`; points whose gradient is zero on a level touch nothing there.
    pub fn backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        positions: &Buffer,
        grad_encoded: &Buffer,
        grad_table: &Buffer,
    ) -> Result<(), GpuError> {
        let points = self.check(positions, grad_table)?;
        if grad_encoded.len() != points * self.output_dim() {
            return Err(GpuError::Shape(format!(
                "hash grid: the encoding's gradient needs {} values, got {}",
                points * self.output_dim(),
                grad_encoded.len()
            )));
        }
        let params = gpu.uniform(&self.params(points));
        self.scatter.dispatch(
            gpu,
            encoder,
            &params,
            &[&self.levels, positions, grad_encoded, grad_table],
            points * self.level_count,
        );
        Ok(())
    }
}

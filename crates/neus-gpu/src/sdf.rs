//! The foreground's SDF on the device: the same hash encoding, input and network as
//! [`autorecon_neus::field::ForegroundField::sdf`], evaluated in batches for the
//! marching-cubes grid and the masks with one read back per batch (the SDF values, or only
//! the rays' opacities), and trained with its gradient and Adam moments on the device.

use std::sync::Mutex;

use autorecon_neus::field::ForegroundField;

use crate::adam::{Adam, AdamState, AdamStep};
use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::{HashEncoding, specialise};
use crate::kernel::{Buffer, Kernel};
use crate::mlp::{Mlp, Workspace};

const SHADER: &str = include_str!("shaders/sdf.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    width: u32,
    active_columns: u32,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct OpacityParams {
    rays: u32,
    samples: u32,
    stride: u32,
    inv_s: f32,
}

/// A foreground field's SDF, its weights on the device: evaluated for the mesh's grid and the
/// masks, and trained through [`SdfField::forward`], [`SdfField::backward`] and
/// [`SdfField::step`], then stored back into the CPU field ([`SdfField::store`]).
#[derive(Debug)]
pub struct SdfField {
    encoding: HashEncoding,
    table: Buffer,
    pub(crate) mlp: Mlp,
    parameters: Buffer,
    assemble: Kernel,
    assemble_backward: Kernel,
    ray_opacity: Kernel,
    adam: Adam,
    /// Encoding columns switched on (coarse to fine).
    active: usize,
    /// The last batch [`SdfField::values`] or [`SdfField::opacity`] used, kept for the next
    /// call of the same size (a frame's masks come in batches of one size).
    scratch: Mutex<Option<SdfBatch>>,
}

/// The buffers of one evaluation of `rows` points: the points, the network's output rows
/// (`[sdf, feature]`) and what its backward reads and writes.
#[derive(Debug)]
pub struct SdfBatch {
    rows: usize,
    positions: Buffer,
    unit: Buffer,
    encoded: Buffer,
    input: Buffer,
    output: Buffer,
    workspace: Workspace,
    grad_input: Buffer,
    grad_encoded: Buffer,
}

impl SdfBatch {
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The network's output, `(rows, outputs)`: the SDF in column 0, the feature after it.
    pub fn output(&self) -> &Buffer {
        &self.output
    }
}

/// The gradient of the field's parameters, added to by [`SdfField::backward`].
#[derive(Debug)]
pub struct SdfGradient {
    pub table: Buffer,
    pub parameters: Buffer,
}

/// Adam's moments for the field's parameters and its step count.
#[derive(Debug)]
pub struct SdfMoments {
    pub(crate) table: AdamState,
    pub(crate) parameters: AdamState,
    pub(crate) steps: i32,
}

impl SdfMoments {
    pub fn steps(&self) -> i32 {
        self.steps
    }
}

/// One Adam step's settings, as `autorecon_neus::optim::Adam` takes them: the rate, and the
/// table's rate as a multiple of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SdfStep {
    pub rate: f32,
    pub table_rate_scale: f32,
}

/// Writes `values` into the variable `tensor` is.
pub(crate) fn store_values(tensor: &candle_core::Tensor, values: Vec<f32>) -> Result<(), GpuError> {
    if !tensor.is_variable() || tensor.elem_count() != values.len() {
        return Err(GpuError::Shape(format!(
            "the cpu field's {:?} weight does not take {} trained values",
            tensor.shape(),
            values.len()
        )));
    }
    let var = candle_core::Var::from_tensor(tensor).map_err(GpuError::Store)?;
    let trained = candle_core::Tensor::from_vec(values, tensor.shape(), tensor.device())
        .map_err(GpuError::Store)?;
    var.set(&trained).map_err(GpuError::Store)
}

pub(crate) fn host(t: &candle_core::Tensor) -> Result<Vec<f32>, GpuError> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| GpuError::Shape(format!("reading the field's weights: {e}")))
}

impl SdfField {
    /// Copies `field`'s table and SDF network to the device.
    pub fn new(gpu: &Gpu, field: &ForegroundField) -> Result<Self, GpuError> {
        let grid = field.grid();
        let encoding = HashEncoding::new(gpu, grid.layout())?;
        let table = gpu.upload(&host(grid.table())?);
        let layers = field.sdf_layers();
        let mut widths = vec![3 + encoding.output_dim()];
        let mut host_layers = Vec::with_capacity(layers.len());
        for layer in layers {
            let (w, b) = (layer.weight(), layer.bias());
            let (inputs, outputs) = w
                .dims2()
                .map_err(|e| GpuError::Shape(format!("an sdf layer's weight: {e}")))?;
            if inputs != *widths.last().expect("a width") {
                return Err(GpuError::Shape(format!(
                    "an sdf layer takes {inputs} inputs after {} outputs",
                    widths.last().expect("a width")
                )));
            }
            widths.push(outputs);
            host_layers.push((host(w)?, host(b)?));
        }
        let mlp = Mlp::new(gpu, &widths)?;
        let pairs: Vec<(&[f32], &[f32])> = host_layers
            .iter()
            .map(|(w, b)| (w.as_slice(), b.as_slice()))
            .collect();
        let parameters = gpu.upload(&mlp.pack(&pairs)?);
        let width = encoding.output_dim();
        let active = field
            .active_levels()
            .map_or(width, |k| k * width / grid.levels());
        Ok(Self {
            assemble: Kernel::new(
                gpu,
                "sdf-assemble",
                &specialise(SHADER, "ASSEMBLE"),
                "assemble",
            ),
            assemble_backward: Kernel::new(
                gpu,
                "sdf-assemble-backward",
                &specialise(SHADER, "ASSEMBLE_BACKWARD"),
                "assemble_backward",
            ),
            ray_opacity: Kernel::new(
                gpu,
                "ray-opacity",
                &specialise(SHADER, "OPACITY"),
                "ray_opacity",
            ),
            adam: Adam::new(gpu),
            scratch: Mutex::new(None),
            encoding,
            table,
            mlp,
            parameters,
            active,
        })
    }

    /// The SDF at normalised points, `batch` points per dispatch.
    pub fn values(
        &self,
        gpu: &Gpu,
        points: &[[f32; 3]],
        batch: usize,
    ) -> Result<Vec<f32>, GpuError> {
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(batch.max(1)) {
            let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
            let rows = self.with_scratch(gpu, chunk.len(), |batch| {
                self.load(gpu, batch, &flat)?;
                let mut encoder = gpu.begin();
                self.forward(gpu, &mut encoder, batch)?;
                gpu.finish(encoder);
                gpu.read(&batch.output)
            })?;
            out.extend(rows.chunks_exact(self.mlp.outputs()).map(|row| row[0]));
        }
        Ok(out)
    }

    /// The foreground opacity of rays from the SDF at their sample points: `points` holds
    /// `samples` normalised points per ray, front to back (`samples` ≥ 2), `inv_s` is NeuS's
    /// inverse deviation; at least one ray per dispatch, about `batch` points. Only the
    /// opacities come back.
    pub fn opacity(
        &self,
        gpu: &Gpu,
        points: &[f32],
        samples: usize,
        inv_s: f32,
        batch: usize,
    ) -> Result<Vec<f32>, GpuError> {
        if samples < 2 || !points.len().is_multiple_of(3 * samples) {
            return Err(GpuError::Shape(format!(
                "{} coordinates are not rays of {samples} points (at least 2)",
                points.len()
            )));
        }
        let rays_per_dispatch = (batch / samples).max(1);
        let mut out = Vec::with_capacity(points.len() / (3 * samples));
        for chunk in points.chunks(3 * samples * rays_per_dispatch) {
            let rays = chunk.len() / (3 * samples);
            let opacity = self.with_scratch(gpu, chunk.len() / 3, |batch| {
                self.load(gpu, batch, chunk)?;
                let mut encoder = gpu.begin();
                self.forward(gpu, &mut encoder, batch)?;
                let opacity = gpu.zeros(rays);
                let params = gpu.uniform(&OpacityParams {
                    rays: rays as u32,
                    samples: samples as u32,
                    stride: self.mlp.outputs() as u32,
                    inv_s,
                });
                self.ray_opacity.dispatch(
                    gpu,
                    &mut encoder,
                    &params,
                    &[&batch.output, &opacity],
                    rays,
                );
                gpu.finish(encoder);
                gpu.read(&opacity)
            })?;
            out.extend(opacity);
        }
        Ok(out)
    }

    /// Runs `f` on the kept batch of `rows` points, made anew when the kept one has another
    /// size.
    fn with_scratch<T>(
        &self,
        gpu: &Gpu,
        rows: usize,
        f: impl FnOnce(&SdfBatch) -> Result<T, GpuError>,
    ) -> Result<T, GpuError> {
        let mut scratch = self
            .scratch
            .lock()
            .expect("the sdf's scratch lock is poisoned");
        if scratch.as_ref().is_none_or(|b| b.rows != rows) {
            *scratch = Some(self.batch(gpu, rows));
        }
        f(scratch.as_ref().expect("a batch was just made"))
    }

    /// Values of each output row: the SDF, then the geometry feature.
    pub fn outputs(&self) -> usize {
        self.mlp.outputs()
    }

    /// Buffers for evaluating `rows` points.
    pub fn batch(&self, gpu: &Gpu, rows: usize) -> SdfBatch {
        let width = self.encoding.output_dim();
        SdfBatch {
            rows,
            positions: gpu.zeros(rows * 3),
            unit: gpu.zeros(rows * 3),
            encoded: gpu.zeros(rows * width),
            input: gpu.zeros(rows * (3 + width)),
            output: gpu.zeros(rows * self.mlp.outputs()),
            workspace: self.mlp.workspace(gpu, rows),
            grad_input: gpu.zeros(rows * (3 + width)),
            grad_encoded: gpu.zeros(rows * width),
        }
    }

    /// Writes `points` (flat, normalised, `batch.rows()` of them) into `batch`.
    pub fn load(&self, gpu: &Gpu, batch: &SdfBatch, points: &[f32]) -> Result<(), GpuError> {
        if points.len() != batch.rows * 3 {
            return Err(GpuError::Shape(format!(
                "{} coordinates for a batch of {} points",
                points.len(),
                batch.rows
            )));
        }
        let unit: Vec<f32> = points.iter().map(|p| (p + 1.0) * 0.5).collect();
        gpu.write(&batch.positions, points)?;
        gpu.write(&batch.unit, &unit)
    }

    /// Records the network's forward at the batch's points into its output.
    pub fn forward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        batch: &SdfBatch,
    ) -> Result<(), GpuError> {
        let width = self.encoding.output_dim();
        let params = gpu.uniform(&self.params(batch.rows));
        self.encoding
            .encode(gpu, encoder, &batch.unit, &self.table, &batch.encoded)?;
        self.assemble.dispatch(
            gpu,
            encoder,
            &params,
            &[&batch.positions, &batch.encoded, &batch.input],
            batch.rows * (3 + width),
        );
        self.mlp.forward(
            gpu,
            encoder,
            &self.parameters,
            &batch.input,
            &batch.output,
            &batch.workspace,
        )
    }

    /// Records the backward of the batch's last forward from its output's gradient
    /// `(rows, outputs)`, adding the parameters' gradient into `gradient`.
    pub fn backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        batch: &SdfBatch,
        grad_output: &Buffer,
        gradient: &SdfGradient,
    ) -> Result<(), GpuError> {
        self.mlp.backward(
            gpu,
            encoder,
            &self.parameters,
            &batch.input,
            grad_output,
            &batch.grad_input,
            &gradient.parameters,
            &batch.workspace,
        )?;
        let params = gpu.uniform(&self.params(batch.rows));
        self.assemble_backward.dispatch(
            gpu,
            encoder,
            &params,
            &[&batch.grad_input, &batch.grad_encoded],
            batch.rows * self.encoding.output_dim(),
        );
        self.encoding.backward(
            gpu,
            encoder,
            &batch.unit,
            &batch.grad_encoded,
            &gradient.table,
        )
    }

    /// A zero gradient for the field's parameters.
    pub fn gradient(&self, gpu: &Gpu) -> SdfGradient {
        SdfGradient {
            table: gpu.zeros(self.table.len()),
            parameters: gpu.zeros(self.parameters.len()),
        }
    }

    /// Zero moments, no step taken.
    pub fn moments(&self, gpu: &Gpu) -> SdfMoments {
        SdfMoments {
            table: AdamState::zeros(gpu, self.table.len()),
            parameters: AdamState::zeros(gpu, self.parameters.len()),
            steps: 0,
        }
    }

    /// Records one Adam step of the parameters from `gradient`, which it clears: the table
    /// with the lazy rule of hash tables, both with `autorecon_neus::optim::Adam`'s betas and
    /// epsilons.
    pub fn step(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        moments: &mut SdfMoments,
        gradient: &SdfGradient,
        settings: SdfStep,
    ) -> Result<(), GpuError> {
        moments.steps += 1;
        let step = |rate: f32, sparse: bool| AdamStep {
            step: moments.steps,
            rate,
            beta1: 0.9,
            beta2: 0.99,
            eps: if sparse { 1e-15 } else { 1e-8 },
            sparse,
            clear_gradient: true,
        };
        self.adam.step(
            gpu,
            encoder,
            step(settings.rate * settings.table_rate_scale, true),
            &self.table,
            &moments.table,
            &gradient.table,
        )?;
        self.adam.step(
            gpu,
            encoder,
            step(settings.rate, false),
            &self.parameters,
            &moments.parameters,
            &gradient.parameters,
        )
    }

    /// Writes the device's table and SDF network back into `field`'s variables, the field
    /// this one was made from.
    pub fn store(&self, gpu: &Gpu, field: &ForegroundField) -> Result<(), GpuError> {
        store_values(field.grid().table(), gpu.read(&self.table)?)?;
        let layers = self.mlp.unpack(&gpu.read(&self.parameters)?);
        if layers.len() != field.sdf_layers().len() {
            return Err(GpuError::Shape(format!(
                "{} trained layers for a field of {}",
                layers.len(),
                field.sdf_layers().len()
            )));
        }
        for ((weight, bias), dense) in layers.into_iter().zip(field.sdf_layers()) {
            store_values(dense.weight(), weight)?;
            store_values(dense.bias(), bias)?;
        }
        Ok(())
    }

    fn params(&self, rows: usize) -> Params {
        Params {
            points: rows as u32,
            width: self.encoding.output_dim() as u32,
            active_columns: self.active as u32,
            pad: 0,
        }
    }
}

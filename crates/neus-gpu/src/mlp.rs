//! A fully fused MLP: the whole network's forward in one kernel and its backward in one
//! kernel per row plus a chunked reduction per layer for the parameters' gradient, with the
//! activations kept on the device between the two. Layers are those of
//! `autorecon_neus::field`'s networks: `x W + b`, `W` stored `(inputs, outputs)` row-major,
//! a ReLU after every layer but the last.

use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::specialise;
use crate::kernel::{Buffer, Kernel};

const SHADER: &str = include_str!("shaders/mlp.wgsl");
const WEIGHTS_SHADER: &str = include_str!("shaders/mlp_weights.wgsl");

/// The widest layer the kernels hold in private memory (`WIDTH` in the shader).
pub const MAX_WIDTH: usize = 64;

/// Rows each invocation of the parameters' gradient sums.
const CHUNK_ROWS: usize = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    layers: u32,
    inputs: u32,
    outputs: u32,
    hidden_width: u32,
    delta_width: u32,
    pad: [u32; 2],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayerRecord {
    inputs: u32,
    outputs: u32,
    weight: u32,
    bias: u32,
    hidden: u32,
    delta: u32,
    pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayerGradientParams {
    rows: u32,
    inputs: u32,
    outputs: u32,
    chunk_rows: u32,
    chunks: u32,
    source_width: u32,
    source_column: u32,
    delta_width: u32,
    delta_column: u32,
    offset: u32,
    pad: [u32; 2],
}

#[derive(Debug)]
pub struct Mlp {
    records: Vec<LayerRecord>,
    layers: Buffer,
    parameters: usize,
    hidden_width: usize,
    delta_width: usize,
    forward: Kernel,
    backward: Kernel,
    weights: Kernel,
    reduce: Kernel,
}

/// What a forward leaves for the backward, and the backward's own scratch, for `rows` rows.
#[derive(Debug)]
pub struct Workspace {
    rows: usize,
    hidden: Buffer,
    deltas: Buffer,
    partial: Buffer,
}

impl Mlp {
    /// A network of `widths.len() - 1` layers: `widths[0]` inputs, `widths[last]` outputs.
    pub fn new(gpu: &Gpu, widths: &[usize]) -> Result<Self, GpuError> {
        if widths.len() < 2 || widths.iter().any(|&w| w == 0 || w > MAX_WIDTH) {
            return Err(GpuError::Shape(format!(
                "mlp: at least one layer, every width 1 to {MAX_WIDTH}, got {widths:?}"
            )));
        }
        let mut records = Vec::new();
        let (mut offset, mut hidden, mut delta) = (0, 0, 0);
        for pair in widths.windows(2) {
            let (inputs, outputs) = (pair[0], pair[1]);
            records.push(LayerRecord {
                inputs: inputs as u32,
                outputs: outputs as u32,
                weight: offset as u32,
                bias: (offset + inputs * outputs) as u32,
                hidden: hidden as u32,
                delta: delta as u32,
                pad: [0; 2],
            });
            offset += inputs * outputs + outputs;
            hidden += outputs;
            delta += outputs;
        }
        let outputs = *widths.last().expect("two widths or more");
        let layers = gpu.upload_u32(bytemuck::cast_slice(&records));
        Ok(Self {
            layers,
            parameters: offset,
            hidden_width: (hidden - outputs).max(1),
            delta_width: delta,
            forward: Kernel::new(
                gpu,
                "mlp-forward",
                &specialise(SHADER, "FORWARD"),
                "forward",
            ),
            backward: Kernel::new(
                gpu,
                "mlp-backward",
                &specialise(SHADER, "BACKWARD"),
                "backward",
            ),
            weights: Kernel::new(
                gpu,
                "mlp-weights",
                &specialise(WEIGHTS_SHADER, "WEIGHTS"),
                "weights",
            ),
            reduce: Kernel::new(
                gpu,
                "mlp-reduce",
                &specialise(WEIGHTS_SHADER, "REDUCE"),
                "reduce",
            ),
            records,
        })
    }

    pub fn inputs(&self) -> usize {
        self.records[0].inputs as usize
    }

    pub fn outputs(&self) -> usize {
        self.records.last().expect("a layer").outputs as usize
    }

    /// Values of the packed parameters: each layer's `W` then its `b`.
    pub fn parameter_count(&self) -> usize {
        self.parameters
    }

    /// Packs `(W, b)` per layer, `W` row-major `(inputs, outputs)`, into the order the
    /// kernels read.
    pub fn pack(&self, layers: &[(&[f32], &[f32])]) -> Result<Vec<f32>, GpuError> {
        if layers.len() != self.records.len() {
            return Err(GpuError::Shape(format!(
                "mlp: {} layers given for {}",
                layers.len(),
                self.records.len()
            )));
        }
        let mut packed = Vec::with_capacity(self.parameters);
        for (record, (w, b)) in self.records.iter().zip(layers) {
            let (inputs, outputs) = (record.inputs as usize, record.outputs as usize);
            if w.len() != inputs * outputs || b.len() != outputs {
                return Err(GpuError::Shape(format!(
                    "mlp: a ({inputs}, {outputs}) layer got {} weights and {} biases",
                    w.len(),
                    b.len()
                )));
            }
            packed.extend_from_slice(w);
            packed.extend_from_slice(b);
        }
        Ok(packed)
    }

    /// The inverse of [`Mlp::pack`]: `(W, b)` per layer.
    pub fn unpack(&self, packed: &[f32]) -> Vec<(Vec<f32>, Vec<f32>)> {
        self.records
            .iter()
            .map(|r| {
                let (w, b) = (r.weight as usize, r.bias as usize);
                (
                    packed[w..b].to_vec(),
                    packed[b..b + r.outputs as usize].to_vec(),
                )
            })
            .collect()
    }

    pub fn workspace(&self, gpu: &Gpu, rows: usize) -> Workspace {
        let largest = self
            .records
            .iter()
            .map(|r| (r.inputs as usize + 1) * r.outputs as usize)
            .max()
            .unwrap_or(0);
        Workspace {
            rows,
            hidden: gpu.zeros(rows * self.hidden_width),
            deltas: gpu.zeros(rows * self.delta_width),
            partial: gpu.zeros(rows.div_ceil(CHUNK_ROWS).max(1) * largest),
        }
    }

    fn params(&self, rows: usize) -> Params {
        Params {
            rows: rows as u32,
            layers: self.records.len() as u32,
            inputs: self.inputs() as u32,
            outputs: self.outputs() as u32,
            hidden_width: self.hidden_width as u32,
            delta_width: self.delta_width as u32,
            pad: [0; 2],
        }
    }

    fn check(
        &self,
        workspace: &Workspace,
        parameters: &Buffer,
        pairs: &[(&Buffer, usize, &str)],
    ) -> Result<(), GpuError> {
        if parameters.len() != self.parameters {
            return Err(GpuError::Shape(format!(
                "mlp: {} parameters, got {}",
                self.parameters,
                parameters.len()
            )));
        }
        for (buffer, width, what) in pairs {
            if buffer.len() != workspace.rows * width {
                return Err(GpuError::Shape(format!(
                    "mlp: {what} must be ({}, {width}), got {} values",
                    workspace.rows,
                    buffer.len()
                )));
            }
        }
        Ok(())
    }

    /// `output` = the network at `input` `(rows, inputs)`; the hidden activations stay in
    /// `workspace` for [`Mlp::backward`].
    pub fn forward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        parameters: &Buffer,
        input: &Buffer,
        output: &Buffer,
        workspace: &Workspace,
    ) -> Result<(), GpuError> {
        self.check(
            workspace,
            parameters,
            &[
                (input, self.inputs(), "the input"),
                (output, self.outputs(), "the output"),
            ],
        )?;
        let params = gpu.uniform(&self.params(workspace.rows));
        self.forward.dispatch(
            gpu,
            encoder,
            &params,
            &[&self.layers, parameters, input, output, &workspace.hidden],
            workspace.rows,
        );
        Ok(())
    }

    /// From the output's gradient: the input's into `grad_input` (overwritten) and the
    /// parameters' added to `grad_parameters`. `input` and `workspace` are the forward's.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        parameters: &Buffer,
        input: &Buffer,
        grad_output: &Buffer,
        grad_input: &Buffer,
        grad_parameters: &Buffer,
        workspace: &Workspace,
    ) -> Result<(), GpuError> {
        self.check(
            workspace,
            parameters,
            &[
                (input, self.inputs(), "the input"),
                (grad_output, self.outputs(), "the output's gradient"),
                (grad_input, self.inputs(), "the input's gradient"),
            ],
        )?;
        if grad_parameters.len() != self.parameters {
            return Err(GpuError::Shape(format!(
                "mlp: the parameters' gradient needs {} values, got {}",
                self.parameters,
                grad_parameters.len()
            )));
        }
        let rows = workspace.rows;
        let params = gpu.uniform(&self.params(rows));
        self.backward.dispatch(
            gpu,
            encoder,
            &params,
            &[
                &self.layers,
                parameters,
                &workspace.hidden,
                grad_output,
                &workspace.deltas,
                grad_input,
            ],
            rows,
        );
        let chunks = rows.div_ceil(CHUNK_ROWS);
        for (l, record) in self.records.iter().enumerate() {
            let (source, source_width, source_column) = if l == 0 {
                (input, self.inputs(), 0)
            } else {
                let below = &self.records[l - 1];
                (&workspace.hidden, self.hidden_width, below.hidden as usize)
            };
            let layer = LayerGradientParams {
                rows: rows as u32,
                inputs: record.inputs,
                outputs: record.outputs,
                chunk_rows: CHUNK_ROWS as u32,
                chunks: chunks as u32,
                source_width: source_width as u32,
                source_column: source_column as u32,
                delta_width: self.delta_width as u32,
                delta_column: record.delta,
                offset: record.weight,
                pad: [0; 2],
            };
            let elements = (record.inputs as usize + 1) * record.outputs as usize;
            let params = gpu.uniform(&layer);
            self.weights.dispatch(
                gpu,
                encoder,
                &params,
                &[source, &workspace.deltas, &workspace.partial],
                elements * chunks,
            );
            self.reduce.dispatch(
                gpu,
                encoder,
                &params,
                &[&workspace.partial, grad_parameters],
                elements,
            );
        }
        Ok(())
    }
}

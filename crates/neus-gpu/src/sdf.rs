//! The foreground's SDF on the device, for the marching-cubes grid and the masks: the same
//! hash encoding, input and network as [`autorecon_neus::field::ForegroundField::sdf`],
//! evaluated in batches with one read back per batch (the SDF values, or only the rays'
//! opacities).

use autorecon_neus::field::ForegroundField;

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

/// A trained foreground field's SDF, its weights on the device.
#[derive(Debug)]
pub struct SdfField {
    encoding: HashEncoding,
    table: Buffer,
    mlp: Mlp,
    parameters: Buffer,
    assemble: Kernel,
    ray_opacity: Kernel,
    /// Encoding columns switched on (coarse to fine).
    active: usize,
}

fn host(t: &candle_core::Tensor) -> Result<Vec<f32>, GpuError> {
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
            ray_opacity: Kernel::new(
                gpu,
                "ray-opacity",
                &specialise(SHADER, "OPACITY"),
                "ray_opacity",
            ),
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
            let mut encoder = gpu.begin();
            let evaluation = self.record(gpu, &mut encoder, &flat)?;
            gpu.finish(encoder);
            let rows = gpu.read(&evaluation.output)?;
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
            let mut encoder = gpu.begin();
            let evaluation = self.record(gpu, &mut encoder, chunk)?;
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
                &[&evaluation.output, &opacity],
                rays,
            );
            gpu.finish(encoder);
            out.extend(gpu.read(&opacity)?);
        }
        Ok(out)
    }

    /// Records the network's forward at `points` (flat, normalised); its rows are in the
    /// evaluation's output.
    fn record(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        points: &[f32],
    ) -> Result<Evaluation, GpuError> {
        let n = points.len() / 3;
        let width = self.encoding.output_dim();
        let unit: Vec<f32> = points.iter().map(|p| (p + 1.0) * 0.5).collect();
        let positions = gpu.upload(points);
        let unit = gpu.upload(&unit);
        let encoded = gpu.zeros(n * width);
        let input = gpu.zeros(n * (3 + width));
        let output = gpu.zeros(n * self.mlp.outputs());
        let workspace = self.mlp.workspace(gpu, n);
        let params = gpu.uniform(&Params {
            points: n as u32,
            width: width as u32,
            active_columns: self.active as u32,
            pad: 0,
        });
        self.encoding
            .encode(gpu, encoder, &unit, &self.table, &encoded)?;
        self.assemble.dispatch(
            gpu,
            encoder,
            &params,
            &[&positions, &encoded, &input],
            n * (3 + width),
        );
        self.mlp
            .forward(gpu, encoder, &self.parameters, &input, &output, &workspace)?;
        Ok(Evaluation {
            output,
            _inputs: [positions, unit, encoded, input],
            _workspace: workspace,
        })
    }
}

/// A recorded forward: its output rows and what the recorded kernels read, kept until the
/// encoder is submitted.
struct Evaluation {
    output: Buffer,
    _inputs: [Buffer; 4],
    _workspace: Workspace,
}

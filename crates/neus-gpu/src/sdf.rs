//! The foreground's SDF on the device, for the marching-cubes grid: the same hash encoding,
//! input and network as [`autorecon_neus::field::ForegroundField::sdf`], evaluated in
//! batches with one read back per batch.

use autorecon_neus::field::ForegroundField;

use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::{HashEncoding, specialise};
use crate::kernel::{Buffer, Kernel};
use crate::mlp::Mlp;

const SHADER: &str = include_str!("shaders/sdf.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    width: u32,
    active_columns: u32,
    pad: u32,
}

/// A trained foreground field's SDF, its weights on the device.
#[derive(Debug)]
pub struct SdfField {
    encoding: HashEncoding,
    table: Buffer,
    mlp: Mlp,
    parameters: Buffer,
    assemble: Kernel,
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
            assemble: Kernel::new(gpu, "sdf-assemble", &specialise(SHADER, ""), "assemble"),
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
        let width = self.encoding.output_dim();
        for chunk in points.chunks(batch.max(1)) {
            let n = chunk.len();
            let normalised: Vec<f32> = chunk.iter().flatten().copied().collect();
            let unit: Vec<f32> = normalised.iter().map(|p| (p + 1.0) * 0.5).collect();
            let positions = gpu.upload(&normalised);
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
            let mut encoder = gpu.begin();
            self.encoding
                .encode(gpu, &mut encoder, &unit, &self.table, &encoded)?;
            self.assemble.dispatch(
                gpu,
                &mut encoder,
                &params,
                &[&positions, &encoded, &input],
                n * (3 + width),
            );
            self.mlp.forward(
                gpu,
                &mut encoder,
                &self.parameters,
                &input,
                &output,
                &workspace,
            )?;
            gpu.finish(encoder);
            let rows = gpu.read(&output)?;
            out.extend(rows.chunks_exact(self.mlp.outputs()).map(|row| row[0]));
        }
        Ok(out)
    }
}

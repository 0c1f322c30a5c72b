//! A photometric training step of the scene on the device, as `autorecon_neus::SceneModel`
//! renders a batch without jitter: the SDF and the geometry feature at each ray's foreground
//! sample ends ([`SdfField`]), NeuS's opacity of the intervals from the learned variance, the
//! colour network at each interval's start, the samples behind a transmittance of
//! `MIN_TRANSMITTANCE` left dark as the CPU model leaves them; the background NeRF at each
//! open ray's contracted samples (its hash grid, density and colour networks); the ground
//! NeRF at the samples of the rays that cross its slab, merged with the foreground's by depth
//! (the order, which depends on the rays alone, comes from the host); compositing, the L1
//! loss against the pixels' colours and the beta prior on the foreground's opacity (the
//! trainer's `opacity_weight`), the backward through all of it, and Adam for every
//! parameter. A step uploads its rays' points, direction encodings and pixels and reads back
//! only its loss.

use autorecon_neus::field::Dense;
use std::collections::HashMap;

use autorecon_neus::{SampleLayout, SceneModel};
use candle_core::{Device, Tensor};

use crate::adam::{Adam, AdamState, AdamStep};
use crate::composite::{Compositor, Foreground, SampleRows};
use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::{HashEncoding, specialise};
use crate::kernel::{Buffer, Kernel};
use crate::mlp::{Mlp, Workspace};
use crate::sdf::{SdfBatch, SdfField, SdfGradient, SdfMoments, SdfStep, host, store_values};

const SHADER: &str = include_str!("shaders/photometric.wgsl");
const SUMS_SHADER: &str = include_str!("shaders/fit.wgsl");

/// Values of a direction's encoding (`autorecon_neus::field::spherical_harmonics`).
const DIRECTION_VALUES: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AlphaParams {
    rays: u32,
    samples: u32,
    stride: u32,
    cap: f32,
    row_samples: u32,
    per_ray: u32,
    use_columns: u32,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ColourParams {
    rays: u32,
    samples: u32,
    stride: u32,
    features: u32,
    ends: u32,
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PlaceParams {
    rays: u32,
    samples: u32,
    row_samples: u32,
    offset: u32,
    gate_per_ray: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NerfParams {
    rays: u32,
    samples: u32,
    stride: u32,
    row_samples: u32,
    offset: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LossParams {
    rays: u32,
    opacity_weight: f32,
    pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct KeepOutParams {
    points: u32,
    stride: u32,
    step_len: f32,
    weight: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumParams {
    len: u32,
    blocks: u32,
    pad: [u32; 2],
}

#[derive(Debug)]
struct Kernels {
    alpha: Kernel,
    alpha_backward: Kernel,
    colour_input: Kernel,
    colour_input_backward: Kernel,
    sigmoid: Kernel,
    sigmoid_backward: Kernel,
    background_alpha: Kernel,
    background_alpha_backward: Kernel,
    l1: Kernel,
    keep_out: Kernel,
    sums: Kernel,
}

impl Kernels {
    fn new(gpu: &Gpu) -> Self {
        let kernel =
            |label, section, entry| Kernel::new(gpu, label, &specialise(SHADER, section), entry);
        Self {
            alpha: kernel("neus-alpha", "ALPHA", "neus_alpha"),
            alpha_backward: kernel(
                "neus-alpha-backward",
                "ALPHA_BACKWARD",
                "neus_alpha_backward",
            ),
            colour_input: kernel("colour-input", "COLOUR_INPUT", "colour_input_rows"),
            colour_input_backward: kernel(
                "colour-input-backward",
                "COLOUR_INPUT_BACKWARD",
                "colour_input_backward",
            ),
            sigmoid: kernel("sigmoid", "SIGMOID", "sigmoid"),
            sigmoid_backward: kernel("sigmoid-backward", "SIGMOID_BACKWARD", "sigmoid_backward"),
            background_alpha: kernel("background-alpha", "BACKGROUND_ALPHA", "background_alpha"),
            background_alpha_backward: kernel(
                "background-alpha-backward",
                "BACKGROUND_ALPHA_BACKWARD",
                "background_alpha_backward",
            ),
            l1: kernel("l1-loss", "L1", "l1_loss"),
            keep_out: kernel("keep-out", "KEEP_OUT", "keep_out"),
            sums: Kernel::new(
                gpu,
                "block-sums",
                &specialise(SUMS_SHADER, "BLOCK_SUMS"),
                "block_sums",
            ),
        }
    }
}

/// A network's parameters on the device with their gradient and moments.
#[derive(Debug)]
struct Trained {
    values: Buffer,
    gradient: Buffer,
    moments: AdamState,
}

impl Trained {
    fn new(gpu: &Gpu, values: &[f32]) -> Self {
        Self {
            values: gpu.upload(values),
            gradient: gpu.zeros(values.len()),
            moments: AdamState::zeros(gpu, values.len()),
        }
    }
}

/// The network of `layers` (a ReLU between them, as the CPU's) and its packed parameters.
fn network(gpu: &Gpu, layers: &[Dense], what: &str) -> Result<(Mlp, Trained), GpuError> {
    let mut widths = Vec::with_capacity(layers.len() + 1);
    let mut host_layers = Vec::with_capacity(layers.len());
    for layer in layers {
        let (inputs, outputs) = layer
            .weight()
            .dims2()
            .map_err(|e| GpuError::Shape(format!("a layer of the {what}: {e}")))?;
        if widths.is_empty() {
            widths.push(inputs);
        }
        widths.push(outputs);
        host_layers.push((host(layer.weight())?, host(layer.bias())?));
    }
    let mlp = Mlp::new(gpu, &widths)?;
    let pairs: Vec<(&[f32], &[f32])> = host_layers
        .iter()
        .map(|(w, b)| (w.as_slice(), b.as_slice()))
        .collect();
    let trained = Trained::new(gpu, &mlp.pack(&pairs)?);
    Ok((mlp, trained))
}

fn store_network(
    gpu: &Gpu,
    mlp: &Mlp,
    trained: &Trained,
    layers: &[Dense],
) -> Result<(), GpuError> {
    let values = mlp.unpack(&gpu.read(&trained.values)?);
    if values.len() != layers.len() {
        return Err(GpuError::Shape(format!(
            "{} trained layers for a network of {}",
            values.len(),
            layers.len()
        )));
    }
    for ((weight, bias), dense) in values.into_iter().zip(layers) {
        store_values(dense.weight(), weight)?;
        store_values(dense.bias(), bias)?;
    }
    Ok(())
}

/// The foreground's colour network and variance.
#[derive(Debug)]
struct Appearance {
    colour: Mlp,
    parameters: Trained,
    variance: Trained,
    features: usize,
}

/// A NeRF (the background, the ground): its table, density and colour networks.
#[derive(Debug)]
struct Nerf {
    encoding: HashEncoding,
    table: Trained,
    density: Mlp,
    density_parameters: Trained,
    colour: Mlp,
    colour_parameters: Trained,
    features: usize,
}

impl Nerf {
    fn new(
        gpu: &Gpu,
        grid: &autorecon_neus::HashGrid,
        density_layers: &[Dense],
        color_layers: &[Dense],
        what: &str,
    ) -> Result<Self, GpuError> {
        let encoding = HashEncoding::new(gpu, grid.layout())?;
        let table = Trained::new(gpu, &host(grid.table())?);
        let (density, density_parameters) = network(gpu, density_layers, what)?;
        let (colour, colour_parameters) = network(gpu, color_layers, what)?;
        let features = density.outputs().saturating_sub(1);
        if density.inputs() != encoding.output_dim()
            || colour.inputs() != features + DIRECTION_VALUES
            || colour.outputs() != 3
        {
            return Err(GpuError::Shape(format!(
                "the {what}'s networks ({} to {}, {} to {}) do not fit its encoding of {}",
                density.inputs(),
                density.outputs(),
                colour.inputs(),
                colour.outputs(),
                encoding.output_dim()
            )));
        }
        Ok(Self {
            encoding,
            table,
            density,
            density_parameters,
            colour,
            colour_parameters,
            features,
        })
    }

    fn buffers(&self, gpu: &Gpu, n: usize) -> NerfBuffers {
        NerfBuffers {
            unit: gpu.zeros(n * 3),
            deltas: gpu.zeros(n),
            encoded: gpu.zeros(n * self.encoding.output_dim()),
            rows: gpu.zeros(n * self.density.outputs()),
            workspace: self.density.workspace(gpu, n),
            colour_input: gpu.zeros(n * self.colour.inputs()),
            logits: gpu.zeros(n * 3),
            colour_workspace: self.colour.workspace(gpu, n),
            grad_logits: gpu.zeros(n * 3),
            grad_colour_input: gpu.zeros(n * self.colour.inputs()),
            grad_rows: gpu.zeros(n * self.density.outputs()),
            grad_encoded: gpu.zeros(n * self.encoding.output_dim()),
        }
    }

    fn store(
        &self,
        gpu: &Gpu,
        grid: &autorecon_neus::HashGrid,
        density_layers: &[Dense],
        color_layers: &[Dense],
    ) -> Result<(), GpuError> {
        store_values(grid.table(), gpu.read(&self.table.values)?)?;
        store_network(gpu, &self.density, &self.density_parameters, density_layers)?;
        store_network(gpu, &self.colour, &self.colour_parameters, color_layers)
    }
}

/// Where a NeRF's samples go in the composite rows: after `offset` columns, or to the
/// columns of the ray's entries from `first` on; and the per-ray gate on them.
#[derive(Clone, Copy)]
struct Placement<'a> {
    samples: usize,
    offset: usize,
    first: usize,
    use_columns: bool,
    gate: &'a Buffer,
}

/// A batch's buffers for a NeRF's `rays × samples` points.
#[derive(Debug)]
struct NerfBuffers {
    unit: Buffer,
    deltas: Buffer,
    encoded: Buffer,
    rows: Buffer,
    workspace: Workspace,
    colour_input: Buffer,
    logits: Buffer,
    colour_workspace: Workspace,
    grad_logits: Buffer,
    grad_colour_input: Buffer,
    grad_rows: Buffer,
    grad_encoded: Buffer,
}

/// A batch's buffers on the device.
#[derive(Debug)]
struct RayBuffers {
    sdf: SdfBatch,
    directions: Buffer,
    wanted: Buffer,
    alpha: Buffer,
    visible: Buffer,
    open: Buffer,
    colour_input: Buffer,
    logits: Buffer,
    colour_workspace: Workspace,
    rgb: Buffer,
    composited: Buffer,
    grad_composited: Buffer,
    grad_samples: Buffer,
    grad_logits: Buffer,
    grad_colour_input: Buffer,
    grad_rows: Buffer,
    variance_shares: Buffer,
    terms: Buffer,
    total: Buffer,
    /// The ground's: each ray's column of each of its foreground then ground samples, which
    /// columns are the foreground's, and which rays cross the slab.
    columns: Buffer,
    marks: Buffer,
    crosses: Buffer,
    background: Option<NerfBuffers>,
    ground: Option<NerfBuffers>,
}

/// A batch's losses before their weights: the mean absolute colour error and the mean beta
/// prior term on the foreground opacity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotometricLosses {
    pub color_l1: f32,
    pub opacity_prior: f32,
}

/// One batch's inputs: where its samples are (`SceneModel::sample_layout`), each ray's
/// direction encoding and its pixel's colour.
#[derive(Debug, Clone, Copy)]
pub struct RayInputs<'a> {
    pub samples: &'a SampleLayout,
    pub directions: &'a [f32],
    pub wanted: &'a [f32],
}

/// The photometric step for batches of `rays` rays of a model's foreground, ground and
/// background samples.
#[derive(Debug)]
pub struct PhotometricStep {
    kernels: Kernels,
    compositor: Compositor,
    adam: Adam,
    appearance: Appearance,
    background: Option<Nerf>,
    ground: Option<Nerf>,
    buffers: RayBuffers,
    gradient: SdfGradient,
    moments: SdfMoments,
    rays: usize,
    samples: usize,
    background_samples: usize,
    ground_samples: usize,
    cap: f32,
    opacity_weight: f32,
}

impl PhotometricStep {
    /// The step for `model` (whose foreground's SDF is `sdf`, made from the same field): its
    /// colour networks, variance, background and ground go to the device beside the SDF's
    /// weights.
    pub fn new(
        gpu: &Gpu,
        sdf: &SdfField,
        model: &SceneModel,
        rays: usize,
    ) -> Result<Self, GpuError> {
        let samples = model.render.foreground_samples;
        let background_samples = model.render.background_samples;
        let ground_samples = if model.ground.is_some() {
            model.render.ground_samples
        } else {
            0
        };
        if rays == 0 || samples == 0 {
            return Err(GpuError::Shape(format!(
                "a step needs rays and foreground samples, got {rays} and {samples}"
            )));
        }
        let field = &model.foreground;
        let (colour, parameters) = network(gpu, field.color_layers(), "colour network")?;
        let features = colour.inputs().saturating_sub(DIRECTION_VALUES);
        let stride = sdf.outputs();
        if stride != 1 + features || colour.outputs() != 3 {
            return Err(GpuError::Shape(format!(
                "the sdf gives {stride} values a row and the colour network takes {} inputs to {} values",
                colour.inputs(),
                colour.outputs()
            )));
        }
        let appearance = Appearance {
            colour,
            parameters,
            variance: Trained::new(gpu, &host(field.variance())?),
            features,
        };
        let background = if background_samples > 0 {
            let bg = &model.background;
            Some(Nerf::new(
                gpu,
                bg.grid(),
                bg.density_layers(),
                bg.color_layers(),
                "background",
            )?)
        } else {
            None
        };
        let ground = match &model.ground {
            Some((g, _)) if ground_samples > 0 => Some(Nerf::new(
                gpu,
                g.grid(),
                g.density_layers(),
                g.color_layers(),
                "ground",
            )?),
            _ => None,
        };
        let row = samples + ground_samples + background_samples;
        let intervals = rays * samples;
        let ends = rays * (samples + 1);
        let colour_inputs = appearance.colour.inputs();
        let buffers = RayBuffers {
            sdf: sdf.batch(gpu, ends),
            directions: gpu.zeros(rays * DIRECTION_VALUES),
            wanted: gpu.zeros(rays * 3),
            alpha: gpu.zeros(rays * row),
            visible: gpu.zeros(intervals),
            open: gpu.zeros(rays),
            colour_input: gpu.zeros(intervals * colour_inputs),
            logits: gpu.zeros(intervals * 3),
            colour_workspace: appearance.colour.workspace(gpu, intervals),
            rgb: gpu.zeros(rays * row * 3),
            composited: gpu.zeros(rays * 5),
            grad_composited: gpu.zeros(rays * 5),
            grad_samples: gpu.zeros(rays * row * 4),
            grad_logits: gpu.zeros(intervals * 3),
            grad_colour_input: gpu.zeros(intervals * colour_inputs),
            grad_rows: gpu.zeros(ends * stride),
            variance_shares: gpu.zeros(rays),
            terms: gpu.zeros(2 * rays),
            total: gpu.zeros(2),
            columns: gpu.zeros(rays * (samples + ground_samples)),
            marks: gpu.zeros(rays * row),
            crosses: gpu.zeros(rays),
            background: background
                .as_ref()
                .map(|bg| bg.buffers(gpu, rays * background_samples)),
            ground: ground
                .as_ref()
                .map(|g| g.buffers(gpu, rays * ground_samples)),
        };
        Ok(Self {
            kernels: Kernels::new(gpu),
            compositor: Compositor::new(gpu),
            adam: Adam::new(gpu),
            gradient: sdf.gradient(gpu),
            moments: sdf.moments(gpu),
            appearance,
            background,
            ground,
            buffers,
            rays,
            samples,
            background_samples,
            ground_samples,
            cap: field.inv_s_cap().unwrap_or(1e5).min(1e5),
            opacity_weight: 0.0,
        })
    }

    /// The weight of the beta prior on the rays' foreground opacity (`TrainConfig`'s
    /// `opacity_weight`; 0 at first).
    pub fn set_opacity_weight(&mut self, weight: f32) {
        self.opacity_weight = weight;
    }

    /// Holds NeuS's inverse deviation at or below `cap` (`None`: only the fixed bound), as
    /// `ForegroundField::set_inv_s_cap` does.
    pub fn set_inv_s_cap(&mut self, cap: Option<f32>) {
        self.cap = cap.unwrap_or(1e5).min(1e5);
    }

    /// The losses of a batch (the L1 loss, and the opacity prior at the weight
    /// [`PhotometricStep::set_opacity_weight`] gives it) and their gradient added into the
    /// parameters' gradients, without a step.
    pub fn accumulate(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        inputs: RayInputs<'_>,
    ) -> Result<PhotometricLosses, GpuError> {
        let (r, nf, nb, ng) = (
            self.rays,
            self.samples,
            self.background_samples,
            self.ground_samples,
        );
        let row = nf + ng + nb;
        let samples = inputs.samples;
        let ground_fits = match (&samples.ground, ng) {
            (None, 0) => true,
            (Some(g), ng) if ng > 0 => {
                g.crosses.len() == r
                    && g.unit_points.len() == r * ng * 3
                    && g.deltas.len() == r * ng
                    && g.columns.len() == r * (nf + ng)
                    && g.foreground_columns.len() == r * (nf + ng)
            }
            _ => false,
        };
        if inputs.directions.len() != r * DIRECTION_VALUES
            || inputs.wanted.len() != r * 3
            || samples.background_points.len() != r * nb * 3
            || samples.background_deltas.len() != r * nb
            || !ground_fits
        {
            return Err(GpuError::Shape(format!(
                "a batch of {r} rays of {nb} background and {ng} ground samples got {} direction values, {} colour values, {} background coordinates, {} intervals and {} ground samples",
                inputs.directions.len(),
                inputs.wanted.len(),
                samples.background_points.len(),
                samples.background_deltas.len(),
                if samples.ground.is_some() {
                    "its"
                } else {
                    "no"
                }
            )));
        }
        let b = &self.buffers;
        let a = &self.appearance;
        let k = &self.kernels;
        sdf.load(gpu, &b.sdf, &samples.foreground_points)?;
        gpu.write(&b.directions, inputs.directions)?;
        gpu.write(&b.wanted, inputs.wanted)?;
        if let Some(bb) = &b.background {
            let unit: Vec<f32> = samples
                .background_points
                .iter()
                .map(|p| p * 0.25 + 0.5)
                .collect();
            gpu.write(&bb.unit, &unit)?;
            gpu.write(&bb.deltas, &samples.background_deltas)?;
        }
        if let (Some(gb), Some(g)) = (&b.ground, &samples.ground) {
            gpu.write(&gb.unit, &g.unit_points)?;
            gpu.write(&gb.deltas, &g.deltas)?;
            gpu.write(&b.crosses, &g.crosses)?;
            gpu.write_u32(&b.columns, &g.columns)?;
            // The background's samples after the merged ones are not the foreground's.
            let marks: Vec<u32> = g
                .foreground_columns
                .chunks(nf + ng)
                .flat_map(|merged| {
                    merged
                        .iter()
                        .map(|m| u32::from(*m))
                        .chain(std::iter::repeat_n(0, nb))
                })
                .collect();
            gpu.write_u32(&b.marks, &marks)?;
        }
        let with_ground = ng > 0;
        let stride = sdf.outputs();
        let intervals = r * nf;
        let alpha_params = gpu.uniform(&AlphaParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            cap: self.cap,
            row_samples: row as u32,
            per_ray: (nf + ng) as u32,
            use_columns: u32::from(with_ground),
            pad: 0,
        });
        let colour_params = gpu.uniform(&ColourParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            features: a.features as u32,
            ends: (nf + 1) as u32,
            pad: [0; 3],
        });
        let place = gpu.uniform(&PlaceParams {
            rays: r as u32,
            samples: nf as u32,
            row_samples: row as u32,
            offset: 0,
            gate_per_ray: 0,
            per_ray: (nf + ng) as u32,
            first: 0,
            use_columns: u32::from(with_ground),
        });
        let rows = SampleRows {
            alpha: &b.alpha,
            rgb: &b.rgb,
            samples: row,
            foreground: if with_ground {
                Foreground::Marked(&b.marks)
            } else {
                Foreground::Leading(nf)
            },
        };
        let mut encoder = gpu.begin();
        sdf.forward(gpu, &mut encoder, &b.sdf)?;
        k.alpha.dispatch(
            gpu,
            &mut encoder,
            &alpha_params,
            &[
                b.sdf.output(),
                &a.variance.values,
                &b.alpha,
                &b.visible,
                &b.open,
                &b.columns,
            ],
            r,
        );
        k.colour_input.dispatch(
            gpu,
            &mut encoder,
            &colour_params,
            &[b.sdf.output(), &b.directions, &b.colour_input],
            intervals * a.colour.inputs(),
        );
        a.colour.forward(
            gpu,
            &mut encoder,
            &a.parameters.values,
            &b.colour_input,
            &b.logits,
            &b.colour_workspace,
        )?;
        k.sigmoid.dispatch(
            gpu,
            &mut encoder,
            &place,
            &[&b.logits, &b.visible, &b.rgb, &b.columns],
            intervals * 3,
        );
        let mut nerfs = Vec::new();
        if let (Some(g), Some(gb)) = (&self.ground, &b.ground) {
            let placement = Placement {
                samples: ng,
                offset: 0,
                first: nf,
                use_columns: true,
                gate: &b.crosses,
            };
            nerfs.push((
                g,
                gb,
                self.record_nerf(gpu, &mut encoder, g, gb, placement)?,
                placement,
            ));
        }
        if let (Some(bg), Some(bb)) = (&self.background, &b.background) {
            let placement = Placement {
                samples: nb,
                offset: nf + ng,
                first: 0,
                use_columns: false,
                gate: &b.open,
            };
            nerfs.push((
                bg,
                bb,
                self.record_nerf(gpu, &mut encoder, bg, bb, placement)?,
                placement,
            ));
        }
        self.compositor
            .forward(gpu, &mut encoder, rows, &b.composited)?;
        let loss_params = gpu.uniform(&LossParams {
            rays: r as u32,
            opacity_weight: self.opacity_weight,
            pad: [0; 2],
        });
        k.l1.dispatch(
            gpu,
            &mut encoder,
            &loss_params,
            &[&b.composited, &b.wanted, &b.grad_composited, &b.terms],
            r,
        );
        let ray_sums = gpu.uniform(&SumParams {
            len: r as u32,
            blocks: 1,
            pad: [0; 2],
        });
        let loss_sums = gpu.uniform(&SumParams {
            len: r as u32,
            blocks: 2,
            pad: [0; 2],
        });
        k.sums
            .dispatch(gpu, &mut encoder, &loss_sums, &[&b.terms, &b.total], 2 * 64);
        self.compositor
            .backward(gpu, &mut encoder, rows, &b.grad_composited, &b.grad_samples)?;
        for (nerf, nb_buffers, uniforms, placement) in &nerfs {
            self.record_nerf_backward(gpu, &mut encoder, nerf, nb_buffers, uniforms, *placement)?;
        }
        k.sigmoid_backward.dispatch(
            gpu,
            &mut encoder,
            &place,
            &[&b.rgb, &b.grad_samples, &b.grad_logits, &b.columns],
            intervals * 3,
        );
        a.colour.backward(
            gpu,
            &mut encoder,
            &a.parameters.values,
            &b.colour_input,
            &b.grad_logits,
            &b.grad_colour_input,
            &a.parameters.gradient,
            &b.colour_workspace,
        )?;
        k.colour_input_backward.dispatch(
            gpu,
            &mut encoder,
            &colour_params,
            &[&b.grad_colour_input, &b.grad_rows],
            r * (nf + 1) * a.features,
        );
        k.alpha_backward.dispatch(
            gpu,
            &mut encoder,
            &alpha_params,
            &[
                b.sdf.output(),
                &a.variance.values,
                &b.grad_samples,
                &b.grad_rows,
                &b.variance_shares,
                &b.columns,
            ],
            r,
        );
        k.sums.dispatch(
            gpu,
            &mut encoder,
            &ray_sums,
            &[&b.variance_shares, &a.variance.gradient],
            64,
        );
        sdf.backward(gpu, &mut encoder, &b.sdf, &b.grad_rows, &self.gradient)?;
        gpu.finish(encoder);
        let total = gpu.read(&b.total)?;
        Ok(PhotometricLosses {
            color_l1: total[0] / (3 * r) as f32,
            opacity_prior: total[1] / r as f32,
        })
    }

    /// A NeRF's forward: alpha and colour into their columns of the composite rows. Returns
    /// the uniforms its backward reuses.
    fn record_nerf(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        nerf: &Nerf,
        nb: &NerfBuffers,
        placement: Placement<'_>,
    ) -> Result<NerfUniforms, GpuError> {
        let b = &self.buffers;
        let r = self.rays;
        let n = r * placement.samples;
        let row = self.samples + self.ground_samples + self.background_samples;
        let per_ray = self.samples + self.ground_samples;
        let stride = nerf.density.outputs();
        let uniforms = NerfUniforms {
            alpha: gpu.uniform(&NerfParams {
                rays: r as u32,
                samples: placement.samples as u32,
                stride: stride as u32,
                row_samples: row as u32,
                offset: placement.offset as u32,
                per_ray: per_ray as u32,
                first: placement.first as u32,
                use_columns: u32::from(placement.use_columns),
            }),
            colour: gpu.uniform(&ColourParams {
                rays: r as u32,
                samples: placement.samples as u32,
                stride: stride as u32,
                features: nerf.features as u32,
                ends: placement.samples as u32,
                pad: [0; 3],
            }),
            place: gpu.uniform(&PlaceParams {
                rays: r as u32,
                samples: placement.samples as u32,
                row_samples: row as u32,
                offset: placement.offset as u32,
                gate_per_ray: 1,
                per_ray: per_ray as u32,
                first: placement.first as u32,
                use_columns: u32::from(placement.use_columns),
            }),
        };
        nerf.encoding
            .encode(gpu, encoder, &nb.unit, &nerf.table.values, &nb.encoded)?;
        nerf.density.forward(
            gpu,
            encoder,
            &nerf.density_parameters.values,
            &nb.encoded,
            &nb.rows,
            &nb.workspace,
        )?;
        self.kernels.background_alpha.dispatch(
            gpu,
            encoder,
            &uniforms.alpha,
            &[&nb.rows, &nb.deltas, placement.gate, &b.alpha, &b.columns],
            n,
        );
        self.kernels.colour_input.dispatch(
            gpu,
            encoder,
            &uniforms.colour,
            &[&nb.rows, &b.directions, &nb.colour_input],
            n * nerf.colour.inputs(),
        );
        nerf.colour.forward(
            gpu,
            encoder,
            &nerf.colour_parameters.values,
            &nb.colour_input,
            &nb.logits,
            &nb.colour_workspace,
        )?;
        self.kernels.sigmoid.dispatch(
            gpu,
            encoder,
            &uniforms.place,
            &[&nb.logits, placement.gate, &b.rgb, &b.columns],
            n * 3,
        );
        Ok(uniforms)
    }

    fn record_nerf_backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        nerf: &Nerf,
        nb: &NerfBuffers,
        uniforms: &NerfUniforms,
        placement: Placement<'_>,
    ) -> Result<(), GpuError> {
        let b = &self.buffers;
        let n = self.rays * placement.samples;
        self.kernels.sigmoid_backward.dispatch(
            gpu,
            encoder,
            &uniforms.place,
            &[&b.rgb, &b.grad_samples, &nb.grad_logits, &b.columns],
            n * 3,
        );
        nerf.colour.backward(
            gpu,
            encoder,
            &nerf.colour_parameters.values,
            &nb.colour_input,
            &nb.grad_logits,
            &nb.grad_colour_input,
            &nerf.colour_parameters.gradient,
            &nb.colour_workspace,
        )?;
        self.kernels.colour_input_backward.dispatch(
            gpu,
            encoder,
            &uniforms.colour,
            &[&nb.grad_colour_input, &nb.grad_rows],
            n * nerf.features,
        );
        self.kernels.background_alpha_backward.dispatch(
            gpu,
            encoder,
            &uniforms.alpha,
            &[
                &nb.rows,
                &nb.deltas,
                placement.gate,
                &b.grad_samples,
                &nb.grad_rows,
                &b.columns,
            ],
            n,
        );
        nerf.density.backward(
            gpu,
            encoder,
            &nerf.density_parameters.values,
            &nb.encoded,
            &nb.grad_rows,
            &nb.grad_encoded,
            &nerf.density_parameters.gradient,
            &nb.workspace,
        )?;
        nerf.encoding.backward(
            gpu,
            encoder,
            &nb.unit,
            &nb.grad_encoded,
            &nerf.table.gradient,
        )
    }

    /// The ground keep-out: the mean opacity of the ground NeRF over one of its sample steps
    /// (`step_len`, normalised units) at `unit_points` (flat, in its slab's unit cube, as
    /// `SceneModel::ground_unit_points` gives them), its gradient at `weight` added into the
    /// ground's; 0 without a ground field or points.
    pub fn accumulate_keep_out(
        &mut self,
        gpu: &Gpu,
        unit_points: &[f32],
        step_len: f32,
        weight: f32,
    ) -> Result<f32, GpuError> {
        let Some(ground) = &self.ground else {
            return Ok(0.0);
        };
        let n = unit_points.len() / 3;
        if n == 0 {
            return Ok(0.0);
        }
        let stride = ground.density.outputs();
        let buffers = ground.buffers(gpu, n);
        gpu.write(&buffers.unit, unit_points)?;
        let terms = gpu.zeros(n);
        let total = gpu.zeros(1);
        let mut encoder = gpu.begin();
        ground.encoding.encode(
            gpu,
            &mut encoder,
            &buffers.unit,
            &ground.table.values,
            &buffers.encoded,
        )?;
        ground.density.forward(
            gpu,
            &mut encoder,
            &ground.density_parameters.values,
            &buffers.encoded,
            &buffers.rows,
            &buffers.workspace,
        )?;
        let params = gpu.uniform(&KeepOutParams {
            points: n as u32,
            stride: stride as u32,
            step_len,
            weight,
        });
        self.kernels.keep_out.dispatch(
            gpu,
            &mut encoder,
            &params,
            &[&buffers.rows, &buffers.grad_rows, &terms],
            n,
        );
        let sums = gpu.uniform(&SumParams {
            len: n as u32,
            blocks: 1,
            pad: [0; 2],
        });
        self.kernels
            .sums
            .dispatch(gpu, &mut encoder, &sums, &[&terms, &total], 64);
        ground.density.backward(
            gpu,
            &mut encoder,
            &ground.density_parameters.values,
            &buffers.encoded,
            &buffers.grad_rows,
            &buffers.grad_encoded,
            &ground.density_parameters.gradient,
            &buffers.workspace,
        )?;
        ground.encoding.backward(
            gpu,
            &mut encoder,
            &buffers.unit,
            &buffers.grad_encoded,
            &ground.table.gradient,
        )?;
        gpu.finish(encoder);
        Ok(gpu.read(&total)?[0] / n as f32)
    }

    /// [`PhotometricStep::accumulate`], then [`PhotometricStep::apply`]; the losses before
    /// the step.
    pub fn step(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        inputs: RayInputs<'_>,
        settings: SdfStep,
    ) -> Result<PhotometricLosses, GpuError> {
        let losses = self.accumulate(gpu, sdf, inputs)?;
        self.apply(gpu, sdf, settings)?;
        Ok(losses)
    }

    /// One Adam step of every parameter from the gradients accumulated since the last (this
    /// step's and the regularisers' and keep-out's), which it clears: the tables' rate
    /// `settings.table_rate_scale` times the others'.
    pub fn apply(&mut self, gpu: &Gpu, sdf: &SdfField, settings: SdfStep) -> Result<(), GpuError> {
        let mut encoder = gpu.begin();
        sdf.step(
            gpu,
            &mut encoder,
            &mut self.moments,
            &self.gradient,
            settings,
        )?;
        let step = |rate: f32, sparse: bool| AdamStep {
            step: self.moments.steps(),
            rate,
            beta1: 0.9,
            beta2: 0.99,
            eps: if sparse { 1e-15 } else { 1e-8 },
            sparse,
            clear_gradient: true,
        };
        let mut trained = vec![
            (&self.appearance.parameters, false),
            (&self.appearance.variance, false),
        ];
        for nerf in [&self.background, &self.ground].into_iter().flatten() {
            trained.extend([
                (&nerf.table, true),
                (&nerf.density_parameters, false),
                (&nerf.colour_parameters, false),
            ]);
        }
        for (t, sparse) in trained {
            let rate = if sparse {
                settings.rate * settings.table_rate_scale
            } else {
                settings.rate
            };
            self.adam.step(
                gpu,
                &mut encoder,
                step(rate, sparse),
                &t.values,
                &t.moments,
                &t.gradient,
            )?;
        }
        gpu.finish(encoder);
        Ok(())
    }

    /// The foreground SDF's parameters' gradient accumulated since the last step.
    pub fn sdf_gradient(&self) -> &SdfGradient {
        &self.gradient
    }

    /// Every other gradient accumulated since the last step, read back: the foreground's
    /// colour network (packed as [`Mlp::pack`] packs its layers), its variance, then with a
    /// background and with a ground field each one's table, density and colour networks.
    pub fn gradients(&self, gpu: &Gpu) -> Result<Vec<Vec<f32>>, GpuError> {
        let mut out = vec![
            gpu.read(&self.appearance.parameters.gradient)?,
            gpu.read(&self.appearance.variance.gradient)?,
        ];
        for nerf in [&self.background, &self.ground].into_iter().flatten() {
            out.push(gpu.read(&nerf.table.gradient)?);
            out.push(gpu.read(&nerf.density_parameters.gradient)?);
            out.push(gpu.read(&nerf.colour_parameters.gradient)?);
        }
        Ok(out)
    }

    /// The networks of [`PhotometricStep::gradients`] in the same order, for packing.
    pub fn networks(&self) -> Vec<&Mlp> {
        let mut out = vec![&self.appearance.colour];
        for nerf in [&self.background, &self.ground].into_iter().flatten() {
            out.push(&nerf.density);
            out.push(&nerf.colour);
        }
        out
    }

    fn moment_blocks<'a>(
        &'a self,
        sdf: &'a SdfField,
        model: &'a SceneModel,
    ) -> Vec<MomentBlock<'a>> {
        let field = &model.foreground;
        let a = &self.appearance;
        let mut blocks = vec![
            MomentBlock {
                moments: &self.moments.table,
                network: None,
                variables: vec![field.grid().table()],
            },
            MomentBlock {
                moments: &self.moments.parameters,
                network: Some(&sdf.mlp),
                variables: layer_tensors(field.sdf_layers()),
            },
            MomentBlock {
                moments: &a.parameters.moments,
                network: Some(&a.colour),
                variables: layer_tensors(field.color_layers()),
            },
            MomentBlock {
                moments: &a.variance.moments,
                network: None,
                variables: vec![field.variance()],
            },
        ];
        let nerfs = [
            self.background.as_ref().map(|n| {
                let cpu = &model.background;
                (n, cpu.grid(), cpu.density_layers(), cpu.color_layers())
            }),
            self.ground
                .as_ref()
                .zip(model.ground.as_ref())
                .map(|(n, (cpu, _))| (n, cpu.grid(), cpu.density_layers(), cpu.color_layers())),
        ];
        for (nerf, grid, density, colour) in nerfs.into_iter().flatten() {
            blocks.push(MomentBlock {
                moments: &nerf.table.moments,
                network: None,
                variables: vec![grid.table()],
            });
            blocks.push(MomentBlock {
                moments: &nerf.density_parameters.moments,
                network: Some(&nerf.density),
                variables: layer_tensors(density),
            });
            blocks.push(MomentBlock {
                moments: &nerf.colour_parameters.moments,
                network: Some(&nerf.colour),
                variables: layer_tensors(colour),
            });
        }
        blocks
    }

    /// Adam's moments and step count as `autorecon_neus::optim::Adam::state` gives them
    /// (`<variable>.m`, `<variable>.v`, `steps`, under `model`'s variable names), so that a
    /// CPU trainer resumes from a GPU run's checkpoint.
    pub fn optimiser_state(
        &self,
        gpu: &Gpu,
        sdf: &SdfField,
        model: &SceneModel,
    ) -> Result<HashMap<String, Tensor>, GpuError> {
        let mut state = HashMap::new();
        for block in self.moment_blocks(sdf, model) {
            for (suffix, buffer) in [("m", &block.moments.first), ("v", &block.moments.second)] {
                let values = gpu.read(buffer)?;
                let parts: Vec<Vec<f32>> = match block.network {
                    Some(mlp) => mlp
                        .unpack(&values)
                        .into_iter()
                        .flat_map(|(w, b)| [w, b])
                        .collect(),
                    None => vec![values],
                };
                for (tensor, part) in block.variables.iter().zip(parts) {
                    let name = variable_name(model, tensor)?;
                    let n = part.len();
                    let t = Tensor::from_vec(part, n, &Device::Cpu).map_err(GpuError::Store)?;
                    state.insert(format!("{name}.{suffix}"), t);
                }
            }
        }
        let steps = Tensor::from_slice(&[self.moments.steps as u32], 1, &Device::Cpu)
            .map_err(GpuError::Store)?;
        state.insert("steps".into(), steps);
        Ok(state)
    }

    /// Takes Adam's moments and step count from a state of
    /// `autorecon_neus::optim::Adam::state`'s form, so that a GPU run resumes from a CPU
    /// trainer's checkpoint; nothing changes unless every variable's moments are there.
    pub fn restore_optimiser_state(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        model: &SceneModel,
        state: &HashMap<String, Tensor>,
    ) -> Result<(), GpuError> {
        let read = |key: &str| -> Result<Vec<f32>, GpuError> {
            state
                .get(key)
                .ok_or_else(|| GpuError::Shape(format!("no optimiser state for {key}")))?
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .map_err(GpuError::Store)
        };
        let mut writes = Vec::new();
        for block in self.moment_blocks(sdf, model) {
            for (suffix, buffer) in [("m", &block.moments.first), ("v", &block.moments.second)] {
                let mut parts = Vec::with_capacity(block.variables.len());
                for tensor in &block.variables {
                    let key = format!("{}.{suffix}", variable_name(model, tensor)?);
                    let part = read(&key)?;
                    if part.len() != tensor.elem_count() {
                        return Err(GpuError::Shape(format!(
                            "{key}: {} values for a weight of {}",
                            part.len(),
                            tensor.elem_count()
                        )));
                    }
                    parts.push(part);
                }
                let values = match block.network {
                    Some(mlp) => {
                        let pairs: Vec<(&[f32], &[f32])> = parts
                            .chunks(2)
                            .map(|p| (p[0].as_slice(), p[1].as_slice()))
                            .collect();
                        mlp.pack(&pairs)?
                    }
                    None => parts.concat(),
                };
                writes.push((buffer, values));
            }
        }
        let steps = state
            .get("steps")
            .and_then(|t| {
                t.flatten_all()
                    .ok()?
                    .to_vec1::<u32>()
                    .ok()?
                    .first()
                    .copied()
            })
            .ok_or_else(|| GpuError::Shape("no optimiser step count".into()))?;
        for (buffer, values) in writes {
            gpu.write(buffer, &values)?;
        }
        self.moments.steps = steps as i32;
        Ok(())
    }

    /// Writes the device's weights back into `model`'s variables, the model the step was
    /// made from.
    pub fn store(&self, gpu: &Gpu, sdf: &SdfField, model: &SceneModel) -> Result<(), GpuError> {
        let field = &model.foreground;
        sdf.store(gpu, field)?;
        let a = &self.appearance;
        store_network(gpu, &a.colour, &a.parameters, field.color_layers())?;
        store_values(field.variance(), gpu.read(&a.variance.values)?)?;
        if let Some(bg) = &self.background {
            let cpu = &model.background;
            bg.store(gpu, cpu.grid(), cpu.density_layers(), cpu.color_layers())?;
        }
        if let (Some(g), Some((cpu, _))) = (&self.ground, &model.ground) {
            g.store(gpu, cpu.grid(), cpu.density_layers(), cpu.color_layers())?;
        }
        Ok(())
    }
}

/// The name `tensor` has among `model`'s variables.
fn variable_name(model: &SceneModel, tensor: &Tensor) -> Result<String, GpuError> {
    let data = model.varmap.data().lock().expect("varmap lock poisoned");
    data.iter()
        .find(|(_, var)| var.as_tensor().id() == tensor.id())
        .map(|(name, _)| name.clone())
        .ok_or_else(|| {
            GpuError::Shape(format!(
                "a {:?} weight is none of the model's variables",
                tensor.shape()
            ))
        })
}

/// One trained block of parameters: its moments on the device, the network it packs (none
/// for a table or the variance) and the CPU variables it stands for, in packing order.
struct MomentBlock<'a> {
    moments: &'a AdamState,
    network: Option<&'a Mlp>,
    variables: Vec<&'a Tensor>,
}

fn layer_tensors(layers: &[Dense]) -> Vec<&Tensor> {
    layers.iter().flat_map(|d| [d.weight(), d.bias()]).collect()
}

/// A NeRF's kernels' uniforms, shared by its forward and backward.
struct NerfUniforms {
    alpha: wgpu::Buffer,
    colour: wgpu::Buffer,
    place: wgpu::Buffer,
}

//! A photometric training step of the foreground alone on the device, as
//! `autorecon_neus::SceneModel` renders a batch whose rays have no background or ground
//! samples: the SDF and the geometry feature at each ray's sample ends ([`SdfField`]), NeuS's
//! opacity of the intervals from the learned variance, the colour network at each interval's
//! start, compositing, the L1 loss against the pixels' colours, the backward through all of
//! it, and Adam for every parameter. A step uploads its rays' points, direction encodings and
//! pixels and reads back only its loss.

use autorecon_neus::field::ForegroundField;

use crate::adam::{Adam, AdamState, AdamStep};
use crate::composite::{Compositor, Foreground, SampleRows};
use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::specialise;
use crate::kernel::{Buffer, Kernel};
use crate::mlp::{Mlp, Workspace};
use crate::sdf::{SdfBatch, SdfField, SdfGradient, SdfMoments, SdfStep, host, store_values};

const SHADER: &str = include_str!("shaders/foreground.wgsl");
const SUMS_SHADER: &str = include_str!("shaders/fit.wgsl");

/// Values of a direction's encoding (`autorecon_neus::field::spherical_harmonics`).
const DIRECTION_VALUES: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RayParams {
    rays: u32,
    samples: u32,
    stride: u32,
    cap: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AlphaBackwardParams {
    rays: u32,
    samples: u32,
    stride: u32,
    cap: f32,
    row_samples: u32,
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ColourParams {
    rays: u32,
    samples: u32,
    stride: u32,
    features: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LenParams {
    len: u32,
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumParams {
    len: u32,
    blocks: u32,
    pad: [u32; 2],
}

/// The kernels of the step.
#[derive(Debug)]
struct Kernels {
    alpha: Kernel,
    alpha_backward: Kernel,
    colour_input: Kernel,
    colour_input_backward: Kernel,
    sigmoid: Kernel,
    sigmoid_backward: Kernel,
    l1: Kernel,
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
            l1: kernel("l1-loss", "L1", "l1_loss"),
            sums: Kernel::new(
                gpu,
                "block-sums",
                &specialise(SUMS_SHADER, "BLOCK_SUMS"),
                "block_sums",
            ),
        }
    }
}

/// The colour network and the variance on the device, with their gradients and moments.
#[derive(Debug)]
struct Appearance {
    colour: Mlp,
    parameters: Buffer,
    gradient: Buffer,
    moments: AdamState,
    variance: Buffer,
    variance_gradient: Buffer,
    variance_moments: AdamState,
    features: usize,
}

/// A batch's buffers on the device, for `rays` rays of `samples` intervals.
#[derive(Debug)]
struct RayBuffers {
    sdf: SdfBatch,
    directions: Buffer,
    wanted: Buffer,
    alpha: Buffer,
    visible: Buffer,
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
}

/// The foreground's photometric step for batches of `rays` rays of `samples` intervals.
#[derive(Debug)]
pub struct ForegroundStep {
    kernels: Kernels,
    compositor: Compositor,
    adam: Adam,
    appearance: Appearance,
    buffers: RayBuffers,
    gradient: SdfGradient,
    moments: SdfMoments,
    rays: usize,
    samples: usize,
    cap: f32,
}

impl ForegroundStep {
    /// The step for `field` (whose SDF is `sdf`, made from the same field): its colour
    /// network and variance go to the device beside the SDF's weights.
    pub fn new(
        gpu: &Gpu,
        sdf: &SdfField,
        field: &ForegroundField,
        rays: usize,
        samples: usize,
    ) -> Result<Self, GpuError> {
        if rays == 0 || samples == 0 {
            return Err(GpuError::Shape(format!(
                "a step needs rays and samples, got {rays} and {samples}"
            )));
        }
        let layers = field.color_layers();
        let mut widths = Vec::with_capacity(layers.len() + 1);
        let mut host_layers = Vec::with_capacity(layers.len());
        for layer in layers {
            let (inputs, outputs) = layer
                .weight()
                .dims2()
                .map_err(|e| GpuError::Shape(format!("a colour layer's weight: {e}")))?;
            if widths.is_empty() {
                widths.push(inputs);
            }
            widths.push(outputs);
            host_layers.push((host(layer.weight())?, host(layer.bias())?));
        }
        let colour = Mlp::new(gpu, &widths)?;
        let features = colour
            .inputs()
            .checked_sub(DIRECTION_VALUES)
            .ok_or_else(|| {
                GpuError::Shape(format!("a colour network of {} inputs", colour.inputs()))
            })?;
        let stride = sdf.outputs();
        if stride != 1 + features || colour.outputs() != 3 {
            return Err(GpuError::Shape(format!(
                "the sdf gives {} values a row and the colour network takes {features} features to {} values",
                stride,
                colour.outputs()
            )));
        }
        let pairs: Vec<(&[f32], &[f32])> = host_layers
            .iter()
            .map(|(w, b)| (w.as_slice(), b.as_slice()))
            .collect();
        let parameters = gpu.upload(&colour.pack(&pairs)?);
        let appearance = Appearance {
            gradient: gpu.zeros(parameters.len()),
            moments: AdamState::zeros(gpu, parameters.len()),
            parameters,
            variance: gpu.upload(&host(field.variance())?),
            variance_gradient: gpu.zeros(1),
            variance_moments: AdamState::zeros(gpu, 1),
            features,
            colour,
        };
        let intervals = rays * samples;
        let ends = rays * (samples + 1);
        let buffers = RayBuffers {
            sdf: sdf.batch(gpu, ends),
            directions: gpu.zeros(rays * DIRECTION_VALUES),
            wanted: gpu.zeros(rays * 3),
            alpha: gpu.zeros(intervals),
            visible: gpu.zeros(intervals),
            colour_input: gpu.zeros(intervals * appearance.colour.inputs()),
            logits: gpu.zeros(intervals * 3),
            colour_workspace: appearance.colour.workspace(gpu, intervals),
            rgb: gpu.zeros(intervals * 3),
            composited: gpu.zeros(rays * 5),
            grad_composited: gpu.zeros(rays * 5),
            grad_samples: gpu.zeros(intervals * 4),
            grad_logits: gpu.zeros(intervals * 3),
            grad_colour_input: gpu.zeros(intervals * appearance.colour.inputs()),
            grad_rows: gpu.zeros(ends * stride),
            variance_shares: gpu.zeros(rays),
            terms: gpu.zeros(rays),
            total: gpu.zeros(1),
        };
        Ok(Self {
            kernels: Kernels::new(gpu),
            compositor: Compositor::new(gpu),
            adam: Adam::new(gpu),
            gradient: sdf.gradient(gpu),
            moments: sdf.moments(gpu),
            appearance,
            buffers,
            rays,
            samples,
            cap: field.inv_s_cap().unwrap_or(1e5).min(1e5),
        })
    }

    /// Holds NeuS's inverse deviation at or below `cap` (`None`: only the fixed bound), as
    /// `ForegroundField::set_inv_s_cap` does.
    pub fn set_inv_s_cap(&mut self, cap: Option<f32>) {
        self.cap = cap.unwrap_or(1e5).min(1e5);
    }

    /// The L1 loss of a batch and its gradient added into the parameters' gradients, without
    /// a step: `points` holds each ray's `samples + 1` sample ends (flat, normalised, front to
    /// back), `directions` each ray's direction encoding, `wanted` each ray's pixel colour.
    pub fn accumulate(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        points: &[f32],
        directions: &[f32],
        wanted: &[f32],
    ) -> Result<f32, GpuError> {
        let (r, nf) = (self.rays, self.samples);
        if directions.len() != r * DIRECTION_VALUES || wanted.len() != r * 3 {
            return Err(GpuError::Shape(format!(
                "a batch of {r} rays got {} direction values and {} colour values",
                directions.len(),
                wanted.len()
            )));
        }
        let b = &self.buffers;
        let a = &self.appearance;
        let k = &self.kernels;
        sdf.load(gpu, &b.sdf, points)?;
        gpu.write(&b.directions, directions)?;
        gpu.write(&b.wanted, wanted)?;
        let stride = sdf.outputs();
        let intervals = r * nf;
        let ray_params = gpu.uniform(&RayParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            cap: self.cap,
        });
        let colour_params = gpu.uniform(&ColourParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            features: a.features as u32,
        });
        let colours = gpu.uniform(&LenParams {
            len: (intervals * 3) as u32,
            pad: [0; 3],
        });
        let rows = SampleRows {
            alpha: &b.alpha,
            rgb: &b.rgb,
            samples: nf,
            foreground: Foreground::Leading(nf),
        };
        let mut encoder = gpu.begin();
        sdf.forward(gpu, &mut encoder, &b.sdf)?;
        k.alpha.dispatch(
            gpu,
            &mut encoder,
            &ray_params,
            &[b.sdf.output(), &a.variance, &b.alpha, &b.visible],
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
            &a.parameters,
            &b.colour_input,
            &b.logits,
            &b.colour_workspace,
        )?;
        k.sigmoid.dispatch(
            gpu,
            &mut encoder,
            &colours,
            &[&b.logits, &b.visible, &b.rgb],
            intervals * 3,
        );
        self.compositor
            .forward(gpu, &mut encoder, rows, &b.composited)?;
        let loss_params = gpu.uniform(&LenParams {
            len: r as u32,
            pad: [0; 3],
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
        k.sums
            .dispatch(gpu, &mut encoder, &ray_sums, &[&b.terms, &b.total], 64);
        self.compositor
            .backward(gpu, &mut encoder, rows, &b.grad_composited, &b.grad_samples)?;
        k.sigmoid_backward.dispatch(
            gpu,
            &mut encoder,
            &colours,
            &[&b.rgb, &b.grad_samples, &b.grad_logits],
            intervals * 3,
        );
        a.colour.backward(
            gpu,
            &mut encoder,
            &a.parameters,
            &b.colour_input,
            &b.grad_logits,
            &b.grad_colour_input,
            &a.gradient,
            &b.colour_workspace,
        )?;
        k.colour_input_backward.dispatch(
            gpu,
            &mut encoder,
            &colour_params,
            &[&b.grad_colour_input, &b.grad_rows],
            r * (nf + 1) * a.features,
        );
        let alpha_params = gpu.uniform(&AlphaBackwardParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            cap: self.cap,
            row_samples: nf as u32,
            pad: [0; 3],
        });
        k.alpha_backward.dispatch(
            gpu,
            &mut encoder,
            &alpha_params,
            &[
                b.sdf.output(),
                &a.variance,
                &b.grad_samples,
                &b.grad_rows,
                &b.variance_shares,
            ],
            r,
        );
        k.sums.dispatch(
            gpu,
            &mut encoder,
            &ray_sums,
            &[&b.variance_shares, &a.variance_gradient],
            64,
        );
        sdf.backward(gpu, &mut encoder, &b.sdf, &b.grad_rows, &self.gradient)?;
        gpu.finish(encoder);
        let total = gpu.read(&b.total)?;
        Ok(total[0] / (3 * r) as f32)
    }

    /// [`ForegroundStep::accumulate`], then one Adam step of every parameter (the table's
    /// rate `settings.table_rate_scale` times the others'); the loss before the step.
    pub fn step(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        points: &[f32],
        directions: &[f32],
        wanted: &[f32],
        settings: SdfStep,
    ) -> Result<f32, GpuError> {
        let loss = self.accumulate(gpu, sdf, points, directions, wanted)?;
        let mut encoder = gpu.begin();
        sdf.step(
            gpu,
            &mut encoder,
            &mut self.moments,
            &self.gradient,
            settings,
        )?;
        let a = &self.appearance;
        let dense = AdamStep {
            step: self.moments.steps(),
            rate: settings.rate,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            sparse: false,
            clear_gradient: true,
        };
        self.adam.step(
            gpu,
            &mut encoder,
            dense,
            &a.parameters,
            &a.moments,
            &a.gradient,
        )?;
        self.adam.step(
            gpu,
            &mut encoder,
            dense,
            &a.variance,
            &a.variance_moments,
            &a.variance_gradient,
        )?;
        gpu.finish(encoder);
        Ok(loss)
    }

    /// The SDF's parameters' gradient accumulated since the last step.
    pub fn sdf_gradient(&self) -> &SdfGradient {
        &self.gradient
    }

    /// The colour network's gradient (packed as [`Mlp::pack`] packs its layers) and the
    /// variance's, read back.
    pub fn appearance_gradient(&self, gpu: &Gpu) -> Result<(Vec<f32>, f32), GpuError> {
        let a = &self.appearance;
        Ok((gpu.read(&a.gradient)?, gpu.read(&a.variance_gradient)?[0]))
    }

    /// Writes the device's SDF, colour network and variance back into `field`'s variables,
    /// the field the step was made from.
    pub fn store(
        &self,
        gpu: &Gpu,
        sdf: &SdfField,
        field: &ForegroundField,
    ) -> Result<(), GpuError> {
        sdf.store(gpu, field)?;
        let a = &self.appearance;
        let layers = a.colour.unpack(&gpu.read(&a.parameters)?);
        if layers.len() != field.color_layers().len() {
            return Err(GpuError::Shape(format!(
                "{} trained colour layers for a field of {}",
                layers.len(),
                field.color_layers().len()
            )));
        }
        for ((weight, bias), dense) in layers.into_iter().zip(field.color_layers()) {
            store_values(dense.weight(), weight)?;
            store_values(dense.bias(), bias)?;
        }
        store_values(field.variance(), gpu.read(&a.variance)?)
    }

    /// The colour network, as [`Mlp::pack`] packs it.
    pub fn colour_network(&self) -> &Mlp {
        &self.appearance.colour
    }
}

//! A photometric training step of the scene on the device, as `autorecon_neus::SceneModel`
//! renders a batch of a model without a ground field: the SDF and the geometry feature at
//! each ray's foreground sample ends ([`SdfField`]), NeuS's opacity of the intervals from the
//! learned variance, the colour network at each interval's start, the samples behind a
//! transmittance of `MIN_TRANSMITTANCE` left dark as the CPU model leaves them; the
//! background NeRF at each open ray's contracted samples (its hash grid, density and colour
//! networks); compositing, the L1 loss against the pixels' colours, the backward through all
//! of it, and Adam for every parameter. A step uploads its rays' points, direction encodings
//! and pixels and reads back only its loss.

use autorecon_neus::SceneModel;
use autorecon_neus::field::Dense;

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
    pad: [u32; 3],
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
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BackgroundParams {
    rays: u32,
    samples: u32,
    stride: u32,
    row_samples: u32,
    offset: u32,
    pad: [u32; 3],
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

/// The background NeRF: its table, density and colour networks.
#[derive(Debug)]
struct Background {
    encoding: HashEncoding,
    table: Trained,
    density: Mlp,
    density_parameters: Trained,
    colour: Mlp,
    colour_parameters: Trained,
    features: usize,
}

/// A batch's buffers for the background's `rays × samples` points.
#[derive(Debug)]
struct BackgroundBuffers {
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
    background: Option<BackgroundBuffers>,
}

/// One batch's inputs: each ray's `foreground_samples + 1` sample ends (flat, normalised,
/// front to back), its direction encoding and its pixel's colour; with a background, its
/// `background_samples` contracted points and their intervals' lengths
/// (`SceneModel::background_sample_points`).
#[derive(Debug, Clone, Copy)]
pub struct RayInputs<'a> {
    pub points: &'a [f32],
    pub directions: &'a [f32],
    pub wanted: &'a [f32],
    pub background_points: &'a [f32],
    pub background_deltas: &'a [f32],
}

/// The photometric step for batches of `rays` rays of a model's foreground and background
/// samples.
#[derive(Debug)]
pub struct PhotometricStep {
    kernels: Kernels,
    compositor: Compositor,
    adam: Adam,
    appearance: Appearance,
    background: Option<Background>,
    buffers: RayBuffers,
    gradient: SdfGradient,
    moments: SdfMoments,
    rays: usize,
    samples: usize,
    background_samples: usize,
    cap: f32,
}

impl PhotometricStep {
    /// The step for `model` (whose foreground's SDF is `sdf`, made from the same field): its
    /// colour networks, variance and background go to the device beside the SDF's weights.
    /// A model with a ground field is refused: the ground is not on the device yet.
    pub fn new(
        gpu: &Gpu,
        sdf: &SdfField,
        model: &SceneModel,
        rays: usize,
    ) -> Result<Self, GpuError> {
        let samples = model.render.foreground_samples;
        let background_samples = model.render.background_samples;
        if rays == 0 || samples == 0 {
            return Err(GpuError::Shape(format!(
                "a step needs rays and foreground samples, got {rays} and {samples}"
            )));
        }
        if model.ground.is_some() {
            return Err(GpuError::Shape(
                "the ground field does not train on the gpu yet".into(),
            ));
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
            let encoding = HashEncoding::new(gpu, bg.grid().layout())?;
            let table = Trained::new(gpu, &host(bg.grid().table())?);
            let (density, density_parameters) =
                network(gpu, bg.density_layers(), "background's density network")?;
            let (bg_colour, colour_parameters) =
                network(gpu, bg.color_layers(), "background's colour network")?;
            let features = density.outputs() - 1;
            if density.inputs() != encoding.output_dim()
                || bg_colour.inputs() != features + DIRECTION_VALUES
                || bg_colour.outputs() != 3
            {
                return Err(GpuError::Shape(format!(
                    "the background's networks ({} to {}, {} to {}) do not fit its encoding of {}",
                    density.inputs(),
                    density.outputs(),
                    bg_colour.inputs(),
                    bg_colour.outputs(),
                    encoding.output_dim()
                )));
            }
            Some(Background {
                encoding,
                table,
                density,
                density_parameters,
                colour: bg_colour,
                colour_parameters,
                features,
            })
        } else {
            None
        };
        let row = samples + background_samples;
        let intervals = rays * samples;
        let ends = rays * (samples + 1);
        let colour_inputs = appearance.colour.inputs();
        let background_buffers = background.as_ref().map(|bg| {
            let n = rays * background_samples;
            BackgroundBuffers {
                unit: gpu.zeros(n * 3),
                deltas: gpu.zeros(n),
                encoded: gpu.zeros(n * bg.encoding.output_dim()),
                rows: gpu.zeros(n * bg.density.outputs()),
                workspace: bg.density.workspace(gpu, n),
                colour_input: gpu.zeros(n * bg.colour.inputs()),
                logits: gpu.zeros(n * 3),
                colour_workspace: bg.colour.workspace(gpu, n),
                grad_logits: gpu.zeros(n * 3),
                grad_colour_input: gpu.zeros(n * bg.colour.inputs()),
                grad_rows: gpu.zeros(n * bg.density.outputs()),
                grad_encoded: gpu.zeros(n * bg.encoding.output_dim()),
            }
        });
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
            terms: gpu.zeros(rays),
            total: gpu.zeros(1),
            background: background_buffers,
        };
        Ok(Self {
            kernels: Kernels::new(gpu),
            compositor: Compositor::new(gpu),
            adam: Adam::new(gpu),
            gradient: sdf.gradient(gpu),
            moments: sdf.moments(gpu),
            appearance,
            background,
            buffers,
            rays,
            samples,
            background_samples,
            cap: field.inv_s_cap().unwrap_or(1e5).min(1e5),
        })
    }

    /// Holds NeuS's inverse deviation at or below `cap` (`None`: only the fixed bound), as
    /// `ForegroundField::set_inv_s_cap` does.
    pub fn set_inv_s_cap(&mut self, cap: Option<f32>) {
        self.cap = cap.unwrap_or(1e5).min(1e5);
    }

    /// The L1 loss of a batch and its gradient added into the parameters' gradients, without
    /// a step.
    pub fn accumulate(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        inputs: RayInputs<'_>,
    ) -> Result<f32, GpuError> {
        let (r, nf, nb) = (self.rays, self.samples, self.background_samples);
        let row = nf + nb;
        if inputs.directions.len() != r * DIRECTION_VALUES
            || inputs.wanted.len() != r * 3
            || inputs.background_points.len() != r * nb * 3
            || inputs.background_deltas.len() != r * nb
        {
            return Err(GpuError::Shape(format!(
                "a batch of {r} rays of {nb} background samples got {} direction values, {} colour values, {} background coordinates and {} intervals",
                inputs.directions.len(),
                inputs.wanted.len(),
                inputs.background_points.len(),
                inputs.background_deltas.len()
            )));
        }
        let b = &self.buffers;
        let a = &self.appearance;
        let k = &self.kernels;
        sdf.load(gpu, &b.sdf, inputs.points)?;
        gpu.write(&b.directions, inputs.directions)?;
        gpu.write(&b.wanted, inputs.wanted)?;
        if let Some(bb) = &b.background {
            let unit: Vec<f32> = inputs
                .background_points
                .iter()
                .map(|p| p * 0.25 + 0.5)
                .collect();
            gpu.write(&bb.unit, &unit)?;
            gpu.write(&bb.deltas, inputs.background_deltas)?;
        }
        let stride = sdf.outputs();
        let intervals = r * nf;
        let alpha_params = gpu.uniform(&AlphaParams {
            rays: r as u32,
            samples: nf as u32,
            stride: stride as u32,
            cap: self.cap,
            row_samples: row as u32,
            pad: [0; 3],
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
            pad: [0; 3],
        });
        let rows = SampleRows {
            alpha: &b.alpha,
            rgb: &b.rgb,
            samples: row,
            foreground: Foreground::Leading(nf),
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
            &[&b.logits, &b.visible, &b.rgb],
            intervals * 3,
        );
        let background = match (&self.background, &b.background) {
            (Some(bg), Some(bb)) => {
                Some((bg, bb, self.record_background(gpu, &mut encoder, bg, bb)?))
            }
            _ => None,
        };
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
        if let Some((bg, bb, params)) = background {
            self.record_background_backward(gpu, &mut encoder, bg, bb, &params)?;
        }
        k.sigmoid_backward.dispatch(
            gpu,
            &mut encoder,
            &place,
            &[&b.rgb, &b.grad_samples, &b.grad_logits],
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
        Ok(total[0] / (3 * r) as f32)
    }

    /// The background's forward: alpha and colour into the composite rows after the
    /// foreground's samples. Returns the uniforms its backward reuses.
    fn record_background(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        bg: &Background,
        bb: &BackgroundBuffers,
    ) -> Result<BackgroundUniforms, GpuError> {
        let b = &self.buffers;
        let (r, nf, nb) = (self.rays, self.samples, self.background_samples);
        let n = r * nb;
        let stride = bg.density.outputs();
        let uniforms = BackgroundUniforms {
            alpha: gpu.uniform(&BackgroundParams {
                rays: r as u32,
                samples: nb as u32,
                stride: stride as u32,
                row_samples: (nf + nb) as u32,
                offset: nf as u32,
                pad: [0; 3],
            }),
            colour: gpu.uniform(&ColourParams {
                rays: r as u32,
                samples: nb as u32,
                stride: stride as u32,
                features: bg.features as u32,
                ends: nb as u32,
                pad: [0; 3],
            }),
            place: gpu.uniform(&PlaceParams {
                rays: r as u32,
                samples: nb as u32,
                row_samples: (nf + nb) as u32,
                offset: nf as u32,
                gate_per_ray: 1,
                pad: [0; 3],
            }),
        };
        bg.encoding
            .encode(gpu, encoder, &bb.unit, &bg.table.values, &bb.encoded)?;
        bg.density.forward(
            gpu,
            encoder,
            &bg.density_parameters.values,
            &bb.encoded,
            &bb.rows,
            &bb.workspace,
        )?;
        self.kernels.background_alpha.dispatch(
            gpu,
            encoder,
            &uniforms.alpha,
            &[&bb.rows, &bb.deltas, &b.open, &b.alpha],
            n,
        );
        self.kernels.colour_input.dispatch(
            gpu,
            encoder,
            &uniforms.colour,
            &[&bb.rows, &b.directions, &bb.colour_input],
            n * bg.colour.inputs(),
        );
        bg.colour.forward(
            gpu,
            encoder,
            &bg.colour_parameters.values,
            &bb.colour_input,
            &bb.logits,
            &bb.colour_workspace,
        )?;
        self.kernels.sigmoid.dispatch(
            gpu,
            encoder,
            &uniforms.place,
            &[&bb.logits, &b.open, &b.rgb],
            n * 3,
        );
        Ok(uniforms)
    }

    fn record_background_backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        bg: &Background,
        bb: &BackgroundBuffers,
        uniforms: &BackgroundUniforms,
    ) -> Result<(), GpuError> {
        let b = &self.buffers;
        let n = self.rays * self.background_samples;
        self.kernels.sigmoid_backward.dispatch(
            gpu,
            encoder,
            &uniforms.place,
            &[&b.rgb, &b.grad_samples, &bb.grad_logits],
            n * 3,
        );
        bg.colour.backward(
            gpu,
            encoder,
            &bg.colour_parameters.values,
            &bb.colour_input,
            &bb.grad_logits,
            &bb.grad_colour_input,
            &bg.colour_parameters.gradient,
            &bb.colour_workspace,
        )?;
        self.kernels.colour_input_backward.dispatch(
            gpu,
            encoder,
            &uniforms.colour,
            &[&bb.grad_colour_input, &bb.grad_rows],
            n * bg.features,
        );
        self.kernels.background_alpha_backward.dispatch(
            gpu,
            encoder,
            &uniforms.alpha,
            &[
                &bb.rows,
                &bb.deltas,
                &b.open,
                &b.grad_samples,
                &bb.grad_rows,
            ],
            n,
        );
        bg.density.backward(
            gpu,
            encoder,
            &bg.density_parameters.values,
            &bb.encoded,
            &bb.grad_rows,
            &bb.grad_encoded,
            &bg.density_parameters.gradient,
            &bb.workspace,
        )?;
        bg.encoding
            .backward(gpu, encoder, &bb.unit, &bb.grad_encoded, &bg.table.gradient)
    }

    /// [`PhotometricStep::accumulate`], then one Adam step of every parameter (the tables'
    /// rate `settings.table_rate_scale` times the others'); the loss before the step.
    pub fn step(
        &mut self,
        gpu: &Gpu,
        sdf: &SdfField,
        inputs: RayInputs<'_>,
        settings: SdfStep,
    ) -> Result<f32, GpuError> {
        let loss = self.accumulate(gpu, sdf, inputs)?;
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
        if let Some(bg) = &self.background {
            trained.extend([
                (&bg.table, true),
                (&bg.density_parameters, false),
                (&bg.colour_parameters, false),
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
        Ok(loss)
    }

    /// The foreground SDF's parameters' gradient accumulated since the last step.
    pub fn sdf_gradient(&self) -> &SdfGradient {
        &self.gradient
    }

    /// Every other gradient accumulated since the last step, read back: the foreground's
    /// colour network (packed as [`Mlp::pack`] packs its layers), its variance, and with a
    /// background its table, density and colour networks.
    pub fn gradients(&self, gpu: &Gpu) -> Result<Vec<Vec<f32>>, GpuError> {
        let mut out = vec![
            gpu.read(&self.appearance.parameters.gradient)?,
            gpu.read(&self.appearance.variance.gradient)?,
        ];
        if let Some(bg) = &self.background {
            out.push(gpu.read(&bg.table.gradient)?);
            out.push(gpu.read(&bg.density_parameters.gradient)?);
            out.push(gpu.read(&bg.colour_parameters.gradient)?);
        }
        Ok(out)
    }

    /// The networks of [`PhotometricStep::gradients`] in the same order, for packing.
    pub fn networks(&self) -> Vec<&Mlp> {
        let mut out = vec![&self.appearance.colour];
        if let Some(bg) = &self.background {
            out.push(&bg.density);
            out.push(&bg.colour);
        }
        out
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
            store_values(cpu.grid().table(), gpu.read(&bg.table.values)?)?;
            store_network(
                gpu,
                &bg.density,
                &bg.density_parameters,
                cpu.density_layers(),
            )?;
            store_network(gpu, &bg.colour, &bg.colour_parameters, cpu.color_layers())?;
        }
        Ok(())
    }
}

/// The background kernels' uniforms, shared by its forward and backward.
struct BackgroundUniforms {
    alpha: wgpu::Buffer,
    colour: wgpu::Buffer,
    place: wgpu::Buffer,
}

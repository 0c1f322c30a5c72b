//! Compositing of [`autorecon_neus::composite`] on the device, forward and backward, with
//! the same transmittance cut-off.

use autorecon_neus::composite::MIN_TRANSMITTANCE;

use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::specialise;
use crate::kernel::{Buffer, Kernel};

const SHADER: &str = include_str!("shaders/composite.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rays: u32,
    samples: u32,
    leading: u32,
    marked: u32,
    min_transmittance: f32,
    pad: [u32; 3],
}

/// Which samples of each row are the foreground's, as `autorecon_neus::composite::ForegroundSamples`.
#[derive(Debug, Clone, Copy)]
pub enum Foreground<'a> {
    Leading(usize),
    /// One u32 per sample, non-zero for the foreground's.
    Marked(&'a Buffer),
}

/// What is composited: `(rays, samples)` alpha and `(rays, samples, 3)` rgb, ordered along
/// each ray, and which samples are the foreground's.
#[derive(Debug, Clone, Copy)]
pub struct SampleRows<'a> {
    pub alpha: &'a Buffer,
    pub rgb: &'a Buffer,
    pub samples: usize,
    pub foreground: Foreground<'a>,
}

#[derive(Debug)]
pub struct Compositor {
    forward: Kernel,
    backward: Kernel,
    no_marks: Buffer,
}

impl Compositor {
    pub fn new(gpu: &Gpu) -> Self {
        Self {
            forward: Kernel::new(
                gpu,
                "composite-forward",
                &specialise(SHADER, "FORWARD"),
                "forward",
            ),
            backward: Kernel::new(
                gpu,
                "composite-backward",
                &specialise(SHADER, "BACKWARD"),
                "backward",
            ),
            no_marks: gpu.zeros(1),
        }
    }

    fn params<'a>(&'a self, rows: &SampleRows<'a>) -> Result<(Params, &'a Buffer), GpuError> {
        let SampleRows {
            alpha,
            rgb,
            samples,
            foreground,
        } = *rows;
        if samples == 0 || !alpha.len().is_multiple_of(samples) || rgb.len() != 3 * alpha.len() {
            return Err(GpuError::Shape(format!(
                "composite: alpha must be (rays, {samples}) and rgb (rays, {samples}, 3), got {} and {} values",
                alpha.len(),
                rgb.len()
            )));
        }
        let (leading, marked, marks) = match foreground {
            Foreground::Leading(n) => (n, 0, &self.no_marks),
            Foreground::Marked(marks) if marks.len() == alpha.len() => (0, 1, marks),
            Foreground::Marked(marks) => {
                return Err(GpuError::Shape(format!(
                    "composite: {} foreground marks for {} samples",
                    marks.len(),
                    alpha.len()
                )));
            }
        };
        Ok((
            Params {
                rays: (alpha.len() / samples) as u32,
                samples: samples as u32,
                leading: leading as u32,
                marked,
                min_transmittance: MIN_TRANSMITTANCE,
                pad: [0; 3],
            },
            marks,
        ))
    }

    /// The rows into `composited` `(rays, 5)`: colour, opacity, foreground opacity.
    pub fn forward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        rows: SampleRows<'_>,
        composited: &Buffer,
    ) -> Result<(), GpuError> {
        let (params, marks) = self.params(&rows)?;
        if composited.len() != params.rays as usize * 5 {
            return Err(GpuError::Shape(format!(
                "composite: the output must be ({}, 5), got {} values",
                params.rays,
                composited.len()
            )));
        }
        let uniform = gpu.uniform(&params);
        self.forward.dispatch(
            gpu,
            encoder,
            &uniform,
            &[rows.alpha, rows.rgb, marks, composited],
            params.rays as usize,
        );
        Ok(())
    }

    /// The gradients of alpha and rgb, packed `(rays, samples, 4)` into `grad_samples`, from
    /// the output's `(rays, 5)`.
    pub fn backward(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        rows: SampleRows<'_>,
        grad_composited: &Buffer,
        grad_samples: &Buffer,
    ) -> Result<(), GpuError> {
        let (params, marks) = self.params(&rows)?;
        let samples = params.samples;
        if grad_composited.len() != params.rays as usize * 5
            || grad_samples.len() != rows.alpha.len() * 4
        {
            return Err(GpuError::Shape(format!(
                "composite: gradients must be ({rays}, 5) and ({rays}, {samples}, 4), got {} and {} values",
                grad_composited.len(),
                grad_samples.len(),
                rays = params.rays,
            )));
        }
        let uniform = gpu.uniform(&params);
        self.backward.dispatch(
            gpu,
            encoder,
            &uniform,
            &[rows.alpha, rows.rgb, marks, grad_composited, grad_samples],
            params.rays as usize,
        );
        Ok(())
    }
}

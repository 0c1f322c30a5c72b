//! The Adam step of [`autorecon_neus::optim::Adam`] on the device: the same update, the
//! same lazy rule for hash tables, the moments kept beside the parameters.

use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::specialise;
use crate::kernel::{Buffer, Kernel};

const SHADER: &str = include_str!("shaders/adam.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    sparse: u32,
    clear: u32,
    pad0: u32,
    rate: f32,
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    eps: f32,
    pad1: [u32; 2],
}

/// One step's settings for one parameter buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    /// The optimiser's step count after this step (1 for the first).
    pub step: i32,
    pub rate: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// An element whose gradient is exactly zero keeps its value and moments.
    pub sparse: bool,
    /// The gradient is zeroed after the step, ready for the next one to add into.
    pub clear_gradient: bool,
}

/// A parameter buffer with its moments.
#[derive(Debug)]
pub struct AdamState {
    pub first: Buffer,
    pub second: Buffer,
}

impl AdamState {
    pub fn zeros(gpu: &Gpu, len: usize) -> Self {
        Self {
            first: gpu.zeros(len),
            second: gpu.zeros(len),
        }
    }
}

#[derive(Debug)]
pub struct Adam {
    kernel: Kernel,
}

impl Adam {
    pub fn new(gpu: &Gpu) -> Self {
        Self {
            kernel: Kernel::new(gpu, "adam", &specialise(SHADER, ""), "adam_step"),
        }
    }

    pub fn step(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        settings: AdamStep,
        theta: &Buffer,
        state: &AdamState,
        gradient: &Buffer,
    ) -> Result<(), GpuError> {
        let len = theta.len();
        if state.first.len() != len || state.second.len() != len || gradient.len() != len {
            return Err(GpuError::Shape(format!(
                "adam: {len} parameters, {} gradients, {} and {} moments",
                gradient.len(),
                state.first.len(),
                state.second.len()
            )));
        }
        let params = Params {
            len: len as u32,
            sparse: settings.sparse as u32,
            clear: settings.clear_gradient as u32,
            pad0: 0,
            rate: settings.rate,
            b1: settings.beta1,
            b2: settings.beta2,
            c1: 1.0 - settings.beta1.powi(settings.step),
            c2: 1.0 - settings.beta2.powi(settings.step),
            eps: settings.eps,
            pad1: [0; 2],
        };
        let uniform = gpu.uniform(&params);
        self.kernel.dispatch(
            gpu,
            encoder,
            &uniform,
            &[theta, &state.first, &state.second, gradient],
            len,
        );
        Ok(())
    }
}

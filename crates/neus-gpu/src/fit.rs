//! The SDF fitted to a target surface on the device, as `autorecon_neus::train::Trainer`
//! fits it before its first step (`init_fit_steps`): the L1 distance to the target's signed
//! distance at random centres plus the eikonal term by central differences, its gradient
//! through the field, and Adam. A step uploads its points and targets and reads back only
//! its two loss terms.

use crate::device::Gpu;
use crate::error::GpuError;
use crate::hashgrid::specialise;
use crate::kernel::{Buffer, Kernel};
use crate::sdf::{SdfBatch, SdfField, SdfGradient, SdfMoments, SdfStep};

const SHADER: &str = include_str!("shaders/fit.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LossParams {
    points: u32,
    stride: u32,
    step_h: f32,
    eikonal_weight: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumParams {
    len: u32,
    blocks: u32,
    pad: [u32; 2],
}

/// A step's loss terms, before their weights: mean |sdf − target| and the mean eikonal term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitLosses {
    pub fit: f32,
    pub eikonal: f32,
}

/// The state of a fit of `points` centres per step: the batch of the centres and their six
/// shifted copies, the loss's gradient, the parameters' gradient and Adam's moments.
#[derive(Debug)]
pub struct SurfaceFit {
    loss: Kernel,
    sums: Kernel,
    points: usize,
    step_h: f32,
    eikonal_weight: f32,
    batch: SdfBatch,
    wanted: Buffer,
    grad_rows: Buffer,
    terms: Buffer,
    totals: Buffer,
    gradient: SdfGradient,
    moments: SdfMoments,
}

impl SurfaceFit {
    /// A fit of `field` at `points` centres a step, the eikonal term's differences of step
    /// `step_h` (normalised units) and its weight `eikonal_weight`.
    pub fn new(
        gpu: &Gpu,
        field: &SdfField,
        points: usize,
        step_h: f32,
        eikonal_weight: f32,
    ) -> Result<Self, GpuError> {
        if points == 0 || step_h <= 0.0 {
            return Err(GpuError::Shape(format!(
                "a fit needs points and a positive difference step, got {points} and {step_h}"
            )));
        }
        let batch = field.batch(gpu, 7 * points);
        let stride = batch.output().len() / batch.rows();
        Ok(Self {
            loss: Kernel::new(gpu, "fit-loss", &specialise(SHADER, "FIT"), "fit_loss"),
            sums: Kernel::new(
                gpu,
                "block-sums",
                &specialise(SHADER, "BLOCK_SUMS"),
                "block_sums",
            ),
            points,
            step_h,
            eikonal_weight,
            wanted: gpu.zeros(points),
            grad_rows: gpu.zeros(7 * points * stride),
            terms: gpu.zeros(2 * points),
            totals: gpu.zeros(2),
            gradient: field.gradient(gpu),
            moments: field.moments(gpu),
            batch,
        })
    }

    /// One step at `centres` (flat, normalised, `points` of them) whose target signed
    /// distances are `wanted`: the losses before the step.
    pub fn step(
        &mut self,
        gpu: &Gpu,
        field: &SdfField,
        centres: &[f32],
        wanted: &[f32],
        settings: SdfStep,
    ) -> Result<FitLosses, GpuError> {
        let losses = self.accumulate(gpu, field, centres, wanted)?;
        let mut encoder = gpu.begin();
        field.step(
            gpu,
            &mut encoder,
            &mut self.moments,
            &self.gradient,
            settings,
        )?;
        gpu.finish(encoder);
        Ok(losses)
    }

    /// The losses at `centres` and their gradient added into [`SurfaceFit::gradient`],
    /// without a step.
    pub fn accumulate(
        &mut self,
        gpu: &Gpu,
        field: &SdfField,
        centres: &[f32],
        wanted: &[f32],
    ) -> Result<FitLosses, GpuError> {
        let n = self.points;
        if centres.len() != 3 * n || wanted.len() != n {
            return Err(GpuError::Shape(format!(
                "a fit of {n} points got {} coordinates and {} targets",
                centres.len(),
                wanted.len()
            )));
        }
        let mut probes = Vec::with_capacity(21 * n);
        probes.extend_from_slice(centres);
        for axis in 0..3 {
            for sign in [1.0f32, -1.0] {
                for c in centres.chunks_exact(3) {
                    let mut p = [c[0], c[1], c[2]];
                    p[axis] += sign * self.step_h;
                    probes.extend_from_slice(&p);
                }
            }
        }
        field.load(gpu, &self.batch, &probes)?;
        gpu.write(&self.wanted, wanted)?;
        let stride = self.batch.output().len() / self.batch.rows();
        let mut encoder = gpu.begin();
        field.forward(gpu, &mut encoder, &self.batch)?;
        let loss = gpu.uniform(&LossParams {
            points: n as u32,
            stride: stride as u32,
            step_h: self.step_h,
            eikonal_weight: self.eikonal_weight,
        });
        self.loss.dispatch(
            gpu,
            &mut encoder,
            &loss,
            &[
                self.batch.output(),
                &self.wanted,
                &self.grad_rows,
                &self.terms,
            ],
            n,
        );
        let sums = gpu.uniform(&SumParams {
            len: n as u32,
            blocks: 2,
            pad: [0; 2],
        });
        self.sums.dispatch(
            gpu,
            &mut encoder,
            &sums,
            &[&self.terms, &self.totals],
            2 * 64,
        );
        field.backward(
            gpu,
            &mut encoder,
            &self.batch,
            &self.grad_rows,
            &self.gradient,
        )?;
        gpu.finish(encoder);
        let totals = gpu.read(&self.totals)?;
        Ok(FitLosses {
            fit: totals[0] / n as f32,
            eikonal: totals[1] / n as f32,
        })
    }

    /// The parameters' gradient accumulated since the last step.
    pub fn gradient(&self) -> &SdfGradient {
        &self.gradient
    }

    /// Steps taken.
    pub fn steps(&self) -> i32 {
        self.moments.steps()
    }
}

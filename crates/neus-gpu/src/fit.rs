//! The SDF fitted to a target surface on the device, as `autorecon_neus::train::Trainer`
//! fits it before its first step (`init_fit_steps`): the L1 distance to the target's signed
//! distance at random centres plus the eikonal term by central differences, its gradient
//! through the field, and Adam. A step uploads its points and targets and reads back only
//! its two loss terms. And the trainer's SDF regularisers of every step ([`Regularisers`]):
//! the eikonal term and the point priors `L_fg` and `L_g`.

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

/// Appends the six blocks of `centres` shifted by `±step_h` along x, y and z (in that
/// order, as `autorecon_neus::field::difference_points` gives them).
fn push_difference_points(probes: &mut Vec<f32>, centres: &[f32], step_h: f32) {
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            for c in centres.chunks_exact(3) {
                let mut p = [c[0], c[1], c[2]];
                p[axis] += sign * step_h;
                probes.extend_from_slice(&p);
            }
        }
    }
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
        push_difference_points(&mut probes, centres, self.step_h);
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

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RegulariserParams {
    eikonal_points: u32,
    foreground_points: u32,
    ground_points: u32,
    stride: u32,
    step_h: f32,
    eikonal_weight: f32,
    prior_weight: f32,
    block: u32,
}

/// A step's regularisers before their weights: the mean eikonal term, `L_fg` and `L_g`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegulariserLosses {
    pub eikonal: f32,
    pub foreground_prior: f32,
    pub ground_prior: f32,
}

/// A step's point priors: positions (flat, normalised) and thresholds, as
/// `autorecon_neus::train::PointPrior` holds them.
#[derive(Debug, Clone, Copy)]
pub struct PriorPoints<'a> {
    pub positions: &'a [f32],
    pub thresholds: &'a [f32],
}

/// The trainer's SDF regularisers on the device for `eikonal_points` centres and up to
/// `prior_points` foreground and ground prior points a step: the eikonal term by central
/// differences and the point priors `L_fg` and `L_g`, their gradient added into the SDF's.
#[derive(Debug)]
pub struct Regularisers {
    kernel: Kernel,
    sums: Kernel,
    eikonal_points: usize,
    prior_points: usize,
    step_h: f32,
    batch: SdfBatch,
    thresholds: Buffer,
    grad_rows: Buffer,
    terms: Buffer,
    totals: Buffer,
}

impl Regularisers {
    pub fn new(
        gpu: &Gpu,
        field: &SdfField,
        eikonal_points: usize,
        prior_points: usize,
        step_h: f32,
    ) -> Result<Self, GpuError> {
        if eikonal_points == 0 || step_h <= 0.0 {
            return Err(GpuError::Shape(format!(
                "the eikonal term needs points and a positive difference step, got {eikonal_points} and {step_h}"
            )));
        }
        let rows = 6 * eikonal_points + 2 * prior_points;
        let batch = field.batch(gpu, rows);
        let block = eikonal_points.max(prior_points);
        Ok(Self {
            kernel: Kernel::new(
                gpu,
                "regularisers",
                &specialise(SHADER, "REGULARISERS"),
                "regularisers",
            ),
            sums: Kernel::new(
                gpu,
                "block-sums",
                &specialise(SHADER, "BLOCK_SUMS"),
                "block_sums",
            ),
            eikonal_points,
            prior_points,
            step_h,
            thresholds: gpu.zeros(2 * prior_points),
            grad_rows: gpu.zeros(rows * field.outputs()),
            terms: gpu.zeros(3 * block),
            totals: gpu.zeros(3),
            batch,
        })
    }

    /// The regularisers at `centres` (flat, normalised, `eikonal_points` of them) and the
    /// step's prior points (at most `prior_points` of each), their gradient at the weights
    /// `eikonal_weight` and `prior_weight` added into `gradient`.
    #[allow(clippy::too_many_arguments)]
    pub fn accumulate(
        &mut self,
        gpu: &Gpu,
        field: &SdfField,
        centres: &[f32],
        foreground: PriorPoints<'_>,
        ground: PriorPoints<'_>,
        (eikonal_weight, prior_weight): (f32, f32),
        gradient: &SdfGradient,
    ) -> Result<RegulariserLosses, GpuError> {
        let n = self.eikonal_points;
        let (nf, ng) = (foreground.thresholds.len(), ground.thresholds.len());
        if centres.len() != 3 * n
            || nf > self.prior_points
            || ng > self.prior_points
            || foreground.positions.len() != 3 * nf
            || ground.positions.len() != 3 * ng
        {
            return Err(GpuError::Shape(format!(
                "regularisers of {n} eikonal and up to {} prior points got {} coordinates, {nf} and {ng} priors",
                self.prior_points,
                centres.len()
            )));
        }
        let mut probes = Vec::with_capacity(self.batch.rows() * 3);
        push_difference_points(&mut probes, centres, self.step_h);
        probes.extend_from_slice(foreground.positions);
        probes.extend_from_slice(ground.positions);
        // Rows past this step's priors.
        probes.resize(self.batch.rows() * 3, 0.0);
        field.load(gpu, &self.batch, &probes)?;
        let mut thresholds = foreground.thresholds.to_vec();
        thresholds.extend_from_slice(ground.thresholds);
        gpu.write(&self.thresholds, &thresholds)?;
        let block = n.max(self.prior_points);
        let stride = field.outputs();
        let mut encoder = gpu.begin();
        // Rows past this step's priors pass nothing back.
        gpu.record_clear(&mut encoder, &self.grad_rows);
        field.forward(gpu, &mut encoder, &self.batch)?;
        let params = gpu.uniform(&RegulariserParams {
            eikonal_points: n as u32,
            foreground_points: nf as u32,
            ground_points: ng as u32,
            stride: stride as u32,
            step_h: self.step_h,
            eikonal_weight,
            prior_weight,
            block: block as u32,
        });
        self.kernel.dispatch(
            gpu,
            &mut encoder,
            &params,
            &[
                self.batch.output(),
                &self.thresholds,
                &self.grad_rows,
                &self.terms,
            ],
            block,
        );
        let sums = gpu.uniform(&SumParams {
            len: block as u32,
            blocks: 3,
            pad: [0; 2],
        });
        self.sums.dispatch(
            gpu,
            &mut encoder,
            &sums,
            &[&self.terms, &self.totals],
            3 * 64,
        );
        field.backward(gpu, &mut encoder, &self.batch, &self.grad_rows, gradient)?;
        gpu.finish(encoder);
        let totals = gpu.read(&self.totals)?;
        let mean = |total: f32, count: usize| {
            if count == 0 {
                0.0
            } else {
                total / count as f32
            }
        };
        Ok(RegulariserLosses {
            eikonal: totals[0] / n as f32,
            foreground_prior: mean(totals[1], nf),
            ground_prior: mean(totals[2], ng),
        })
    }
}

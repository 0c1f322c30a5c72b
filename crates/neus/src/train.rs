//! Training: ray batches from the views, the losses of the paper's eq. 7 and the schedule.

use autorecon_geometry::OrientedBox;
use candle_core::{Device, Tensor};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::composite::{FOREGROUND_OPACITY, RED};
use crate::error::NeusError;
use crate::field::{
    FieldConfig, all_finite, derivatives_from, difference_points, difference_shifts,
};
use crate::model::{RayBatch, RenderConfig, SceneModel};
use crate::optim::Adam;
use crate::refine::MaskRefinement;
use crate::scene::{Domain, OccupancyGrid, View};

/// Step of the central differences that give the eikonal term's gradient (normalised units).
const DIFFERENCE_STEP: f32 = 4e-3;

/// Fewest foreground prior points [`TrainConfig::init_fit_steps`] fits a surface to.
pub const MIN_FIT_POINTS: usize = 16;

/// One view with its image: `rgb` holds `width × height × 3` values in [0, 1], rows top first.
#[derive(Debug, Clone)]
pub struct TrainingImage {
    pub view: View,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<f32>,
}

/// A point prior in normalised coordinates with its threshold (normalised units): for
/// foreground points the SDF's magnitude should stay below it (eq. 6), for ground points above
/// it (eq. 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPrior {
    pub position: [f32; 3],
    pub threshold: f32,
}

/// A stretch of a camera's ray in front of a point it sees, in normalised coordinates: empty
/// space, since the point is visible along it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FreeSegment {
    pub from: [f32; 3],
    pub to: [f32; 3],
}

#[derive(Debug, Clone, Default)]
pub struct Priors {
    pub foreground: Vec<PointPrior>,
    pub ground: Vec<PointPrior>,
    /// Where the SDF must be outside the object (`L_free`).
    pub free_space: Vec<FreeSegment>,
    /// The decomposition's box around the object, in normalised coordinates.
    pub object_box: Option<OrientedBox>,
}

/// The surface [`TrainConfig::init_fit_steps`] fits the SDF to before the first step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialSurface {
    /// The union of balls around the foreground prior points, each as wide as its threshold.
    #[default]
    PriorBalls,
    /// The object's box ([`Priors::object_box`]), so that every part of the object starts
    /// inside and the training only carves.
    ObjectBox,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub iterations: usize,
    pub rays_per_batch: usize,
    pub field: FieldConfig,
    pub render: RenderConfig,
    pub learning_rate: f64,
    /// Hash tables learn this many times faster than the MLPs.
    pub grid_lr_scale: f64,
    pub warmup: usize,
    pub eikonal_weight: f64,
    pub eikonal_points: usize,
    /// Weight of the mean absolute Laplacian of the SDF at the eikonal points (0: off).
    #[serde(default)]
    pub curvature_weight: f64,
    /// Coarse to fine: the SDF's encoding starts with `coarse_levels` levels and switches the
    /// finer ones on evenly until `coarse_to_fine` of training (0: all levels from the start).
    #[serde(default)]
    pub coarse_to_fine: f64,
    #[serde(default = "default_coarse_levels")]
    pub coarse_levels: usize,
    /// Weight of `L_fg` and `L_g`, cosine-annealed to zero over `prior_anneal` of training.
    pub prior_weight: f64,
    pub prior_anneal: f64,
    pub prior_points: usize,
    /// Weight of the beta prior on foreground opacity.
    pub opacity_weight: f64,
    /// Weight of the ground field's opacity at foreground points, which keeps the ground
    /// field off the object's lower part (not annealed).
    #[serde(default)]
    pub ground_keep_out_weight: f64,
    /// The keep-out also acts at the step's random domain points that the SDF puts inside
    /// the object, not only at foreground prior points.
    #[serde(default)]
    pub ground_keep_out_inside: bool,
    /// Weight of `L_free`, by how much the SDF falls short of `free_space_margin` (normalised
    /// units) at `prior_points` random points of the free segments a step (not annealed;
    /// 0: off).
    #[serde(default)]
    pub free_space_weight: f64,
    #[serde(default)]
    pub free_space_margin: f64,
    /// Sharpness schedule: NeuS's inverse standard deviation is held below a cap that grows
    /// geometrically from `inv_s_cap_start` to `inv_s_cap_end` over `inv_s_cap_ramp` of
    /// training and is free afterwards, so that the surface still feels rays that pass near
    /// it while it settles (ramp 0: never capped).
    #[serde(default)]
    pub inv_s_cap_start: f64,
    #[serde(default)]
    pub inv_s_cap_end: f64,
    #[serde(default)]
    pub inv_s_cap_ramp: f64,
    /// Steps that fit the SDF to `init_surface` before the first rendering step, so that
    /// the surface starts where the decomposition puts the object instead of as a sphere in
    /// the region's middle (0: the sphere). A resumed run does not fit again.
    #[serde(default)]
    pub init_fit_steps: usize,
    #[serde(default)]
    pub init_surface: InitialSurface,
    /// The foreground's colour ignores the view direction for this fraction of training (0:
    /// never).
    #[serde(default)]
    pub view_independent_until: f64,
    pub occupancy_resolution: usize,
    pub occupancy_every: usize,
    pub occupancy_start: usize,
    pub mesh_resolution: usize,
    /// How the extracted masks follow their frame's edges.
    #[serde(default)]
    pub mask_refinement: MaskRefinement,
    pub seed: u64,
}

/// 2000 steps of 512 rays with the default field and renderer, uncapped inverse deviation.
impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            iterations: 2000,
            rays_per_batch: 512,
            field: FieldConfig::default(),
            render: RenderConfig::default(),
            learning_rate: 1e-3,
            grid_lr_scale: 10.0,
            warmup: 100,
            eikonal_weight: 0.1,
            eikonal_points: 1024,
            curvature_weight: 0.0,
            coarse_to_fine: 0.0,
            coarse_levels: default_coarse_levels(),
            prior_weight: 0.1,
            prior_anneal: 0.25,
            prior_points: 1024,
            opacity_weight: 0.01,
            ground_keep_out_weight: 0.1,
            ground_keep_out_inside: false,
            free_space_weight: 0.0,
            free_space_margin: 0.0,
            inv_s_cap_start: 0.0,
            inv_s_cap_end: 0.0,
            inv_s_cap_ramp: 0.0,
            init_fit_steps: 0,
            init_surface: InitialSurface::default(),
            view_independent_until: 0.0,
            occupancy_resolution: 64,
            occupancy_every: 16,
            occupancy_start: 200,
            mesh_resolution: 192,
            mask_refinement: MaskRefinement::default(),
            seed: 0,
        }
    }
}

fn default_coarse_levels() -> usize {
    4
}

/// Losses of one step.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StepStats {
    pub step: usize,
    pub loss: f32,
    pub color_l1: f32,
    pub psnr: f32,
    pub eikonal: f32,
    /// Mean absolute Laplacian of the SDF (0 when its weight is 0).
    pub curvature: f32,
    pub foreground_prior: f32,
    pub ground_prior: f32,
    /// The ground field's mean opacity at foreground points.
    pub ground_keep_out: f32,
    /// `L_free` before its weight.
    pub free_space: f32,
    pub inv_s: f32,
    /// Wall time of the step's parts: occupancy update, sampling and rendering (forward),
    /// regularisers (forward), backward, optimiser.
    pub seconds: StepSeconds,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StepSeconds {
    pub occupancy: f64,
    pub render: f64,
    pub regularizers: f64,
    pub backward: f64,
    pub optimizer: f64,
}

/// The signed distance [`Trainer::fit_initial_surface`] fits the SDF to.
enum FitTarget {
    /// Centres and radii.
    Balls(Vec<([f32; 3], f32)>),
    Box(OrientedBox),
}

impl FitTarget {
    fn distance(&self, x: &[f32]) -> f32 {
        match self {
            Self::Balls(balls) => balls
                .iter()
                .map(|(p, r)| {
                    let d2 = (0..3).map(|k| (x[k] - p[k]).powi(2)).sum::<f32>();
                    d2.sqrt() - r
                })
                .fold(f32::INFINITY, f32::min),
            Self::Box(b) => {
                let p = Vector3::new(f64::from(x[0]), f64::from(x[1]), f64::from(x[2]));
                b.signed_distance(&p) as f32
            }
        }
    }
}

pub struct Trainer {
    pub model: SceneModel,
    pub occupancy: OccupancyGrid,
    pub config: TrainConfig,
    images: Vec<TrainingImage>,
    /// (image, pixel) of every pixel whose ray meets the domain.
    pool: Vec<(u32, u32)>,
    priors: Priors,
    pub(crate) adam: Adam,
    step: usize,
    rng: StdRng,
}

impl Trainer {
    pub fn new(
        images: Vec<TrainingImage>,
        domain: Domain,
        priors: Priors,
        config: TrainConfig,
        device: &Device,
    ) -> Result<Self, NeusError> {
        if images.is_empty() {
            return Err(NeusError::NoViews);
        }
        for (i, im) in images.iter().enumerate() {
            if im.rgb.len() != im.width as usize * im.height as usize * 3 {
                return Err(NeusError::BadImage(format!(
                    "image {i}: {} values for {}x{}",
                    im.rgb.len(),
                    im.width,
                    im.height
                )));
            }
        }
        let mut model = SceneModel::new(
            &config.field,
            config.render.clone(),
            domain,
            device,
            config.seed,
        )?;
        let occupancy = OccupancyGrid::full(config.occupancy_resolution, &domain);
        let mut pool = Vec::new();
        for (i, im) in images.iter().enumerate() {
            for y in 0..im.height {
                for x in 0..im.width {
                    let (o, d) = im.view.ray(&domain, f64::from(x), f64::from(y));
                    if domain.intersect(o, d).is_some() {
                        pool.push((i as u32, y * im.width + x));
                    }
                }
            }
        }
        if pool.is_empty() {
            return Err(NeusError::RegionNotSeen);
        }
        let mut adam = Adam::new();
        let data = model.varmap.data().lock().expect("varmap lock poisoned");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let table = name.ends_with("grid.table");
            adam.add(
                name,
                data[name].clone(),
                table,
                if table { config.grid_lr_scale } else { 1.0 },
            );
        }
        drop(data);
        if device.is_cpu() {
            for (name, grid) in model.hash_grids_mut() {
                let collected = adam.collect_from(name, grid.collect_gradient());
                debug_assert!(collected, "{name} is a variable");
            }
        }
        let rng = StdRng::seed_from_u64(config.seed ^ 0x9e37_79b9_7f4a_7c15);
        Ok(Self {
            model,
            occupancy,
            config,
            images,
            pool,
            priors,
            adam,
            step: 0,
            rng,
        })
    }

    pub fn step_index(&self) -> usize {
        self.step
    }

    pub fn is_done(&self) -> bool {
        self.step >= self.config.iterations
    }

    /// Goes on from `step`, with a random stream of its own so that a resumed run does not
    /// draw the first batches again.
    pub(crate) fn resume_at(&mut self, step: usize) {
        self.step = step;
        self.rng = StdRng::seed_from_u64(
            (self.config.seed ^ 0x9e37_79b9_7f4a_7c15)
                .wrapping_add((step as u64).wrapping_mul(0xd1b5_4a32_d192_ed03)),
        );
    }

    fn learning_rate(&self) -> f64 {
        let c = &self.config;
        let s = self.step as f64;
        let warm = (s / c.warmup.max(1) as f64).min(1.0);
        // Exponential decay to a tenth by the end.
        let progress = (s / c.iterations.max(1) as f64).min(1.0);
        c.learning_rate * warm.max(0.01) * 0.1f64.powf(progress)
    }

    fn prior_weight(&self) -> f64 {
        let c = &self.config;
        let end = c.prior_anneal * c.iterations as f64;
        if end <= 0.0 || self.step as f64 >= end {
            return 0.0;
        }
        c.prior_weight * 0.5 * (1.0 + (std::f64::consts::PI * self.step as f64 / end).cos())
    }

    /// The cap on the inverse standard deviation at this step (`None`: free).
    fn inv_s_cap(&self) -> Option<f32> {
        let c = &self.config;
        let end = c.inv_s_cap_ramp * c.iterations as f64;
        if end <= 0.0 || self.step as f64 >= end || c.inv_s_cap_start <= 0.0 {
            return None;
        }
        let (from, to) = (c.inv_s_cap_start, c.inv_s_cap_end.max(c.inv_s_cap_start));
        Some((from * (to / from).powf(self.step as f64 / end)) as f32)
    }

    /// Encoding levels the SDF uses at this step (`None`: all).
    fn active_levels(&self) -> Option<usize> {
        let c = &self.config;
        let end = c.coarse_to_fine * c.iterations as f64;
        let total = c.field.grid.levels;
        if end <= 0.0 || self.step as f64 >= end || c.coarse_levels >= total {
            return None;
        }
        let progress = self.step as f64 / end;
        Some(c.coarse_levels + ((total - c.coarse_levels) as f64 * progress) as usize)
    }

    /// Re-marks the occupancy grid from the current SDF.
    pub fn update_occupancy(&mut self) -> candle_core::Result<()> {
        self.model.mark_occupancy(&mut self.occupancy)
    }

    fn sample_rays(&mut self) -> (RayBatch, Vec<f32>) {
        let n = self.config.rays_per_batch;
        let mut rays = RayBatch::default();
        let mut target = Vec::with_capacity(n * 3);
        while rays.len() < n {
            let (image, pixel) = self.pool[self.rng.random_range(0..self.pool.len())];
            let im = &self.images[image as usize];
            let (x, y) = (pixel % im.width, pixel / im.width);
            let jx = self.rng.random_range(-0.5..0.5);
            let jy = self.rng.random_range(-0.5..0.5);
            let (o, d) = im
                .view
                .ray(&self.model.domain, f64::from(x) + jx, f64::from(y) + jy);
            if rays.push(&self.model.domain, &self.occupancy, o, d) {
                let p = pixel as usize * 3;
                target.extend_from_slice(&im.rgb[p..p + 3]);
            }
        }
        (rays, target)
    }

    fn random_domain_points(&mut self, n: usize) -> Vec<f32> {
        let half = self.model.domain.normalized_half();
        let mut out = Vec::with_capacity(n * 3);
        let fg = &self.priors.foreground;
        for i in 0..n {
            if i % 2 == 1 && !fg.is_empty() {
                let p = fg[self.rng.random_range(0..fg.len())].position;
                for v in p {
                    out.push(v + self.rng.random_range(-0.05..0.05));
                }
            } else {
                for h in half {
                    out.push(self.rng.random_range(-h..h));
                }
            }
        }
        out
    }

    fn foreground_prior_positions(&mut self, n: usize) -> Vec<[f32; 3]> {
        let fg = &self.priors.foreground;
        if fg.is_empty() {
            return Vec::new();
        }
        (0..n.min(fg.len()))
            .map(|_| fg[self.rng.random_range(0..fg.len())].position)
            .collect()
    }

    /// `prior_points` random points of random free segments, `(n, 3)`.
    fn free_space_batch(&mut self) -> Option<Tensor> {
        let segments = &self.priors.free_space;
        if segments.is_empty() {
            return None;
        }
        let n = self.config.prior_points;
        let mut positions = Vec::with_capacity(n * 3);
        for _ in 0..n {
            let s = segments[self.rng.random_range(0..segments.len())];
            let t: f32 = self.rng.random();
            positions.extend((0..3).map(|k| s.from[k] + t * (s.to[k] - s.from[k])));
        }
        Tensor::from_vec(positions, (n, 3), &self.model.device).ok()
    }

    fn prior_batch(&mut self, ground: bool) -> Option<(Tensor, Tensor)> {
        let list = if ground {
            &self.priors.ground
        } else {
            &self.priors.foreground
        };
        if list.is_empty() {
            return None;
        }
        let n = self.config.prior_points.min(list.len());
        let mut positions = Vec::with_capacity(n * 3);
        let mut thresholds = Vec::with_capacity(n);
        for _ in 0..n {
            let p = list[self.rng.random_range(0..list.len())];
            positions.extend_from_slice(&p.position);
            thresholds.push(p.threshold);
        }
        let device = &self.model.device;
        Some((
            Tensor::from_vec(positions, (n, 3), device).ok()?,
            Tensor::from_vec(thresholds, n, device).ok()?,
        ))
    }

    /// The SDF fitted to [`TrainConfig::init_surface`] for `init_fit_steps` steps (L1 to that
    /// surface's signed distance, with the eikonal term), the optimiser's moments forgotten
    /// afterwards. Nothing when the surface is not known: fewer than [`MIN_FIT_POINTS`] prior
    /// points, or no object box.
    fn fit_initial_surface(&mut self) -> Result<(), NeusError> {
        if self.config.init_fit_steps == 0 {
            return Ok(());
        }
        let target = match self.config.init_surface {
            InitialSurface::PriorBalls if self.priors.foreground.len() >= MIN_FIT_POINTS => {
                FitTarget::Balls(
                    self.priors
                        .foreground
                        .iter()
                        .map(|p| (p.position, p.threshold))
                        .collect(),
                )
            }
            InitialSurface::ObjectBox => match self.priors.object_box {
                Some(object_box) => FitTarget::Box(object_box),
                None => return Ok(()),
            },
            InitialSurface::PriorBalls => return Ok(()),
        };
        let n = self.config.eikonal_points;
        let device = self.model.device.clone();
        for _ in 0..self.config.init_fit_steps {
            let host = self.random_domain_points(n);
            let target: Vec<f32> = host.chunks_exact(3).map(|x| target.distance(x)).collect();
            let points = Tensor::from_vec(host, (n, 3), &device)?;
            let probes = Tensor::cat(
                &[
                    points.clone(),
                    difference_points(&points, DIFFERENCE_STEP, false)?,
                ],
                0,
            )?;
            let sdf = self.model.foreground.sdf(&probes)?;
            let fit = (sdf.narrow(0, 0, n)? - Tensor::from_vec(target, n, &device)?)?
                .abs()?
                .mean_all()?;
            let (grad, _) = derivatives_from(&sdf.narrow(0, n, 6 * n)?, n, DIFFERENCE_STEP, false)?;
            let eikonal = ((grad.sqr()?.sum(1)? + 1e-10)?.sqrt()? - 1.0)?
                .sqr()?
                .mean_all()?;
            let loss = (fit + (eikonal * self.config.eikonal_weight)?)?;
            let grads = loss.backward()?;
            self.adam.step(&grads, self.config.learning_rate)?;
        }
        self.adam.reset();
        Ok(())
    }

    /// One optimisation step.
    pub fn train_step(&mut self) -> Result<StepStats, NeusError> {
        if self.step == 0 {
            self.fit_initial_surface()?;
        }
        let c = self.config.clone();
        let mut seconds = StepSeconds::default();
        let mut clock = std::time::Instant::now();
        let mut lap = |slot: &mut f64| {
            *slot = clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
        };
        let levels = self.active_levels();
        self.model.foreground.set_active_levels(levels);
        let inv_s_cap = self.inv_s_cap();
        self.model.foreground.set_inv_s_cap(inv_s_cap);
        let view_independent = (self.step as f64) < c.view_independent_until * c.iterations as f64;
        self.model.foreground.set_view_independent(view_independent);
        if self.step >= c.occupancy_start && self.step.is_multiple_of(c.occupancy_every) {
            self.update_occupancy()?;
        }
        lap(&mut seconds.occupancy);
        let (rays, target) = self.sample_rays();
        let device = self.model.device.clone();
        let r = rays.len();
        let target = Tensor::from_vec(target, (r, 3), &device)?;
        // The SDF at the eikonal and prior points is evaluated in the rendering's pass.
        let eik_host = self.random_domain_points(c.eikonal_points);
        let eik_points = Tensor::from_vec(eik_host.clone(), (c.eikonal_points, 3), &device)?;
        let with_laplacian = c.curvature_weight > 0.0;
        let mut extra = vec![difference_points(
            &eik_points,
            DIFFERENCE_STEP,
            with_laplacian,
        )?];
        let prior_w = self.prior_weight();
        let mut priors = Vec::new();
        if prior_w > 0.0 {
            for ground in [false, true] {
                if let Some((p, threshold)) = self.prior_batch(ground) {
                    extra.push(p);
                    priors.push((ground, threshold));
                }
            }
        }
        let mut free_points = 0;
        if c.free_space_weight > 0.0
            && let Some(points) = self.free_space_batch()
        {
            free_points = points.dim(0)?;
            extra.push(points);
        }
        let extra = Tensor::cat(&extra, 0)?;
        let mut jitter = StdRng::seed_from_u64(self.rng.random());
        let rendered = self
            .model
            .render_with(&rays, Some(&mut jitter), Some(&extra))?;
        let extra_sdf = rendered.extra_sdf.clone().expect("extra points were given");
        let rgb = rendered.composite.narrow(1, RED, 3)?;
        let residual = (rgb - &target)?;
        let color_l1 = residual.abs()?.mean_all()?;
        let mse: f32 = residual.detach().sqr()?.mean_all()?.to_scalar()?;
        let mut loss = color_l1.clone();

        lap(&mut seconds.render);
        let eik_count = difference_shifts(with_laplacian) * c.eikonal_points;
        let (grad, laplacian) = derivatives_from(
            &extra_sdf.narrow(0, 0, eik_count)?,
            c.eikonal_points,
            DIFFERENCE_STEP,
            with_laplacian,
        )?;
        let eikonal = ((grad.sqr()?.sum(1)? + 1e-10)?.sqrt()? - 1.0)?
            .sqr()?
            .mean_all()?;
        loss = (loss + (&eikonal * c.eikonal_weight)?)?;
        let mut curvature = 0f32;
        if let Some(laplacian) = laplacian {
            let term = laplacian.abs()?.mean_all()?;
            curvature = term.to_scalar()?;
            loss = (loss + (term * c.curvature_weight)?)?;
        }

        let mut fg_prior = 0f32;
        let mut ground_prior = 0f32;
        let mut next = eik_count;
        for (ground, threshold) in priors {
            let n = threshold.dim(0)?;
            let distance = extra_sdf.narrow(0, next, n)?.abs()?;
            next += n;
            // L_fg pulls object points within their threshold of the surface, L_g pushes
            // ground points beyond theirs.
            let term = if ground {
                (threshold - distance)?
            } else {
                (distance - threshold)?
            }
            .relu()?
            .mean_all()?;
            let value = term.to_scalar()?;
            if ground {
                ground_prior = value;
            } else {
                fg_prior = value;
            }
            loss = (loss + (term * prior_w)?)?;
        }
        let mut free_space = 0f32;
        if free_points > 0 {
            let sdf = extra_sdf.narrow(0, next, free_points)?;
            let term = (c.free_space_margin - sdf)?.relu()?.mean_all()?;
            free_space = term.to_scalar()?;
            loss = (loss + (term * c.free_space_weight)?)?;
        }
        let mut ground_keep_out = 0f32;
        if c.ground_keep_out_weight > 0.0 && self.model.ground.is_some() {
            let mut points = self.foreground_prior_positions(c.prior_points);
            if c.ground_keep_out_inside {
                let shifts = difference_shifts(with_laplacian);
                let sdf: Vec<f32> = extra_sdf
                    .narrow(0, 0, eik_count)?
                    .detach()
                    .reshape((shifts, c.eikonal_points))?
                    .mean(0)?
                    .to_vec1()?;
                points.extend(
                    sdf.iter()
                        .zip(eik_host.chunks_exact(3))
                        .filter(|(s, _)| **s < 0.0)
                        .map(|(_, p)| [p[0], p[1], p[2]]),
                );
            }
            if let Some(opacity) = self.model.ground_opacity(&points)? {
                let term = opacity.mean_all()?;
                ground_keep_out = term.to_scalar()?;
                loss = (loss + (term * c.ground_keep_out_weight)?)?;
            }
        }
        if c.opacity_weight > 0.0 {
            let o = rendered
                .composite
                .narrow(1, FOREGROUND_OPACITY, 1)?
                .clamp(0.0, 1.0)?;
            let eps = 1e-2;
            let beta = ((&o + eps)?.log()? + ((1.0 - &o)? + eps)?.log()?)?.mean_all()?;
            loss = (loss + (beta * c.opacity_weight)?)?;
        }
        let loss_value: f32 = loss.to_scalar()?;
        if !loss_value.is_finite() {
            return Err(NeusError::Diverged(format!(
                "loss is {loss_value} at step {}",
                self.step
            )));
        }
        lap(&mut seconds.regularizers);
        let grads = loss.backward()?;
        lap(&mut seconds.backward);
        self.adam.step(&grads, self.learning_rate())?;
        lap(&mut seconds.optimizer);
        self.step += 1;
        if self.is_done() {
            self.model.foreground.set_active_levels(None);
            self.model.foreground.set_inv_s_cap(None);
            self.model.foreground.set_view_independent(false);
        }
        let l1: f32 = color_l1.to_scalar()?;
        Ok(StepStats {
            step: self.step,
            loss: loss_value,
            color_l1: l1,
            psnr: -10.0 * mse.max(1e-10).log10(),
            eikonal: eikonal.to_scalar()?,
            curvature,
            foreground_prior: fg_prior,
            ground_prior,
            ground_keep_out,
            free_space,
            inv_s: self.model.foreground.inv_s()?.to_vec1::<f32>()?[0],
            seconds,
        })
    }

    /// After training: finite weights, and an SDF that crosses zero inside the domain.
    pub fn check_surface(&self) -> Result<(), NeusError> {
        if !self.all_weights_finite()? {
            return Err(NeusError::Diverged(
                "the weights have non-finite values".into(),
            ));
        }
        let centers = self.occupancy_probe();
        let sdf = self.model.sdf_values(&centers, 65_536)?;
        if sdf.iter().any(|s| !s.is_finite()) {
            return Err(NeusError::Diverged("the SDF has non-finite values".into()));
        }
        let inside = sdf.iter().filter(|s| **s < 0.0).count();
        if inside == 0 {
            return Err(NeusError::Diverged(
                "the SDF is empty: no surface inside the region".into(),
            ));
        }
        if inside == sdf.len() {
            return Err(NeusError::Diverged(
                "the SDF is full: the whole region is inside".into(),
            ));
        }
        Ok(())
    }

    fn occupancy_probe(&self) -> Vec<[f32; 3]> {
        OccupancyGrid::full(32, &self.model.domain).cell_centers()
    }

    pub fn all_weights_finite(&self) -> Result<bool, NeusError> {
        let data = self
            .model
            .varmap
            .data()
            .lock()
            .expect("varmap lock poisoned");
        for var in data.values() {
            if !all_finite(var.as_tensor())? {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

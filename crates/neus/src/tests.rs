//! Training on the tiny ray-traced ball scene.

use nalgebra::Vector3;

use crate::ball::{RADIUS, center, domain, images, priors, render_view, view};
use crate::*;

fn tiny_config(iterations: usize) -> TrainConfig {
    let grid = HashGridConfig {
        levels: 8,
        features_per_level: 2,
        log2_table_size: 14,
        base_resolution: 8,
        finest_resolution: 128,
        smoothstep: false,
    };
    TrainConfig {
        iterations,
        rays_per_batch: 256,
        field: FieldConfig {
            grid: grid.clone(),
            hidden: 32,
            color_hidden: 32,
            background_grid: HashGridConfig {
                levels: 6,
                log2_table_size: 14,
                finest_resolution: 128,
                ..grid
            },
            background_hidden: 32,
            ..FieldConfig::default()
        },
        render: RenderConfig {
            foreground_samples: 32,
            background_samples: 16,
            ..RenderConfig::default()
        },
        learning_rate: 5e-3,
        warmup: 20,
        eikonal_points: 256,
        prior_points: 256,
        init_fit_steps: 0,
        occupancy_resolution: 32,
        occupancy_start: 100,
        occupancy_every: 20,
        mesh_resolution: 48,
        inv_s_cap_start: 20.0,
        inv_s_cap_end: 300.0,
        inv_s_cap_ramp: 0.6,
        ..TrainConfig::default()
    }
}

fn iou(a: &[bool], b: &[bool]) -> f64 {
    let inter = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
    let union = a.iter().zip(b).filter(|(x, y)| **x || **y).count();
    inter as f64 / union.max(1) as f64
}

#[test]
fn a_few_hundred_steps_give_masks_of_unseen_views_and_a_mesh_of_the_ball() {
    let size = (64, 48);
    let domain = domain();
    let mut trainer = Trainer::new(
        images(16, size),
        domain,
        priors(&domain),
        tiny_config(400),
        &Device::Cpu,
    )
    .unwrap();
    let mut last = StepStats::default();
    while !trainer.is_done() {
        last = trainer.train_step().unwrap();
    }
    trainer.check_surface().unwrap();
    // Views between the training ones.
    let mut ious = Vec::new();
    for i in [1, 7] {
        let v = view(2 * i + 1, 32, size);
        let (_, truth) = render_view(&v);
        let mask = render_mask(&trainer.model, &trainer.occupancy, &v, 4).unwrap();
        ious.push(iou(&mask, &truth));
    }
    eprintln!("held-out mask IoU {ious:?}, {last:?}");
    assert!(
        ious.iter().all(|v| *v >= 0.8),
        "held-out mask IoU {ious:?}, {last:?}"
    );
    assert!(last.psnr > 15.0, "{last:?}");
    let mesh = extract_mesh(&trainer.model, 48).unwrap();
    assert!(!mesh.faces.is_empty());
    let (lo, hi) = mesh.bounds().unwrap();
    let extent = hi - lo;
    assert!(
        (extent.x - 2.0 * RADIUS).abs() < 0.08 && (extent.y - 2.0 * RADIUS).abs() < 0.08,
        "{extent:?}"
    );
    let mean_radius: f64 = mesh
        .vertices
        .iter()
        .map(|v| (v - center()).norm())
        .sum::<f64>()
        / mesh.vertices.len() as f64;
    assert!(
        (mean_radius - RADIUS).abs() < 0.03,
        "mean radius {mean_radius}"
    );
    assert!(
        mesh.colors
            .as_ref()
            .is_some_and(|c| c.len() == mesh.vertices.len())
    );
    // The SDF's normals on the trained ball point away from its centre (inward or random
    // ones are 180 or about 60 degrees off on average), unit length.
    let normals = mesh.normals.as_ref().expect("normals");
    assert_eq!(normals.len(), mesh.vertices.len());
    let off_radial = |n: &Vector3<f64>, v: &Vector3<f64>| {
        n.dot(&(v - center()).normalize())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    };
    let mean_angle = mesh
        .vertices
        .iter()
        .zip(normals)
        .map(|(v, n)| {
            assert!((n.norm() - 1.0).abs() < 1e-6);
            off_radial(n, v)
        })
        .sum::<f64>()
        / normals.len() as f64;
    let faceted_angle = mesh
        .vertices
        .iter()
        .zip(&mesh.face_normals_at_vertices())
        .map(|(v, n)| off_radial(n, v))
        .sum::<f64>()
        / normals.len() as f64;
    eprintln!("normals {mean_angle:.1} degrees off radial, the faces' {faceted_angle:.1}");
    assert!(
        mean_angle < 15.0,
        "normals {mean_angle:.1} degrees off radial"
    );
}

#[test]
fn checkpoints_resume_the_step_and_refuse_other_settings() {
    let size = (32, 24);
    let domain = domain();
    let new_trainer = |iterations| {
        Trainer::new(
            images(4, size),
            domain,
            priors(&domain),
            tiny_config(iterations),
            &Device::Cpu,
        )
        .unwrap()
    };
    let mut trainer = new_trainer(20);
    for _ in 0..5 {
        trainer.train_step().unwrap();
    }
    let dir = std::env::temp_dir().join(format!("neus-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("checkpoint.safetensors");
    trainer.save_checkpoint(&path).unwrap();
    let probe = [[0.1f32, 0.2, 0.3], [0.0, 0.0, 0.0]];
    let before = trainer.model.sdf_values(&probe, 16).unwrap();

    let mut resumed = new_trainer(20);
    let resume = resumed.load_checkpoint(&path).unwrap();
    assert_eq!(
        resume,
        Resume {
            step: 5,
            moments_restored: true
        }
    );
    assert_eq!(resumed.step_index(), 5);
    assert_eq!(resumed.model.sdf_values(&probe, 16).unwrap(), before);
    let moments = |t: &Trainer| {
        let mut state: Vec<(String, Vec<f32>)> = t
            .adam
            .state()
            .unwrap()
            .into_iter()
            .map(|(k, v)| {
                (
                    k,
                    v.flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap_or_default(),
                )
            })
            .collect();
        state.sort_by(|a, b| a.0.cmp(&b.0));
        state
    };
    assert_eq!(resumed.adam.steps(), 5);
    assert_eq!(moments(&resumed), moments(&trainer));
    assert!(
        moments(&resumed)
            .iter()
            .any(|(_, v)| v.iter().any(|x| *x != 0.0))
    );

    let [optimizer, _, _] = Trainer::checkpoint_files(&path);
    std::fs::remove_file(&optimizer).unwrap();
    let mut fresh = new_trainer(20);
    assert_eq!(
        fresh.load_checkpoint(&path).unwrap(),
        Resume {
            step: 5,
            moments_restored: false
        }
    );
    assert_eq!(fresh.adam.steps(), 0);

    let mut other = new_trainer(30);
    assert!(matches!(
        other.load_checkpoint(&path),
        Err(NeusError::Checkpoint {
            source: CheckpointError::OtherSettings,
            ..
        })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_empty_field_and_bad_inputs_are_reported() {
    let size = (32, 24);
    let domain = domain();
    let mut config = tiny_config(1);
    config.field.init_radius = -5.0;
    let trainer = Trainer::new(
        images(2, size),
        domain,
        Priors::default(),
        config,
        &Device::Cpu,
    )
    .unwrap();
    assert!(matches!(
        trainer.check_surface(),
        Err(NeusError::Diverged(_))
    ));
    assert!(matches!(
        Trainer::new(
            Vec::new(),
            domain,
            Priors::default(),
            tiny_config(1),
            &Device::Cpu
        ),
        Err(NeusError::NoViews)
    ));
    let mut bad = images(1, size);
    bad[0].rgb.pop();
    assert!(matches!(
        Trainer::new(bad, domain, Priors::default(), tiny_config(1), &Device::Cpu),
        Err(NeusError::BadImage(_))
    ));
    let far = Domain::from_bounds(
        Vector3::new(50.0, 50.0, 50.0),
        Vector3::new(51.0, 51.0, 51.0),
    );
    assert!(matches!(
        Trainer::new(
            images(2, size),
            far,
            Priors::default(),
            tiny_config(1),
            &Device::Cpu
        ),
        Err(NeusError::RegionNotSeen)
    ));
}

#[test]
fn a_capped_inverse_deviation_follows_its_ramp_and_is_free_after_it() {
    let size = (32, 24);
    let domain = domain();
    let config = TrainConfig {
        inv_s_cap_start: 5.0,
        inv_s_cap_end: 10.0,
        inv_s_cap_ramp: 0.5,
        ..tiny_config(20)
    };
    let mut trainer = Trainer::new(
        images(2, size),
        domain,
        priors(&domain),
        config,
        &Device::Cpu,
    )
    .unwrap();
    // The variance starts at 0.3, so inv_s = e³ ≈ 20.1, over the whole ramp's cap; capped,
    // it learns nothing, so the first free step starts from e³ and moves it by one small step.
    let free = 3f32.exp();
    for step in 0..11 {
        let stats = trainer.train_step().unwrap();
        let (expected, tolerance) = if step < 10 {
            (5.0 * 2f32.powf(step as f32 / 10.0), 1e-3)
        } else {
            (free, 2e-2)
        };
        assert!(
            (stats.inv_s - expected).abs() < tolerance * expected,
            "step {step}: inv_s {} against {expected}",
            stats.inv_s
        );
    }
}

#[test]
fn a_line_of_sight_through_the_object_is_carved_and_one_beside_it_costs_nothing() {
    let size = (32, 24);
    let domain = domain();
    let segment = |offset: f64| {
        let side = Vector3::new(0.0, offset, 0.0);
        FreeSegment {
            from: domain.to_normalized(&(center() + side - Vector3::x() * RADIUS)),
            to: domain.to_normalized(&(center() + side + Vector3::x() * RADIUS)),
        }
    };
    let trainer_with = |segments: Vec<FreeSegment>| {
        let mut priors = priors(&domain);
        priors.free_space = segments;
        let config = TrainConfig {
            free_space_weight: 1.0,
            free_space_margin: 0.01,
            ..tiny_config(40)
        };
        Trainer::new(images(2, size), domain, priors, config, &Device::Cpu).unwrap()
    };
    let mut beside = trainer_with(vec![segment(3.0 * RADIUS)]);
    assert_eq!(beside.train_step().unwrap().free_space, 0.0);

    let mut through = trainer_with(vec![segment(0.0)]);
    let first = through.train_step().unwrap().free_space;
    assert!(first > 0.0, "the initial surface holds the ball's centre");
    let mut last = first;
    for _ in 0..30 {
        last = through.train_step().unwrap().free_space;
    }
    assert!(last < 0.5 * first, "L_free {first} -> {last}");
}

#[test]
fn the_initial_fit_moves_the_surface_onto_the_foreground_points() {
    let size = (32, 24);
    let domain = domain();
    let c = [0.35f32, -0.2, -0.25];
    let radius = 0.2f32;
    let foreground: Vec<PointPrior> = (0..300)
        .map(|i| {
            // A Fibonacci sphere around `c`.
            let t = (i as f32 + 0.5) / 300.0;
            let z = 1.0 - 2.0 * t;
            let phi = i as f32 * 2.399_963;
            let r = (1.0 - z * z).sqrt();
            PointPrior {
                position: [
                    c[0] + radius * r * phi.cos(),
                    c[1] + radius * r * phi.sin(),
                    c[2] + radius * z,
                ],
                threshold: 0.03,
            }
        })
        .collect();
    let priors = Priors {
        foreground: foreground.clone(),
        ..Priors::default()
    };
    let sdf_after_one_step = |fit_steps: usize| {
        let config = TrainConfig {
            init_fit_steps: fit_steps,
            ..tiny_config(10)
        };
        let mut trainer = Trainer::new(
            images(4, size),
            domain,
            priors.clone(),
            config,
            &Device::Cpu,
        )
        .unwrap();
        trainer.train_step().unwrap();
        let probes: Vec<[f32; 3]> = [c, [0.0, 0.0, 0.0]]
            .into_iter()
            .chain(foreground.iter().step_by(10).map(|p| p.position))
            .collect();
        trainer.model.sdf_values(&probes, 1024).unwrap()
    };
    let sphere = sdf_after_one_step(0);
    assert!(
        sphere[1] < 0.0,
        "the region's middle starts inside: {}",
        sphere[1]
    );
    let fitted = sdf_after_one_step(300);
    assert!(
        fitted[0] < -0.1,
        "the balls' middle is inside: {}",
        fitted[0]
    );
    assert!(
        fitted[1] > 0.05,
        "the region's middle is outside: {}",
        fitted[1]
    );
    let on_points = fitted[2..].iter().map(|s| s.abs()).sum::<f32>() / (fitted.len() - 2) as f32;
    assert!(on_points < 0.06, "mean |sdf| {on_points} at the points");
}

#[test]
fn the_box_fit_starts_the_whole_box_inside_and_nothing_outside_it() {
    let object_box = autorecon_geometry::OrientedBox {
        center: Vector3::new(0.1, 0.0, -0.2),
        rotation: autorecon_geometry::rotation::rotation_z(0.4),
        half_extents: Vector3::new(0.7, 0.5, 0.6),
    };
    let at = |x: f64, y: f64, z: f64| {
        let p = object_box.center + object_box.rotation * Vector3::new(x, y, z);
        [p.x as f32, p.y as f32, p.z as f32]
    };
    // A leg at a bottom corner, the box's middle, a point beyond a side face, and points on
    // three faces.
    let probes = [
        at(0.6, 0.4, -0.5),
        at(0.0, 0.0, 0.0),
        at(0.95, 0.0, 0.0),
        at(0.7, 0.1, 0.2),
        at(-0.2, 0.5, -0.3),
        at(0.3, -0.1, 0.6),
    ];
    let sdf_after_one_step = |fit_steps: usize| {
        let config = TrainConfig {
            init_fit_steps: fit_steps,
            init_surface: InitialSurface::ObjectBox,
            ..tiny_config(10)
        };
        let priors = Priors {
            object_box: Some(object_box),
            ..Priors::default()
        };
        let mut trainer =
            Trainer::new(images(4, (32, 24)), domain(), priors, config, &Device::Cpu).unwrap();
        trainer.train_step().unwrap();
        trainer.model.sdf_values(&probes, 1024).unwrap()
    };
    let sphere = sdf_after_one_step(0);
    assert!(
        sphere[0] > 0.0,
        "the corner starts outside the sphere: {}",
        sphere[0]
    );
    let fitted = sdf_after_one_step(300);
    assert!(fitted[0] < -0.03, "the corner is inside: {}", fitted[0]);
    assert!(fitted[1] < -0.3, "the middle is inside: {}", fitted[1]);
    assert!(
        fitted[2] > 0.15,
        "beyond the face is outside: {}",
        fitted[2]
    );
    let on_faces = fitted[3..].iter().map(|s| s.abs()).sum::<f32>() / 3.0;
    assert!(on_faces < 0.06, "mean |sdf| {on_faces} on the faces");
}

//! Feature map sampling, the colour backend and aggregation onto SfM points.

use std::collections::BTreeMap;
use std::path::Path;

use autorecon_features::{
    ColorBackend, FeatureBackend, FeatureError, FeatureMap, aggregate, grouped_cosine,
};
use autorecon_geometry::Intrinsics;
use autorecon_sfm::model::{Camera, Image, Model, Observation, Point3D, TrackElement, write_model};
use image::{Rgb, RgbImage};

fn ramp_map() -> FeatureMap {
    // 3 x 2 cells, stride 4, one 1-d head: value = gx + 10 gy.
    let data = (0..2)
        .flat_map(|gy| (0..3).map(move |gx| (gx + 10 * gy) as f32))
        .collect();
    FeatureMap {
        grid_width: 3,
        grid_height: 2,
        stride: 4.0,
        heads: 1,
        head_dim: 1,
        data,
        prototype: vec![1.0],
    }
}

#[test]
fn sampling_is_bilinear_between_cell_centres() {
    let m = ramp_map();
    assert_eq!(m.dim(), 1);
    let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
    // Cell centres.
    assert!(close(m.sample(2.0, 2.0)[0], 0.0));
    assert!(close(m.sample(6.0, 2.0)[0], 1.0));
    assert!(close(m.sample(10.0, 6.0)[0], 12.0));
    // Half-way between centres.
    assert!(close(m.sample(4.0, 2.0)[0], 0.5));
    assert!(close(m.sample(4.0, 4.0)[0], 5.5));
    assert!(close(m.sample(7.0, 3.0)[0], 1.25 + 2.5));
    // Clamped beyond the outer centres.
    assert!(close(m.sample(0.0, 0.0)[0], 0.0));
    assert!(close(m.sample(0.5, 0.5)[0], 0.0));
    assert!(close(m.sample(100.0, 100.0)[0], 12.0));
    assert!(close(m.sample(-5.0, 7.0)[0], 10.0));
}

#[test]
fn grouped_cosine_takes_the_best_head() {
    let a = [1.0, 0.0, 0.0, 2.0];
    let b = [0.0, 1.0, 0.0, 3.0];
    assert!((grouped_cosine(&a, &b, 2) - 1.0).abs() < 1e-6);
    assert!(grouped_cosine(&a, &b, 1) < 0.9);
    let neg: Vec<f32> = a.iter().map(|x| -x).collect();
    assert!((grouped_cosine(&a, &neg, 2) + 1.0).abs() < 1e-6);
}

#[test]
fn backend_errors_show_their_message() {
    let e = FeatureError::Backend("dinov2: tensor computation failed: out of memory".into());
    assert_eq!(
        e.to_string(),
        "dinov2: tensor computation failed: out of memory"
    );
}

/// Left half red with a stripe texture, right half flat green.
fn split_image(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        if x < w / 2 {
            let s = ((x * 7 + y * 3) % 5) as u8 * 20;
            Rgb([170 + s / 2, 20 + s / 3, 25])
        } else {
            Rgb([40, 150, 50])
        }
    })
}

#[test]
fn color_backend_separates_the_halves() {
    let backend = ColorBackend;
    let img = split_image(128, 64);
    let map = backend.extract(&img).unwrap();
    assert_eq!((map.grid_width, map.grid_height), (32, 16));
    assert_eq!(map.dim(), backend.heads() * backend.head_dim());
    assert_eq!(map.data.len(), 32 * 16 * map.dim());
    assert!(map.data.iter().all(|v| v.is_finite()));
    let heads = map.heads;
    let red: Vec<Vec<f32>> = (0..5)
        .flat_map(|i| (0..3).map(move |j| (6.0 + 10.0 * i as f64, 10.0 + 20.0 * j as f64)))
        .map(|(u, v)| map.sample(u, v))
        .collect();
    let green: Vec<Vec<f32>> = (0..5)
        .flat_map(|i| (0..3).map(move |j| (82.0 + 10.0 * i as f64, 10.0 + 20.0 * j as f64)))
        .map(|(u, v)| map.sample(u, v))
        .collect();
    let mut within = f32::INFINITY;
    for set in [&red, &green] {
        for a in set.iter() {
            for b in set.iter() {
                within = within.min(grouped_cosine(a, b, heads));
            }
        }
    }
    let mut across = f32::NEG_INFINITY;
    for a in &red {
        for b in &green {
            across = across.max(grouped_cosine(a, b, heads));
        }
    }
    assert!(
        within > across + 0.2,
        "within-half similarity {within} should exceed across-half {across}"
    );
    // The prototype is unit length per head.
    for h in map.prototype.chunks_exact(map.head_dim) {
        let n: f32 = h.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4);
    }
}

fn write_fake_sfm(dir: &Path) {
    let (w, h) = (48u32, 32u32);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let k = Intrinsics {
        width: w,
        height: h,
        fx: 40.0,
        fy: 40.0,
        cx: 24.0,
        cy: 16.0,
    };
    let mut model = Model::default();
    model.cameras.insert(1, Camera::pinhole(1, &k));
    // Point 1 in the red half of both images, point 2 in the green half of image 2 only,
    // point 3 never observed.
    let obs = |x: f64, y: f64, id: u64| Observation {
        xy: [x, y],
        point3d_id: Some(id),
    };
    for id in 1..=2u32 {
        let name = format!("{:03}.png", id - 1);
        split_image(w, h)
            .save(dir.join("images").join(&name))
            .unwrap();
        let mut points2d = vec![
            obs(6.5, 10.5, 1),
            Observation {
                xy: [30.0, 3.0],
                point3d_id: None,
            },
        ];
        if id == 2 {
            points2d.push(obs(40.5, 20.5, 2));
        }
        model.images.insert(
            id,
            Image {
                id,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, 0.0, 0.0],
                camera_id: 1,
                name,
                points2d,
            },
        );
    }
    let track = |elems: &[(u32, u32)]| {
        elems
            .iter()
            .map(|&(image_id, point2d_idx)| TrackElement {
                image_id,
                point2d_idx,
            })
            .collect::<Vec<_>>()
    };
    let mut points = BTreeMap::new();
    for (id, t) in [
        (1u64, track(&[(1, 0), (2, 0)])),
        (2, track(&[(2, 2)])),
        (3, track(&[])),
    ] {
        points.insert(
            id,
            Point3D {
                id,
                xyz: [0.0, 0.0, 1.0],
                color: [128, 128, 128],
                error: 0.5,
                track: t,
            },
        );
    }
    model.points = points;
    write_model(&dir.join("sparse"), &model).unwrap();
}

#[test]
fn aggregation_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    write_fake_sfm(tmp.path());
    let backend = ColorBackend;
    let mut calls = Vec::new();
    let pf = aggregate(tmp.path(), &backend, &mut |done, total| {
        calls.push((done, total))
    })
    .unwrap();
    assert_eq!(calls, vec![(0, 2), (1, 2), (2, 2)]);
    assert_eq!(pf.point_ids, vec![1, 2, 3]);
    assert_eq!(pf.observations, vec![2, 1, 0]);
    assert_eq!(pf.data.len(), 3 * pf.dim());
    assert!(pf.get(3).unwrap().iter().all(|v| *v == 0.0));

    let red = backend
        .extract(&RgbImage::from_pixel(32, 32, Rgb([180, 25, 25])))
        .unwrap();
    let green = backend
        .extract(&RgbImage::from_pixel(32, 32, Rgb([40, 150, 50])))
        .unwrap();
    let heads = pf.heads;
    let p1 = pf.get(1).unwrap();
    let p2 = pf.get(2).unwrap();
    assert!(
        grouped_cosine(p1, &red.prototype, heads) > grouped_cosine(p1, &green.prototype, heads)
    );
    assert!(
        grouped_cosine(p2, &green.prototype, heads) > grouped_cosine(p2, &red.prototype, heads)
    );
    assert!(grouped_cosine(p1, p2, heads) < 0.8);
    for h in p1.chunks_exact(pf.head_dim) {
        let n: f32 = h.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4);
    }
    assert_eq!(pf.prototype.len(), pf.dim());
}

#[test]
fn aggregation_reports_a_missing_image() {
    let tmp = tempfile::tempdir().unwrap();
    write_fake_sfm(tmp.path());
    std::fs::remove_file(tmp.path().join("images/001.png")).unwrap();
    let err = aggregate(tmp.path(), &ColorBackend, &mut |_, _| {}).unwrap_err();
    assert!(err.to_string().contains("001.png"), "{err}");
}

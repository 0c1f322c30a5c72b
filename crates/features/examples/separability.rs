//! How well the point features separate an object from its surroundings, printed: the mean
//! grouped cosine within and across the two sets and the AUC of a centroid score, with the
//! sets taken from a scene's ground-truth masks at each point's observations.
//!
//! `cargo run --release -p autorecon-features --example separability -- SFM_DIR SCENE_DIR`,
//! where SFM_DIR is an `autorecon sfm` folder of the scene's frames and SCENE_DIR a scene
//! with masks (`shared/data/FORMAT.md`, or `autorecon synth`).

use std::path::PathBuf;
use std::time::Instant;

use autorecon_features::{ColorBackend, aggregate, grouped_cosine};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [sfm, scene] = args.as_slice() else {
        eprintln!("usage: separability SFM_DIR SCENE_DIR");
        std::process::exit(2);
    };
    let (sfm, scene) = (PathBuf::from(sfm), PathBuf::from(scene));
    let sfm = sfm.as_path();
    if !sfm.join("sparse").is_dir() || !scene.join("masks").is_dir() {
        eprintln!(
            "separability: {} needs a sparse/ model and {} a masks/ folder",
            sfm.display(),
            scene.display()
        );
        std::process::exit(2);
    }
    let t = Instant::now();
    let pf = aggregate(sfm, &ColorBackend, &mut |_, _| {}).unwrap();
    println!(
        "aggregate: {} points, {:.2} s",
        pf.len(),
        t.elapsed().as_secs_f64()
    );

    // Label each point by the ground-truth masks at its observations (majority vote).
    let model = autorecon_sfm::model::read_model(&sfm.join("sparse")).unwrap();
    let mut votes = vec![(0u32, 0u32); pf.len()];
    for image in model.images.values() {
        let Ok(mask) = image::open(scene.join("masks").join(&image.name)) else {
            continue;
        };
        let mask = mask.to_luma8();
        for obs in &image.points2d {
            let Some(i) = obs
                .point3d_id
                .and_then(|id| pf.point_ids.binary_search(&id).ok())
            else {
                continue;
            };
            let x = (obs.xy[0].floor() as u32).min(mask.width() - 1);
            let y = (obs.xy[1].floor() as u32).min(mask.height() - 1);
            if mask.get_pixel(x, y).0[0] > 127 {
                votes[i].0 += 1;
            } else {
                votes[i].1 += 1;
            }
        }
    }
    let fg: Vec<usize> = (0..pf.len()).filter(|&i| votes[i].0 > votes[i].1).collect();
    let bg: Vec<usize> = (0..pf.len())
        .filter(|&i| votes[i].0 <= votes[i].1 && votes[i].1 > 0)
        .collect();
    let heads = pf.heads;
    let mean_sim = |a: &[usize], b: &[usize]| {
        let step_a = (a.len() / 300).max(1);
        let step_b = (b.len() / 300).max(1);
        let (mut s, mut n) = (0.0f64, 0usize);
        for &i in a.iter().step_by(step_a) {
            for &j in b.iter().step_by(step_b) {
                if i != j {
                    s += f64::from(grouped_cosine(pf.row(i), pf.row(j), heads));
                    n += 1;
                }
            }
        }
        s / n.max(1) as f64
    };
    println!(
        "fg {} / bg {} points; mean grouped cosine fg-fg {:.3}, fg-bg {:.3}, bg-bg {:.3}",
        fg.len(),
        bg.len(),
        mean_sim(&fg, &fg),
        mean_sim(&fg, &bg),
        mean_sim(&bg, &bg)
    );

    // AUC of "closer to the foreground mean than to the background mean".
    let centroid = |set: &[usize]| {
        let mut c = vec![0.0f32; pf.dim()];
        for &i in set {
            c.iter_mut().zip(pf.row(i)).for_each(|(a, b)| *a += b);
        }
        c
    };
    let (cf, cb) = (centroid(&fg), centroid(&bg));
    let score =
        |i: usize| grouped_cosine(pf.row(i), &cf, heads) - grouped_cosine(pf.row(i), &cb, heads);
    let sf: Vec<f32> = fg.iter().map(|&i| score(i)).collect();
    let sb: Vec<f32> = bg.iter().map(|&i| score(i)).collect();
    let mut wins = 0.0f64;
    for a in &sf {
        for b in &sb {
            wins += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    println!(
        "centroid-score auc {:.3}",
        wins / (sf.len() * sb.len()).max(1) as f64
    );
}

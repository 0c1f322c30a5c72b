//! Coarse decomposition (paper §4.1, DESIGN §4–5): point filtering, NCut on the neural
//! point cloud, choosing the object side, post-processing (largest cluster, outliers,
//! ground plane, tight upright box, NeuS region) and the object frame.
//!
//! Pure functions on values: no I/O, network or async.

mod filter;
mod ncut;
mod post;
mod single_view;
mod transformer;

pub use filter::{FilterParams, filter_points, filter_points_with};
pub use ncut::{NcutParams, NcutResult, grouped_cosine, ncut};
pub use post::{
    Decomposition, PostParams, choose_foreground, look_at_point, mean_camera_up, object_frame,
    postprocess, postprocess_with, refit_box,
};

pub use single_view::{SingleViewParams, segment_frame};
pub use transformer::{camera_normalized_positions, training_targets};

use autorecon_geometry::{PointIndex, Pose, Vector3};
pub use autorecon_segmenter::Segmenter;
use serde::{Deserialize, Serialize};

/// Why a decomposition failed.
#[derive(Debug, thiserror::Error)]
pub enum DecomposeError {
    /// No object could be separated (job code `no_object_found`).
    #[error("no object found: {0}")]
    NoObject(String),
    /// No ground plane, and no camera up to fall back on.
    #[error("no ground plane found and no camera up direction to fall back on")]
    NoPlane,
    /// Inconsistent inputs.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The segmentation transformer failed to run.
    #[error("segmentation transformer: {0}")]
    Transformer(#[from] autorecon_segmenter::SegmenterError),
}

/// How the filtered cloud is split into object and rest.
#[derive(Debug, Clone, Copy)]
pub enum Method<'a> {
    /// Normalized Cut on the grouped-cosine graph, the side the cameras look at.
    Ncut,
    /// The segmentation transformer: foreground where its probability exceeds 0.5.
    Transformer(&'a Segmenter),
}

impl Method<'_> {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Ncut => "ncut",
            Method::Transformer(_) => "transformer",
        }
    }
}

/// Label of a point in [`decompose_points`]' output.
pub const LABEL_FILTERED: u8 = 0;
pub const LABEL_BACKGROUND: u8 = 1;
pub const LABEL_FOREGROUND: u8 = 2;

/// Settings of [`decompose_points`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DecomposeParams {
    pub filter: FilterParams,
    pub ncut: NcutParams,
    pub post: PostParams,
    /// Seed of NCut's subsample and Lanczos start.
    pub seed: u64,
    /// Whether (when > 0) the chosen side is cut once more when the background leaves no
    /// supported ground plane ([`Decomposition::ground_supported`]) (1).
    pub max_recuts: usize,
}

impl Default for DecomposeParams {
    fn default() -> Self {
        Self {
            filter: FilterParams::default(),
            ncut: NcutParams::default(),
            post: PostParams::default(),
            seed: 0,
            max_recuts: 1,
        }
    }
}

/// Filtering, NCut, choosing the object side and post-processing, chained. Returns a label
/// per input point ([`LABEL_FILTERED`], [`LABEL_BACKGROUND`], [`LABEL_FOREGROUND`]) and the
/// decomposition, whose `foreground` is indexed by input point (filtered points false).
#[allow(clippy::too_many_arguments)]
pub fn decompose_points(
    xyz: &[Vector3<f64>],
    track_len: &[u32],
    reproj_err: &[f64],
    features: &[f32],
    heads: usize,
    head_dim: usize,
    prototype: &[f32],
    cameras: &[Pose],
    method: Method<'_>,
    params: &DecomposeParams,
) -> Result<(Vec<u8>, Decomposition), DecomposeError> {
    let n = xyz.len();
    let dim = heads * head_dim;
    if track_len.len() != n || reproj_err.len() != n {
        return Err(DecomposeError::InvalidInput(format!(
            "{n} points but {} track lengths and {} reprojection errors",
            track_len.len(),
            reproj_err.len()
        )));
    }
    if dim == 0 || features.len() != n * dim {
        return Err(DecomposeError::InvalidInput(format!(
            "{} feature values for {n} points of {heads} × {head_dim}",
            features.len()
        )));
    }
    let keep = filter_points_with(xyz, track_len, reproj_err, &params.filter);
    let kept: Vec<usize> = (0..n).filter(|&i| keep[i]).collect();
    let min = params.post.min_object_points.max(4);
    if kept.len() < 2 * min {
        return Err(DecomposeError::NoObject(format!(
            "only {} of {n} points left after filtering (need at least {})",
            kept.len(),
            2 * min
        )));
    }
    let pts: Vec<Vector3<f64>> = kept.iter().map(|&i| xyz[i]).collect();
    let feats: Vec<f32> = kept
        .iter()
        .flat_map(|&i| features[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let mut transformer_foreground = None;
    let mut unsupported_segmentation = None;
    if let Method::Transformer(model) = method {
        if prototype.len() != dim {
            return Err(DecomposeError::InvalidInput(format!(
                "prototype has {} values, features {dim}",
                prototype.len()
            )));
        }
        let positions = camera_normalized_positions(&pts, cameras);
        let probability = model.predict(&feats, &positions, prototype)?;
        let fg = autorecon_segmenter::foreground_labels(&probability);
        transformer_foreground = Some(fg.iter().filter(|&&f| f).count());
        // A segmentation that leaves no supported ground plane in the background (or too little
        // object) is not trusted: NCut decides instead, and the result says so.
        match postprocess_with(&pts, &fg, cameras, &params.post) {
            Ok(mut d) if d.ground_supported() && !d.is_flat() => {
                d.method = "transformer";
                d.transformer_foreground = transformer_foreground;
                return Ok(expand_labels(n, &kept, d));
            }
            Ok(d) if !d.is_flat() => unsupported_segmentation = Some(d),
            _ => {}
        }
    }
    let cut = ncut(&pts, &feats, heads, head_dim, &params.ncut, params.seed);
    let object_side = choose_foreground(&pts, &cut.labels, cameras);
    let fg: Vec<bool> = cut.labels.iter().map(|&l| l == object_side).collect();
    let mut d = postprocess_with(&pts, &fg, cameras, &params.post)?;
    let mut eigenvalue = cut.eigenvalue;
    // No supported ground plane among the background usually means the cut split clutter
    // from "object and ground": cut the chosen side again, keeping the result only if it
    // then leaves a plane with more inliers in the background.
    'recut: {
        if params.max_recuts == 0 || d.ground_supported() {
            break 'recut;
        }
        let sub: Vec<usize> = (0..pts.len()).filter(|&j| fg[j]).collect();
        if sub.len() < 4 * min {
            break 'recut;
        }
        let sub_pts: Vec<Vector3<f64>> = sub.iter().map(|&j| pts[j]).collect();
        let sub_feats: Vec<f32> = sub
            .iter()
            .flat_map(|&j| feats[j * dim..(j + 1) * dim].iter().copied())
            .collect();
        let seed = params.seed.wrapping_add(1);
        let recut = ncut(&sub_pts, &sub_feats, heads, head_dim, &params.ncut, seed);
        let side = choose_foreground(&sub_pts, &recut.labels, cameras);
        let mut fg2 = vec![false; pts.len()];
        for (k, &j) in sub.iter().enumerate() {
            fg2[j] = recut.labels[k] == side;
        }
        match postprocess_with(&pts, &fg2, cameras, &params.post) {
            Ok(d2) if !d2.ground_fallback && d2.ground_inliers > d.ground_inliers => {
                d = d2;
                eigenvalue = recut.eigenvalue;
                break 'recut;
            }
            _ => {}
        }
    }
    d.ncut_eigenvalue = Some(eigenvalue);
    d.transformer_foreground = transformer_foreground;
    d.method = if transformer_foreground.is_some() {
        "ncut (the transformer's segmentation left no supported ground plane)"
    } else {
        "ncut"
    };
    // The object stands on the ground: a cut whose object is a flat patch lying on it took
    // a piece of the ground. The other side of the cut, or the segmentation that left too
    // little ground, is then the better answer, when it is not flat itself.
    if d.is_flat() {
        let other: Vec<bool> = cut.labels.iter().map(|&l| l != object_side).collect();
        match (
            unsupported_segmentation,
            postprocess_with(&pts, &other, cameras, &params.post),
        ) {
            (Some(mut t), _) => {
                t.method = "transformer (the cut's object was a flat patch of the ground)";
                t.transformer_foreground = transformer_foreground;
                if t.ground_fallback {
                    stand_on_patch(&mut t, &pts, &d.foreground, cameras, &params.post);
                }
                d = t;
            }
            (None, Ok(mut o)) if !o.is_flat() => {
                o.ncut_eigenvalue = Some(cut.eigenvalue);
                o.method = "ncut (the other side: the chosen one was a flat patch of the ground)";
                d = o;
            }
            _ => {}
        }
    }
    Ok(expand_labels(n, &kept, d))
}

/// `d`, which found no ground plane of its own, stands on the flat patch of the ground that
/// `patch` marks among `pts`: the plane through the patch (facing the cameras, within 30° of
/// the object's up, under the object by at most twice its height) becomes its ground, and its
/// box reaches down to it, so that thin parts under the object (legs, a stem) lie in the
/// region.
fn stand_on_patch(
    d: &mut Decomposition,
    pts: &[Vector3<f64>],
    patch: &[bool],
    cameras: &[Pose],
    params: &PostParams,
) {
    let on_patch: Vec<Vector3<f64>> = pts
        .iter()
        .zip(patch)
        .filter(|(_, on)| **on)
        .map(|(p, _)| *p)
        .collect();
    let Some(plane) = autorecon_geometry::fit_least_squares(&on_patch) else {
        return;
    };
    let eyes = cameras.iter().map(Pose::center).sum::<Vector3<f64>>() / cameras.len().max(1) as f64;
    let plane = plane.oriented_towards(&eyes);
    let up = d.ground.normal.normalize();
    let height = 2.0 * d.tight_box.half_extents.z;
    let gap = plane.distance(&d.tight_box.center) - height / 2.0;
    if plane.normal.normalize().dot(&up) < 30f64.to_radians().cos()
        || gap < -height / 2.0
        || gap > 2.0 * height
    {
        return;
    }
    d.tight_box = autorecon_geometry::snap_to_plane(&d.tight_box, &plane);
    d.region = d.tight_box.scaled(params.region_scale);
    d.ground = plane;
    d.ground_fallback = false;
    d.ground_inliers = on_patch.len();
}

/// Which input points are the object's: the foreground, and every other point (background or
/// filtered) above the ground inside the region (the enlarged box) whose feature is closer, by grouped cosine, to the
/// foreground's mean feature than to the mean of the background around the box. Inside the
/// box geometry alone cannot tell the object's base from the ground it stands on, nor a noisy
/// object point from the ground seen between its legs; the features can.
pub fn object_points(
    xyz: &[Vector3<f64>],
    features: &[f32],
    heads: usize,
    head_dim: usize,
    labels: &[u8],
    d: &Decomposition,
) -> Vec<bool> {
    let dim = heads * head_dim;
    let row = |i: usize| &features[i * dim..(i + 1) * dim];
    let near = d.tight_box.scaled(3.0);
    let mut fg_mean = vec![0.0f32; dim];
    let mut bg_mean = vec![0.0f32; dim];
    for (i, p) in xyz.iter().enumerate() {
        if d.foreground[i] {
            fg_mean.iter_mut().zip(row(i)).for_each(|(m, v)| *m += v);
        } else if labels[i] == LABEL_BACKGROUND && !d.region.contains(p) && near.contains(p) {
            bg_mean.iter_mut().zip(row(i)).for_each(|(m, v)| *m += v);
        }
    }
    let informative = |m: &[f32]| m.iter().any(|v| *v != 0.0);
    let decide = informative(&fg_mean) && informative(&bg_mean);
    (0..xyz.len())
        .map(|i| {
            if d.foreground[i] {
                return true;
            }
            if !decide || !above_ground_in_region(d, &xyz[i]) {
                return false;
            }
            let f = row(i);
            grouped_cosine(f, &fg_mean, heads) > grouped_cosine(f, &bg_mean, heads)
        })
        .collect()
}

fn above_ground_in_region(d: &Decomposition, p: &Vector3<f64>) -> bool {
    d.region.contains(p) && d.ground.distance(p) > 0.0
}

/// The object's points ([`object_points`]) and the other points above the ground inside the
/// region that lie among them ([`with_neighbours`]). The box is fitted before these join:
/// they are the object's surface by position alone, so they label the object without
/// stretching its box.
pub fn join_adjacent(xyz: &[Vector3<f64>], object: Vec<bool>, d: &Decomposition) -> Vec<bool> {
    with_neighbours(xyz, object, |p| above_ground_in_region(d, p))
}

/// How far, in the object cloud's median nearest-neighbour spacing, a point may lie from the
/// object's points to join them.
const ADJACENT_SPACINGS: f64 = 2.0;

/// `object` and the `candidate` points within [`ADJACENT_SPACINGS`] median spacings of one of
/// its points (one pass, so the object does not creep along a cloud that touches it): SfM
/// points on the object's surface that the filter or the segmentation left out lie among the
/// object's own points; points an object point's spacing away from the surface lie apart.
fn with_neighbours(
    xyz: &[Vector3<f64>],
    mut object: Vec<bool>,
    candidate: impl Fn(&Vector3<f64>) -> bool,
) -> Vec<bool> {
    let members: Vec<Vector3<f64>> = xyz
        .iter()
        .zip(&object)
        .filter(|(_, o)| **o)
        .map(|(p, _)| *p)
        .collect();
    if members.len() < 2 {
        return object;
    }
    let index = PointIndex::new(&members);
    let mut spacing: Vec<f64> = members
        .iter()
        .map(|p| index.k_nearest(p, 2).get(1).map_or(f64::INFINITY, |n| n.1))
        .collect();
    let mid = spacing.len() / 2;
    let spacing = *spacing.select_nth_unstable_by(mid, f64::total_cmp).1;
    if !spacing.is_finite() || spacing <= 0.0 {
        return object;
    }
    let reach = ADJACENT_SPACINGS * spacing;
    let joins: Vec<usize> = (0..xyz.len())
        .filter(|&i| !object[i] && candidate(&xyz[i]) && index.nearest(&xyz[i]).1 < reach)
        .collect();
    for i in joins {
        object[i] = true;
    }
    object
}

/// Labels of all `n` input points from a decomposition of the `kept` ones; `d.foreground`
/// is re-indexed by input point.
fn expand_labels(n: usize, kept: &[usize], mut d: Decomposition) -> (Vec<u8>, Decomposition) {
    let mut labels = vec![LABEL_FILTERED; n];
    let mut foreground = vec![false; n];
    for (j, &i) in kept.iter().enumerate() {
        if d.foreground[j] {
            labels[i] = LABEL_FOREGROUND;
            foreground[i] = true;
        } else {
            labels[i] = LABEL_BACKGROUND;
        }
    }
    d.foreground = foreground;
    (labels, d)
}

#[cfg(test)]
pub(crate) mod test_scene {
    //! A synthetic object-centric scene: ground disk z = 0 (feature A), a yawed box on it
    //! (feature B, surface points), two clutter blobs far out (feature A-ish), cameras
    //! orbiting and looking at the box centre.
    use autorecon_geometry::{Matrix3, OrientedBox, Pose, Vector3};
    use rand::{Rng, SeedableRng, rngs::StdRng};

    pub struct Scene {
        pub xyz: Vec<Vector3<f64>>,
        pub features: Vec<f32>,
        pub heads: usize,
        pub head_dim: usize,
        pub is_object: Vec<bool>,
        pub truth: OrientedBox,
        pub cameras: Vec<Pose>,
    }

    fn gauss(rng: &mut StdRng) -> f64 {
        let u: f64 = rng.random::<f64>().max(1e-12);
        let v: f64 = rng.random();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    impl Scene {
        pub fn new(n: usize, seed: u64) -> Self {
            let (heads, head_dim) = (4, 16);
            let dim = heads * head_dim;
            let mut rng = StdRng::seed_from_u64(seed);
            let proto = |rng: &mut StdRng| -> Vec<f64> { (0..dim).map(|_| gauss(rng)).collect() };
            let a = proto(&mut rng);
            let b = proto(&mut rng);
            let c = proto(&mut rng);
            let yaw: f64 = 0.3;
            let rot = Matrix3::new(
                yaw.cos(),
                -yaw.sin(),
                0.0,
                yaw.sin(),
                yaw.cos(),
                0.0,
                0.0,
                0.0,
                1.0,
            );
            let truth = OrientedBox {
                center: Vector3::new(0.0, 0.0, 0.4),
                rotation: rot,
                half_extents: Vector3::new(0.5, 0.3, 0.4),
            };
            let mut xyz = Vec::with_capacity(n);
            let mut features = Vec::with_capacity(n * dim);
            let mut is_object = Vec::with_capacity(n);
            let mut push = |rng: &mut StdRng, p: Vector3<f64>, f: &[f64], obj: bool| {
                xyz.push(p);
                for h in 0..heads {
                    let v: Vec<f64> = (0..head_dim)
                        .map(|k| f[h * head_dim + k] / 4.0 + 0.15 * gauss(rng))
                        .collect();
                    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                    features.extend(v.iter().map(|x| (x / norm) as f32));
                }
                is_object.push(obj);
            };
            let n_obj = n * 2 / 5;
            let n_clutter = n / 10;
            for _ in 0..n_obj {
                // Uniform on the five visible faces (no bottom), weighted by area.
                let h = truth.half_extents;
                let areas = [h.y * h.z, h.y * h.z, h.x * h.z, h.x * h.z, h.x * h.y];
                let total: f64 = areas.iter().sum();
                let mut r = rng.random::<f64>() * total;
                let mut face = 4;
                for (k, ar) in areas.iter().enumerate() {
                    if r < *ar {
                        face = k;
                        break;
                    }
                    r -= ar;
                }
                let (s, t) = (
                    rng.random::<f64>() * 2.0 - 1.0,
                    rng.random::<f64>() * 2.0 - 1.0,
                );
                let local = match face {
                    0 => Vector3::new(1.0, s, t),
                    1 => Vector3::new(-1.0, s, t),
                    2 => Vector3::new(s, 1.0, t),
                    3 => Vector3::new(s, -1.0, t),
                    _ => Vector3::new(s, t, 1.0),
                };
                let noise = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 0.005;
                let p = truth.center + rot * local.component_mul(&h) + noise;
                push(&mut rng, p, &b, true);
            }
            let blobs = [Vector3::new(2.2, 1.4, 0.2), Vector3::new(-1.8, -2.0, 0.15)];
            for k in 0..n_clutter {
                let centre = blobs[k % 2];
                let p = centre
                    + Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng).abs()) * 0.12;
                let f: Vec<f64> = a.iter().zip(&c).map(|(x, y)| 0.8 * x + 0.6 * y).collect();
                push(&mut rng, p, &f, false);
            }
            let mut ground = 0;
            while ground < n - n_obj - n_clutter {
                let r = 3.0 * rng.random::<f64>().sqrt();
                let th = rng.random::<f64>() * std::f64::consts::TAU;
                let p = Vector3::new(r * th.cos(), r * th.sin(), 0.005 * gauss(&mut rng));
                if truth.contains(&(p + Vector3::z() * 0.01)) {
                    continue; // under the object: not visible
                }
                push(&mut rng, p, &a, false);
                ground += 1;
            }
            let cameras = (0..24)
                .map(|k| {
                    let th = k as f64 / 24.0 * std::f64::consts::TAU;
                    let eye = Vector3::new(4.0 * th.cos(), 4.0 * th.sin(), 2.0);
                    Pose::look_at(&eye, &truth.center, &Vector3::z())
                })
                .collect();
            Scene {
                xyz,
                features,
                heads,
                head_dim,
                is_object,
                truth,
                cameras,
            }
        }

        pub fn feature(&self, i: usize) -> &[f32] {
            let d = self.heads * self.head_dim;
            &self.features[i * d..(i + 1) * d]
        }
    }

    /// IoU of two masks.
    pub fn iou(a: &[bool], b: &[bool]) -> f64 {
        let inter = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
        let union = a.iter().zip(b).filter(|(x, y)| **x || **y).count();
        if union == 0 {
            1.0
        } else {
            inter as f64 / union as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scene::{Scene, iou};
    use autorecon_geometry::box_iou;

    #[test]
    fn points_among_the_object_join_it_and_points_apart_do_not() {
        // An object sampled on a grid of spacing 0.01, a point it left out in the middle of
        // it, one just off its edge, one far off, and one that is no candidate.
        let mut xyz = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                xyz.push(Vector3::new(i as f64 * 0.01, j as f64 * 0.01, 0.5));
            }
        }
        let mut object = vec![true; xyz.len()];
        object[55] = false;
        xyz.push(Vector3::new(0.105, 0.05, 0.5));
        xyz.push(Vector3::new(0.2, 0.05, 0.5));
        xyz.push(Vector3::new(0.05, 0.05, 0.51));
        object.extend([false, false, false]);
        let far_from_candidates = xyz.len() - 1;
        let joined = with_neighbours(&xyz, object, |p| p.z < 0.505);
        assert!(joined[55], "the point in the middle joins");
        assert!(joined[100], "the point beside the edge joins");
        assert!(!joined[101], "the point apart stays out");
        assert!(
            !joined[far_from_candidates],
            "a point that is no candidate stays out"
        );
        assert_eq!(joined.iter().filter(|o| **o).count(), 101);
    }

    #[test]
    fn an_object_without_ground_stands_on_the_patch_of_ground_below_it() {
        let s = Scene::new(3000, 27);
        let d = postprocess(&s.xyz, &s.is_object, &s.cameras).unwrap();
        let top = d.tight_box.center.z + d.tight_box.half_extents.z;
        // Only the object's upper half was found, and no ground under it.
        let mut upper = d.clone();
        upper.tight_box.half_extents.z /= 2.0;
        upper.tight_box.center.z = top - upper.tight_box.half_extents.z;
        upper.ground_fallback = true;
        let patch: Vec<bool> = s
            .xyz
            .iter()
            .zip(&s.is_object)
            .map(|(p, &object)| !object && p.z.abs() < 0.01)
            .collect();
        stand_on_patch(
            &mut upper,
            &s.xyz,
            &patch,
            &s.cameras,
            &PostParams::default(),
        );
        assert!(!upper.ground_fallback);
        let b = &upper.tight_box;
        let bottom = b.center.z - b.half_extents.z;
        assert!(bottom.abs() < 0.02, "bottom at {bottom}");
        let new_top = b.center.z + b.half_extents.z;
        assert!(
            (new_top - top).abs() < 0.01,
            "the top moved from {top} to {new_top}"
        );
        assert!(upper.ground.normal.z > 0.99, "{:?}", upper.ground.normal);
        // A patch far below (twice the height and more) is not the object's ground.
        let mut floating = d.clone();
        floating.tight_box.center.z += 3.0;
        floating.ground_fallback = true;
        stand_on_patch(
            &mut floating,
            &s.xyz,
            &patch,
            &s.cameras,
            &PostParams::default(),
        );
        assert!(floating.ground_fallback);
    }

    #[test]
    fn end_to_end_on_a_synthetic_scene() {
        let s = Scene::new(3000, 31);
        let n = s.xyz.len();
        let track = vec![5u32; n];
        let err = vec![0.4f64; n];
        let (labels, d) = decompose_points(
            &s.xyz,
            &track,
            &err,
            &s.features,
            s.heads,
            s.head_dim,
            &[],
            &s.cameras,
            Method::Ncut,
            &DecomposeParams::default(),
        )
        .unwrap();
        assert_eq!(labels.len(), n);
        let kept: Vec<usize> = (0..n).filter(|&i| labels[i] != LABEL_FILTERED).collect();
        assert!(kept.len() > n / 2);
        let pred: Vec<bool> = kept
            .iter()
            .map(|&i| labels[i] == LABEL_FOREGROUND)
            .collect();
        let truth: Vec<bool> = kept.iter().map(|&i| s.is_object[i]).collect();
        assert!(iou(&pred, &truth) > 0.9, "label iou {}", iou(&pred, &truth));
        assert!((0..n).all(|i| d.foreground[i] == (labels[i] == LABEL_FOREGROUND)));
        assert!(!d.ground_fallback, "the ground must survive filtering");
        assert!(d.ground.normal.z > 0.99);
        assert!(box_iou(&d.tight_box, &s.truth) > 0.7);
        assert!(d.ncut_eigenvalue.is_some());
        let frame = object_frame(&d);
        assert!(
            frame.apply(&Vector3::zeros()).norm() < 0.1,
            "world origin ≈ box bottom centre"
        );
    }

    #[test]
    fn bad_inputs_and_tiny_clouds() {
        let s = Scene::new(200, 32);
        let p = DecomposeParams::default();
        let r = decompose_points(
            &s.xyz,
            &[1],
            &[0.0],
            &s.features,
            4,
            16,
            &[],
            &s.cameras,
            Method::Ncut,
            &p,
        );
        assert!(matches!(r, Err(DecomposeError::InvalidInput(_))));
        let r = decompose_points(
            &s.xyz[..10],
            &[3; 10],
            &[0.1; 10],
            &s.features[..640],
            4,
            16,
            &[],
            &s.cameras,
            Method::Ncut,
            &p,
        );
        assert!(matches!(r, Err(DecomposeError::NoObject(_))), "{r:?}");
    }
}

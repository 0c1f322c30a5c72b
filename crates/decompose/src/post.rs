//! Which side of the cut is the object, the post-processing of the foreground (largest
//! cluster, outlier removal), the ground plane, the boxes and the object frame
//! (DESIGN §4 "Post-processing", §5).

use autorecon_geometry::{
    Matrix3, OrientedBox, Plane, Pose, Sim3, Vector3, euclidean_clusters, mean_knn_distances,
    ransac_plane, snap_to_plane, statistical_outlier_mask, tight_upright_box,
};
use serde::{Deserialize, Serialize};

use crate::DecomposeError;
use crate::filter::quantile_sorted;

/// See [`Decomposition::is_flat`].
pub const FLAT_BOX_RATIO: f64 = 0.05;

/// Post-processing settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PostParams {
    /// Fewer foreground points than this (after any step) is [`DecomposeError::NoObject`].
    pub min_object_points: usize,
    /// Euclidean clustering radius = this × the foreground's mean 4-NN distance (3).
    pub cluster_radius_factor: f64,
    /// Outlier removal on the kept cluster: neighbours (10) and σ ratio (2).
    pub sor_neighbours: usize,
    pub sor_std_ratio: f64,
    /// Background points within this many object radii of the object's centroid are
    /// ground candidates (3); the radius is the 90th percentile distance to the centroid.
    pub near_radius_factor: f64,
    /// RANSAC inlier threshold = max(this × object radius, foreground point spacing) (0.02).
    pub ransac_threshold_factor: f64,
    pub ransac_iterations: usize,
    /// Planes tried before falling back (3): a candidate is rejected (and its inliers
    /// removed) when its normal is more than 60° from the mean camera up or when more than
    /// 20 % of the object lies below it.
    pub max_planes: usize,
    /// Region growing after the ground is found: points not in the foreground join it when
    /// they lie within this many foreground point spacings of it (3) and higher above the
    /// ground than [`PostParams::grow_margin_factor`] × the plane's inlier threshold (1), so
    /// that parts the cut or the cleaning lost (thin limbs, the base) come back while the
    /// ground stays out; 0 disables it.
    pub grow_radius_factor: f64,
    pub grow_margin_factor: f64,
    /// The box is fit to the object points higher above the ground than this fraction of
    /// the object's height (0.1), then its bottom is snapped onto the ground: at the contact
    /// band object and ground cannot be told apart, and ground points there would widen the
    /// footprint and turn it.
    pub box_base_fraction: f64,
    /// The NeuS region is the tight box scaled by this (1.125).
    pub region_scale: f64,
    pub seed: u64,
}

impl Default for PostParams {
    fn default() -> Self {
        Self {
            min_object_points: 20,
            cluster_radius_factor: 3.0,
            sor_neighbours: 10,
            sor_std_ratio: 2.0,
            near_radius_factor: 3.0,
            ransac_threshold_factor: 0.02,
            ransac_iterations: 500,
            max_planes: 3,
            grow_radius_factor: 3.0,
            grow_margin_factor: 1.0,
            box_base_fraction: 0.1,
            region_scale: 1.125,
            seed: 0,
        }
    }
}

/// The coarse decomposition of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Decomposition {
    /// Final object points (one flag per input point).
    pub foreground: Vec<bool>,
    /// Ground plane, normal toward the cameras.
    pub ground: Plane,
    /// True when no plane was found among the background and the documented fallback was
    /// used: normal = mean camera up, through the lowest foreground point.
    pub ground_fallback: bool,
    /// RANSAC inliers of the ground (0 for the fallback).
    pub ground_inliers: usize,
    /// Tight upright box of the foreground, bottom snapped onto the ground (`box.json`).
    pub tight_box: OrientedBox,
    /// The region modelled as foreground: the tight box scaled by `region_scale`.
    pub region: OrientedBox,
    /// NCut's generalised eigenvalue when the decomposition came from
    /// [`crate::decompose_points`].
    pub ncut_eigenvalue: Option<f64>,
    /// Points (of those kept by filtering) the segmentation transformer called foreground,
    /// when it ran; set also when its result was rejected for NCut's.
    pub transformer_foreground: Option<usize>,
    /// The segmentation that produced the foreground (set by [`crate::decompose_points`]).
    pub method: &'static str,
    /// Height above the ground below which a point counts as ground (the plane's inlier
    /// threshold; 0 for the fallback plane).
    pub ground_margin: f64,
}

impl Decomposition {
    /// Whether the ground plane is one the scene supports: found among the background (not
    /// the fallback) with at least a quarter as many inliers as the object has points. An
    /// object standing on the ground in a capture around it shows plenty of ground; a plane
    /// through a handful of clutter points means the segmentation took the ground for part
    /// of the object.
    pub fn ground_supported(&self) -> bool {
        let object = self.foreground.iter().filter(|f| **f).count();
        !self.ground_fallback && 4 * self.ground_inliers >= object
    }

    /// Whether the object's box is a flat slab: less tall than [`FLAT_BOX_RATIO`] of its
    /// footprint's longer side. An object a capture walks around stands up from the ground;
    /// such a slab is a patch of the ground or of a wall taken for the object.
    pub fn is_flat(&self) -> bool {
        let h = &self.tight_box.half_extents;
        h.z < FLAT_BOX_RATIO * h.x.max(h.y)
    }
}

/// The point closest (least squares) to all camera optical axes `c + t f`; None for fewer
/// than two cameras or (nearly) parallel axes.
pub fn look_at_point(cameras: &[Pose]) -> Option<Vector3<f64>> {
    if cameras.len() < 2 {
        return None;
    }
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for cam in cameras {
        let f = cam.forward().normalize();
        let p = Matrix3::identity() - f * f.transpose();
        a += p;
        b += p * cam.center();
    }
    let eig = a.symmetric_eigen();
    let min = eig.eigenvalues.min();
    if min.is_nan() || min <= 1e-6 * eig.eigenvalues.sum() {
        return None;
    }
    a.try_inverse().map(|inv| inv * b)
}

/// Mean camera "up" (OpenCV cameras: image −y) in world coordinates, unit; None without
/// cameras or when they cancel out.
pub fn mean_camera_up(cameras: &[Pose]) -> Option<Vector3<f64>> {
    let sum: Vector3<f64> = cameras.iter().map(|c| -c.rotation.row(1).transpose()).sum();
    (sum.norm() > 1e-9).then(|| sum.normalize())
}

/// Whether `side == true` is the object. The object is what the cameras look at: with `p*`
/// the least-squares intersection of the optical axes ([`look_at_point`]; the centroid of
/// all points when the axes do not determine one), each side is scored by the median
/// distance of its points to `p*`, which is small only for a side that is both compact and
/// central; the smaller score wins. An empty side never wins.
pub fn choose_foreground(xyz: &[Vector3<f64>], side: &[bool], cameras: &[Pose]) -> bool {
    let (t, f): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = {
        let mut t = Vec::new();
        let mut f = Vec::new();
        for (p, &s) in xyz.iter().zip(side) {
            if s { t.push(*p) } else { f.push(*p) }
        }
        (t, f)
    };
    if t.is_empty() || f.is_empty() {
        return !t.is_empty();
    }
    let target = look_at_point(cameras)
        .unwrap_or_else(|| xyz.iter().sum::<Vector3<f64>>() / xyz.len() as f64);
    let score = |pts: &[Vector3<f64>]| {
        let mut d: Vec<f64> = pts.iter().map(|p| (p - target).norm()).collect();
        d.sort_by(f64::total_cmp);
        quantile_sorted(&d, 0.5)
    };
    score(&t) <= score(&f)
}

/// [`postprocess_with`] with the default [`PostParams`].
pub fn postprocess(
    xyz: &[Vector3<f64>],
    fg: &[bool],
    cameras: &[Pose],
) -> Result<Decomposition, DecomposeError> {
    postprocess_with(xyz, fg, cameras, &PostParams::default())
}

/// Cleans the foreground (largest Euclidean cluster, then statistical outlier removal),
/// finds the ground among the background points near the object (RANSAC, least-squares
/// refit, normal toward the mean camera centre) and fits the tight upright box snapped onto
/// the ground. Without an acceptable plane the documented fallback is used (see
/// [`Decomposition::ground_fallback`]); [`DecomposeError::NoPlane`] only when even that is
/// undetermined (no cameras).
pub fn postprocess_with(
    xyz: &[Vector3<f64>],
    fg: &[bool],
    cameras: &[Pose],
    params: &PostParams,
) -> Result<Decomposition, DecomposeError> {
    if fg.len() != xyz.len() {
        return Err(DecomposeError::InvalidInput(format!(
            "{} foreground flags for {} points",
            fg.len(),
            xyz.len()
        )));
    }
    let min = params.min_object_points.max(4);
    let too_few = |k: usize, stage: &str| {
        DecomposeError::NoObject(format!(
            "only {k} foreground points {stage} (need at least {min})"
        ))
    };
    let fg_idx: Vec<usize> = (0..xyz.len()).filter(|&i| fg[i]).collect();
    if fg_idx.len() < min {
        return Err(too_few(fg_idx.len(), "from the segmentation"));
    }
    let fg_pts: Vec<Vector3<f64>> = fg_idx.iter().map(|&i| xyz[i]).collect();
    let knn = mean_knn_distances(&fg_pts, 4);
    let spacing = knn.iter().sum::<f64>() / knn.len() as f64;
    let clusters = euclidean_clusters(&fg_pts, params.cluster_radius_factor * spacing);
    let largest: Vec<usize> = clusters.into_iter().next().unwrap_or_default();
    if largest.len() < min {
        return Err(too_few(largest.len(), "in the largest cluster"));
    }
    let cl_pts: Vec<Vector3<f64>> = largest.iter().map(|&j| fg_pts[j]).collect();
    let mask = statistical_outlier_mask(&cl_pts, params.sor_neighbours, params.sor_std_ratio);
    let kept: Vec<usize> = largest
        .iter()
        .zip(&mask)
        .filter(|(_, k)| **k)
        .map(|(&j, _)| fg_idx[j])
        .collect();
    if kept.len() < min {
        return Err(too_few(kept.len(), "after outlier removal"));
    }
    let obj: Vec<Vector3<f64>> = kept.iter().map(|&i| xyz[i]).collect();
    let mut foreground = vec![false; xyz.len()];
    kept.iter().for_each(|&i| foreground[i] = true);

    let centroid = obj.iter().sum::<Vector3<f64>>() / obj.len() as f64;
    let mut dist: Vec<f64> = obj.iter().map(|p| (p - centroid).norm()).collect();
    dist.sort_by(f64::total_cmp);
    let radius = quantile_sorted(&dist, 0.9).max(1e-9);
    let threshold = (params.ransac_threshold_factor * radius).max(spacing);
    let up = mean_camera_up(cameras);
    let toward = if cameras.is_empty() {
        centroid
    } else {
        cameras.iter().map(Pose::center).sum::<Vector3<f64>>() / cameras.len() as f64
    };
    let mut candidates: Vec<Vector3<f64>> = (0..xyz.len())
        .filter(|&i| !fg[i] && (xyz[i] - centroid).norm() <= params.near_radius_factor * radius)
        .map(|i| xyz[i])
        .collect();
    let min_inliers = 10usize.max(candidates.len() / 20);
    let mut found = None;
    for attempt in 0..params.max_planes {
        if candidates.len() < min_inliers.max(3) {
            break;
        }
        let seed = params.seed.wrapping_add(attempt as u64);
        let Some((plane, inliers)) =
            ransac_plane(&candidates, threshold, params.ransac_iterations, seed)
        else {
            break;
        };
        if inliers.len() < min_inliers {
            break;
        }
        let plane = plane.oriented_towards(&toward);
        let upright = up.is_none_or(|u| plane.normal.dot(&u) > 0.5);
        let below = obj
            .iter()
            .filter(|p| plane.distance(p) < -threshold)
            .count();
        if upright && (below as f64) <= 0.2 * obj.len() as f64 {
            found = Some((plane, inliers.len()));
            break;
        }
        let mut drop = vec![false; candidates.len()];
        inliers.iter().for_each(|&i| drop[i] = true);
        let mut k = 0;
        candidates.retain(|_| {
            k += 1;
            !drop[k - 1]
        });
    }
    let (ground, ground_inliers, ground_fallback) = match found {
        Some((plane, n)) => (plane, n, false),
        None => {
            let normal = up.ok_or(DecomposeError::NoPlane)?;
            let lowest = obj
                .iter()
                .min_by(|a, b| a.dot(&normal).total_cmp(&b.dot(&normal)))
                .copied()
                .unwrap_or(centroid);
            let plane =
                Plane::from_point_normal(&lowest, &normal).ok_or(DecomposeError::NoPlane)?;
            (plane, 0, true)
        }
    };
    let mut obj = obj;
    if !ground_fallback && params.grow_radius_factor > 0.0 {
        let reach = params.near_radius_factor * radius;
        let grown = grow_above_ground(
            xyz,
            &mut foreground,
            &ground,
            params.grow_margin_factor * threshold,
            params.grow_radius_factor * spacing,
            |p| (p - centroid).norm() <= reach,
        );
        if grown > 0 {
            obj = (0..xyz.len())
                .filter(|&i| foreground[i])
                .map(|i| xyz[i])
                .collect();
        }
    }
    // The plane's own inliers are ground, whatever the segmentation said.
    let ground_margin = if ground_fallback { 0.0 } else { threshold };
    if !ground_fallback {
        let above = (0..xyz.len())
            .filter(|&i| foreground[i] && ground.distance(&xyz[i]) > ground_margin)
            .count();
        if above >= min {
            for (i, f) in foreground.iter_mut().enumerate() {
                if *f && ground.distance(&xyz[i]) <= ground_margin {
                    *f = false;
                }
            }
            obj = (0..xyz.len())
                .filter(|&i| foreground[i])
                .map(|i| xyz[i])
                .collect();
        }
    }
    let tight_box = fit_box(&obj, &ground, ground_fallback, params);
    Ok(Decomposition {
        foreground,
        ground,
        ground_fallback,
        ground_inliers,
        region: tight_box.scaled(params.region_scale),
        tight_box,
        ncut_eigenvalue: None,
        transformer_foreground: None,
        method: "given",
        ground_margin,
    })
}

/// The tight upright box of `obj` with its bottom snapped onto `ground`, fit to the points
/// higher than [`PostParams::box_base_fraction`] of the object's height (all of them for the
/// fallback plane or when too few are that high).
fn fit_box(
    obj: &[Vector3<f64>],
    ground: &Plane,
    ground_fallback: bool,
    params: &PostParams,
) -> OrientedBox {
    let top = obj
        .iter()
        .map(|p| ground.distance(p))
        .fold(f64::NEG_INFINITY, f64::max);
    let base = params.box_base_fraction * top;
    let clear: Vec<Vector3<f64>> = obj
        .iter()
        .filter(|p| ground.distance(p) > base)
        .copied()
        .collect();
    let fit = if ground_fallback || clear.len() < params.min_object_points.max(4) {
        obj
    } else {
        &clear
    };
    snap_to_plane(&tight_upright_box(fit, ground), ground)
}

/// `d` with its tight box (and the region around it) fit again to `object`, the final object
/// points of [`crate::object_points`]: the segmentation's foreground plus the points around it
/// that the features claim, among them points the filter left out. The foreground alone can
/// miss whole parts (legs near the ground, a limb seen by few frames), and on a nearly square
/// footprint a missing part turns the minimum-area box. Too few points keep `d` as it is.
pub fn refit_box(
    xyz: &[Vector3<f64>],
    object: &[bool],
    d: &Decomposition,
    params: &PostParams,
) -> Decomposition {
    let obj: Vec<Vector3<f64>> = xyz
        .iter()
        .zip(object)
        .filter(|(p, o)| **o && d.ground.distance(p) > 0.0)
        .map(|(p, _)| *p)
        .collect();
    if obj.len() < params.min_object_points.max(4) {
        return d.clone();
    }
    let tight_box = fit_box(&obj, &d.ground, d.ground_fallback, params);
    Decomposition {
        region: tight_box.scaled(params.region_scale),
        tight_box,
        ..d.clone()
    }
}

/// Breadth-first growth of `foreground` through points within `radius` of it that are more
/// than `margin` above `ground` and pass `allowed`; returns how many joined.
fn grow_above_ground(
    xyz: &[Vector3<f64>],
    foreground: &mut [bool],
    ground: &Plane,
    margin: f64,
    radius: f64,
    allowed: impl Fn(&Vector3<f64>) -> bool,
) -> usize {
    let candidates: Vec<usize> = (0..xyz.len())
        .filter(|&i| !foreground[i] && ground.distance(&xyz[i]) > margin && allowed(&xyz[i]))
        .collect();
    if candidates.is_empty() || radius <= 0.0 {
        return 0;
    }
    let pts: Vec<Vector3<f64>> = candidates.iter().map(|&i| xyz[i]).collect();
    let index = autorecon_geometry::PointIndex::new(&pts);
    let mut queue: std::collections::VecDeque<usize> =
        (0..xyz.len()).filter(|&i| foreground[i]).collect();
    let mut grown = 0;
    while let Some(i) = queue.pop_front() {
        for k in index.within(&xyz[i], radius) {
            let j = candidates[k];
            if !foreground[j] {
                foreground[j] = true;
                grown += 1;
                queue.push_back(j);
            }
        }
    }
    grown
}

/// World → object frame (scale 1): origin at the centre of the tight box's bottom face, +z
/// along the ground normal, +x along the box's longest horizontal side.
pub fn object_frame(d: &Decomposition) -> Sim3 {
    let b = &d.tight_box;
    let mut x = b.rotation.column(0).into_owned();
    let mut y = b.rotation.column(1).into_owned();
    if b.half_extents.y > b.half_extents.x {
        std::mem::swap(&mut x, &mut y);
    }
    let z = d.ground.normal.normalize();
    let x = (x - z * z.dot(&x)).normalize();
    let y = z.cross(&x);
    let up_axis = b.rotation.column(2).into_owned();
    let h = b.half_extents.z * up_axis.dot(&z).signum();
    let bottom = b.center - up_axis * h;
    let rotation = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    Sim3 {
        scale: 1.0,
        rotation,
        translation: -(rotation * bottom),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scene::{Scene, iou};
    use autorecon_geometry::box_iou;

    #[test]
    fn the_object_is_the_side_the_cameras_look_at() {
        let s = Scene::new(1500, 21);
        let p = look_at_point(&s.cameras).unwrap();
        assert!((p - s.truth.center).norm() < 1e-6);
        assert!(choose_foreground(&s.xyz, &s.is_object, &s.cameras));
        let flipped: Vec<bool> = s.is_object.iter().map(|b| !b).collect();
        assert!(!choose_foreground(&s.xyz, &flipped, &s.cameras));
        assert!(choose_foreground(&s.xyz, &s.is_object, &[]));
        assert!(!choose_foreground(
            &s.xyz,
            &vec![false; s.xyz.len()],
            &s.cameras
        ));
    }

    #[test]
    fn postprocess_finds_ground_and_box() {
        let s = Scene::new(3000, 22);
        // A few mislabelled far points must not survive.
        let mut fg = s.is_object.clone();
        let far: Vec<usize> = (0..s.xyz.len())
            .filter(|&i| !s.is_object[i] && s.xyz[i].norm() > 2.5)
            .take(5)
            .collect();
        far.iter().for_each(|&i| fg[i] = true);
        let d = postprocess(&s.xyz, &fg, &s.cameras).unwrap();
        assert!(!d.ground_fallback);
        assert!(
            d.ground.normal.dot(&Vector3::z()) > 0.99,
            "{:?}",
            d.ground.normal
        );
        assert!(d.ground.distance(&Vector3::zeros()).abs() < 0.02);
        assert!(far.iter().all(|&i| !d.foreground[i]));
        assert!(iou(&d.foreground, &s.is_object) > 0.9);
        let score = box_iou(&d.tight_box, &s.truth);
        assert!(score > 0.7, "box iou {score}: {:?}", d.tight_box);
        let ratio = d
            .region
            .half_extents
            .component_div(&d.tight_box.half_extents);
        assert!(ratio.iter().all(|r| (r - 1.125).abs() < 1e-12));
        assert_eq!(d.region.center, d.tight_box.center);

        let frame = object_frame(&d);
        let b = &d.tight_box;
        let bottom = b.center - b.rotation.column(2) * b.half_extents.z;
        assert!(frame.apply(&bottom).norm() < 1e-9);
        assert!((frame.rotation.determinant() - 1.0).abs() < 1e-9);
        assert!((frame.rotation * d.ground.normal - Vector3::z()).norm() < 1e-9);
        let top = frame.apply(&(b.center + b.rotation.column(2) * b.half_extents.z));
        assert!((top.z - 2.0 * b.half_extents.z).abs() < 1e-9);
        let long = frame.rotation * b.rotation.column(0) * b.half_extents.x.max(b.half_extents.y);
        let long_axis = if b.half_extents.x >= b.half_extents.y {
            0
        } else {
            1
        };
        let along = frame.rotation * b.rotation.column(long_axis);
        assert!(along.x.abs() > 1.0 - 1e-9 && long.norm() > 0.0);
    }

    #[test]
    fn refit_box_follows_the_object_points() {
        let s = Scene::new(3000, 24);
        let d = postprocess(&s.xyz, &s.is_object, &s.cameras).unwrap();
        let inv = s.truth.rotation.transpose();
        let local = |p: &Vector3<f64>| inv * (p - s.truth.center);
        // Half of the object along its long side, and one stray point under the ground.
        let mut half: Vec<bool> = (0..s.xyz.len())
            .map(|i| s.is_object[i] && local(&s.xyz[i]).x < 0.0)
            .collect();
        let mut xyz = s.xyz.clone();
        xyz.push(Vector3::new(0.0, 0.0, -0.5));
        half.push(true);
        let mut object = s.is_object.clone();
        object.push(false);

        let cut = refit_box(&xyz, &half, &d, &PostParams::default());
        let score = box_iou(&cut.tight_box, &s.truth);
        assert!(
            (0.4..0.6).contains(&score),
            "half the object: box iou {score}"
        );
        let bottom = cut.tight_box.center.z - cut.tight_box.half_extents.z;
        assert!(
            bottom.abs() < 0.05,
            "the point under the ground is left out: {bottom}"
        );
        assert_eq!(cut.foreground, d.foreground);
        assert_eq!(cut.ground, d.ground);
        let ratio = cut
            .region
            .half_extents
            .component_div(&cut.tight_box.half_extents);
        assert!(ratio.iter().all(|r| (r - 1.125).abs() < 1e-12));

        let whole = refit_box(&xyz, &object, &cut, &PostParams::default());
        let score = box_iou(&whole.tight_box, &s.truth);
        assert!(score > 0.85, "the whole object: box iou {score}");

        let none = vec![false; xyz.len()];
        assert_eq!(refit_box(&xyz, &none, &cut, &PostParams::default()), cut);
    }

    #[test]
    fn a_plane_is_supported_only_with_enough_ground() {
        let s = Scene::new(3000, 25);
        let d = postprocess(&s.xyz, &s.is_object, &s.cameras).unwrap();
        assert!(d.ground_supported(), "{} inliers", d.ground_inliers);
        // The same decomposition with a plane through a handful of points.
        let weak = Decomposition {
            ground_inliers: 10,
            ..d.clone()
        };
        assert!(!weak.ground_supported());
        let fallback = Decomposition {
            ground_fallback: true,
            ..d
        };
        assert!(!fallback.ground_supported());
    }

    #[test]
    fn a_patch_of_ground_taken_for_the_object_is_flat() {
        let s = Scene::new(3000, 26);
        let d = postprocess(&s.xyz, &s.is_object, &s.cameras).unwrap();
        assert!(
            !d.is_flat(),
            "the standing object: {:?}",
            d.tight_box.half_extents
        );
        // A box as wide as a piece of floor and as tall as the ground's noise.
        let patch = Decomposition {
            tight_box: OrientedBox {
                half_extents: Vector3::new(1.0, 0.6, 0.02),
                ..d.tight_box
            },
            ..d
        };
        assert!(patch.is_flat());
    }

    #[test]
    fn no_ground_falls_back_to_camera_up() {
        let s = Scene::new(1500, 23);
        // Only the object: no background to find a plane in.
        let d = postprocess(&s.xyz, &vec![true; s.xyz.len()], &s.cameras);
        // The whole scene as foreground still yields something; now drop the background.
        assert!(d.is_ok());
        let obj: Vec<Vector3<f64>> = (0..s.xyz.len())
            .filter(|&i| s.is_object[i])
            .map(|i| s.xyz[i])
            .collect();
        let d = postprocess(&obj, &vec![true; obj.len()], &s.cameras).unwrap();
        assert!(d.ground_fallback);
        assert!(d.ground.normal.dot(&Vector3::z()) > 0.99);
        assert!(matches!(
            postprocess(&obj, &vec![true; obj.len()], &[]),
            Err(DecomposeError::NoPlane)
        ));
    }

    #[test]
    fn too_few_points_is_no_object() {
        let s = Scene::new(500, 24);
        let mut fg = vec![false; s.xyz.len()];
        fg[..5].iter_mut().for_each(|f| *f = true);
        match postprocess(&s.xyz, &fg, &s.cameras) {
            Err(DecomposeError::NoObject(msg)) => assert!(msg.contains("foreground points")),
            other => panic!("expected no_object, got {other:?}"),
        }
    }
}

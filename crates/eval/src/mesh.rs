//! Chamfer distance and F-score between a reconstructed and the ground-truth mesh.

use autorecon_geometry::{OrientedBox, TriMesh, TriangleIndex, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::sampling::sample_surface;

/// Surface distances in percent of the ground-truth box's longest side.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChamferResult {
    /// Mean of accuracy and completeness.
    pub chamfer_l2_pct: f64,
    /// Mean distance from predicted samples to the ground-truth surface.
    pub accuracy_pct: f64,
    /// Mean distance from ground-truth samples to the predicted surface.
    pub completeness_pct: f64,
    /// F-score at τ = 1 % of the longest side.
    pub fscore_1pct: f64,
    /// F-score at τ = 2 % of the longest side.
    pub fscore_2pct: f64,
}

/// Distance from each query point to the surface `index` holds.
pub(crate) fn surface_distances(index: &TriangleIndex, queries: &[Vector3<f64>]) -> Vec<f64> {
    queries.par_iter().map(|q| index.distance(q)).collect()
}

fn fscore(pred_to_gt: &[f64], gt_to_pred: &[f64], tau: f64) -> f64 {
    let frac = |d: &[f64]| d.iter().filter(|&&v| v < tau).count() as f64 / d.len() as f64;
    let (p, r) = (frac(pred_to_gt), frac(gt_to_pred));
    if p + r > 0.0 {
        2.0 * p * r / (p + r)
    } else {
        0.0
    }
}

/// Chamfer-L2 of the paper's Table 2 (BlendedMVS): `samples` points are drawn uniformly by
/// area on each mesh (deterministic for a `seed`), distances are divided by the longest side
/// of `gt_box` (2 × its largest half extent) so that it measures 1, and
///
/// - accuracy = mean over predicted samples of the Euclidean distance to the ground-truth
///   *surface* (the closest point on its triangles), completeness the same the other way
///   round;
/// - Chamfer-L2 = (accuracy + completeness) / 2, in percent.
///
/// The samples are a Monte Carlo estimate of the mean surface-to-surface distance, so a
/// perfect surface scores 0 however it is triangulated. Distances to the other mesh's
/// *samples* instead (nearest neighbour between two point sets) would add the sampling
/// spacing: at 100k samples on the dev scenes' meshes that floor alone is 0.20–0.25 %.
/// Mean of unsquared distances as in the NeuS / DTU evaluations, without DTU's outlier
/// cut-off; not the sum of squared distances some papers call Chamfer-L2. F-score at τ: the
/// harmonic mean of the fraction of predicted samples closer than τ to the ground truth and
/// of ground-truth samples closer than τ to the prediction.
///
/// An empty (or zero-area) mesh on either side gives infinite distances and F-scores of 0.
pub fn chamfer(
    gt: &TriMesh,
    pred: &TriMesh,
    gt_box: &OrientedBox,
    samples: usize,
    seed: u64,
) -> ChamferResult {
    let unit = 2.0 * gt_box.half_extents.max();
    let gt_pts = sample_surface(gt, samples, seed);
    let pred_pts = sample_surface(pred, samples, seed);
    if gt_pts.is_empty() || pred_pts.is_empty() || unit.is_nan() || unit <= 0.0 {
        return ChamferResult {
            chamfer_l2_pct: f64::INFINITY,
            accuracy_pct: f64::INFINITY,
            completeness_pct: f64::INFINITY,
            fscore_1pct: 0.0,
            fscore_2pct: 0.0,
        };
    }
    let (pred_to_gt, gt_to_pred) = rayon::join(
        || surface_distances(&TriangleIndex::new(gt), &pred_pts),
        || surface_distances(&TriangleIndex::new(pred), &gt_pts),
    );
    let scaled = |d: Vec<f64>| d.into_iter().map(|v| v / unit).collect::<Vec<_>>();
    let (pred_to_gt, gt_to_pred) = (scaled(pred_to_gt), scaled(gt_to_pred));
    let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len() as f64;
    let accuracy = mean(&pred_to_gt);
    let completeness = mean(&gt_to_pred);
    ChamferResult {
        chamfer_l2_pct: 50.0 * (accuracy + completeness),
        accuracy_pct: 100.0 * accuracy,
        completeness_pct: 100.0 * completeness,
        fscore_1pct: fscore(&pred_to_gt, &gt_to_pred, 0.01),
        fscore_2pct: fscore(&pred_to_gt, &gt_to_pred, 0.02),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::tests::cuboid;

    fn unit_cube(offset: Vector3<f64>) -> TriMesh {
        cuboid(offset, Vector3::repeat(1.0) + offset)
    }

    #[test]
    fn identical_meshes_score_perfectly() {
        let gt = unit_cube(Vector3::zeros());
        let b = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::repeat(1.0));
        let r = chamfer(&gt, &gt, &b, 20_000, 3);
        assert!(r.chamfer_l2_pct < 1e-9, "{r:?}");
        assert_eq!((r.fscore_1pct, r.fscore_2pct), (1.0, 1.0));
    }

    /// The unit cube with every face cut into `n × n` quads, two triangles each.
    fn subdivided_unit_cube(n: usize) -> TriMesh {
        let mut mesh = TriMesh::default();
        for axis in 0..3 {
            for side in [0.0, 1.0] {
                let base = mesh.vertices.len() as u32;
                for i in 0..=n {
                    for j in 0..=n {
                        let mut v = Vector3::zeros();
                        v[axis] = side;
                        v[(axis + 1) % 3] = i as f64 / n as f64;
                        v[(axis + 2) % 3] = j as f64 / n as f64;
                        mesh.vertices.push(v);
                    }
                }
                let at = |i: usize, j: usize| base + (i * (n + 1) + j) as u32;
                for i in 0..n {
                    for j in 0..n {
                        mesh.faces.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
                        mesh.faces.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
                    }
                }
            }
        }
        mesh
    }

    #[test]
    fn the_same_surface_triangulated_otherwise_scores_zero() {
        let gt = unit_cube(Vector3::zeros());
        let pred = subdivided_unit_cube(7);
        let b = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::repeat(1.0));
        let r = chamfer(&gt, &pred, &b, 20_000, 5);
        assert!(r.chamfer_l2_pct < 1e-9, "{r:?}");
        assert_eq!((r.fscore_1pct, r.fscore_2pct), (1.0, 1.0));
    }

    #[test]
    fn grown_cube_is_about_one_percent() {
        // Every face moved out by 0.01 of the GT's side: distances are ≈ 1 %.
        let gt = unit_cube(Vector3::zeros());
        let pred = cuboid(Vector3::repeat(-0.01), Vector3::repeat(1.01));
        let b = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::repeat(1.0));
        let r = chamfer(&gt, &pred, &b, 40_000, 1);
        assert!((r.chamfer_l2_pct - 1.0).abs() < 0.02, "{r:?}");
        assert!(r.fscore_2pct > 0.95 && r.fscore_1pct < 0.6, "{r:?}");
        // The same shape twice as large, with a box twice as large: the same percentages.
        let big = |m: &TriMesh| TriMesh {
            vertices: m.vertices.iter().map(|v| v * 2.0).collect(),
            ..m.clone()
        };
        let r2 = chamfer(&big(&gt), &big(&pred), &b.scaled(2.0), 40_000, 1);
        assert!((r2.chamfer_l2_pct - r.chamfer_l2_pct).abs() < 1e-6);
    }

    #[test]
    fn shifted_cube_is_asymmetric_per_face() {
        // Shifted by 1 % along x: only the two x faces (1/3 of the area) are 1 % off.
        let gt = unit_cube(Vector3::zeros());
        let pred = unit_cube(Vector3::new(0.01, 0.0, 0.0));
        let b = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::repeat(1.0));
        let r = chamfer(&gt, &pred, &b, 40_000, 1);
        assert!(
            (r.chamfer_l2_pct - 100.0 / 3.0 / 100.0).abs() < 0.02,
            "{r:?}"
        );
        let empty = chamfer(&gt, &TriMesh::default(), &b, 100, 0);
        assert!(empty.chamfer_l2_pct.is_infinite() && empty.fscore_1pct == 0.0);
    }
}

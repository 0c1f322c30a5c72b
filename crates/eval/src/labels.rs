//! Quality of per-point foreground labels (the decomposition's SfM point labels) against
//! the ground-truth mesh.

use autorecon_geometry::{OrientedBox, TriMesh, TriangleIndex, Vector3};
use serde::Serialize;

use crate::mesh::surface_distances;

/// Precision, recall and IoU of predicted foreground points.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelScores {
    pub precision: f64,
    pub recall: f64,
    pub iou: f64,
    /// Points that truly belong to the object.
    pub gt_positive: usize,
    /// Points labelled foreground.
    pub predicted_positive: usize,
}

fn ratio(num: usize, den: usize) -> f64 {
    if den == 0 {
        1.0
    } else {
        num as f64 / den as f64
    }
}

/// Scores `predicted_fg` (one flag per point) against the truth: a point is truly
/// foreground when its distance to the ground-truth surface is at most `tolerance` times
/// the diagonal of `gt_box` (0.02, i.e. 2 % of the diagonal, is a good default: SfM points
/// scatter around the surface, and background points closer than that to the object are
/// indistinguishable from it).
///
/// The distance is to the closest point of `gt_mesh`'s triangles. Points inside a closed mesh
/// far from its surface count as background, which is right for SfM points (they lie on
/// visible surfaces).
///
/// A ratio with an empty denominator is 1 (nothing predicted: precision 1; nothing to find:
/// recall 1; both empty: IoU 1).
///
/// # Panics
/// When `points` and `predicted_fg` differ in length.
pub fn label_scores(
    points: &[Vector3<f64>],
    predicted_fg: &[bool],
    gt_mesh: &TriMesh,
    gt_box: &OrientedBox,
    tolerance: f64,
) -> LabelScores {
    assert_eq!(points.len(), predicted_fg.len(), "one label per point");
    let diagonal = 2.0 * gt_box.half_extents.norm();
    let tol = tolerance * diagonal;
    let surface = TriangleIndex::new(gt_mesh);
    let truth: Vec<bool> = surface_distances(&surface, points)
        .into_iter()
        .map(|d| d <= tol)
        .collect();
    let (mut tp, mut gt_positive, mut predicted_positive) = (0, 0, 0);
    for (&t, &p) in truth.iter().zip(predicted_fg) {
        tp += usize::from(t && p);
        gt_positive += usize::from(t);
        predicted_positive += usize::from(p);
    }
    LabelScores {
        precision: ratio(tp, predicted_positive),
        recall: ratio(tp, gt_positive),
        iou: ratio(tp, gt_positive + predicted_positive - tp),
        gt_positive,
        predicted_positive,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::tests::cuboid;

    #[test]
    fn labels_against_a_cube() {
        let mesh = cuboid(Vector3::zeros(), Vector3::repeat(1.0));
        let b = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::repeat(1.0));
        // Tolerance 0.02 × √3 ≈ 0.035.
        let points = vec![
            Vector3::new(0.5, 0.5, 1.0),    // on the top face
            Vector3::new(0.0, 0.3, 0.6),    // on a side face
            Vector3::new(1.02, 0.5, 0.5),   // 0.02 outside: still the object
            Vector3::new(0.5, 0.5, 0.5),    // deep inside: not a surface point
            Vector3::new(2.0, 2.0, 0.0),    // background
            Vector3::new(0.5, -0.2, 0.0),   // background near the object
            Vector3::new(0.3, 0.7, 1.0345), // just inside the tolerance: the object
        ];
        let pred = [true, true, false, false, true, false, true];
        let s = label_scores(&points, &pred, &mesh, &b, 0.02);
        assert_eq!((s.gt_positive, s.predicted_positive), (4, 4));
        assert!((s.precision - 3.0 / 4.0).abs() < 1e-12);
        assert!((s.recall - 3.0 / 4.0).abs() < 1e-12);
        assert!((s.iou - 0.6).abs() < 1e-12);
        let none = label_scores(&points, &[false; 7], &mesh, &b, 0.02);
        assert_eq!((none.precision, none.recall, none.iou), (1.0, 0.0, 0.0));
        let perfect = label_scores(
            &points,
            &[true, true, true, false, false, false, true],
            &mesh,
            &b,
            0.02,
        );
        assert_eq!(
            (perfect.precision, perfect.recall, perfect.iou),
            (1.0, 1.0, 1.0)
        );
    }
}

//! 3D box IoU and average precision.

use autorecon_geometry::OrientedBox;

/// Exact IoU of two oriented boxes (volume of the intersection polyhedron over the union).
pub fn box_iou(a: &OrientedBox, b: &OrientedBox) -> f64 {
    autorecon_geometry::box_iou(a, b)
}

/// AP at an IoU threshold over scenes with one ground-truth object and one prediction each.
///
/// With a single prediction per scene the precision–recall curve has one point per scene:
/// a prediction is a true positive when its IoU ≥ `threshold`, else it is a false positive
/// *and* its object is missed. Precision and recall are then both the fraction of scenes
/// that pass, and the (all-point interpolated) AP reduces to that fraction. Scenes without a
/// prediction should be passed as IoU 0. An empty list gives 0.
pub fn average_precision(ious: &[f64], threshold: f64) -> f64 {
    if ious.is_empty() {
        return 0.0;
    }
    ious.iter().filter(|&&iou| iou >= threshold).count() as f64 / ious.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    use autorecon_geometry::{Vector3, rotation::rotation_z};

    #[test]
    fn box_iou_of_simple_boxes() {
        let a = OrientedBox::axis_aligned(Vector3::zeros(), Vector3::new(2.0, 1.0, 1.0));
        let b = OrientedBox::axis_aligned(Vector3::new(1.0, 0.0, 0.0), Vector3::new(3.0, 1.0, 1.0));
        assert!((box_iou(&a, &b) - 1.0 / 3.0).abs() < 1e-9);
        assert!((box_iou(&a, &a) - 1.0).abs() < 1e-9);
        // A 180° turn is a symmetry of the box.
        let turned = OrientedBox {
            rotation: rotation_z(std::f64::consts::PI),
            ..a
        };
        assert!((box_iou(&a, &turned) - 1.0).abs() < 1e-9);
        let far = OrientedBox::axis_aligned(Vector3::repeat(5.0), Vector3::repeat(6.0));
        assert_eq!(box_iou(&a, &far), 0.0);
    }

    #[test]
    fn ap_is_the_fraction_passing() {
        let ious = [0.9, 0.72, 0.69, 0.5, 0.1, 0.0];
        assert!((average_precision(&ious, 0.5) - 4.0 / 6.0).abs() < 1e-12);
        assert!((average_precision(&ious, 0.7) - 2.0 / 6.0).abs() < 1e-12);
        assert_eq!(average_precision(&[], 0.5), 0.0);
    }
}

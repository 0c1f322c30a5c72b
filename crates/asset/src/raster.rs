//! A z-buffer rasteriser for pinhole cameras: which face each pixel sees, how far, and where
//! on the face (perspective-correct barycentric weights). Pixel centres at integer + 0.5.

use autorecon_geometry::{Intrinsics, Pose, Vector3};

/// No face at this pixel.
pub const NO_FACE: u32 = u32::MAX;

/// What a camera sees of a mesh, row-major.
#[derive(Debug, Clone)]
pub struct Rasterized {
    pub width: u32,
    pub height: u32,
    /// Camera-space depth (z), infinite where no face is seen.
    pub depth: Vec<f32>,
    pub face: Vec<u32>,
    /// Weights of the face's three vertices at the pixel centre.
    pub weights: Vec<[f32; 3]>,
}

impl Rasterized {
    pub fn index(&self, x: u32, y: u32) -> usize {
        (y * self.width + x) as usize
    }
}

/// Rasterises the faces through the camera; faces reaching behind the near plane (a
/// thousandth of the nearest vertex's depth) are left out.
pub fn rasterize(
    positions: &[Vector3<f64>],
    faces: &[[u32; 3]],
    intrinsics: &Intrinsics,
    pose: &Pose,
) -> Rasterized {
    let (w, h) = (intrinsics.width, intrinsics.height);
    let n = (w as usize) * (h as usize);
    let mut out = Rasterized {
        width: w,
        height: h,
        depth: vec![f32::INFINITY; n],
        face: vec![NO_FACE; n],
        weights: vec![[0.0; 3]; n],
    };
    let camera: Vec<Vector3<f64>> = positions.iter().map(|p| pose.transform(p)).collect();
    let nearest = camera
        .iter()
        .map(|p| p.z)
        .filter(|z| *z > 0.0)
        .fold(f64::INFINITY, f64::min);
    if !nearest.is_finite() {
        return out;
    }
    let near = nearest * 1e-3;
    for (fi, f) in faces.iter().enumerate() {
        let c = f.map(|v| camera[v as usize]);
        if c.iter().any(|p| p.z < near) {
            continue;
        }
        let s = c.map(|p| {
            [
                intrinsics.fx * p.x / p.z + intrinsics.cx,
                intrinsics.fy * p.y / p.z + intrinsics.cy,
            ]
        });
        let area = edge(s[0], s[1], s[2]);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo_x = s.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min);
        let hi_x = s.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max);
        let lo_y = s.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
        let hi_y = s.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max);
        let x0 = (lo_x - 0.5).ceil().max(0.0) as i64;
        let x1 = ((hi_x - 0.5).floor() as i64).min(i64::from(w) - 1);
        let y0 = (lo_y - 0.5).ceil().max(0.0) as i64;
        let y1 = ((hi_y - 0.5).floor() as i64).min(i64::from(h) - 1);
        let inv_z = c.map(|p| 1.0 / p.z);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64 + 0.5, y as f64 + 0.5];
                let b = [
                    edge(s[1], s[2], p) / area,
                    edge(s[2], s[0], p) / area,
                    edge(s[0], s[1], p) / area,
                ];
                if b.iter().any(|&b| b < 0.0) {
                    continue;
                }
                let q = [b[0] * inv_z[0], b[1] * inv_z[1], b[2] * inv_z[2]];
                let sum = q[0] + q[1] + q[2];
                let depth = (1.0 / sum) as f32;
                let i = (y as usize) * (w as usize) + x as usize;
                if depth < out.depth[i] {
                    out.depth[i] = depth;
                    out.face[i] = fi as u32;
                    out.weights[i] = [
                        (q[0] / sum) as f32,
                        (q[1] / sum) as f32,
                        (q[2] / sum) as f32,
                    ];
                }
            }
        }
    }
    out
}

fn edge(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> (Intrinsics, Pose) {
        let k = Intrinsics {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
        };
        let pose = Pose::look_at(
            &Vector3::new(0.0, -4.0, 0.0),
            &Vector3::zeros(),
            &Vector3::z(),
        );
        (k, pose)
    }

    #[test]
    fn the_nearer_face_wins_with_its_depth_and_weights() {
        let (k, pose) = camera();
        // Two squares facing the camera (on -y), at distance 3 and 4, each two triangles.
        let square = |y: f64| {
            [
                Vector3::new(-1.0, y, -1.0),
                Vector3::new(1.0, y, -1.0),
                Vector3::new(1.0, y, 1.0),
                Vector3::new(-1.0, y, 1.0),
            ]
        };
        let mut positions = square(0.0).to_vec();
        positions.extend(square(-1.0));
        let faces = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
        let r = rasterize(&positions, &faces, &k, &pose);
        let centre = r.index(32, 24);
        assert!((r.depth[centre] - 3.0).abs() < 1e-5, "{}", r.depth[centre]);
        assert!(r.face[centre] >= 2);
        // The weights put the pixel centre's point back on the square.
        let f = faces[r.face[centre] as usize];
        let wts = r.weights[centre];
        let p: Vector3<f64> = (0..3)
            .map(|j| positions[f[j] as usize] * f64::from(wts[j]))
            .sum();
        let ray = k.ray(32.5, 24.5) * 3.0;
        assert!((pose.transform(&p) - ray).norm() < 1e-5);
        // The nearer square covers 2 / 3 * 60 = 40 pixels across; outside it, nothing.
        let covered = r.face.iter().filter(|&&f| f != NO_FACE).count();
        assert!((covered as f64 - 40.0 * 40.0).abs() < 100.0, "{covered}");
        assert_eq!(r.face[r.index(0, 0)], NO_FACE);
        assert!(r.depth[r.index(0, 0)].is_infinite());
    }

    #[test]
    fn faces_behind_the_camera_are_left_out() {
        let (k, pose) = camera();
        let positions = [
            Vector3::new(-1.0, -5.0, -1.0),
            Vector3::new(1.0, -5.0, -1.0),
            Vector3::new(0.0, -5.0, 1.0),
        ];
        let r = rasterize(&positions, &[[0, 1, 2]], &k, &pose);
        assert!(r.face.iter().all(|&f| f == NO_FACE));
    }
}

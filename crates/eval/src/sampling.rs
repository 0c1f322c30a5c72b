//! Deterministic uniform sampling of points on triangle meshes.

use autorecon_geometry::{TriMesh, Vector3};

/// SplitMix64: small, fast and reproducible across platforms.
#[derive(Debug, Clone)]
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed ^ 0x5DEE_CE66_D1CE_4E5B)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` points uniformly distributed over the surface (triangles chosen with probability
/// proportional to area, then a uniform point inside each); empty for a mesh without area.
pub(crate) fn sample_surface(mesh: &TriMesh, n: usize, seed: u64) -> Vec<Vector3<f64>> {
    let mut cumulative = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0;
    for i in 0..mesh.faces.len() {
        let [a, b, c] = mesh.triangle(i);
        total += (b - a).cross(&(c - a)).norm() * 0.5;
        cumulative.push(total);
    }
    if total.is_nan() || total <= 0.0 || n == 0 {
        return Vec::new();
    }
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| {
            let target = rng.next_f64() * total;
            let i = cumulative
                .partition_point(|&c| c <= target)
                .min(cumulative.len() - 1);
            let [a, b, c] = mesh.triangle(i);
            let (r1, r2) = (rng.next_f64().sqrt(), rng.next_f64());
            a * (1.0 - r1) + b * (r1 * (1.0 - r2)) + c * (r1 * r2)
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Axis-aligned box mesh from `min` to `max`, 12 triangles, outward normals.
    pub(crate) fn cuboid(min: Vector3<f64>, max: Vector3<f64>) -> TriMesh {
        let v = |x: bool, y: bool, z: bool| {
            Vector3::new(
                if x { max.x } else { min.x },
                if y { max.y } else { min.y },
                if z { max.z } else { min.z },
            )
        };
        let vertices = (0..8)
            .map(|i| v(i & 1 != 0, i & 2 != 0, i & 4 != 0))
            .collect();
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let faces = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        TriMesh {
            vertices,
            faces,
            colors: None,
            normals: None,
        }
    }

    #[test]
    fn samples_lie_on_the_surface_and_are_spread_by_area() {
        let mesh = cuboid(Vector3::zeros(), Vector3::new(2.0, 1.0, 1.0));
        let pts = sample_surface(&mesh, 20_000, 7);
        assert_eq!(pts, sample_surface(&mesh, 20_000, 7));
        assert_ne!(pts, sample_surface(&mesh, 20_000, 8));
        let on_x0 = pts.iter().filter(|p| p.x.abs() < 1e-12).count() as f64;
        let on_z0 = pts.iter().filter(|p| p.z.abs() < 1e-12).count() as f64;
        for p in &pts {
            let d = [p.x, 2.0 - p.x, p.y, 1.0 - p.y, p.z, 1.0 - p.z];
            assert!(d.iter().all(|&v| v > -1e-12) && d.iter().any(|&v| v.abs() < 1e-9));
        }
        // Area 1 vs 2 out of a total of 10.
        assert!((on_x0 / 20_000.0 - 0.1).abs() < 0.01);
        assert!((on_z0 / 20_000.0 - 0.2).abs() < 0.015);
        assert!(sample_surface(&TriMesh::default(), 10, 0).is_empty());
    }
}

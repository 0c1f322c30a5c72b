//! Meshes the tests share.

use autorecon_geometry::{TriMesh, Vector3};

/// A sphere of radius 1 as a latitude-longitude grid.
pub fn sphere(n: usize) -> TriMesh {
    let mut vertices = vec![Vector3::new(0.0, 0.0, 1.0)];
    for i in 1..n {
        let theta = std::f64::consts::PI * i as f64 / n as f64;
        for j in 0..2 * n {
            let phi = std::f64::consts::PI * j as f64 / n as f64;
            vertices.push(Vector3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ));
        }
    }
    vertices.push(Vector3::new(0.0, 0.0, -1.0));
    let ring = |i: usize, j: usize| (1 + (i - 1) * 2 * n + j % (2 * n)) as u32;
    let last = (vertices.len() - 1) as u32;
    let mut faces = Vec::new();
    for j in 0..2 * n {
        faces.push([0, ring(1, j), ring(1, j + 1)]);
        faces.push([last, ring(n - 1, j + 1), ring(n - 1, j)]);
    }
    for i in 1..n - 1 {
        for j in 0..2 * n {
            faces.push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
            faces.push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
        }
    }
    let colors = Some(
        vertices
            .iter()
            .map(|v| [(v.z * 100.0 + 128.0) as u8; 3])
            .collect(),
    );
    let normals = Some(vertices.clone());
    TriMesh {
        vertices,
        faces,
        colors,
        normals,
    }
}

/// The unit square on the ground (z = 0) from the origin to (1, 1), facing up, with a 4 x 4
/// texture.
pub fn textured_square() -> crate::TexturedMesh {
    crate::TexturedMesh {
        positions: vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(1.0, 1.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
        ],
        normals: vec![Vector3::z(); 4],
        uvs: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        texture: image::RgbImage::from_fn(4, 4, |x, y| {
            image::Rgb([x as u8 * 60, y as u8 * 60, 128])
        }),
    }
}

//! Level of detail: meshoptimizer's quadric-error simplifier.

use autorecon_geometry::TriMesh;
use autorecon_geometry::mcubes::submesh;

/// The mesh with at most `target_faces` faces, collapsing the edges that change its shape
/// least first; colours and normals stay with their vertices and unused vertices are
/// dropped. A mesh already within the target comes back as it is.
pub fn simplify(mesh: &TriMesh, target_faces: usize) -> TriMesh {
    if mesh.faces.len() <= target_faces {
        return mesh.clone();
    }
    let positions = mesh.vertices_f32();
    let indices = mesh.flat_indices();
    // An error bound of the whole extent: the face count is the only limit.
    let mut kept = meshopt::simplify_decoder(
        &indices,
        &positions,
        target_faces * 3,
        1.0,
        meshopt::SimplifyOptions::None,
        None,
    );
    if kept.len() > target_faces * 3 {
        // Topology the quadric simplifier may not collapse (non-manifold edges) can stop it
        // short of the target; the sloppy one always gets there.
        kept = meshopt::simplify_sloppy_decoder(&indices, &positions, target_faces * 3, 1.0, None);
        kept.truncate(target_faces * 3);
    }
    let reduced = TriMesh {
        faces: kept.chunks_exact(3).map(|f| [f[0], f[1], f[2]]).collect(),
        ..mesh.clone()
    };
    let all: Vec<usize> = (0..reduced.faces.len()).collect();
    submesh(&reduced, &all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::sphere;

    #[test]
    fn reaches_the_target_and_keeps_the_shape_and_attributes() {
        let mesh = sphere(48);
        assert!(mesh.faces.len() > 9000);
        let small = simplify(&mesh, 1000);
        assert!(small.faces.len() <= 1000, "{} faces", small.faces.len());
        assert!(small.faces.len() > 800, "{} faces", small.faces.len());
        assert_eq!(small.colors.as_ref().unwrap().len(), small.vertices.len());
        let normals = small.normals.as_ref().unwrap();
        assert_eq!(normals.len(), small.vertices.len());
        for (v, n) in small.vertices.iter().zip(normals) {
            assert!((v.norm() - 1.0).abs() < 1e-6, "vertices stay on the sphere");
            assert!((v - n).norm() < 1e-9, "normals stay with their vertices");
        }
        let area = small.area();
        let sphere_area = 4.0 * std::f64::consts::PI;
        assert!((area / sphere_area - 1.0).abs() < 0.03, "area {area}");
    }

    #[test]
    fn a_mesh_within_the_target_is_kept() {
        let mesh = sphere(8);
        assert_eq!(simplify(&mesh, mesh.faces.len()), mesh);
    }
}

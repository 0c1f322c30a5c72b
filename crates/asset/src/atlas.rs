//! The UV atlas: xatlas cuts the mesh into charts, flattens and packs them.

use autorecon_geometry::{TriMesh, Vector3};

use crate::AssetError;

/// A mesh split along its charts' seams, each vertex with its place in the atlas.
#[derive(Debug, Clone, PartialEq)]
pub struct UvMesh {
    pub positions: Vec<Vector3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    /// Vertex colours of the source mesh (sRGB), where it had them.
    pub colors: Option<Vec<[u8; 3]>>,
    /// In `[0, 1]`, origin at the texture's top-left corner, v down.
    pub uvs: Vec<[f32; 2]>,
    /// The source mesh's faces in the same order, indexing the split vertices.
    pub faces: Vec<[u32; 3]>,
    /// For each vertex, the source mesh's vertex it was split from.
    pub source_vertex: Vec<u32>,
    /// The texture's size in texels: the page size asked for, square (a power of two where
    /// that was asked for, as mipmapping likes).
    pub width: u32,
    pub height: u32,
}

/// Charts the mesh and packs them at the highest texel density that fits one page `size`
/// texels wide, charts `2 * padding` texels apart. Normals are the mesh's own, else its
/// faces' area-weighted ones. `progress` answers whether to go on.
pub fn unwrap(
    mesh: &TriMesh,
    size: u32,
    padding: u32,
    progress: &(dyn Fn() -> bool + Sync),
) -> Result<UvMesh, AssetError> {
    if mesh.faces.is_empty() {
        return Err(AssetError::EmptyMesh);
    }
    let normals = match &mesh.normals {
        Some(n) if n.len() == mesh.vertices.len() => n.clone(),
        Some(n) => {
            return Err(AssetError::Normals {
                normals: n.len(),
                vertices: mesh.vertices.len(),
            });
        }
        None => mesh.face_normals_at_vertices(),
    };
    let positions = mesh.vertices_f32();
    let indices = mesh.flat_indices();
    let options = uvunwrap::Options {
        density: uvunwrap::Density::Auto { page_size: size },
        padding,
        ..Default::default()
    };
    let atlas = uvunwrap::generate_with_progress(
        &[uvunwrap::MeshInput::new(&positions, &indices)],
        &options,
        |_| progress(),
    )
    .map_err(|e| match e {
        uvunwrap::Error::Cancelled => AssetError::Stopped,
        other => AssetError::Atlas(other.to_string()),
    })?;
    if atlas.page_count != 1 {
        return Err(AssetError::Atlas(format!(
            "the charts need {} pages of {size} texels",
            atlas.page_count
        )));
    }
    let [out] = atlas.meshes.as_slice() else {
        return Err(AssetError::Atlas("one mesh in, another count out".into()));
    };
    if out.indices.len() != indices.len()
        || out
            .vertices
            .iter()
            .any(|v| v.xref as usize >= mesh.vertices.len())
    {
        return Err(AssetError::Atlas(
            "the atlas does not match its mesh".into(),
        ));
    }
    let source_vertex: Vec<u32> = out.vertices.iter().map(|v| v.xref).collect();
    let pick = |i: &u32| *i as usize;
    Ok(UvMesh {
        positions: source_vertex
            .iter()
            .map(|i| mesh.vertices[pick(i)])
            .collect(),
        normals: source_vertex.iter().map(|i| normals[pick(i)]).collect(),
        colors: mesh
            .colors
            .as_ref()
            .filter(|c| c.len() == mesh.vertices.len())
            .map(|c| source_vertex.iter().map(|i| c[pick(i)]).collect()),
        // The packer crops the page to the rows it used; the texture stays square.
        uvs: out
            .vertices
            .iter()
            .map(|v| [v.uv[0], v.uv[1] * atlas.height as f32 / atlas.width as f32])
            .collect(),
        faces: out
            .indices
            .chunks_exact(3)
            .map(|f| [f[0], f[1], f[2]])
            .collect(),
        source_vertex,
        width: atlas.width,
        height: atlas.width,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::sphere;

    /// Twice the signed area of a triangle in the plane.
    fn signed_area(a: [f32; 2], b: [f32; 2], c: [f32; 2]) -> f64 {
        let (ax, ay) = (f64::from(a[0]), f64::from(a[1]));
        let (bx, by) = (f64::from(b[0]), f64::from(b[1]));
        let (cx, cy) = (f64::from(c[0]), f64::from(c[1]));
        (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
    }

    #[test]
    fn charts_cover_the_texture_without_overlapping() {
        let mesh = sphere(24);
        let uv = unwrap(&mesh, 256, 2, &|| true).unwrap();
        assert_eq!((uv.width, uv.height), (256, 256));
        assert_eq!(uv.faces.len(), mesh.faces.len());
        for (i, f) in uv.faces.iter().enumerate() {
            let source = f.map(|v| uv.source_vertex[v as usize]);
            assert_eq!(source, mesh.faces[i], "faces keep their order and vertices");
        }
        assert!(uv.uvs.iter().flatten().all(|t| (0.0..=1.0).contains(t)));
        // Rasterise every chart: no texel centre is inside two faces, and the charts fill a
        // good part of the texture.
        let (n, m) = (uv.width as usize, uv.height as usize);
        let mut owner = vec![u32::MAX; n * m];
        let mut overlaps = 0;
        let mut covered = 0;
        for (fi, f) in uv.faces.iter().enumerate() {
            let t = f.map(|v| {
                let [u, v] = uv.uvs[v as usize];
                [u * n as f32, v * m as f32]
            });
            let total = signed_area(t[0], t[1], t[2]);
            if total.abs() < 1e-12 {
                continue;
            }
            for y in 0..m {
                for x in 0..n {
                    let p = [x as f32 + 0.5, y as f32 + 0.5];
                    let w = [
                        signed_area(t[1], t[2], p) / total,
                        signed_area(t[2], t[0], p) / total,
                        signed_area(t[0], t[1], p) / total,
                    ];
                    if w.iter().all(|&w| w > 1e-6) {
                        if owner[y * n + x] == u32::MAX {
                            owner[y * n + x] = fi as u32;
                            covered += 1;
                        } else {
                            overlaps += 1;
                        }
                    }
                }
            }
        }
        assert_eq!(overlaps, 0);
        let fill = covered as f64 / (n * m) as f64;
        assert!(fill > 0.3, "the charts fill {fill:.2} of the texture");
    }

    #[test]
    fn an_empty_mesh_is_an_error() {
        assert!(matches!(
            unwrap(&TriMesh::default(), 64, 2, &|| true),
            Err(AssetError::EmptyMesh)
        ));
    }
}

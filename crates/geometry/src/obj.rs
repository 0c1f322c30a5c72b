//! Wavefront OBJ export.

use std::io::Write;
use std::path::Path;

use crate::mesh::TriMesh;

/// Writes a mesh as OBJ: `v x y z` (or `v x y z r g b` with colours as floats in 0–1 when
/// the mesh has colours) and 1-based `f a b c` faces.
pub fn write_obj(path: &Path, mesh: &TriMesh) -> Result<(), std::io::Error> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(out, "# autorecon")?;
    let colors = mesh
        .colors
        .as_ref()
        .filter(|c| c.len() == mesh.vertices.len());
    for (i, v) in mesh.vertices.iter().enumerate() {
        match colors {
            Some(c) => {
                let [r, g, b] = c[i].map(|x| f64::from(x) / 255.0);
                writeln!(out, "v {} {} {} {r:.6} {g:.6} {b:.6}", v.x, v.y, v.z)?;
            }
            None => writeln!(out, "v {} {} {}", v.x, v.y, v.z)?,
        }
    }
    for [a, b, c] in &mesh.faces {
        writeln!(out, "f {} {} {}", a + 1, b + 1, c + 1)?;
    }
    out.flush()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn writes_vertices_colours_and_one_based_faces() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.obj");
        let mesh = TriMesh {
            vertices: vec![Vector3::zeros(), Vector3::x(), Vector3::new(0.0, 1.5, 0.0)],
            faces: vec![[0, 1, 2]],
            colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 51]]),
            normals: None,
        };
        write_obj(&path, &mesh).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
        assert_eq!(lines[0], "v 0 0 0 1.000000 0.000000 0.000000");
        assert_eq!(lines[2], "v 0 1.5 0 0.000000 0.000000 0.200000");
        assert_eq!(lines[3], "f 1 2 3");
        let plain = TriMesh {
            colors: None,
            ..mesh
        };
        write_obj(&path, &plain).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\nv 1 0 0\n"));
    }
}

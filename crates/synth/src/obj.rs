//! A minimal Wavefront OBJ reader: `v` and `f` lines only (polygons fan-triangulated,
//! `v/vt/vn` and negative indices accepted); everything else is ignored.

use autorecon_geometry::{TriMesh, Vector3};

/// Parses OBJ text; errors name the 1-based line.
pub fn parse_obj(text: &str) -> Result<TriMesh, String> {
    let mut m = TriMesh::default();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .map_err(|e| format!("line {}: bad vertex: {e}", n + 1))?;
                if c.len() != 3 {
                    return Err(format!("line {}: a vertex needs 3 coordinates", n + 1));
                }
                m.vertices.push(Vector3::new(c[0], c[1], c[2]));
            }
            Some("f") => {
                let mut idx = Vec::new();
                for tok in it {
                    let first = tok.split('/').next().unwrap_or("");
                    let i: i64 = first
                        .parse()
                        .map_err(|e| format!("line {}: bad face index {tok:?}: {e}", n + 1))?;
                    let count = m.vertices.len() as i64;
                    let i = if i < 0 { count + i } else { i - 1 };
                    if i < 0 || i >= count {
                        return Err(format!("line {}: face index {tok} out of range", n + 1));
                    }
                    idx.push(i as u32);
                }
                if idx.len() < 3 {
                    return Err(format!("line {}: a face needs 3 vertices", n + 1));
                }
                for k in 1..idx.len() - 1 {
                    m.faces.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if m.faces.is_empty() {
        return Err("no faces".into());
    }
    Ok(m)
}

/// Drops vertices no face uses (renumbering faces) and faces with repeated vertices.
pub(crate) fn compact(m: &mut TriMesh) {
    m.faces
        .retain(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2]);
    let mut map = vec![u32::MAX; m.vertices.len()];
    let mut verts = Vec::new();
    for f in &mut m.faces {
        for i in f.iter_mut() {
            let slot = &mut map[*i as usize];
            if *slot == u32::MAX {
                *slot = verts.len() as u32;
                verts.push(m.vertices[*i as usize]);
            }
            *i = *slot;
        }
    }
    m.vertices = verts;
    m.colors = None;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_vertices_and_fans_polygons() {
        let text = "# a quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 5 5 5\nvn 0 0 1\n\
                    f 1/1/1 2/2/1 3/3/1 4/4/1\nf -5 -4 -3\n";
        let mut m = parse_obj(text).unwrap();
        assert_eq!(m.vertices.len(), 5);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
        compact(&mut m);
        assert_eq!(m.vertices.len(), 4);
        assert!(parse_obj("v 0 0 0\nf 1 2 3\n").is_err());
        assert!(parse_obj("v 0 0\n").is_err());
    }
}

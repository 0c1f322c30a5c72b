//! Binary glTF 2.0 (`.glb`) export.
//!
//! Our world is z-up; glTF is y-up, so every position is mapped (x, y, z) → (x, z, −y), a
//! proper rotation that keeps the triangle winding.

use std::path::Path;

use nalgebra::Vector3;
use serde_json::json;

use crate::mesh::TriMesh;

const GLB_MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A; // "JSON"
const CHUNK_BIN: u32 = 0x004E_4942; // "BIN\0"

/// Maps a z-up world point to glTF's y-up frame: (x, y, z) → (x, z, −y).
pub fn to_gltf_frame(p: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p.x, p.z, -p.y)
}

/// Writes a mesh as a binary glTF 2.0 file: one mesh with `POSITION` (f32, with min/max),
/// `COLOR_0` (normalized u8 RGBA, alpha 255) when the mesh has colours, and u32 indices.
pub fn write_glb(path: &Path, mesh: &TriMesh) -> Result<(), std::io::Error> {
    std::fs::write(path, glb_bytes(mesh))
}

/// The bytes [`write_glb`] writes.
pub fn glb_bytes(mesh: &TriMesh) -> Vec<u8> {
    let n = mesh.vertices.len();
    let colors = mesh.colors.as_ref().filter(|c| c.len() == n);
    let mut bin = Vec::new();
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for v in &mesh.vertices {
        let g = to_gltf_frame(v);
        for k in 0..3 {
            let x = g[k] as f32;
            lo[k] = lo[k].min(x);
            hi[k] = hi[k].max(x);
            bin.extend(x.to_le_bytes());
        }
    }
    let pos_len = bin.len();
    let color_off = bin.len();
    if let Some(c) = colors {
        for rgb in c {
            bin.extend([rgb[0], rgb[1], rgb[2], 255]);
        }
    }
    let color_len = bin.len() - color_off;
    let index_off = bin.len();
    for f in &mesh.faces {
        for &i in f {
            bin.extend(i.to_le_bytes());
        }
    }
    let index_len = bin.len() - index_off;

    let doc = if n == 0 || mesh.faces.is_empty() {
        // glTF forbids empty accessors: an empty scene.
        json!({
            "asset": {"version": "2.0", "generator": "autorecon"},
            "scene": 0,
            "scenes": [{"nodes": []}],
        })
    } else {
        let mut views =
            vec![json!({"buffer": 0, "byteOffset": 0, "byteLength": pos_len, "target": 34962})];
        let mut accessors = vec![json!({
            "bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3",
            "min": lo, "max": hi,
        })];
        let mut attributes = serde_json::Map::new();
        attributes.insert("POSITION".into(), json!(0));
        if colors.is_some() {
            views.push(json!({"buffer": 0, "byteOffset": color_off, "byteLength": color_len, "target": 34962}));
            accessors.push(json!({
                "bufferView": views.len() - 1, "componentType": 5121, "normalized": true,
                "count": n, "type": "VEC4",
            }));
            attributes.insert("COLOR_0".into(), json!(accessors.len() - 1));
        }
        views.push(
            json!({"buffer": 0, "byteOffset": index_off, "byteLength": index_len, "target": 34963}),
        );
        accessors.push(json!({
            "bufferView": views.len() - 1, "componentType": 5125,
            "count": mesh.faces.len() * 3, "type": "SCALAR",
        }));
        json!({
            "asset": {"version": "2.0", "generator": "autorecon"},
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "nodes": [{"mesh": 0, "name": "object"}],
            "meshes": [{"name": "object", "primitives": [{
                "attributes": attributes,
                "indices": accessors.len() - 1,
                "material": 0,
                "mode": 4,
            }]}],
            "materials": [{"name": "vertex_colour", "pbrMetallicRoughness": {
                "baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0,
            }}],
            "buffers": [{"byteLength": bin.len()}],
            "bufferViews": views,
            "accessors": accessors,
        })
    };
    let has_bin = doc.get("buffers").is_some();
    let mut json_bytes = serde_json::to_vec(&doc).expect("json of plain values");
    while json_bytes.len() % 4 != 0 {
        json_bytes.push(b' ');
    }
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let mut total = 12 + 8 + json_bytes.len();
    if has_bin {
        total += 8 + bin.len();
    }
    let mut out = Vec::with_capacity(total);
    out.extend(GLB_MAGIC.to_le_bytes());
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((json_bytes.len() as u32).to_le_bytes());
    out.extend(CHUNK_JSON.to_le_bytes());
    out.extend(&json_bytes);
    if has_bin {
        out.extend((bin.len() as u32).to_le_bytes());
        out.extend(CHUNK_BIN.to_le_bytes());
        out.extend(&bin);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u32_at(b: &[u8], i: usize) -> u32 {
        u32::from_le_bytes(b[i..i + 4].try_into().unwrap())
    }

    #[test]
    fn writes_a_valid_glb_in_the_y_up_frame() {
        let mesh = TriMesh {
            vertices: vec![
                Vector3::new(0.0, 0.0, 0.0),
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.0, 2.0, 3.0),
            ],
            faces: vec![[0, 1, 2]],
            colors: Some(vec![[10, 20, 30], [40, 50, 60], [70, 80, 90]]),
            normals: None,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.glb");
        write_glb(&path, &mesh).unwrap();
        let b = std::fs::read(&path).unwrap();
        assert_eq!(&b[0..4], b"glTF");
        assert_eq!(u32_at(&b, 4), 2);
        assert_eq!(u32_at(&b, 8) as usize, b.len());
        let jlen = u32_at(&b, 12) as usize;
        assert_eq!(&b[16..20], b"JSON");
        assert_eq!(jlen % 4, 0);
        let doc: serde_json::Value = serde_json::from_slice(&b[20..20 + jlen]).unwrap();
        assert_eq!(doc["asset"]["version"], "2.0");
        let prim = &doc["meshes"][0]["primitives"][0];
        let pos = &doc["accessors"][prim["attributes"]["POSITION"].as_u64().unwrap() as usize];
        assert_eq!(pos["count"], 3);
        assert_eq!(pos["min"], json!([0.0, 0.0, -2.0]));
        assert_eq!(pos["max"], json!([1.0, 3.0, 0.0]));
        let col = &doc["accessors"][prim["attributes"]["COLOR_0"].as_u64().unwrap() as usize];
        assert_eq!(col["componentType"], 5121);
        assert_eq!(col["normalized"], true);
        let idx = &doc["accessors"][prim["indices"].as_u64().unwrap() as usize];
        assert_eq!(idx["componentType"], 5125);
        let bin_at = 20 + jlen;
        let blen = u32_at(&b, bin_at) as usize;
        assert_eq!(&b[bin_at + 4..bin_at + 8], b"BIN\0");
        assert_eq!(bin_at + 8 + blen, b.len());
        assert!(blen as u64 >= doc["buffers"][0]["byteLength"].as_u64().unwrap());
        let bin = &b[bin_at + 8..];
        // Third vertex (0, 2, 3) becomes (0, 3, -2).
        let f = |i: usize| f32::from_le_bytes(bin[i * 4..i * 4 + 4].try_into().unwrap());
        assert_eq!([f(6), f(7), f(8)], [0.0, 3.0, -2.0]);
        let view = &doc["bufferViews"][idx["bufferView"].as_u64().unwrap() as usize];
        let off = view["byteOffset"].as_u64().unwrap() as usize;
        assert_eq!(u32_at(bin, off + 8), 2);
    }

    #[test]
    fn empty_meshes_give_an_empty_scene() {
        let b = glb_bytes(&TriMesh::default());
        assert_eq!(&b[0..4], b"glTF");
        assert_eq!(u32_at(&b, 8) as usize, b.len());
        let jlen = u32_at(&b, 12) as usize;
        let doc: serde_json::Value = serde_json::from_slice(&b[20..20 + jlen]).unwrap();
        assert!(doc.get("meshes").is_none());
    }
}

//! Binary glTF 2.0: one textured mesh with a metallic-roughness material, its image embedded.

use serde_json::json;

use crate::placement::Placement;
use crate::{AssetError, TextureFormat, TexturedMesh};

const GLB_MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A; // "JSON"
const CHUNK_BIN: u32 = 0x004E_4942; // "BIN\0"
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;

/// The roughness of the material: a matte surface, as the captured colours carry their own
/// shading.
pub const ROUGHNESS: f32 = 0.8;

/// The `.glb` bytes of `mesh` placed by `placement`: `POSITION`, `NORMAL` and `TEXCOORD_0`
/// accessors, u32 indices, the texture as an embedded image in `format`, a material with
/// it as `baseColorTexture`, metallic 0.
pub fn glb_bytes(
    mesh: &TexturedMesh,
    placement: &Placement,
    format: TextureFormat,
) -> Result<Vec<u8>, AssetError> {
    mesh.check()?;
    let image = format.encode(&mesh.texture)?;
    let n = mesh.positions.len();
    let mut bin: Vec<u8> = Vec::new();
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in &mesh.positions {
        let q = placement.point(p);
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
            bin.extend(q[k].to_le_bytes());
        }
    }
    let positions = (0, bin.len());
    let start = bin.len();
    for normal in &mesh.normals {
        // Unit length in f32, as the validator checks.
        let d = placement.direction(normal);
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = if len > 0.0 {
            d.map(|v| v / len)
        } else {
            [0.0, 1.0, 0.0]
        };
        for v in d {
            bin.extend(v.to_le_bytes());
        }
    }
    let normals = (start, bin.len() - start);
    let start = bin.len();
    for uv in &mesh.uvs {
        bin.extend(uv[0].to_le_bytes());
        bin.extend(uv[1].to_le_bytes());
    }
    let uvs = (start, bin.len() - start);
    let start = bin.len();
    for f in &mesh.faces {
        for i in f {
            bin.extend(i.to_le_bytes());
        }
    }
    let indices = (start, bin.len() - start);
    let start = bin.len();
    bin.extend(&image);
    let image_view = (start, image.len());
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let vertex_view = |(offset, length): (usize, usize), stride: usize| json!({"buffer": 0, "byteOffset": offset, "byteLength": length, "byteStride": stride, "target": ARRAY_BUFFER});
    let doc = json!({
        "asset": {"version": "2.0", "generator": "autorecon"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "object"}],
        "meshes": [{"name": "object", "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
            "indices": 3,
            "material": 0,
            "mode": 4,
        }]}],
        "materials": [{
            "name": "captured",
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicFactor": 0.0,
                "roughnessFactor": ROUGHNESS,
            },
        }],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": 4, "mimeType": format.mime_type()}],
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": [
            vertex_view(positions, 12),
            vertex_view(normals, 12),
            vertex_view(uvs, 8),
            {"buffer": 0, "byteOffset": indices.0, "byteLength": indices.1, "target": ELEMENT_ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": image_view.0, "byteLength": image_view.1},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi},
            {"bufferView": 1, "componentType": FLOAT, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": FLOAT, "count": n, "type": "VEC2"},
            {"bufferView": 3, "componentType": UNSIGNED_INT, "count": mesh.faces.len() * 3, "type": "SCALAR"},
        ],
    });
    let mut json_bytes = serde_json::to_vec(&doc).expect("json of plain values");
    while !json_bytes.len().is_multiple_of(4) {
        json_bytes.push(b' ');
    }
    let total = 12 + 8 + json_bytes.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend(GLB_MAGIC.to_le_bytes());
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((json_bytes.len() as u32).to_le_bytes());
    out.extend(CHUNK_JSON.to_le_bytes());
    out.extend(&json_bytes);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(CHUNK_BIN.to_le_bytes());
    out.extend(&bin);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::textured_square;

    fn u32_at(b: &[u8], i: usize) -> u32 {
        u32::from_le_bytes(b[i..i + 4].try_into().unwrap())
    }

    #[test]
    fn the_glb_holds_a_textured_y_up_mesh() {
        let mesh = textured_square();
        let placement = Placement {
            origin: autorecon_geometry::Vector3::new(0.5, 0.5, 0.0),
            axes: autorecon_geometry::Matrix3::identity(),
            scale: 2.0,
        };
        let b = glb_bytes(&mesh, &placement, TextureFormat::Png).unwrap();
        assert_eq!(&b[0..4], b"glTF");
        assert_eq!(u32_at(&b, 8) as usize, b.len());
        let jlen = u32_at(&b, 12) as usize;
        let doc: serde_json::Value = serde_json::from_slice(&b[20..20 + jlen]).unwrap();
        let prim = &doc["meshes"][0]["primitives"][0];
        assert_eq!(prim["attributes"]["NORMAL"], 1);
        assert_eq!(prim["attributes"]["TEXCOORD_0"], 2);
        let material = &doc["materials"][0]["pbrMetallicRoughness"];
        assert_eq!(material["baseColorTexture"]["index"], 0);
        assert_eq!(material["metallicFactor"], 0.0);
        // The square lies on the ground, z = 0 in the object frame: y = 0 here, centred,
        // twice as large.
        assert_eq!(doc["accessors"][0]["min"], json!([-1.0, 0.0, -1.0]));
        assert_eq!(doc["accessors"][0]["max"], json!([1.0, 0.0, 1.0]));
        let bin = &b[20 + jlen + 8..];
        let view = &doc["bufferViews"][4];
        let offset = view["byteOffset"].as_u64().unwrap() as usize;
        let length = view["byteLength"].as_u64().unwrap() as usize;
        let png = image::load_from_memory(&bin[offset..offset + length]).unwrap();
        assert_eq!(png.to_rgb8(), mesh.texture);
        // The normal (0, 0, 1) is glTF's up.
        let normal_at = doc["bufferViews"][1]["byteOffset"].as_u64().unwrap() as usize;
        let f = |i: usize| {
            f32::from_le_bytes(
                bin[normal_at + 4 * i..normal_at + 4 * i + 4]
                    .try_into()
                    .unwrap(),
            )
        };
        assert_eq!([f(0), f(1), f(2)], [0.0, 1.0, 0.0]);
    }
}

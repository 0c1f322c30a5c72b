//! USDZ for Apple's Quick Look and AR: a USD layer (text) with one mesh and a
//! `UsdPreviewSurface` material, and its texture, in an uncompressed zip whose files start
//! on 64-byte boundaries, as the USDZ specification asks.

use std::fmt::Write as _;
use std::io::Write as _;

use crate::glb::ROUGHNESS;
use crate::placement::Placement;
use crate::{AssetError, TextureFormat, TexturedMesh};

/// The bytes of `mesh.usdz`: `mesh.usda`, y-up, one unit a metre when `metres` (else one
/// object unit as one metre), and its texture.
pub fn usdz_bytes(
    mesh: &TexturedMesh,
    placement: &Placement,
    format: TextureFormat,
) -> Result<Vec<u8>, AssetError> {
    mesh.check()?;
    let texture_name = format!("texture.{}", format.extension());
    let texture = format.encode(&mesh.texture)?;
    let layer = usda(mesh, placement, &texture_name);
    let zip_error = |source| AssetError::Zip {
        path: "mesh.usdz".into(),
        source,
    };
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .with_alignment(64);
    for (name, bytes) in [("mesh.usda", layer.as_bytes()), (&texture_name, &texture)] {
        zip.start_file(name, options).map_err(zip_error)?;
        zip.write_all(bytes).map_err(|e| zip_error(e.into()))?;
    }
    Ok(zip.finish().map_err(zip_error)?.into_inner())
}

fn usda(mesh: &TexturedMesh, placement: &Placement, texture: &str) -> String {
    let mut s = String::with_capacity(mesh.positions.len() * 120 + mesh.faces.len() * 24);
    let list = |s: &mut String, items: &mut dyn Iterator<Item = String>| {
        s.push('[');
        let mut first = true;
        for item in items {
            if !first {
                s.push_str(", ");
            }
            first = false;
            s.push_str(&item);
        }
        s.push(']');
    };
    let _ = write!(
        s,
        "#usda 1.0\n(\n    defaultPrim = \"Object\"\n    metersPerUnit = 1\n    upAxis = \"Y\"\n)\n\n\
         def Xform \"Object\" (\n    kind = \"component\"\n)\n{{\n    def Mesh \"Mesh\" (\n        prepend apiSchemas = [\"MaterialBindingAPI\"]\n    )\n    {{\n\
         \x20       uniform bool doubleSided = 0\n        int[] faceVertexCounts = "
    );
    list(&mut s, &mut mesh.faces.iter().map(|_| "3".to_string()));
    s.push_str("\n        int[] faceVertexIndices = ");
    list(
        &mut s,
        &mut mesh.faces.iter().flat_map(|f| f.map(|i| i.to_string())),
    );
    s.push_str("\n        rel material:binding = </Object/Materials/Captured>\n        normal3f[] normals = ");
    list(
        &mut s,
        &mut mesh.normals.iter().map(|n| {
            let [x, y, z] = placement.direction(n);
            format!("({x}, {y}, {z})")
        }),
    );
    s.push_str(
        " (\n            interpolation = \"vertex\"\n        )\n        point3f[] points = ",
    );
    list(
        &mut s,
        &mut mesh.positions.iter().map(|p| {
            let [x, y, z] = placement.point(p);
            format!("({x}, {y}, {z})")
        }),
    );
    s.push_str("\n        texCoord2f[] primvars:st = ");
    list(
        &mut s,
        &mut mesh.uvs.iter().map(|[u, v]| format!("({u}, {})", 1.0 - v)),
    );
    let _ = write!(
        s,
        " (\n            interpolation = \"vertex\"\n        )\n        uniform token subdivisionScheme = \"none\"\n    }}\n\n\
         \x20   def Scope \"Materials\"\n    {{\n        def Material \"Captured\"\n        {{\n\
         \x20           token outputs:surface.connect = </Object/Materials/Captured/Surface.outputs:surface>\n\n\
         \x20           def Shader \"Surface\"\n            {{\n\
         \x20               uniform token info:id = \"UsdPreviewSurface\"\n\
         \x20               color3f inputs:diffuseColor.connect = </Object/Materials/Captured/BaseColour.outputs:rgb>\n\
         \x20               float inputs:metallic = 0\n\
         \x20               float inputs:roughness = {ROUGHNESS}\n\
         \x20               token outputs:surface\n            }}\n\n\
         \x20           def Shader \"BaseColour\"\n            {{\n\
         \x20               uniform token info:id = \"UsdUVTexture\"\n\
         \x20               asset inputs:file = @{texture}@\n\
         \x20               float2 inputs:st.connect = </Object/Materials/Captured/Coordinates.outputs:result>\n\
         \x20               token inputs:sourceColorSpace = \"sRGB\"\n\
         \x20               token inputs:wrapS = \"clamp\"\n\
         \x20               token inputs:wrapT = \"clamp\"\n\
         \x20               float3 outputs:rgb\n            }}\n\n\
         \x20           def Shader \"Coordinates\"\n            {{\n\
         \x20               uniform token info:id = \"UsdPrimvarReader_float2\"\n\
         \x20               string inputs:varname = \"st\"\n\
         \x20               float2 outputs:result\n            }}\n        }}\n    }}\n}}\n"
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::textured_square;

    #[test]
    fn files_are_stored_uncompressed_on_64_byte_boundaries() {
        let mesh = textured_square();
        let placement = Placement {
            origin: autorecon_geometry::Vector3::zeros(),
            axes: autorecon_geometry::Matrix3::identity(),
            scale: 1.0,
        };
        let bytes = usdz_bytes(&mesh, &placement, TextureFormat::Png).unwrap();
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(&bytes)).unwrap();
        assert_eq!(zip.len(), 2);
        let first = zip.by_index(0).unwrap();
        assert_eq!(
            first.name().unwrap(),
            "mesh.usda",
            "the root layer comes first"
        );
        drop(first);
        for i in 0..zip.len() {
            let file = zip.by_index(i).unwrap();
            assert_eq!(file.compression(), zip::CompressionMethod::Stored);
            assert_eq!(
                file.data_start().unwrap() % 64,
                0,
                "{}",
                file.name().unwrap()
            );
        }
        let mut layer = String::new();
        std::io::Read::read_to_string(&mut zip.by_name("mesh.usda").unwrap(), &mut layer).unwrap();
        assert!(layer.starts_with("#usda 1.0\n"));
        assert!(layer.contains("upAxis = \"Y\""));
        assert!(layer.contains("int[] faceVertexIndices = [0, 1, 2, 0, 2, 3]"));
        assert!(layer.contains("asset inputs:file = @texture.png@"));
    }
}

//! Content-ready assets from the reconstructed mesh: fewer faces (meshoptimizer's quadric
//! simplifier), a UV atlas (xatlas), a base-colour texture baked from the frames that see
//! each surface point, and the files content tools open as they are (binary glTF, OBJ with
//! its material, USDZ), all y-up with the object standing on the origin.
//!
//! Pure computation on values; the only I/O is writing the files it is asked to write.

mod atlas;
mod bake;
mod glb;
mod obj;
mod placement;
mod raster;
mod simplify;
#[cfg(test)]
mod testing;
mod usdz;
mod view;

use autorecon_geometry::Vector3;
use image::RgbImage;

pub use atlas::{UvMesh, unwrap};
pub use bake::{BakeOptions, BakeReport, BakeView, bake};
pub use glb::glb_bytes;
pub use obj::{ObjFiles, write_obj, write_whole};
pub use placement::Placement;
pub use raster::{Rasterized, rasterize};
pub use simplify::simplify;
pub use usdz::usdz_bytes;
pub use view::{Rendering, render_textured, render_vertex_colours};

/// A mesh with a UV map and its base-colour texture, in the object frame (z-up).
#[derive(Debug, Clone)]
pub struct TexturedMesh {
    pub positions: Vec<Vector3<f64>>,
    /// Unit vertex normals.
    pub normals: Vec<Vector3<f64>>,
    /// Texture coordinates in `[0, 1]`, origin at the image's top-left corner, v down
    /// (glTF's convention).
    pub uvs: Vec<[f32; 2]>,
    pub faces: Vec<[u32; 3]>,
    /// The base colour as the frames show it (sRGB).
    pub texture: RgbImage,
}

impl TexturedMesh {
    /// Whether the mesh can be written: faces, and a normal and texture coordinate for every
    /// vertex.
    pub fn check(&self) -> Result<(), AssetError> {
        if self.faces.is_empty() {
            return Err(AssetError::EmptyMesh);
        }
        let vertices = self.positions.len();
        if self.normals.len() != vertices || self.uvs.len() != vertices {
            return Err(AssetError::Attributes {
                normals: self.normals.len(),
                uvs: self.uvs.len(),
                vertices,
            });
        }
        Ok(())
    }
}

/// How the texture is stored in the files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TextureFormat {
    Png,
    /// JPEG at the given quality (1–100).
    Jpeg(u8),
}

impl TextureFormat {
    pub fn extension(self) -> &'static str {
        match self {
            TextureFormat::Png => "png",
            TextureFormat::Jpeg(_) => "jpg",
        }
    }

    pub fn mime_type(self) -> &'static str {
        match self {
            TextureFormat::Png => "image/png",
            TextureFormat::Jpeg(_) => "image/jpeg",
        }
    }

    /// The image's file bytes in this format.
    pub fn encode(self, image: &RgbImage) -> Result<Vec<u8>, AssetError> {
        let mut bytes = std::io::Cursor::new(Vec::new());
        match self {
            TextureFormat::Png => image
                .write_to(&mut bytes, image::ImageFormat::Png)
                .map_err(AssetError::Encode)?,
            TextureFormat::Jpeg(quality) => {
                let encoder =
                    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality);
                image
                    .write_with_encoder(encoder)
                    .map_err(AssetError::Encode)?
            }
        }
        Ok(bytes.into_inner())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AssetError {
    #[error("the mesh has no faces")]
    EmptyMesh,
    #[error("stopped")]
    Stopped,
    #[error("the mesh has {normals} normals and {uvs} texture coordinates for {vertices} vertices")]
    Attributes {
        normals: usize,
        uvs: usize,
        vertices: usize,
    },
    #[error("the mesh has {normals} normals for {vertices} vertices")]
    Normals { normals: usize, vertices: usize },
    #[error("the uv atlas could not be made: {0}")]
    Atlas(String),
    #[error("cannot encode the texture")]
    Encode(#[source] image::ImageError),
    #[error("cannot write {path}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write the archive {path}")]
    Zip {
        path: String,
        #[source]
        source: zip::result::ZipError,
    },
}

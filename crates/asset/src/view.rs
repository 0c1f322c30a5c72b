//! The model as a camera sees it: the textured mesh with bilinear texture lookups, or a
//! vertex-coloured mesh with its colours interpolated, through a pinhole camera. Colours are
//! interpolated in linear light, as a viewer does. This is how a texture is measured against
//! frames it was not baked from.

use autorecon_geometry::{Intrinsics, Pose, TriMesh};
use image::RgbImage;

use crate::TexturedMesh;
use crate::bake::{linear_to_srgb, srgb_to_linear};
use crate::raster::{NO_FACE, Rasterized, rasterize};

/// A rendered view: the colour at each pixel the mesh covers (black elsewhere).
#[derive(Debug, Clone)]
pub struct Rendering {
    pub image: RgbImage,
    /// Row-major: whether a face is seen at the pixel.
    pub covered: Vec<bool>,
}

/// The textured mesh through the camera.
pub fn render_textured(mesh: &TexturedMesh, intrinsics: &Intrinsics, pose: &Pose) -> Rendering {
    let seen = rasterize(&mesh.positions, &mesh.faces, intrinsics, pose);
    let texture = LinearTexture::new(&mesh.texture);
    shade(&seen, |face, w| {
        let f = mesh.faces[face as usize].map(|v| mesh.uvs[v as usize]);
        let u = w[0] * f[0][0] + w[1] * f[1][0] + w[2] * f[2][0];
        let v = w[0] * f[0][1] + w[1] * f[1][1] + w[2] * f[2][1];
        texture.bilinear(u, v)
    })
}

/// The mesh with its vertex colours (grey without them) through the camera.
pub fn render_vertex_colours(mesh: &TriMesh, intrinsics: &Intrinsics, pose: &Pose) -> Rendering {
    let seen = rasterize(&mesh.vertices, &mesh.faces, intrinsics, pose);
    let linear: Vec<[f32; 3]> = match &mesh.colors {
        Some(colors) => colors.iter().map(|c| c.map(srgb_to_linear)).collect(),
        None => vec![[srgb_to_linear(180); 3]; mesh.vertices.len()],
    };
    shade(&seen, |face, w| {
        let f = mesh.faces[face as usize].map(|v| linear[v as usize]);
        std::array::from_fn(|k| w[0] * f[0][k] + w[1] * f[1][k] + w[2] * f[2][k])
    })
}

fn shade(seen: &Rasterized, colour: impl Fn(u32, [f32; 3]) -> [f32; 3]) -> Rendering {
    let mut covered = vec![false; seen.face.len()];
    let image = RgbImage::from_fn(seen.width, seen.height, |x, y| {
        let i = seen.index(x, y);
        let face = seen.face[i];
        if face == NO_FACE {
            return image::Rgb([0, 0, 0]);
        }
        covered[i] = true;
        image::Rgb(colour(face, seen.weights[i]).map(linear_to_srgb))
    });
    Rendering { image, covered }
}

/// A texture in linear light, sampled at texture coordinates in [0, 1] with v down (glTF's
/// convention), clamped at the edges.
struct LinearTexture {
    width: usize,
    height: usize,
    texels: Vec<[f32; 3]>,
}

impl LinearTexture {
    fn new(image: &RgbImage) -> Self {
        LinearTexture {
            width: image.width() as usize,
            height: image.height() as usize,
            texels: image.pixels().map(|p| p.0.map(srgb_to_linear)).collect(),
        }
    }

    fn bilinear(&self, u: f32, v: f32) -> [f32; 3] {
        let x = (u * self.width as f32 - 0.5).clamp(0.0, (self.width - 1) as f32);
        let y = (v * self.height as f32 - 0.5).clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |x: usize, y: usize| self.texels[y * self.width + x];
        let (a, b, c, d) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
        std::array::from_fn(|k| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::textured_square;
    use autorecon_geometry::Vector3;

    /// 64 x 64 pixels looking down at the unit square from above its centre; it covers
    /// the middle 50 pixels.
    fn camera_above() -> (Intrinsics, Pose) {
        let k = Intrinsics {
            width: 64,
            height: 64,
            fx: 100.0,
            fy: 100.0,
            cx: 32.0,
            cy: 32.0,
        };
        let pose = Pose::look_at(
            &Vector3::new(0.5, 0.5, 2.0),
            &Vector3::new(0.5, 0.5, 0.0),
            &Vector3::y(),
        );
        (k, pose)
    }

    #[test]
    fn the_texture_shows_where_its_uvs_put_it() {
        let mesh = textured_square();
        let (k, pose) = camera_above();
        let seen = render_textured(&mesh, &k, &pose);
        assert!(seen.covered[32 * 64 + 32]);
        assert!(!seen.covered[0], "the corner pixel is off the square");
        // Red grows with u (x on the ground) from 0 to 180 in four texels: across the middle
        // row it rises, and at the centre it lies between the two middle texels' 60 and 120.
        let row: Vec<u8> = (8..56).map(|x| seen.image.get_pixel(x, 32)[0]).collect();
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        assert!(row[0] < 10 && row[row.len() - 1] > 170, "{row:?}");
        let centre = seen.image.get_pixel(32, 32);
        assert!((60..=120).contains(&centre[0]), "{centre:?}");
        assert!(
            (120..=136).contains(&centre[2]),
            "blue is 128 everywhere: {centre:?}"
        );
    }

    #[test]
    fn vertex_colours_are_interpolated_across_faces() {
        let square = textured_square();
        let mesh = TriMesh {
            vertices: square.positions.clone(),
            faces: square.faces.clone(),
            colors: Some(vec![[0, 0, 0], [255, 255, 255], [255, 255, 255], [0, 0, 0]]),
            normals: None,
        };
        let (k, pose) = camera_above();
        let seen = render_vertex_colours(&mesh, &k, &pose);
        let row: Vec<u8> = (8..56).map(|x| seen.image.get_pixel(x, 32)[1]).collect();
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        assert!(row[0] < 60 && row[row.len() - 1] > 240, "{row:?}");
    }
}

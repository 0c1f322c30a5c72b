//! Texture baking: every texel of the atlas takes its surface point's colour from the frames
//! that see that point.
//!
//! A frame sees a texel's point when the point projects into it and is not behind the mesh's
//! depth there (the mesh rasterised from that camera). Its colour is weighted by how squarely
//! the frame faces the surface, its distance, its sharpness and how far the pixel lies from a
//! depth edge (where a small error of pose or shape picks up the background). The frames are
//! blended in linear light after an exposure gain per frame and channel, fitted so that each
//! frame agrees with the blend of all of them: a frame filmed brighter does not leave a step
//! where it is the best view. Around the charts the colours are grown outwards by the
//! padding, so that mipmapping and bilinear filtering never reach an unfilled texel.

use autorecon_geometry::{Intrinsics, Matrix3, Pose, Vector3};
use image::RgbImage;
use rayon::prelude::*;

use crate::AssetError;
use crate::atlas::UvMesh;
use crate::raster::{NO_FACE, rasterize};

/// One frame to take colours from: its image and the camera that took it (intrinsics at the
/// image's size).
#[derive(Debug, Clone, Copy)]
pub struct BakeView<'a> {
    pub intrinsics: Intrinsics,
    pub pose: Pose,
    pub image: &'a RgbImage,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BakeOptions {
    /// Texels the colours are grown outwards from each chart.
    pub padding: u32,
}

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions { padding: 16 }
    }
}

/// What the baking found.
#[derive(Debug, Clone, PartialEq)]
pub struct BakeReport {
    /// Texels inside the charts.
    pub texels: usize,
    /// Of those, the ones at least one frame sees; the rest take the mesh's vertex colours.
    pub seen: usize,
    /// Each frame's exposure gain (red, green, blue).
    pub gains: Vec<[f32; 3]>,
}

/// Bakes the base-colour texture of `mesh` from `views`, at the atlas's size. `progress` gets the fraction done
/// and answers whether to go on; when it answers no, baking stops with
/// [`AssetError::Stopped`].
pub fn bake(
    mesh: &UvMesh,
    views: &[BakeView<'_>],
    options: &BakeOptions,
    progress: &mut dyn FnMut(f64) -> bool,
) -> Result<(RgbImage, BakeReport), AssetError> {
    if mesh.faces.is_empty() {
        return Err(AssetError::EmptyMesh);
    }
    let (width, height) = (mesh.width.max(1), mesh.height.max(1));
    let texels = texel_samples(mesh, width, height);
    let extent = mesh_extent(&mesh.positions);
    let sharpness = relative_sharpness(views);
    let mut prepared = Vec::with_capacity(views.len());
    for (i, view) in views.iter().enumerate() {
        prepared.push(PreparedView::new(view, mesh, extent, sharpness[i]));
        if !progress(0.5 * (i + 1) as f64 / views.len().max(1) as f64) {
            return Err(AssetError::Stopped);
        }
    }
    // Gains from every 16th texel: each frame is fitted to the blend of the others (with
    // their gains), a few rounds from gains of 1.
    let subset: Vec<&Texel> = texels.iter().step_by(16).collect();
    let mut gains = vec![[1.0f32; 3]; prepared.len()];
    for _ in 0..GAIN_ROUNDS {
        let blended = blend(&subset, &prepared, &gains);
        gains = fit_gains(&subset, &blended, &prepared, &gains);
    }
    if !progress(0.6) {
        return Err(AssetError::Stopped);
    }
    let all: Vec<&Texel> = texels.iter().collect();
    let mut accumulated = vec![[0.0f32; 4]; all.len()];
    let chunk = (prepared.len() / 8).max(1);
    for (c, views) in prepared.chunks(chunk).enumerate() {
        let part = blend(&all, views, &gains[c * chunk..c * chunk + views.len()]);
        for (total, add) in accumulated.iter_mut().zip(part) {
            for k in 0..4 {
                total[k] += add[k];
            }
        }
        if !progress(
            0.6 + 0.35 * ((c + 1) * chunk).min(prepared.len()) as f64 / prepared.len() as f64,
        ) {
            return Err(AssetError::Stopped);
        }
    }
    let n = (width as usize) * (height as usize);
    let mut colour: Vec<Option<[f32; 3]>> = vec![None; n];
    let mut seen = 0;
    for (texel, acc) in texels.iter().zip(&accumulated) {
        let c = if acc[3] > 0.0 {
            seen += 1;
            Some([acc[0] / acc[3], acc[1] / acc[3], acc[2] / acc[3]])
        } else {
            texel.fallback
        };
        if c.is_some() {
            colour[texel.index as usize] = c;
        }
    }
    grow(&mut colour, width as usize, options.padding as usize);
    let image = RgbImage::from_fn(width, height, |x, y| {
        let c = colour[(y * width + x) as usize].unwrap_or([0.0; 3]);
        image::Rgb(c.map(linear_to_srgb))
    });
    progress(1.0);
    Ok((
        image,
        BakeReport {
            texels: texels.len(),
            seen,
            gains,
        },
    ))
}

/// A texel centre inside a chart: where on the surface it is.
struct Texel {
    index: u32,
    point: Vector3<f32>,
    normal: Vector3<f32>,
    /// The vertex colours there (linear), for texels no frame sees.
    fallback: Option<[f32; 3]>,
}

fn texel_samples(mesh: &UvMesh, width: u32, height: u32) -> Vec<Texel> {
    let (sx, sy) = (f64::from(width), f64::from(height));
    let mut owner = vec![false; (width as usize) * (height as usize)];
    let mut out = Vec::new();
    for f in &mesh.faces {
        let v = f.map(|i| i as usize);
        let t = v.map(|i| {
            [
                f64::from(mesh.uvs[i][0]) * sx,
                f64::from(mesh.uvs[i][1]) * sy,
            ]
        });
        let area =
            (t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[2][0] - t[0][0]) * (t[1][1] - t[0][1]);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo = |k: usize| t.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
        let hi = |k: usize| t.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
        let x0 = (lo(0) - 0.5).ceil().max(0.0) as i64;
        let x1 = ((hi(0) - 0.5).floor() as i64).min(i64::from(width) - 1);
        let y0 = (lo(1) - 0.5).ceil().max(0.0) as i64;
        let y1 = ((hi(1) - 0.5).floor() as i64).min(i64::from(height) - 1);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64 + 0.5, y as f64 + 0.5];
                let edge = |a: [f64; 2], b: [f64; 2]| {
                    ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])) / area
                };
                let w = [edge(t[1], t[2]), edge(t[2], t[0]), edge(t[0], t[1])];
                if w.iter().any(|&w| w < -1e-9) {
                    continue;
                }
                let index = (y as usize) * (width as usize) + x as usize;
                if owner[index] {
                    continue;
                }
                owner[index] = true;
                let point: Vector3<f64> = (0..3).map(|j| mesh.positions[v[j]] * w[j]).sum();
                let normal: Vector3<f64> = (0..3).map(|j| mesh.normals[v[j]] * w[j]).sum();
                let normal = normal.try_normalize(1e-12).unwrap_or_else(|| {
                    let [a, b, c] = v.map(|i| mesh.positions[i]);
                    (b - a).cross(&(c - a)).normalize()
                });
                let fallback = mesh.colors.as_ref().map(|c| {
                    let mut sum = [0.0f32; 3];
                    for j in 0..3 {
                        for k in 0..3 {
                            sum[k] += w[j] as f32 * srgb_to_linear(c[v[j]][k]);
                        }
                    }
                    sum
                });
                out.push(Texel {
                    index: index as u32,
                    point: point.cast(),
                    normal: normal.cast(),
                    fallback,
                });
            }
        }
    }
    out
}

/// The diagonal of the mesh's bounding box.
fn mesh_extent(positions: &[Vector3<f64>]) -> f64 {
    let Some(first) = positions.first() else {
        return 1.0;
    };
    let (lo, hi) = positions
        .iter()
        .fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    (hi - lo).norm().max(f64::MIN_POSITIVE)
}

/// Each frame's sharpness against the others': the variance of its grey image's Laplacian
/// over the median one's, square-rooted and kept within [0.25, 2].
fn relative_sharpness(views: &[BakeView<'_>]) -> Vec<f32> {
    let variance: Vec<f64> = views
        .par_iter()
        .map(|view| laplacian_variance(view.image))
        .collect();
    let mut sorted = variance.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    variance
        .iter()
        .map(|v| {
            if median > 0.0 {
                ((v / median).sqrt() as f32).clamp(0.25, 2.0)
            } else {
                1.0
            }
        })
        .collect()
}

fn laplacian_variance(image: &RgbImage) -> f64 {
    let (w, h) = image.dimensions();
    if w < 3 || h < 3 {
        return 0.0;
    }
    let grey = |x: u32, y: u32| {
        let p = image.get_pixel(x, y);
        (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0
    };
    let (mut sum, mut sum2, mut n) = (0.0, 0.0, 0.0);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let l = grey(x - 1, y) + grey(x + 1, y) + grey(x, y - 1) + grey(x, y + 1)
                - 4.0 * grey(x, y);
            sum += l;
            sum2 += l * l;
            n += 1.0;
        }
    }
    sum2 / n - (sum / n).powi(2)
}

/// A frame ready for lookups: the mesh's depth from its camera and how near each pixel is to
/// a depth edge.
struct PreparedView<'a> {
    intrinsics: Intrinsics,
    rotation: Matrix3<f32>,
    translation: Vector3<f32>,
    centre: Vector3<f32>,
    depth: Vec<f32>,
    /// 1 inside a surface, less within two pixels of a depth edge.
    confidence: Vec<f32>,
    image: &'a RgbImage,
    /// sRGB byte to linear light.
    linear: [f32; 256],
    /// Depth difference up to which a point counts as the surface the camera sees.
    tolerance: f32,
    sharpness: f32,
    /// A typical distance from the camera to the surface, so weights are relative.
    distance: f32,
}

impl<'a> PreparedView<'a> {
    fn new(view: &BakeView<'a>, mesh: &UvMesh, extent: f64, sharpness: f32) -> Self {
        let (w, h) = view.image.dimensions();
        let intrinsics = view.intrinsics.scaled(w, h);
        let raster = rasterize(&mesh.positions, &mesh.faces, &intrinsics, &view.pose);
        let tolerance = (0.01 * extent) as f32;
        let confidence = edge_confidence(
            &raster.depth,
            raster.face.as_slice(),
            w as usize,
            h as usize,
            tolerance,
        );
        let seen: Vec<f32> = raster
            .depth
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        let distance = if seen.is_empty() {
            1.0
        } else {
            seen.iter().sum::<f32>() / seen.len() as f32
        };
        PreparedView {
            intrinsics,
            rotation: view.pose.rotation.cast(),
            translation: view.pose.translation.cast(),
            centre: view.pose.center().cast(),
            depth: raster.depth,
            confidence,
            image: view.image,
            linear: std::array::from_fn(|v| srgb_to_linear(v as u8)),
            tolerance,
            sharpness,
            distance,
        }
    }

    /// The weight and linear colour this frame gives the texel, if it sees it.
    fn sample(&self, texel: &Texel) -> Option<(f32, [f32; 3])> {
        let c = self.rotation * texel.point + self.translation;
        if c.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        let u = k.fx as f32 * c.x / c.z + k.cx as f32;
        let v = k.fy as f32 * c.y / c.z + k.cy as f32;
        let (w, h) = (k.width as f32, k.height as f32);
        if !(u >= 0.5 && v >= 0.5 && u <= w - 0.5 && v <= h - 0.5) {
            return None;
        }
        let i = (v as usize) * (k.width as usize) + u as usize;
        // Behind what the camera sees there (the depth is infinite where it sees nothing).
        if c.z > self.depth[i] + self.tolerance {
            return None;
        }
        let to_camera = self.centre - texel.point;
        let distance = to_camera.norm();
        let facing = texel.normal.dot(&to_camera) / distance;
        if facing < 0.15 {
            return None;
        }
        let weight = facing.powi(3)
            * (self.distance / distance).powi(2)
            * self.sharpness
            * self.confidence[i];
        Some((weight, self.bilinear(u - 0.5, v - 0.5)))
    }

    fn bilinear(&self, x: f32, y: f32) -> [f32; 3] {
        let w = self.intrinsics.width as usize;
        let h = self.intrinsics.height as usize;
        let (x0, y0) = (x.floor().max(0.0) as usize, y.floor().max(0.0) as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |x: usize, y: usize| {
            let p = self.image.get_pixel(x as u32, y as u32);
            [
                self.linear[p[0] as usize],
                self.linear[p[1] as usize],
                self.linear[p[2] as usize],
            ]
        };
        let (a, b, c, d) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
        std::array::from_fn(|k| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        })
    }
}

/// 1 for pixels whose 5 x 5 neighbourhood is one surface, 0.05 near a depth edge (an
/// occluding contour or the silhouette), 0 where no face is seen.
fn edge_confidence(depth: &[f32], face: &[u32], w: usize, h: usize, tolerance: f32) -> Vec<f32> {
    let mut edge = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if face[i] == NO_FACE {
                continue;
            }
            let neighbours = [
                (x > 0, i.wrapping_sub(1)),
                (x + 1 < w, i + 1),
                (y > 0, i.wrapping_sub(w)),
                (y + 1 < h, i + w),
            ];
            edge[i] = neighbours.iter().any(|&(inside, j)| {
                !inside || face[j] == NO_FACE || (depth[j] - depth[i]).abs() > tolerance
            });
        }
    }
    let mut confidence: Vec<f32> = face
        .iter()
        .map(|&f| if f == NO_FACE { 0.0 } else { 1.0 })
        .collect();
    for y in 0..h {
        for x in 0..w {
            if !edge[y * w + x] {
                continue;
            }
            for yy in y.saturating_sub(2)..(y + 3).min(h) {
                for xx in x.saturating_sub(2)..(x + 3).min(w) {
                    let j = yy * w + xx;
                    if confidence[j] > 0.0 {
                        confidence[j] = 0.05;
                    }
                }
            }
        }
    }
    confidence
}

/// Σ weight · gain · colour and Σ weight per texel over the views.
fn blend(texels: &[&Texel], views: &[PreparedView<'_>], gains: &[[f32; 3]]) -> Vec<[f32; 4]> {
    texels
        .par_iter()
        .map(|texel| {
            let mut acc = [0.0f32; 4];
            for (view, gain) in views.iter().zip(gains) {
                if let Some((w, c)) = view.sample(texel) {
                    for k in 0..3 {
                        acc[k] += w * gain[k] * c[k];
                    }
                    acc[3] += w;
                }
            }
            acc
        })
        .collect()
}

/// Rounds of fitting the frames' exposure gains.
const GAIN_ROUNDS: usize = 3;

/// Per view and channel, the gain that best maps what the view saw onto the blend of the
/// other views (`blended` holds every view's weighted sums with `gains`): a weighted ratio
/// of sums, within [0.5, 2], normalised to a geometric mean of 1.
fn fit_gains(
    texels: &[&Texel],
    blended: &[[f32; 4]],
    views: &[PreparedView<'_>],
    gains: &[[f32; 3]],
) -> Vec<[f32; 3]> {
    let mut fitted: Vec<[f32; 3]> = views
        .par_iter()
        .zip(gains)
        .map(|(view, gain)| {
            let mut seen = [0.0f64; 3];
            let mut wanted = [0.0f64; 3];
            for (texel, total) in texels.iter().zip(blended) {
                let Some((w, c)) = view.sample(texel) else {
                    continue;
                };
                let others = total[3] - w;
                if others <= 1e-3 * total[3] {
                    continue;
                }
                for k in 0..3 {
                    let target = (total[k] - w * gain[k] * c[k]) / others;
                    seen[k] += f64::from(w * c[k]);
                    wanted[k] += f64::from(w * target);
                }
            }
            std::array::from_fn(|k| {
                if seen[k] > 1e-6 {
                    ((wanted[k] / seen[k]) as f32).clamp(0.5, 2.0)
                } else {
                    gain[k]
                }
            })
        })
        .collect();
    for k in 0..3 {
        let mean_log = fitted.iter().map(|g| g[k].ln()).sum::<f32>() / fitted.len().max(1) as f32;
        for g in &mut fitted {
            g[k] /= mean_log.exp();
        }
    }
    fitted
}

/// Grows the filled texels outwards by `padding` rings (each new texel the mean of its filled
/// neighbours), then gives every texel still empty the mean colour, so that filtering at any
/// mipmap level blends only colours of the surface.
fn grow(colour: &mut [Option<[f32; 3]>], width: usize, padding: usize) {
    let height = colour.len() / width.max(1);
    for _ in 0..padding {
        let grown: Vec<(usize, [f32; 3])> = (0..colour.len())
            .into_par_iter()
            .filter(|&i| colour[i].is_none())
            .filter_map(|i| {
                let (x, y) = (i % width, i / width);
                let mut sum = [0.0f32; 3];
                let mut n = 0.0;
                for yy in y.saturating_sub(1)..(y + 2).min(height) {
                    for xx in x.saturating_sub(1)..(x + 2).min(width) {
                        if let Some(c) = colour[yy * width + xx] {
                            for k in 0..3 {
                                sum[k] += c[k];
                            }
                            n += 1.0;
                        }
                    }
                }
                (n > 0.0).then(|| (i, sum.map(|s| s / n)))
            })
            .collect();
        if grown.is_empty() {
            break;
        }
        for (i, c) in grown {
            colour[i] = Some(c);
        }
    }
    let filled: Vec<[f32; 3]> = colour.iter().flatten().copied().collect();
    let mean = if filled.is_empty() {
        [0.5; 3]
    } else {
        let n = filled.len() as f32;
        std::array::from_fn(|k| filled.iter().map(|c| c[k]).sum::<f32>() / n)
    };
    for c in colour.iter_mut() {
        c.get_or_insert(mean);
    }
}

pub(crate) fn srgb_to_linear(v: u8) -> f32 {
    let c = f32::from(v) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

pub(crate) fn linear_to_srgb(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atlas::unwrap;
    use crate::raster::rasterize;
    use crate::testing::sphere;

    /// A colour that changes smoothly over the surface, in sRGB bytes.
    fn paint(p: &Vector3<f64>) -> [u8; 3] {
        [
            (128.0 + 100.0 * p.x) as u8,
            (128.0 + 100.0 * p.y) as u8,
            (128.0 + 100.0 * (3.0 * p.z).sin()) as u8,
        ]
    }

    /// Views of the painted unit sphere from all around, above and below, one per `gains`
    /// entry, each image's light scaled by its gain.
    fn painted_views(gains: &[f32]) -> (Vec<(Intrinsics, Pose)>, Vec<RgbImage>) {
        let mesh = sphere(32);
        let k = Intrinsics {
            width: 160,
            height: 120,
            fx: 150.0,
            fy: 150.0,
            cx: 80.0,
            cy: 60.0,
        };
        let mut cameras = Vec::new();
        let mut images = Vec::new();
        for (i, gain) in gains.iter().enumerate() {
            let a = i as f64 * std::f64::consts::TAU / gains.len() as f64;
            let height = [2.5, -2.5, 0.0][i % 3];
            let eye = Vector3::new(4.0 * a.cos(), 4.0 * a.sin(), height);
            let pose = Pose::look_at(&eye, &Vector3::zeros(), &Vector3::z());
            let r = rasterize(&mesh.vertices, &mesh.faces, &k, &pose);
            let image = RgbImage::from_fn(k.width, k.height, |x, y| {
                let i = r.index(x, y);
                if r.face[i] == NO_FACE {
                    return image::Rgb([20, 200, 20]);
                }
                let f = mesh.faces[r.face[i] as usize];
                let p: Vector3<f64> = (0..3)
                    .map(|j| mesh.vertices[f[j] as usize] * f64::from(r.weights[i][j]))
                    .sum();
                image::Rgb(paint(&p.normalize()).map(|c| linear_to_srgb(srgb_to_linear(c) * gain)))
            });
            cameras.push((k, pose));
            images.push(image);
        }
        (cameras, images)
    }

    fn bake_painted(gains: &[f32]) -> (UvMesh, RgbImage, BakeReport) {
        let uv = unwrap(&sphere(32), 256, 2, &|| true).unwrap();
        let (cameras, images) = painted_views(gains);
        let views: Vec<BakeView<'_>> = cameras
            .iter()
            .zip(&images)
            .map(|((k, pose), image)| BakeView {
                intrinsics: *k,
                pose: *pose,
                image,
            })
            .collect();
        let (texture, report) = bake(&uv, &views, &BakeOptions::default(), &mut |_| true).unwrap();
        (uv, texture, report)
    }

    /// The mean and the 99th percentile of the absolute difference, in sRGB levels, between
    /// the texture and the paint at the centres of the texels inside the charts.
    fn texture_error(uv: &UvMesh, texture: &RgbImage) -> (f64, f64) {
        let texels = texel_samples(uv, uv.width, uv.height);
        let mut errors: Vec<f64> = texels
            .iter()
            .map(|t| {
                let want = paint(&t.point.cast::<f64>().normalize());
                let got = &texture.as_raw()[3 * t.index as usize..][..3];
                (0..3)
                    .map(|k| (f64::from(want[k]) - f64::from(got[k])).abs())
                    .sum::<f64>()
                    / 3.0
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        (mean, errors[errors.len() * 99 / 100])
    }

    #[test]
    fn the_texture_holds_the_colours_the_frames_saw() {
        let (uv, texture, report) = bake_painted(&[1.0; 8]);
        assert_eq!(texture.dimensions(), (uv.width, uv.height));
        assert!(
            report.seen as f64 > 0.95 * report.texels as f64,
            "{report:?}"
        );
        // On average within a few levels, and nowhere the green background.
        let (mean, worst) = texture_error(&uv, &texture);
        assert!(
            mean < 4.0 && worst < 20.0,
            "{mean:.2} levels off the paint, 1 % {worst:.1}"
        );
    }

    #[test]
    fn a_frame_filmed_brighter_gets_a_gain_that_undoes_it() {
        let mut gains = [1.0; 8];
        gains[3] = 1.25;
        let (uv, texture, report) = bake_painted(&gains);
        for k in 0..3 {
            let ratio = report.gains[0][k] / report.gains[3][k];
            assert!((ratio - 1.25).abs() < 0.08, "gains {:?}", report.gains);
        }
        let (mean, worst) = texture_error(&uv, &texture);
        assert!(
            mean < 4.0 && worst < 20.0,
            "{mean:.2} levels off the paint, 1 % {worst:.1}"
        );
    }

    #[test]
    fn srgb_round_trips() {
        for v in 0..=255u8 {
            assert_eq!(linear_to_srgb(srgb_to_linear(v)), v);
        }
    }

    #[test]
    fn growing_fills_the_padding_then_the_rest() {
        let size = 8;
        let mut colour = vec![None; size * size];
        colour[0] = Some([1.0, 0.0, 0.0]);
        grow(&mut colour, size, 2);
        assert_eq!(
            colour[2 * size + 2],
            Some([1.0, 0.0, 0.0]),
            "two rings grown"
        );
        assert!(colour.iter().all(Option::is_some));
        assert_eq!(
            colour[size * size - 1],
            Some([1.0, 0.0, 0.0]),
            "the rest is the mean"
        );
    }
}

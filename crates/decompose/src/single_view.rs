//! The single-view baseline: each frame segmented on its own with the same 2D features, by
//! NCut on its feature grid (no 3D, no other frame), the object being the side that touches
//! the image border least. It shows what going through the point cloud gains.

use autorecon_features::FeatureMap;
use autorecon_geometry::Vector3;

use crate::ncut::{NcutParams, ncut};

/// Settings of [`segment_frame`]: by default the 3D cut's, features alone (a spatial term as
/// wide as the object cut the benchmark frames into left and right halves).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SingleViewParams {
    pub ncut: NcutParams,
}

/// Foreground of one frame of `width` × `height` pixels from its feature map, row-major.
pub fn segment_frame(
    map: &FeatureMap,
    width: u32,
    height: u32,
    params: &SingleViewParams,
    seed: u64,
) -> Vec<bool> {
    let (gw, gh) = (map.grid_width, map.grid_height);
    let (w, h) = (width as usize, height as usize);
    if gw == 0 || gh == 0 || w == 0 || h == 0 {
        return vec![false; w * h];
    }
    let scale = 1.0 / gw.max(gh) as f64;
    let xyz: Vec<Vector3<f64>> = (0..gh)
        .flat_map(|gy| {
            (0..gw).map(move |gx| Vector3::new(gx as f64 * scale, gy as f64 * scale, 0.0))
        })
        .collect();
    let cut = ncut(&xyz, &map.data, map.heads, map.head_dim, &params.ncut, seed);
    let on_border = |i: usize| {
        let (gx, gy) = (i % gw, i / gw);
        gx == 0 || gy == 0 || gx + 1 == gw || gy + 1 == gh
    };
    let border_share = |side: bool| {
        let cells: Vec<usize> = (0..cut.labels.len())
            .filter(|&i| cut.labels[i] == side)
            .collect();
        if cells.is_empty() {
            return f64::INFINITY;
        }
        cells.iter().filter(|&&i| on_border(i)).count() as f64 / cells.len() as f64
    };
    let object = border_share(true) <= border_share(false);
    let stride = map.stride.max(1e-9);
    let mut mask = vec![false; w * h];
    for y in 0..h {
        let gy = (((y as f64 + 0.5) / stride) as usize).min(gh - 1);
        for x in 0..w {
            let gx = (((x as f64 + 0.5) / stride) as usize).min(gw - 1);
            mask[y * w + x] = cut.labels[gy * gw + gx] == object;
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two-feature map: a centred square of feature A on a background of feature B.
    fn square_map(gw: usize, gh: usize) -> FeatureMap {
        let (heads, head_dim) = (2, 2);
        let mut data = Vec::with_capacity(gw * gh * 4);
        for gy in 0..gh {
            for gx in 0..gw {
                let inside = gx >= gw / 4 && gx < 3 * gw / 4 && gy >= gh / 4 && gy < 3 * gh / 4;
                data.extend_from_slice(if inside {
                    &[1.0, 0.0, 1.0, 0.0]
                } else {
                    &[0.0, 1.0, 0.0, 1.0]
                });
            }
        }
        FeatureMap {
            grid_width: gw,
            grid_height: gh,
            stride: 4.0,
            heads,
            head_dim,
            data,
            prototype: vec![0.5; 4],
        }
    }

    #[test]
    fn the_centred_region_is_the_object() {
        let map = square_map(24, 16);
        let mask = segment_frame(&map, 96, 64, &SingleViewParams::default(), 0);
        assert_eq!(mask.len(), 96 * 64);
        assert!(mask[32 * 96 + 48], "the centre is foreground");
        assert!(!mask[2 * 96 + 2], "the corner is background");
        let fg = mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
        assert!((fg - 0.25).abs() < 0.05, "foreground share {fg}");
    }

    #[test]
    fn an_empty_map_gives_an_empty_mask() {
        let map = FeatureMap {
            grid_width: 0,
            grid_height: 0,
            stride: 4.0,
            heads: 1,
            head_dim: 1,
            data: vec![],
            prototype: vec![0.0],
        };
        assert!(
            segment_frame(&map, 8, 8, &SingleViewParams::default(), 0)
                .iter()
                .all(|&m| !m)
        );
    }
}

//! Hash-based value noise and the solid (3D, position-based) procedural materials the scenes
//! are painted with. Colours are display values in [0, 1]; a material's colour at a surface
//! point depends only on the point, so texture is exact and consistent across views.

use rand::Rng;
use serde::Serialize;

pub(crate) type Rgb = [f64; 3];

#[inline]
fn mix32(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// A well-mixed 32-bit hash of an integer lattice point.
#[inline]
pub(crate) fn hash3(x: i64, y: i64, z: i64, seed: u32) -> u32 {
    let mut h = mix32(seed ^ 0x9e37_79b9);
    h = mix32(h ^ (x as u32));
    h = mix32(h ^ (y as u32));
    mix32(h ^ (z as u32))
}

/// Hash to [0, 1).
#[inline]
fn unit(h: u32) -> f64 {
    f64::from(h >> 8) * (1.0 / 16_777_216.0)
}

#[inline]
fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// `x.floor()` without a libm call (the inner loops run at low optimisation levels).
#[inline]
fn floor_i(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// Trilinear value noise in [0, 1) with a smoothstep fade; lattice spacing 1. The corner
/// values are `hash3` of the lattice points, sharing the hash prefixes between corners.
pub(crate) fn value_noise(p: [f64; 3], seed: u32) -> f64 {
    let (x, y, z) = (floor_i(p[0]), floor_i(p[1]), floor_i(p[2]));
    let u = smooth(p[0] - x as f64);
    let v = smooth(p[1] - y as f64);
    let w = smooth(p[2] - z as f64);
    let s = mix32(seed ^ 0x9e37_79b9);
    let hx = [mix32(s ^ (x as u32)), mix32(s ^ ((x + 1) as u32))];
    let (y0, y1, z0, z1) = (y as u32, (y + 1) as u32, z as u32, (z + 1) as u32);
    let hxy = [
        mix32(hx[0] ^ y0),
        mix32(hx[1] ^ y0),
        mix32(hx[0] ^ y1),
        mix32(hx[1] ^ y1),
    ];
    let c = |i: usize, zz: u32| unit(mix32(hxy[i] ^ zz));
    let x00 = lerp(c(0, z0), c(1, z0), u);
    let x10 = lerp(c(2, z0), c(3, z0), u);
    let x01 = lerp(c(0, z1), c(1, z1), u);
    let x11 = lerp(c(2, z1), c(3, z1), u);
    lerp(lerp(x00, x10, v), lerp(x01, x11, v), w)
}

/// Fractal sum of `octaves` value-noise layers at `freq`, `2 freq`, ...; in [0, 1).
pub(crate) fn fbm(p: [f64; 3], freq: f64, octaves: u32, seed: u32) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    let mut f = freq;
    for o in 0..octaves {
        sum += amp * value_noise(scale(p, f), seed.wrapping_add(o * 7919));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

#[inline]
fn scale(p: [f64; 3], s: f64) -> [f64; 3] {
    [p[0] * s, p[1] * s, p[2] * s]
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn mul(c: Rgb, s: f64) -> Rgb {
    [c[0] * s, c[1] * s, c[2] * s]
}

#[inline]
fn blend(a: Rgb, b: Rgb, t: f64) -> Rgb {
    [
        lerp(a[0], b[0], t),
        lerp(a[1], b[1], t),
        lerp(a[2], b[2], t),
    ]
}

/// HSV (hue in turns) to RGB.
pub(crate) fn hsv(h: f64, s: f64, v: f64) -> Rgb {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let c = match i as u32 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    };
    c.map(round3)
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// A fractional cell position and the cell's lattice index.
#[inline]
fn cell(x: f64) -> (i64, f64) {
    let i = floor_i(x);
    (i, x - i as f64)
}

/// A solid procedural material.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub(crate) enum Material {
    /// The salient object's: domain-warped colour mosaic, bands, dots and fine grain, so
    /// features exist at several scales and in several colours.
    Rich {
        seed: u32,
        patch_m: f64,
        warp: f64,
        band_m: f64,
        band_axis: [f64; 3],
        dot_cell_m: f64,
        palette: Vec<Rgb>,
        dot_color: Rgb,
    },
    /// Floor tiles in a staggered bond with grout and speckled stone.
    Tiles {
        seed: u32,
        tile_m: f64,
        grout: Rgb,
        palette: Vec<Rgb>,
    },
    /// Vertical wooden planks with grain; `across` is the horizontal wall direction.
    Planks {
        seed: u32,
        width_m: f64,
        across: [f64; 3],
        palette: Vec<Rgb>,
    },
    /// Mottled plaster with scattered blotches.
    Plaster {
        seed: u32,
        base: Rgb,
        spot: Rgb,
        spot_cell_m: f64,
    },
    /// Brick courses with mortar; `across` is the horizontal wall direction.
    Bricks {
        seed: u32,
        brick_m: [f64; 2],
        across: [f64; 3],
        mortar: Rgb,
        palette: Vec<Rgb>,
    },
    Checker {
        seed: u32,
        cell_m: f64,
        a: Rgb,
        b: Rgb,
    },
    Stripes {
        seed: u32,
        period_m: f64,
        axis: [f64; 3],
        palette: Vec<Rgb>,
    },
    Spots {
        seed: u32,
        cell_m: f64,
        base: Rgb,
        dot: Rgb,
    },
    Marble {
        seed: u32,
        band_m: f64,
        a: Rgb,
        b: Rgb,
    },
    /// `above` over a dark, nearly uniform colour below `below_m` (height in the object
    /// frame), with a short blend, so the lower part offers few features and little contrast.
    DarkBase {
        above: Box<Material>,
        below_m: f64,
        color: Rgb,
    },
}

fn random_axis(rng: &mut impl Rng) -> [f64; 3] {
    loop {
        let v: [f64; 3] = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let n = dot(v, v).sqrt();
        if n > 0.2 && n <= 1.0 {
            return v.map(|x| round3(x / n));
        }
    }
}

/// Saturated colours spread around the hue circle, for the salient object.
fn vivid_palette(rng: &mut impl Rng, n: usize) -> Vec<Rgb> {
    let h0: f64 = rng.random();
    (0..n)
        .map(|i| {
            let h = h0 + i as f64 / n as f64 + rng.random_range(-0.06..0.06);
            hsv(
                h,
                rng.random_range(0.55..0.95),
                rng.random_range(0.55..0.95),
            )
        })
        .collect()
}

/// Muted colours for floors and walls (low saturation, so the object stands out).
fn muted_palette(rng: &mut impl Rng, n: usize, hue: f64, v: (f64, f64)) -> Vec<Rgb> {
    (0..n)
        .map(|_| {
            hsv(
                hue + rng.random_range(-0.05..0.05),
                rng.random_range(0.05..0.28),
                rng.random_range(v.0..v.1),
            )
        })
        .collect()
}

impl Material {
    /// The salient object's material; `size` is its longest side in metres.
    pub(crate) fn rich(rng: &mut impl Rng, size: f64) -> Material {
        let n = rng.random_range(3..=5);
        let palette = vivid_palette(rng, n);
        let dot_color = if rng.random_bool(0.5) {
            [0.95, 0.95, 0.92]
        } else {
            [0.08, 0.07, 0.07]
        };
        Material::Rich {
            seed: rng.random(),
            patch_m: round3(size * rng.random_range(0.12..0.22)),
            warp: round3(rng.random_range(0.5..1.1)),
            band_m: round3(size * rng.random_range(0.05..0.09)),
            band_axis: random_axis(rng),
            dot_cell_m: round3(size * rng.random_range(0.035..0.06)),
            palette,
            dot_color,
        }
    }

    /// A tiled floor whose hue (in turns) is drawn from `hues`.
    pub(crate) fn ground(rng: &mut impl Rng, hues: (f64, f64)) -> Material {
        let hue = rng.random_range(hues.0..hues.1);
        Material::Tiles {
            seed: rng.random(),
            tile_m: round3(rng.random_range(0.2..0.34)),
            grout: hsv(hue, 0.1, rng.random_range(0.18..0.3)),
            palette: muted_palette(rng, 4, hue, (0.45, 0.8)),
        }
    }

    /// A wall material; `across` is the horizontal direction along the wall.
    pub(crate) fn wall(rng: &mut impl Rng, across: [f64; 3]) -> Material {
        let hue: f64 = rng.random();
        match rng.random_range(0..3) {
            0 => {
                let h = rng.random_range(0.06..0.1);
                Material::Planks {
                    seed: rng.random(),
                    width_m: round3(rng.random_range(0.1..0.2)),
                    across,
                    palette: muted_palette(rng, 3, h, (0.35, 0.7))
                        .into_iter()
                        .map(|c| [c[0], c[1] * 0.85, c[2] * 0.7].map(round3))
                        .collect(),
                }
            }
            1 => Material::Plaster {
                seed: rng.random(),
                base: hsv(
                    hue,
                    rng.random_range(0.05..0.2),
                    rng.random_range(0.6..0.85),
                ),
                spot: hsv(
                    hue + 0.5,
                    rng.random_range(0.1..0.3),
                    rng.random_range(0.3..0.5),
                ),
                spot_cell_m: round3(rng.random_range(0.08..0.2)),
            },
            _ => {
                let h = rng.random_range(0.0..0.08);
                Material::Bricks {
                    seed: rng.random(),
                    brick_m: [
                        round3(rng.random_range(0.2..0.3)),
                        round3(rng.random_range(0.06..0.1)),
                    ],
                    across,
                    mortar: hsv(hue, 0.05, rng.random_range(0.6..0.8)),
                    palette: muted_palette(rng, 3, h, (0.35, 0.6)),
                }
            }
        }
    }

    /// A clutter object's material; `size` is its longest side in metres.
    pub(crate) fn clutter(rng: &mut impl Rng, size: f64) -> Material {
        let seed = rng.random();
        let c1 = hsv(
            rng.random(),
            rng.random_range(0.2..0.8),
            rng.random_range(0.3..0.9),
        );
        let c2 = hsv(
            rng.random(),
            rng.random_range(0.1..0.6),
            rng.random_range(0.2..0.95),
        );
        match rng.random_range(0..4) {
            0 => Material::Checker {
                seed,
                cell_m: round3(size * rng.random_range(0.12..0.25)),
                a: c1,
                b: c2,
            },
            1 => Material::Stripes {
                seed,
                period_m: round3(size * rng.random_range(0.1..0.25)),
                axis: random_axis(rng),
                palette: vec![c1, c2, hsv(rng.random(), 0.5, 0.7)],
            },
            2 => Material::Spots {
                seed,
                cell_m: round3(size * rng.random_range(0.08..0.16)),
                base: c1,
                dot: c2,
            },
            _ => Material::Marble {
                seed,
                band_m: round3(size * rng.random_range(0.1..0.3)),
                a: c1,
                b: c2,
            },
        }
    }

    /// Colour at world point `p`.
    /// `above` with a dark, low-texture lower part below `below_m`.
    pub(crate) fn dark_base(rng: &mut impl Rng, above: Material, below_m: f64) -> Material {
        let v = rng.random_range(0.06..0.12);
        Material::DarkBase {
            above: Box::new(above),
            below_m: round3(below_m),
            color: [round3(v), round3(v * 0.95), round3(v * 0.9)],
        }
    }

    pub(crate) fn albedo(&self, p: [f64; 3]) -> Rgb {
        match self {
            Material::DarkBase {
                above,
                below_m,
                color,
            } => {
                let blend = 0.01;
                let t = ((p[2] - below_m) / blend + 0.5).clamp(0.0, 1.0);
                let grain = 1.0 + 0.08 * (value_noise(scale(p, 200.0), 7) - 0.5);
                let dark = color.map(|c| c * grain);
                if t >= 1.0 {
                    return above.albedo(p);
                }
                let top = above.albedo(p);
                std::array::from_fn(|k| dark[k] * (1.0 - t) + top[k] * t)
            }
            Material::Rich {
                seed,
                patch_m,
                warp,
                band_m,
                band_axis,
                dot_cell_m,
                palette,
                dot_color,
            } => {
                let s = *seed;
                let q = scale(p, 1.0 / patch_m);
                let wq = scale(q, 0.7);
                let w = [
                    value_noise(wq, s ^ 1) - 0.5,
                    value_noise(wq, s ^ 2) - 0.5,
                    value_noise(wq, s ^ 3) - 0.5,
                ];
                let qw = [
                    q[0] + 2.0 * warp * w[0],
                    q[1] + 2.0 * warp * w[1],
                    q[2] + 2.0 * warp * w[2],
                ];
                let h = hash3(floor_i(qw[0]), floor_i(qw[1]), floor_i(qw[2]), s);
                let mut c = mul(
                    palette[h as usize % palette.len()],
                    0.8 + 0.2 * unit(mix32(h)),
                );
                // Bands, bent by the same warp field.
                let b = (dot(p, *band_axis) / band_m + 1.5 * w[0]).rem_euclid(1.0);
                if b < 0.22 {
                    c = mul(c, 0.55);
                }
                // Dots: one per cell, jittered, of random radius.
                let (ix, fx) = cell(p[0] / dot_cell_m);
                let (iy, fy) = cell(p[1] / dot_cell_m);
                let (iz, fz) = cell(p[2] / dot_cell_m);
                let hd = hash3(ix, iy, iz, s ^ 0xd07);
                if hd & 3 != 0 {
                    let ox = 0.3 + 0.4 * unit(hd);
                    let oy = 0.3 + 0.4 * unit(mix32(hd ^ 1));
                    let oz = 0.3 + 0.4 * unit(mix32(hd ^ 2));
                    let r = 0.12 + 0.18 * unit(mix32(hd ^ 3));
                    let d2 = (fx - ox).powi(2) + (fy - oy).powi(2) + (fz - oz).powi(2);
                    if d2 < r * r {
                        c = if hd & 4 == 0 {
                            *dot_color
                        } else {
                            palette[(hd >> 3) as usize % palette.len()]
                        };
                    }
                }
                let grain = fbm(p, 1.0 / (dot_cell_m * 0.5), 2, s ^ 0x9a1);
                mul(c, 0.82 + 0.36 * grain)
            }
            Material::Tiles {
                seed,
                tile_m,
                grout,
                palette,
            } => {
                let v = p[1] / tile_m;
                let (iv, fv) = cell(v);
                let u = p[0] / tile_m + if iv & 1 == 1 { 0.5 } else { 0.0 };
                let (iu, fu) = cell(u);
                let g = 0.035;
                if fu < g || fu > 1.0 - g || fv < g || fv > 1.0 - g {
                    return mul(*grout, 0.85 + 0.3 * value_noise(scale(p, 150.0), *seed));
                }
                let h = hash3(iu, iv, 0, *seed);
                let base = mul(
                    palette[h as usize % palette.len()],
                    0.85 + 0.3 * unit(mix32(h)),
                );
                let mottle = fbm(p, 12.0, 2, seed ^ 5);
                let speck = value_noise(scale(p, 90.0), seed ^ 9);
                let mut c = mul(base, 0.75 + 0.5 * mottle);
                if speck > 0.78 {
                    c = mul(c, 0.55);
                } else if speck < 0.18 {
                    c = blend(c, [1.0, 1.0, 1.0], 0.35);
                }
                c
            }
            Material::Planks {
                seed,
                width_m,
                across,
                palette,
            } => {
                let a = dot(p, *across) / width_m;
                let (ia, fa) = cell(a);
                if !(0.03..=0.97).contains(&fa) {
                    return [0.12, 0.09, 0.07];
                }
                let h = hash3(ia, 0, 0, *seed);
                let base = mul(
                    palette[h as usize % palette.len()],
                    0.85 + 0.3 * unit(mix32(h)),
                );
                let n = value_noise([a * 3.0, p[2] * 2.0, f64::from(h & 255)], seed ^ 3);
                let grain = ((a * 9.0 + n * 6.0) * std::f64::consts::TAU).sin();
                let knot = value_noise([a * 2.0, p[2] * 6.0, 0.5], seed ^ 11);
                let mut c = mul(base, 0.85 + 0.15 * grain);
                if knot > 0.85 {
                    c = mul(c, 0.6);
                }
                mul(c, 0.9 + 0.2 * value_noise(scale(p, 60.0), seed ^ 13))
            }
            Material::Plaster {
                seed,
                base,
                spot,
                spot_cell_m,
            } => {
                let m = fbm(p, 3.0, 3, *seed);
                let mut c = mul(*base, 0.8 + 0.35 * m);
                let blot = fbm(p, 1.0 / spot_cell_m, 2, seed ^ 77);
                if blot > 0.66 {
                    c = blend(c, *spot, 0.8);
                }
                mul(c, 0.92 + 0.16 * value_noise(scale(p, 70.0), seed ^ 3))
            }
            Material::Bricks {
                seed,
                brick_m,
                across,
                mortar,
                palette,
            } => {
                let v = p[2] / brick_m[1];
                let (iv, fv) = cell(v);
                let u = dot(p, *across) / brick_m[0] + if iv & 1 == 1 { 0.5 } else { 0.0 };
                let (iu, fu) = cell(u);
                if fv < 0.1 || fu < 0.03 {
                    return mul(*mortar, 0.9 + 0.2 * value_noise(scale(p, 120.0), *seed));
                }
                let h = hash3(iu, iv, 1, *seed);
                let c = mul(
                    palette[h as usize % palette.len()],
                    0.8 + 0.4 * unit(mix32(h)),
                );
                mul(c, 0.8 + 0.4 * fbm(p, 25.0, 2, seed ^ 21))
            }
            Material::Checker { seed, cell_m, a, b } => {
                let (ix, _) = cell(p[0] / cell_m);
                let (iy, _) = cell(p[1] / cell_m);
                let (iz, _) = cell(p[2] / cell_m);
                let c = if (ix + iy + iz) & 1 == 0 { *a } else { *b };
                mul(c, 0.85 + 0.3 * value_noise(scale(p, 80.0), *seed))
            }
            Material::Stripes {
                seed,
                period_m,
                axis,
                palette,
            } => {
                let t = dot(p, *axis) / period_m + 0.6 * value_noise(scale(p, 4.0), *seed);
                let (i, _) = cell(t);
                let c = palette[(i.rem_euclid(palette.len() as i64)) as usize];
                mul(c, 0.85 + 0.3 * value_noise(scale(p, 70.0), seed ^ 1))
            }
            Material::Spots {
                seed,
                cell_m,
                base,
                dot,
            } => {
                let (ix, fx) = cell(p[0] / cell_m);
                let (iy, fy) = cell(p[1] / cell_m);
                let (iz, fz) = cell(p[2] / cell_m);
                let h = hash3(ix, iy, iz, *seed);
                let r = 0.2 + 0.2 * unit(h);
                let d2 = (fx - 0.5).powi(2) + (fy - 0.5).powi(2) + (fz - 0.5).powi(2);
                let c = if d2 < r * r { *dot } else { *base };
                mul(c, 0.85 + 0.3 * value_noise(scale(p, 60.0), seed ^ 1))
            }
            Material::Marble { seed, band_m, a, b } => {
                let n = fbm(p, 1.0 / band_m, 4, *seed);
                let t = 0.5 + 0.5 * ((p[2] / band_m + 6.0 * n) * std::f64::consts::TAU).sin();
                blend(*a, *b, t * t)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn noise_corners_are_lattice_hashes() {
        for (x, y, z) in [(0, 0, 0), (3, -2, 7), (-5, 1, -1)] {
            let v = value_noise([f64::from(x), f64::from(y), f64::from(z)], 42);
            assert_eq!(v, unit(hash3(i64::from(x), i64::from(y), i64::from(z), 42)));
        }
        assert_eq!(floor_i(-0.5), -1);
        assert_eq!(floor_i(2.0), 2);
        assert_eq!(floor_i(-3.0), -3);
    }

    #[test]
    fn noise_is_bounded_and_continuous() {
        let mut prev = value_noise([0.0, 0.3, 0.7], 1);
        for i in 1..2000 {
            let x = f64::from(i) * 0.001;
            let v = value_noise([x, 0.3, 0.7], 1);
            assert!((0.0..1.0).contains(&v));
            assert!((v - prev).abs() < 0.01);
            prev = v;
        }
        let f = fbm([0.1, 0.2, 0.3], 5.0, 3, 2);
        assert!((0.0..1.0).contains(&f));
    }

    #[test]
    fn every_material_gives_valid_colours() {
        let mut rng = StdRng::seed_from_u64(3);
        let mut mats = vec![
            Material::rich(&mut rng, 0.4),
            Material::ground(&mut rng, (0.05, 0.15)),
        ];
        for _ in 0..6 {
            mats.push(Material::wall(&mut rng, [1.0, 0.0, 0.0]));
            mats.push(Material::clutter(&mut rng, 0.2));
        }
        for m in &mats {
            for i in 0..500 {
                let t = f64::from(i);
                let c = m.albedo([(t * 0.37).sin(), (t * 0.11).cos() * 2.0, t * 0.003 - 0.7]);
                assert!(c.iter().all(|v| (0.0..=1.4).contains(v)), "{m:?} {c:?}");
            }
        }
    }
}

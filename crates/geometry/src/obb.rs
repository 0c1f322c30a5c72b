//! Oriented 3D boxes: exact IoU, the minimum-area rectangle of a 2D point set, and the
//! canonical tight upright box of `data/FORMAT.md`.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::plane::Plane;

/// A box `center + rotation * (half_extents ⊙ p)` for p in [-1, 1]³; `rotation` is
/// world-from-box (its columns are the box axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub half_extents: Vector3<f64>,
}

/// Corner signs in PyTorch3D's `box3d_overlap` order.
pub const CORNER_SIGNS: [[f64; 3]; 8] = [
    [-1.0, -1.0, -1.0],
    [1.0, -1.0, -1.0],
    [1.0, 1.0, -1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [1.0, -1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, 1.0, 1.0],
];

impl OrientedBox {
    pub fn axis_aligned(min: Vector3<f64>, max: Vector3<f64>) -> Self {
        Self {
            center: (min + max) * 0.5,
            rotation: Matrix3::identity(),
            half_extents: (max - min) * 0.5,
        }
    }

    pub fn corners(&self) -> [Vector3<f64>; 8] {
        CORNER_SIGNS.map(|s| {
            self.center
                + self.rotation * Vector3::new(s[0], s[1], s[2]).component_mul(&self.half_extents)
        })
    }

    pub fn volume(&self) -> f64 {
        8.0 * self.half_extents.x * self.half_extents.y * self.half_extents.z
    }

    /// Coordinates of a world point in the box frame, in units of the half extents.
    pub fn to_local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.rotation.transpose() * (p - self.center)).component_div(&self.half_extents)
    }

    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        let l = self.to_local(p);
        l.x.abs() <= 1.0 && l.y.abs() <= 1.0 && l.z.abs() <= 1.0
    }

    /// Euclidean distance to the box's surface, negative inside.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        let q = (self.rotation.transpose() * (p - self.center)).abs() - self.half_extents;
        q.sup(&Vector3::zeros()).norm() + q.max().min(0.0)
    }

    /// The same box with every half extent multiplied by `factor`.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            half_extents: self.half_extents * factor,
            ..*self
        }
    }
}

/// Box faces as corner indices (of [`CORNER_SIGNS`]), counter-clockwise seen from outside a
/// right-handed box, with the local axis and side of the outward normal.
const FACES: [([usize; 4], usize, f64); 6] = [
    ([0, 3, 2, 1], 2, -1.0),
    ([4, 5, 6, 7], 2, 1.0),
    ([0, 1, 5, 4], 1, -1.0),
    ([2, 3, 7, 6], 1, 1.0),
    ([0, 4, 7, 3], 0, -1.0),
    ([1, 2, 6, 5], 0, 1.0),
];

/// One face of a box: its polygon (outward winding), outward unit normal and offset
/// (`normal · x = offset` on the face, `<= offset` inside).
struct Face {
    polygon: Vec<Vector3<f64>>,
    normal: Vector3<f64>,
    offset: f64,
}

fn box_faces(b: &OrientedBox) -> Vec<Face> {
    let corners = b.corners();
    let flip = b.rotation.determinant() < 0.0;
    FACES
        .iter()
        .map(|&(ix, axis, side)| {
            let normal = b.rotation.column(axis).into_owned() * side;
            let mut polygon: Vec<Vector3<f64>> = ix.iter().map(|&i| corners[i]).collect();
            if flip {
                polygon.reverse();
            }
            Face {
                polygon,
                normal,
                offset: normal.dot(&b.center) + b.half_extents[axis].abs(),
            }
        })
        .collect()
}

/// Sutherland–Hodgman: the part of `poly` with `normal · x <= offset`.
fn clip(poly: &[Vector3<f64>], normal: &Vector3<f64>, offset: f64) -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(poly.len() + 2);
    for (i, cur) in poly.iter().enumerate() {
        let next = &poly[(i + 1) % poly.len()];
        let dc = normal.dot(cur) - offset;
        let dn = normal.dot(next) - offset;
        let (cin, nin) = (dc <= 0.0, dn <= 0.0);
        if cin {
            out.push(*cur);
        }
        if cin != nin {
            let t = (dc / (dc - dn)).clamp(0.0, 1.0);
            out.push(cur + (next - cur) * t);
        }
    }
    out
}

/// Exact volume of the intersection of two oriented boxes (a convex polytope): each box's
/// faces are clipped to the other's six half-spaces, and the volume follows from the
/// divergence theorem (signed tetrahedra from a common point). Coplanar faces with the same
/// outward normal are counted once.
pub fn box_intersection_volume(a: &OrientedBox, b: &OrientedBox) -> f64 {
    let reach = |x: &OrientedBox| x.half_extents.abs().norm();
    if (a.center - b.center).norm() > reach(a) + reach(b) {
        return 0.0;
    }
    let fa = box_faces(a);
    let fb = box_faces(b);
    let scale = reach(a) + reach(b) + a.center.norm() + b.center.norm();
    let tol = 1e-9 * scale.max(f64::MIN_POSITIVE);
    let same = |f: &Face, g: &Face| {
        f.normal.dot(&g.normal) > 1.0 - 1e-9 && (f.offset - g.offset).abs() <= tol
    };
    let mut polygons: Vec<Vec<Vector3<f64>>> = Vec::new();
    for f in &fa {
        let mut poly = f.polygon.clone();
        for g in &fb {
            if poly.len() < 3 {
                break;
            }
            if same(f, g) {
                continue;
            }
            poly = clip(&poly, &g.normal, g.offset);
        }
        if poly.len() >= 3 {
            polygons.push(poly);
        }
    }
    for g in &fb {
        if fa.iter().any(|f| same(f, g)) {
            continue;
        }
        let mut poly = g.polygon.clone();
        for f in &fa {
            if poly.len() < 3 {
                break;
            }
            poly = clip(&poly, &f.normal, f.offset);
        }
        if poly.len() >= 3 {
            polygons.push(poly);
        }
    }
    let count: usize = polygons.iter().map(Vec::len).sum();
    if count == 0 {
        return 0.0;
    }
    let origin = polygons.iter().flatten().sum::<Vector3<f64>>() / count as f64;
    let mut volume = 0.0;
    for poly in &polygons {
        let p0 = poly[0] - origin;
        for w in poly[1..].windows(2) {
            volume += p0.dot(&(w[0] - origin).cross(&(w[1] - origin)));
        }
    }
    (volume / 6.0).clamp(0.0, a.volume().abs().min(b.volume().abs()))
}

/// Exact 3D intersection-over-union of two oriented boxes (0 when either is empty).
pub fn box_iou(a: &OrientedBox, b: &OrientedBox) -> f64 {
    let (va, vb) = (a.volume().abs(), b.volume().abs());
    if !(va > 0.0 && vb > 0.0) {
        return 0.0;
    }
    let inter = box_intersection_volume(a, b);
    let union = va + vb - inter;
    if union <= 0.0 {
        return 0.0;
    }
    (inter / union).clamp(0.0, 1.0)
}

fn cross2(o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, without repeated or collinear
/// points, starting at the lowest-x (then lowest-y) point. Non-finite points are ignored.
pub fn convex_hull_2d(points: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
    let mut pts: Vec<Vector2<f64>> = points
        .iter()
        .filter(|p| p.x.is_finite() && p.y.is_finite())
        .copied()
        .collect();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let mut hull: Vec<Vector2<f64>> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Vector2<f64>>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for p in iter {
            while hull.len() >= start + 2
                && cross2(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(*p);
        }
        hull.pop(); // the last point starts the other chain
    }
    hull
}

/// Normalises an angle to (−π/2, π/2] (a direction up to sign).
fn half_turn_angle(mut a: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    while a > FRAC_PI_2 {
        a -= PI;
    }
    while a <= -FRAC_PI_2 {
        a += PI;
    }
    a
}

/// One enclosing rectangle of a point set with a side along a convex-hull edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnclosingRect {
    pub center: Vector2<f64>,
    /// Angle of the long side in (−π/2, π/2], radians from +x.
    pub angle: f64,
    /// Half extents along the long and the short side (x ≥ y).
    pub half: Vector2<f64>,
}

impl EnclosingRect {
    pub fn area(&self) -> f64 {
        4.0 * self.half.x * self.half.y
    }
}

/// The enclosing rectangles with a side along each convex-hull edge (the rotating-calipers
/// candidates, one of which has the minimum area), in hull order.
pub fn enclosing_rects(points: &[Vector2<f64>]) -> Vec<EnclosingRect> {
    let hull = convex_hull_2d(points);
    match hull.len() {
        0 => return Vec::new(),
        1 => {
            return vec![EnclosingRect {
                center: hull[0],
                angle: 0.0,
                half: Vector2::zeros(),
            }];
        }
        _ => {}
    }
    let mut rects = Vec::with_capacity(hull.len());
    for i in 0..hull.len() {
        let e = hull[(i + 1) % hull.len()] - hull[i];
        let Some(u) = e.try_normalize(0.0) else {
            continue;
        };
        let v = Vector2::new(-u.y, u.x);
        let mut r = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in &hull {
            let (a, b) = (p.dot(&u), p.dot(&v));
            r = [r[0].min(a), r[1].max(a), r[2].min(b), r[3].max(b)];
        }
        let center = u * ((r[0] + r[1]) / 2.0) + v * ((r[2] + r[3]) / 2.0);
        let (hu, hv) = ((r[1] - r[0]) / 2.0, (r[3] - r[2]) / 2.0);
        let (axis, half) = if hu >= hv {
            (u, Vector2::new(hu, hv))
        } else {
            (v, Vector2::new(hv, hu))
        };
        rects.push(EnclosingRect {
            center,
            angle: half_turn_angle(axis.y.atan2(axis.x)),
            half,
        });
    }
    rects
}

/// Minimum-area enclosing rectangle of 2D points: the best of [`enclosing_rects`]. Returns
/// the centre, the angle of the long side in (−π/2, π/2] (radians from +x) and the half
/// extents along the long and short side (x ≥ y). Empty input gives zeros.
pub fn min_area_rect(points: &[Vector2<f64>]) -> (Vector2<f64>, f64, Vector2<f64>) {
    let rects = enclosing_rects(points);
    let best = rects
        .iter()
        .fold(None::<&EnclosingRect>, |best, r| match best {
            Some(b) if b.area() <= r.area() => Some(b),
            _ => Some(r),
        });
    match best {
        Some(r) => (r.center, r.angle, r.half),
        None => (Vector2::zeros(), 0.0, Vector2::zeros()),
    }
}

/// How far apart two rectangle orientations are, in radians in [0, π/4]: a rectangle is the
/// same under a quarter turn (with its sides swapped), so angles count modulo π/2.
pub fn rect_angle_distance(a: f64, b: f64) -> f64 {
    let quarter = std::f64::consts::FRAC_PI_2;
    let d = (a - b).rem_euclid(quarter);
    d.min(quarter - d)
}

/// A footprint orientation that fits within the tolerance, for reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawCandidate {
    /// The long side's angle in (−90°, 90°], degrees from the reference axis.
    pub yaw_deg: f64,
    /// Its area over the minimum area (1 for the minimum).
    pub area_ratio: f64,
}

/// Unit direction in `ground` that the canonical box's x axis is measured from: world +x
/// projected into the plane (world +y if the normal is along x).
fn ground_reference_axis(up: &Vector3<f64>) -> Vector3<f64> {
    let x = Vector3::x();
    let e = x - up * up.dot(&x);
    if e.norm() > 1e-6 {
        e.normalize()
    } else {
        let y = Vector3::y();
        (y - up * up.dot(&y)).normalize()
    }
}

/// The canonical tight upright box of `data/FORMAT.md`: `rotation[:, 2]` is the ground
/// normal (up), the footprint is the minimum-area rectangle of the points projected into the
/// plane, `rotation[:, 0]` is its longer side (hx ≥ hy) within (−90°, 90°] of world +x
/// projected into the plane, `rotation[:, 1] = z × x`; the bottom is at the lowest point
/// along the normal and the top at the highest (not snapped, see [`snap_to_plane`]).
pub fn tight_upright_box(points: &[Vector3<f64>], ground: &Plane) -> OrientedBox {
    upright_box_with(points, ground, |flat| {
        let (center, angle, half) = min_area_rect(flat);
        EnclosingRect {
            center,
            angle,
            half,
        }
    })
}

/// A footprint orientation is a mode of [`tight_upright_box_near`] when no rectangle turned
/// less than this from it is smaller.
pub const YAW_MODE_WIDTH_DEG: f64 = 10.0;

/// Like [`tight_upright_box`], but stable where several footprint orientations fit almost
/// equally well (a nearly square footprint): the modes (enclosing rectangles that are the
/// smallest within [`YAW_MODE_WIDTH_DEG`] of their orientation, so that the slope of one
/// broad minimum is not a mode of its own) whose area is within `tolerance` (a fraction, e.g.
/// 0.05) of the minimum are the candidates, and the one nearest `reference`'s orientation wins
/// ([`rect_angle_distance`]). Also returns the candidates, smallest first.
pub fn tight_upright_box_near(
    points: &[Vector3<f64>],
    ground: &Plane,
    reference: &OrientedBox,
    tolerance: f64,
) -> (OrientedBox, Vec<YawCandidate>) {
    let up = ground.normal.normalize();
    let e1 = ground_reference_axis(&up);
    let e2 = up.cross(&e1);
    let reference_x = reference
        .rotation
        .column(0)
        .into_owned()
        .try_normalize(1e-12)
        .unwrap_or(e1);
    let reference_angle = reference_x.dot(&e2).atan2(reference_x.dot(&e1));
    let mut candidates = Vec::new();
    let fitted = upright_box_with(points, ground, |flat| {
        let mut rects = enclosing_rects(flat);
        rects.sort_by(|a, b| a.area().total_cmp(&b.area()));
        let Some(min_area) = rects.first().map(EnclosingRect::area) else {
            return EnclosingRect {
                center: Vector2::zeros(),
                angle: 0.0,
                half: Vector2::zeros(),
            };
        };
        let limit = min_area * (1.0 + tolerance.max(0.0));
        let width = YAW_MODE_WIDTH_DEG.to_radians();
        // The rectangles come smallest first: one is a mode when none before it lies within
        // the mode width (equal areas: the first wins, so a mode is counted once).
        let mut near: Vec<EnclosingRect> = Vec::new();
        for (i, r) in rects
            .iter()
            .enumerate()
            .take_while(|(_, r)| r.area() <= limit)
        {
            if rects[..i]
                .iter()
                .all(|smaller| rect_angle_distance(smaller.angle, r.angle) >= width)
            {
                near.push(*r);
            }
        }
        candidates = near
            .iter()
            .map(|r| YawCandidate {
                yaw_deg: r.angle.to_degrees(),
                area_ratio: if min_area > 0.0 {
                    r.area() / min_area
                } else {
                    1.0
                },
            })
            .collect();
        *near
            .iter()
            .min_by(|a, b| {
                rect_angle_distance(a.angle, reference_angle)
                    .total_cmp(&rect_angle_distance(b.angle, reference_angle))
            })
            .expect("the minimum is always a candidate")
    });
    (fitted, candidates)
}

/// The upright box over the rectangle that `footprint` picks for the points projected into
/// `ground` (coordinates along the reference axis and `up × reference`).
fn upright_box_with(
    points: &[Vector3<f64>],
    ground: &Plane,
    footprint: impl FnOnce(&[Vector2<f64>]) -> EnclosingRect,
) -> OrientedBox {
    let up = ground.normal.normalize();
    let e1 = ground_reference_axis(&up);
    let e2 = up.cross(&e1);
    if points.is_empty() {
        return OrientedBox {
            center: Vector3::zeros(),
            rotation: Matrix3::from_columns(&[e1, e2, up]),
            half_extents: Vector3::zeros(),
        };
    }
    let flat: Vec<Vector2<f64>> = points
        .iter()
        .map(|p| Vector2::new(p.dot(&e1), p.dot(&e2)))
        .collect();
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let h = p.dot(&up);
            (lo.min(h), hi.max(h))
        });
    let rect = footprint(&flat);
    let (s, c) = rect.angle.sin_cos();
    let x = e1 * c + e2 * s;
    let y = up.cross(&x);
    OrientedBox {
        center: e1 * rect.center.x + e2 * rect.center.y + up * ((lo + hi) / 2.0),
        rotation: Matrix3::from_columns(&[x, y, up]),
        half_extents: Vector3::new(rect.half.x, rect.half.y, (hi - lo) / 2.0),
    }
}

/// The box with its bottom face moved (extended down or cut) onto `ground`, the top face
/// kept. "Bottom" is the face of the box axis most aligned with the normal that lies
/// further down; the box must be (nearly) upright for the result to be a tight fit. A top
/// below the plane gives a flat box on the plane.
pub fn snap_to_plane(b: &OrientedBox, ground: &Plane) -> OrientedBox {
    let n = ground.normal.normalize();
    let k = (0..3)
        .max_by(|&i, &j| {
            b.rotation
                .column(i)
                .dot(&n)
                .abs()
                .total_cmp(&b.rotation.column(j).dot(&n).abs())
        })
        .unwrap_or(2);
    let axis = b.rotation.column(k).into_owned();
    let along = axis.dot(&n);
    if along.abs() < 1e-12 {
        return *b;
    }
    let u = axis * along.signum();
    let h = b.half_extents[k].abs();
    let top = b.center + u * h;
    // Point on the axis line through the centre where it meets the plane.
    let plane = Plane {
        normal: n,
        d: ground.d / ground.normal.norm(),
    };
    let t = -plane.distance(&b.center) / n.dot(&u);
    let bottom = b.center + u * t;
    let new_h = ((top - bottom).dot(&u) / 2.0).max(0.0);
    let mut out = *b;
    out.center = bottom + u * new_h;
    out.half_extents[k] = new_h;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::rotation_z;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use std::f64::consts::FRAC_PI_4;

    fn cube(center: Vector3<f64>, half: f64) -> OrientedBox {
        OrientedBox {
            center,
            rotation: Matrix3::identity(),
            half_extents: Vector3::repeat(half),
        }
    }

    #[test]
    fn the_signed_distance_of_a_turned_box_is_negative_inside_and_euclidean_outside() {
        let b = OrientedBox {
            center: Vector3::new(1.0, 2.0, 0.5),
            rotation: rotation_z(FRAC_PI_4),
            half_extents: Vector3::new(2.0, 1.0, 0.5),
        };
        let at = |x: f64, y: f64, z: f64| b.center + b.rotation * Vector3::new(x, y, z);
        assert!((b.signed_distance(&b.center) + 0.5).abs() < 1e-12);
        assert!((b.signed_distance(&at(1.8, 0.0, 0.0)) + 0.2).abs() < 1e-12);
        assert!((b.signed_distance(&at(0.0, 1.5, 0.0)) - 0.5).abs() < 1e-12);
        let corner = b.signed_distance(&at(2.3, 1.4, 0.5));
        assert!(
            (corner - 0.5).abs() < 1e-12,
            "off a vertical edge: {corner}"
        );
        assert!(b.signed_distance(&at(2.0, 0.3, 0.1)).abs() < 1e-12);
    }

    /// A prism 0.3 tall over the octagon where an axis-aligned square of half side `a` meets
    /// a square of half side `b` turned by 45°, the whole turned by `yaw`, its faces filled
    /// with points and each point moved by up to `jitter` along every axis.
    fn octagon_prism(a: f64, b: f64, yaw: f64, jitter: f64, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = StdRng::seed_from_u64(seed);
        let inside = |x: f64, y: f64| {
            x.abs() <= a
                && y.abs() <= a
                && (x + y).abs() <= b * 2f64.sqrt()
                && (x - y).abs() <= b * 2f64.sqrt()
        };
        let turn = rotation_z(yaw);
        let mut points = Vec::new();
        while points.len() < 4000 {
            let (x, y) = (rng.random_range(-a..a), rng.random_range(-a..a));
            if !inside(x, y) {
                continue;
            }
            let z = rng.random_range(0.0..0.3);
            let mut p = turn * Vector3::new(x, y, z);
            for k in 0..3 {
                p[k] += rng.random_range(-jitter..=jitter);
            }
            points.push(p);
        }
        // The octagon's corners, so that its edges are exact without jitter.
        let c = b * 2f64.sqrt() - a;
        for (x, y) in [
            (a, c),
            (c, a),
            (-c, a),
            (-a, c),
            (-a, -c),
            (-c, -a),
            (c, -a),
            (a, -c),
        ] {
            for z in [0.0, 0.3] {
                let mut p = turn * Vector3::new(x, y, z);
                for k in 0..3 {
                    p[k] += rng.random_range(-jitter..=jitter);
                }
                points.push(p);
            }
        }
        points
    }

    fn yaw_of(b: &OrientedBox) -> f64 {
        b.rotation[(1, 0)].atan2(b.rotation[(0, 0)])
    }

    #[test]
    fn a_nearly_square_footprint_keeps_the_reference_boxs_yaw() {
        let ground = Plane::z_up();
        let (a, yaw) = (0.2, 20f64.to_radians());
        // The turned square's rectangle is 0.3 % larger than the axis-aligned one.
        let b = a * 1.003f64.sqrt();
        let points = octagon_prism(a, b, yaw, 0.0, 1);
        let rects = enclosing_rects(&points.iter().map(|p| p.xy()).collect::<Vec<_>>());
        let areas: Vec<f64> = rects.iter().map(EnclosingRect::area).collect();
        let min = areas.iter().copied().fold(f64::INFINITY, f64::min);
        let max = areas.iter().copied().fold(0.0, f64::max);
        assert!((max / min - 1.003).abs() < 1e-6, "{min} {max}");
        // Without a reference the minimum wins: the orientation of the axis-aligned square.
        let plain = tight_upright_box(&points, &ground);
        assert!(rect_angle_distance(yaw_of(&plain), yaw) < 1e-6);
        // The coarse box lies near the other orientation, 2° off it.
        let other = yaw + FRAC_PI_4;
        let coarse = OrientedBox {
            center: Vector3::new(0.0, 0.0, 0.15),
            rotation: rotation_z(other + 2f64.to_radians()),
            half_extents: Vector3::new(0.2, 0.2, 0.15),
        };
        let (near, candidates) = tight_upright_box_near(&points, &ground, &coarse, 0.02);
        assert!(
            rect_angle_distance(yaw_of(&near), other) < 1e-6,
            "{} vs {}",
            yaw_of(&near).to_degrees(),
            other.to_degrees()
        );
        assert_eq!(candidates.len(), 2, "{candidates:?}");
        assert!(candidates[0].area_ratio == 1.0);
        assert!((candidates[1].area_ratio - 1.003).abs() < 1e-6);
        // The same surface moved by up to a millimetre keeps that orientation.
        for seed in 2..6 {
            let jittered = octagon_prism(a, b, yaw, 1e-3, seed);
            let (box_j, _) = tight_upright_box_near(&jittered, &ground, &coarse, 0.02);
            let d = rect_angle_distance(yaw_of(&box_j), other);
            assert!(d < 1f64.to_radians(), "seed {seed}: {}°", d.to_degrees());
        }
        // A tolerance below the difference leaves only the minimum.
        let (strict, candidates) = tight_upright_box_near(&points, &ground, &coarse, 0.001);
        assert_eq!(candidates.len(), 1);
        assert!(rect_angle_distance(yaw_of(&strict), yaw) < 1e-6);
        // The choice keeps the box tight: same footprint area as that candidate's.
        let area = 4.0 * near.half_extents.x * near.half_extents.y;
        assert!((area / (4.0 * plain.half_extents.x * plain.half_extents.y) - 1.003).abs() < 1e-6);
    }

    #[test]
    fn footprints_a_few_percent_apart_follow_the_reference_within_the_tolerance() {
        let ground = Plane::z_up();
        let (a, yaw) = (0.2, -5f64.to_radians());
        let b = a * 1.04f64.sqrt();
        let points = octagon_prism(a, b, yaw, 0.0, 1);
        let near_minimum = OrientedBox {
            center: Vector3::new(0.0, 0.0, 0.15),
            rotation: rotation_z(0.0),
            half_extents: Vector3::new(0.2, 0.2, 0.15),
        };
        let other = OrientedBox {
            rotation: rotation_z(yaw + FRAC_PI_4 - 3f64.to_radians()),
            ..near_minimum
        };
        let (chosen, candidates) = tight_upright_box_near(&points, &ground, &other, 0.05);
        assert_eq!(candidates.len(), 2, "{candidates:?}");
        assert!((candidates[1].area_ratio - 1.04).abs() < 1e-6);
        assert!(rect_angle_distance(yaw_of(&chosen), yaw + FRAC_PI_4) < 1e-6);
        let (chosen, _) = tight_upright_box_near(&points, &ground, &near_minimum, 0.05);
        assert!(rect_angle_distance(yaw_of(&chosen), yaw) < 1e-6);
    }

    #[test]
    fn the_slope_of_one_broad_minimum_is_not_a_candidate() {
        // An ellipse's enclosing rectangle grows slowly away from its axes (2.5 % at 45° for
        // axes 1 and 0.8), so every orientation is within 5 % of the minimum; only one is a mode.
        let ground = Plane::z_up();
        let yaw = 10f64.to_radians();
        let points: Vec<Vector3<f64>> = (0..720)
            .map(|i| {
                let t = i as f64 * std::f64::consts::TAU / 720.0;
                rotation_z(yaw) * Vector3::new(t.cos(), 0.8 * t.sin(), (i % 2) as f64)
            })
            .collect();
        let reference = OrientedBox {
            center: Vector3::new(0.0, 0.0, 0.5),
            rotation: rotation_z(yaw + 35f64.to_radians()),
            half_extents: Vector3::new(1.0, 0.8, 0.5),
        };
        let (chosen, candidates) = tight_upright_box_near(&points, &ground, &reference, 0.05);
        assert_eq!(candidates.len(), 1, "{candidates:?}");
        assert!(
            rect_angle_distance(yaw_of(&chosen), yaw) < 1f64.to_radians(),
            "{}°",
            yaw_of(&chosen).to_degrees()
        );
    }

    #[test]
    fn iou_of_simple_configurations() {
        let a = cube(Vector3::zeros(), 0.5);
        assert!((box_iou(&a, &a) - 1.0).abs() < 1e-12);
        assert_eq!(box_iou(&a, &cube(Vector3::new(3.0, 0.0, 0.0), 0.5)), 0.0);
        let shifted = cube(Vector3::new(0.5, 0.0, 0.0), 0.5);
        assert!((box_iou(&a, &shifted) - 1.0 / 3.0).abs() < 1e-12);
        // Touching faces: no volume.
        let touching = cube(Vector3::new(1.0, 0.0, 0.0), 0.5);
        assert!(box_iou(&a, &touching).abs() < 1e-12);
        let rot = OrientedBox {
            rotation: rotation_z(FRAC_PI_4),
            ..a
        };
        assert!((box_iou(&rot, &rot) - 1.0).abs() < 1e-12);
        // Square vs the same square turned 45°: IoU 1/√2.
        assert!((box_iou(&a, &rot) - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
        let small = OrientedBox {
            center: Vector3::new(0.1, -0.1, 0.05),
            rotation: rotation_z(0.3),
            half_extents: Vector3::new(0.2, 0.1, 0.3),
        };
        assert!((box_iou(&a, &small) - small.volume() / a.volume()).abs() < 1e-12);
        assert!((box_iou(&small, &a) - small.volume() / a.volume()).abs() < 1e-12);
        // A left-handed rotation describes the same box.
        let mirrored = OrientedBox {
            rotation: small.rotation * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)),
            ..small
        };
        assert!((box_iou(&mirrored, &small) - 1.0).abs() < 1e-12);
        assert!((box_iou(&a, &mirrored) - small.volume() / a.volume()).abs() < 1e-12);
        let flat = OrientedBox {
            half_extents: Vector3::new(1.0, 1.0, 0.0),
            ..a
        };
        assert_eq!(box_iou(&a, &flat), 0.0);
    }

    #[test]
    fn iou_matches_monte_carlo_for_random_pairs() {
        let mut rng = StdRng::seed_from_u64(11);
        let random_box = |rng: &mut StdRng| OrientedBox {
            center: Vector3::new(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
            ),
            rotation: *nalgebra::Rotation3::from_euler_angles(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            )
            .matrix(),
            half_extents: Vector3::new(
                rng.random_range(0.2..0.8),
                rng.random_range(0.2..0.8),
                rng.random_range(0.2..0.8),
            ),
        };
        for _ in 0..8 {
            let a = random_box(&mut rng);
            let b = random_box(&mut rng);
            let exact = box_iou(&a, &b);
            let n = 100_000;
            let mut inside = 0usize;
            for _ in 0..n {
                let l = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                let p = a.center + a.rotation * l.component_mul(&a.half_extents);
                if b.contains(&p) {
                    inside += 1;
                }
            }
            let inter = a.volume() * inside as f64 / n as f64;
            let mc = inter / (a.volume() + b.volume() - inter);
            assert!((exact - mc).abs() < 1e-2, "exact {exact} monte carlo {mc}");
            assert!((box_iou(&b, &a) - exact).abs() < 1e-9);
        }
    }

    #[test]
    fn hull_and_min_area_rect() {
        let mut pts = vec![
            Vector2::new(0.0, 0.0),
            Vector2::new(1.0, 0.0),
            Vector2::new(1.0, 1.0),
            Vector2::new(0.0, 1.0),
            Vector2::new(0.5, 0.5),
            Vector2::new(0.5, 0.0),
            Vector2::new(0.0, 0.0),
        ];
        let hull = convex_hull_2d(&pts);
        assert_eq!(hull.len(), 4);
        assert_eq!(hull[0], Vector2::new(0.0, 0.0));
        assert_eq!(hull[1], Vector2::new(1.0, 0.0));
        // A rotated rectangle 4 × 1 at 30°, with interior points.
        let (s, c) = 0.61f64.sin_cos();
        let (u, v) = (Vector2::new(c, s), Vector2::new(-s, c));
        pts.clear();
        for i in 0..=8 {
            for j in 0..=2 {
                let a = f64::from(i) / 4.0 - 1.0;
                let b = f64::from(j) - 1.0;
                pts.push(Vector2::new(3.0, -1.0) + u * (2.0 * a) + v * (0.5 * b));
            }
        }
        let (center, angle, half) = min_area_rect(&pts);
        assert!((center - Vector2::new(3.0, -1.0)).norm() < 1e-9);
        assert!((angle - 0.61).abs() < 1e-9);
        assert!((half - Vector2::new(2.0, 0.5)).norm() < 1e-9);
        // The long side at 120° is reported at −60°.
        let turned: Vec<_> = pts
            .iter()
            .map(|p| nalgebra::Rotation2::new(std::f64::consts::FRAC_PI_2) * p)
            .collect();
        let (_, angle, _) = min_area_rect(&turned);
        assert!((angle - (0.61 - std::f64::consts::FRAC_PI_2)).abs() < 1e-9);
        let (_, _, half) = min_area_rect(&[Vector2::new(0.0, 0.0), Vector2::new(2.0, 0.0)]);
        assert_eq!(half, Vector2::new(1.0, 0.0));
        assert_eq!(min_area_rect(&[]).2, Vector2::zeros());
    }

    #[test]
    fn tight_box_is_canonical_and_snaps_to_the_ground() {
        let truth = OrientedBox {
            center: Vector3::new(0.5, -0.2, 0.4),
            rotation: rotation_z(-2.0),
            half_extents: Vector3::new(0.3, 0.6, 0.3),
        };
        let pts: Vec<Vector3<f64>> = truth.corners().to_vec();
        let b = tight_upright_box(&pts, &Plane::z_up());
        assert!((b.center - truth.center).norm() < 1e-9);
        assert!((b.half_extents - Vector3::new(0.6, 0.3, 0.3)).norm() < 1e-9);
        assert!(b.rotation.column(0).x > 0.0);
        assert_eq!(b.rotation.column(2).into_owned(), Vector3::z());
        assert!((b.rotation.determinant() - 1.0).abs() < 1e-12);
        assert!((box_iou(&b, &truth) - 1.0).abs() < 1e-9);
        let snapped = snap_to_plane(&b, &Plane::z_up());
        assert!((snapped.center.z - 0.35).abs() < 1e-12);
        assert!((snapped.half_extents.z - 0.35).abs() < 1e-12);
        let cut = snap_to_plane(
            &b,
            &Plane::from_coefficients([0.0, 0.0, 1.0, -0.3]).unwrap(),
        );
        assert!((cut.center.z - 0.5).abs() < 1e-12 && (cut.half_extents.z - 0.2).abs() < 1e-12);
        // A tilted ground: the box's z axis is its normal.
        let n = Vector3::new(0.1, 0.0, 1.0).normalize();
        let tilted = tight_upright_box(&pts, &Plane { normal: n, d: 0.0 });
        assert!((tilted.rotation.column(2) - n).norm() < 1e-12);
        assert!(tilted.rotation.column(0).x > 0.0);
    }

    /// Points filling a box of known yaw, corners included, in a scrambled order.
    fn points_in(b: &OrientedBox, count: usize) -> Vec<Vector3<f64>> {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut unit = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut points: Vec<Vector3<f64>> = b.corners().to_vec();
        for _ in 0..count {
            let local = Vector3::new(unit(), unit(), unit()).component_mul(&b.half_extents);
            points.push(b.center + b.rotation * local);
        }
        points.rotate_left(count / 3);
        points
    }

    #[test]
    fn the_tight_box_of_points_filling_a_box_is_that_box_in_canonical_form() {
        for (yaw, canonical_yaw) in [
            (0.4_f64, 0.4_f64),
            (-1.2, -1.2),
            (2.0, 2.0 - std::f64::consts::PI),
            (-2.5, -2.5 + std::f64::consts::PI),
        ] {
            let rotation = |a: f64| {
                Matrix3::from_columns(&[
                    Vector3::new(a.cos(), a.sin(), 0.0),
                    Vector3::new(-a.sin(), a.cos(), 0.0),
                    Vector3::z(),
                ])
            };
            let truth = OrientedBox {
                center: Vector3::new(0.3, -0.2, 0.45),
                rotation: rotation(yaw),
                half_extents: Vector3::new(0.5, 0.3, 0.4),
            };
            let b = tight_upright_box(&points_in(&truth, 600), &Plane::z_up());
            assert!((b.center - truth.center).norm() < 1e-9, "{}", b.center);
            assert!(
                (b.half_extents - truth.half_extents).norm() < 1e-9,
                "{}",
                b.half_extents
            );
            assert!(
                (b.rotation - rotation(canonical_yaw)).norm() < 1e-9,
                "yaw {yaw}: {}",
                b.rotation
            );
            let snapped = snap_to_plane(&b, &Plane::z_up());
            assert!(snapped.center.z - snapped.half_extents.z < 1e-12);
        }
    }
}

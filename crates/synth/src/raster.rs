//! A small z-buffered CPU triangle rasteriser with the pixel-centre rule.
//!
//! A pixel (i, j) is covered by a triangle when its centre (i + 0.5, j + 0.5) lies inside or on
//! the projected triangle. Edge functions are evaluated with each edge's endpoints in a
//! canonical order, so two triangles sharing an edge agree exactly on which side a pixel
//! centre lies (no cracks). Depth is 1/z, interpolated linearly in screen space (perspective
//! correct). Triangles are clipped against the near plane z_cam = `NEAR` before projection.

use autorecon_geometry::{Intrinsics, Pose, TriMesh};

/// No triangle at this pixel.
pub(crate) const NONE: u32 = u32::MAX;

/// Near clipping plane distance in metres.
pub(crate) const NEAR: f64 = 0.01;

type P3 = [f64; 3];

/// An ID and inverse-depth buffer.
pub(crate) struct Target {
    pub width: usize,
    pub height: usize,
    /// 1/z of the nearest surface so far; 0 where nothing was drawn.
    pub inv_depth: Vec<f64>,
    /// The nearest triangle's id, `NONE` where nothing was drawn.
    pub id: Vec<u32>,
}

/// World-to-camera transform as plain rows, for the inner loops.
#[derive(Clone, Copy)]
pub(crate) struct Xform {
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl Xform {
    pub(crate) fn new(pose: &Pose) -> Self {
        let m = pose.to_rows();
        Self {
            r: [
                [m[0][0], m[0][1], m[0][2]],
                [m[1][0], m[1][1], m[1][2]],
                [m[2][0], m[2][1], m[2][2]],
            ],
            t: [m[0][3], m[1][3], m[2][3]],
        }
    }

    #[inline]
    pub(crate) fn apply(&self, p: &P3) -> P3 {
        let r = &self.r;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2],
        ]
    }

    /// Rotates a camera-frame direction into the world frame (Rᵀ d).
    #[inline]
    pub(crate) fn dir_to_world(&self, d: &P3) -> P3 {
        let r = &self.r;
        [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ]
    }
}

/// One edge function `sign · edge(p, q, r)` with (p, q) in canonical (lexicographic) order.
#[derive(Clone, Copy)]
struct Edge {
    px: f64,
    py: f64,
    dx: f64,
    dy: f64,
    sign: f64,
}

impl Edge {
    fn new(a: &P3, b: &P3, orient: f64) -> Self {
        let (p, q, s) = if (a[0], a[1]) <= (b[0], b[1]) {
            (a, b, 1.0)
        } else {
            (b, a, -1.0)
        };
        Edge {
            px: p[0],
            py: p[1],
            dx: q[0] - p[0],
            dy: q[1] - p[1],
            sign: s * orient,
        }
    }

    #[inline]
    fn eval(&self, x: f64, y: f64) -> f64 {
        self.sign * (self.dx * (y - self.py) - self.dy * (x - self.px))
    }

    /// Narrows [lo, hi] to the x where the edge function is ≥ 0 on row y (approximately; the
    /// caller tests each pixel exactly).
    #[inline]
    fn clip_span(&self, y: f64, lo: &mut f64, hi: &mut f64) {
        let k = self.sign * self.dx * (y - self.py);
        let s = -self.sign * self.dy;
        if s > 0.0 {
            *lo = lo.max(self.px - k / s);
        } else if s < 0.0 {
            *hi = hi.min(self.px - k / s);
        } else if k < 0.0 {
            *hi = f64::NEG_INFINITY;
        }
    }
}

fn orient2d(a: &P3, b: &P3, c: &P3) -> f64 {
    Edge::new(a, b, 1.0).eval(c[0], c[1])
}

/// The point on segment a–b at z = near, computed the same way whichever end comes first.
fn near_point(a: &P3, b: &P3, near: f64) -> P3 {
    let (p, q) = if a <= b { (a, b) } else { (b, a) };
    let t = (near - p[2]) / (q[2] - p[2]);
    [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), near]
}

impl Target {
    pub(crate) fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            inv_depth: vec![0.0; width * height],
            id: vec![NONE; width * height],
        }
    }

    /// Draws the triangles `tris` of camera-frame vertices `cam` with ids `first_id + index`.
    pub(crate) fn draw(&mut self, k: &Intrinsics, cam: &[P3], tris: &[[u32; 3]], first_id: u32) {
        for (t, tri) in tris.iter().enumerate() {
            let c = tri.map(|i| cam[i as usize]);
            self.draw_triangle(k, &c, first_id + t as u32);
        }
    }

    fn draw_triangle(&mut self, k: &Intrinsics, c: &[P3; 3], id: u32) {
        let inside = c.map(|p| p[2] >= NEAR);
        if !inside.iter().any(|&b| b) {
            return;
        }
        let mut poly = [[0.0; 3]; 4];
        let mut n = 0;
        if inside.iter().all(|&b| b) {
            poly[..3].copy_from_slice(c);
            n = 3;
        } else {
            for i in 0..3 {
                let (a, b) = (&c[i], &c[(i + 1) % 3]);
                if inside[i] {
                    poly[n] = *a;
                    n += 1;
                }
                if inside[i] != inside[(i + 1) % 3] {
                    poly[n] = near_point(a, b, NEAR);
                    n += 1;
                }
            }
        }
        let mut s = [[0.0; 3]; 4];
        for (dst, p) in s.iter_mut().zip(&poly[..n]) {
            let iz = 1.0 / p[2];
            *dst = [k.fx * p[0] * iz + k.cx, k.fy * p[1] * iz + k.cy, iz];
        }
        for i in 1..n - 1 {
            self.fill(&s[0], &s[i], &s[i + 1], id);
        }
    }

    /// Fills a screen triangle whose vertices are (u, v, 1/z).
    fn fill(&mut self, a: &P3, b: &P3, c: &P3, id: u32) {
        let area = orient2d(a, b, c);
        if area == 0.0 || !area.is_finite() {
            return;
        }
        let o = area.signum();
        // Weight of a is the edge opposite it, and so on.
        let ea = Edge::new(b, c, o);
        let eb = Edge::new(c, a, o);
        let ec = Edge::new(a, b, o);
        let (w, h) = (self.width as f64, self.height as f64);
        let min_x = a[0].min(b[0]).min(c[0]);
        let max_x = a[0].max(b[0]).max(c[0]);
        let min_y = a[1].min(b[1]).min(c[1]);
        let max_y = a[1].max(b[1]).max(c[1]);
        // Pixel index i has centre i + 0.5.
        let j0 = (min_y - 0.5).ceil().max(0.0);
        let j1 = (max_y - 0.5).floor().min(h - 1.0);
        let i0 = (min_x - 0.5).ceil().max(0.0);
        let i1 = (max_x - 0.5).floor().min(w - 1.0);
        if j0 > j1 || i0 > i1 {
            return;
        }
        for j in j0 as usize..=j1 as usize {
            let y = j as f64 + 0.5;
            let (mut lo, mut hi) = (min_x, max_x);
            ea.clip_span(y, &mut lo, &mut hi);
            eb.clip_span(y, &mut lo, &mut hi);
            ec.clip_span(y, &mut lo, &mut hi);
            if lo > hi + 2.0 {
                continue;
            }
            // One pixel of slack each side; the exact test decides.
            let s0 = ((lo - 0.5).ceil() - 1.0).max(i0);
            let s1 = ((hi - 0.5).floor() + 1.0).min(i1);
            if s0 > s1 {
                continue;
            }
            let row = j * self.width;
            for i in s0 as usize..=s1 as usize {
                let x = i as f64 + 0.5;
                let wa = ea.eval(x, y);
                let wb = eb.eval(x, y);
                let wc = ec.eval(x, y);
                if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                    continue;
                }
                let sum = wa + wb + wc;
                if sum <= 0.0 {
                    continue;
                }
                let iz = (wa * a[2] + wb * b[2] + wc * c[2]) / sum;
                let idx = row + i;
                if iz > self.inv_depth[idx] {
                    self.inv_depth[idx] = iz;
                    self.id[idx] = id;
                }
            }
        }
    }
}

/// Camera-frame coordinates of `vertices`.
pub(crate) fn to_camera(x: &Xform, vertices: &[P3]) -> Vec<P3> {
    vertices.iter().map(|p| x.apply(p)).collect()
}

/// The silhouette of `mesh` alone seen by camera `k` at `pose`, rasterised with the same
/// pixel-centre rule as the scene masks: row-major, `true` where a pixel centre's ray hits the
/// mesh.
pub fn silhouette(mesh: &TriMesh, k: &Intrinsics, pose: &Pose) -> Vec<bool> {
    let x = Xform::new(pose);
    let verts: Vec<P3> = mesh.vertices.iter().map(|v| [v.x, v.y, v.z]).collect();
    let cam = to_camera(&x, &verts);
    let mut t = Target::new(k.width as usize, k.height as usize);
    t.draw(k, &cam, &mesh.faces, 0);
    t.id.iter().map(|&i| i != NONE).collect()
}

#[cfg(test)]
mod tests {
    use autorecon_geometry::Vector3;

    use super::*;

    fn cam(w: u32, h: u32, f: f64) -> Intrinsics {
        Intrinsics {
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: f64::from(w) / 2.0,
            cy: f64::from(h) / 2.0,
        }
    }

    #[test]
    fn pixel_centres_decide_coverage() {
        let k = cam(8, 8, 8.0);
        // A square from u = 2 to 6 exactly (z = 1): centres 2.5 .. 5.5 are inside.
        let mesh = TriMesh {
            vertices: vec![
                Vector3::new(-0.25, -0.25, 1.0),
                Vector3::new(0.25, -0.25, 1.0),
                Vector3::new(0.25, 0.25, 1.0),
                Vector3::new(-0.25, 0.25, 1.0),
            ],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            colors: None,
            normals: None,
        };
        let s = silhouette(&mesh, &k, &Pose::identity());
        let n = s.iter().filter(|&&b| b).count();
        assert_eq!(n, 16);
        assert!(s[2 * 8 + 2] && s[5 * 8 + 5] && !s[8 + 1] && !s[6 * 8 + 6]);
    }

    #[test]
    fn shared_edges_leave_no_cracks_and_depth_wins() {
        let k = cam(64, 48, 40.0);
        // A fan of thin triangles around a centre covers a disc without holes.
        let mut m = TriMesh::default();
        m.vertices.push(Vector3::new(0.0, 0.0, 2.0));
        let n = 37;
        for i in 0..n {
            let a = std::f64::consts::TAU * f64::from(i) / f64::from(n);
            m.vertices.push(Vector3::new(
                1.0 * a.cos(),
                0.9 * a.sin(),
                2.0 + 0.3 * a.sin(),
            ));
        }
        for i in 0..n {
            m.faces.push([0, 1 + i, 1 + (i + 1) % n]);
        }
        let s = silhouette(&m, &k, &Pose::identity());
        // The disc around the centre is solid.
        for j in 14..34 {
            for i in 22..42 {
                assert!(s[j * 64 + i], "hole at {i},{j}");
            }
        }
        // A nearer triangle wins over a farther one drawn later.
        let mut t = Target::new(64, 48);
        let near = [[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [0.0, 1.0, 1.0]];
        let far = [[-1.0, -1.0, 3.0], [1.0, -1.0, 3.0], [0.0, 1.0, 3.0]];
        t.draw(&k, &near, &[[0, 1, 2]], 0);
        t.draw(&k, &far, &[[0, 1, 2]], 1);
        assert_eq!(t.id[24 * 64 + 32], 0);
        assert!((t.inv_depth[24 * 64 + 32] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn triangles_crossing_the_near_plane_are_clipped() {
        let k = cam(32, 24, 20.0);
        // A ground plane 1 m below the camera, extending behind it: the lower half of the image
        // sees it, the upper half does not.
        let cam_pts = [
            [-50.0, 1.0, -50.0],
            [50.0, 1.0, -50.0],
            [50.0, 1.0, 50.0],
            [-50.0, 1.0, 50.0],
        ];
        let mut t = Target::new(32, 24);
        t.draw(&k, &cam_pts, &[[0, 1, 2], [0, 2, 3]], 0);
        for i in 0..32 {
            assert_eq!(t.id[i], NONE);
            assert_ne!(t.id[23 * 32 + i], NONE);
            // Depth at the bottom row: ray y/z = (23.5 - 12) / 20 hits y = 1 at z = 20 / 11.5.
            let z = 1.0 / t.inv_depth[23 * 32 + i];
            assert!((z - 20.0 / 11.5).abs() < 1e-9);
        }
    }
}

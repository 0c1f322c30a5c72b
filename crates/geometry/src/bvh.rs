//! Closest points on a triangle mesh: a bounding-volume hierarchy over its triangles.

use nalgebra::Vector3;

use crate::TriMesh;

/// Triangles per leaf, at most.
const LEAF_SIZE: usize = 4;

#[derive(Debug, Clone, Copy)]
struct Node {
    lo: Vector3<f64>,
    hi: Vector3<f64>,
    /// A leaf holds `order[first..first + count]`; an inner node (count 0) has its children
    /// at `first` and `first + 1`.
    first: u32,
    count: u32,
}

/// A triangle mesh indexed for exact point-to-surface distance queries.
#[derive(Debug, Clone)]
pub struct TriangleIndex {
    triangles: Vec<[Vector3<f64>; 3]>,
    order: Vec<u32>,
    nodes: Vec<Node>,
}

/// The closest point of a query on the indexed surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Face index in the mesh.
    pub face: usize,
    pub point: Vector3<f64>,
    pub distance: f64,
}

fn bounds_of(points: impl Iterator<Item = Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let inf = Vector3::repeat(f64::INFINITY);
    points.fold((inf, -inf), |(lo, hi), p| (lo.inf(&p), hi.sup(&p)))
}

fn box_distance_squared(lo: &Vector3<f64>, hi: &Vector3<f64>, p: &Vector3<f64>) -> f64 {
    (0..3)
        .map(|a| {
            let d = (lo[a] - p[a]).max(0.0).max(p[a] - hi[a]);
            d * d
        })
        .sum()
}

/// The point of triangle `abc` closest to `p` (by Voronoi regions of its vertices, edges and
/// face).
pub fn closest_point_on_triangle(
    p: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Vector3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = va + vb + vc;
    if denom.abs() < f64::MIN_POSITIVE {
        // A degenerate (zero-area) triangle whose regions above did not catch `p`.
        return *a;
    }
    a + ab * (vb / denom) + ac * (vc / denom)
}

impl TriangleIndex {
    /// Indexes the faces of `mesh`; faces that name a missing vertex are skipped.
    pub fn new(mesh: &TriMesh) -> Self {
        let n = mesh.vertices.len();
        let triangles: Vec<[Vector3<f64>; 3]> = mesh
            .faces
            .iter()
            .filter(|f| f.iter().all(|&i| (i as usize) < n))
            .map(|f| f.map(|i| mesh.vertices[i as usize]))
            .collect();
        let centroids: Vec<Vector3<f64>> = triangles
            .iter()
            .map(|t| (t[0] + t[1] + t[2]) / 3.0)
            .collect();
        let mut index = Self {
            order: (0..triangles.len() as u32).collect(),
            triangles,
            nodes: Vec::new(),
        };
        if !index.triangles.is_empty() {
            index.nodes.push(Node {
                lo: Vector3::zeros(),
                hi: Vector3::zeros(),
                first: 0,
                count: 0,
            });
            index.build(0, 0, index.order.len(), &centroids);
        }
        index
    }

    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Fills node `at` with `order[start..end]`, splitting at the median centroid along the
    /// longest side of the centroids' bounds.
    fn build(&mut self, at: usize, start: usize, end: usize, centroids: &[Vector3<f64>]) {
        let (lo, hi) = bounds_of(
            self.order[start..end]
                .iter()
                .flat_map(|&t| self.triangles[t as usize]),
        );
        self.nodes[at].lo = lo;
        self.nodes[at].hi = hi;
        if end - start <= LEAF_SIZE {
            self.nodes[at].first = start as u32;
            self.nodes[at].count = (end - start) as u32;
            return;
        }
        let (clo, chi) = bounds_of(
            self.order[start..end]
                .iter()
                .map(|&t| centroids[t as usize]),
        );
        let extent = chi - clo;
        let axis = extent.imax();
        let mid = start + (end - start) / 2;
        self.order[start..end].select_nth_unstable_by(mid - start, |&x, &y| {
            centroids[x as usize][axis].total_cmp(&centroids[y as usize][axis])
        });
        let left = self.nodes.len();
        let blank = Node {
            lo,
            hi,
            first: 0,
            count: 0,
        };
        self.nodes.push(blank);
        self.nodes.push(blank);
        self.nodes[at].first = left as u32;
        self.nodes[at].count = 0;
        self.build(left, start, mid, centroids);
        self.build(left + 1, mid, end, centroids);
    }

    /// The closest point of the surface to `p`; None for an index without triangles.
    pub fn closest(&self, p: &Vector3<f64>) -> Option<SurfacePoint> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best_d2 = f64::INFINITY;
        let mut best = (0usize, *p);
        let mut stack: Vec<(u32, f64)> = Vec::with_capacity(64);
        stack.push((
            0,
            box_distance_squared(&self.nodes[0].lo, &self.nodes[0].hi, p),
        ));
        while let Some((at, d2)) = stack.pop() {
            if d2 >= best_d2 {
                continue;
            }
            let node = self.nodes[at as usize];
            if node.count > 0 {
                let range = node.first as usize..(node.first + node.count) as usize;
                for &t in &self.order[range] {
                    let [a, b, c] = &self.triangles[t as usize];
                    let q = closest_point_on_triangle(p, a, b, c);
                    let d2 = (q - p).norm_squared();
                    if d2 < best_d2 {
                        best_d2 = d2;
                        best = (t as usize, q);
                    }
                }
                continue;
            }
            let (l, r) = (node.first, node.first + 1);
            let dl =
                box_distance_squared(&self.nodes[l as usize].lo, &self.nodes[l as usize].hi, p);
            let dr =
                box_distance_squared(&self.nodes[r as usize].lo, &self.nodes[r as usize].hi, p);
            // The nearer child is popped first.
            if dl < dr {
                stack.push((r, dr));
                stack.push((l, dl));
            } else {
                stack.push((l, dl));
                stack.push((r, dr));
            }
        }
        Some(SurfacePoint {
            face: best.0,
            point: best.1,
            distance: best_d2.sqrt(),
        })
    }

    /// Distance from `p` to the surface; infinite for an index without triangles.
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.closest(p).map_or(f64::INFINITY, |s| s.distance)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn brute_force(mesh: &TriMesh, p: &Vector3<f64>) -> f64 {
        mesh.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| mesh.vertices[i as usize]);
                (closest_point_on_triangle(p, &a, &b, &c) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn closest_point_regions_of_a_triangle() {
        let a = Vector3::new(0.0, 0.0, 0.0);
        let b = Vector3::new(1.0, 0.0, 0.0);
        let c = Vector3::new(0.0, 1.0, 0.0);
        let at =
            |x: f64, y: f64, z: f64| closest_point_on_triangle(&Vector3::new(x, y, z), &a, &b, &c);
        let close =
            |p: Vector3<f64>, q: Vector3<f64>| assert!((p - q).norm() < 1e-12, "{p} vs {q}");
        close(at(0.2, 0.3, 5.0), Vector3::new(0.2, 0.3, 0.0));
        close(at(-1.0, -1.0, 0.0), a);
        close(at(2.0, -0.5, 1.0), b);
        close(at(-0.5, 3.0, 0.0), c);
        close(at(0.5, -2.0, 0.0), Vector3::new(0.5, 0.0, 0.0));
        close(at(-2.0, 0.5, 0.0), Vector3::new(0.0, 0.5, 0.0));
        let on_hypotenuse = at(1.0, 1.0, 0.0);
        assert!((on_hypotenuse - Vector3::new(0.5, 0.5, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn agrees_with_brute_force_on_a_random_soup() {
        let mut rng = StdRng::seed_from_u64(7);
        let mut mesh = TriMesh::default();
        for i in 0..300u32 {
            let base = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            for _ in 0..3 {
                let jitter = Vector3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                );
                mesh.vertices.push(base + jitter);
            }
            mesh.faces.push([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        let index = TriangleIndex::new(&mesh);
        for _ in 0..500 {
            let p = Vector3::new(
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
            );
            let expected = brute_force(&mesh, &p);
            let got = index.closest(&p).unwrap();
            assert!(
                (got.distance - expected).abs() < 1e-12,
                "{} vs {expected}",
                got.distance
            );
            assert!(((got.point - p).norm() - got.distance).abs() < 1e-12);
        }
    }

    #[test]
    fn an_empty_mesh_has_no_closest_point() {
        let index = TriangleIndex::new(&TriMesh::default());
        assert!(index.is_empty());
        assert!(index.closest(&Vector3::zeros()).is_none());
        assert_eq!(index.distance(&Vector3::zeros()), f64::INFINITY);
    }
}

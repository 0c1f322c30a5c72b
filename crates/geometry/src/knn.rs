//! Nearest-neighbour queries on 3D points (a kiddo k-d tree) and the point-cloud filters
//! built on them.

use std::num::NonZero;

use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use nalgebra::Vector3;
use rayon::prelude::*;

type Tree = ImmutableKdTree<f64, u64, 3, 32>;

/// A static k-d tree over a point slice; results are indices into that slice and
/// Euclidean (not squared) distances.
pub struct PointIndex {
    tree: Option<Tree>,
    len: usize,
}

impl std::fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointIndex")
            .field("len", &self.len)
            .finish()
    }
}

impl PointIndex {
    /// Builds the index. Duplicate points are fine.
    pub fn new(points: &[Vector3<f64>]) -> Self {
        let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = (!coords.is_empty()).then(|| Tree::new_from_slice(&coords));
        Self {
            tree,
            len: points.len(),
        }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index holds no points.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The closest point and its distance.
    ///
    /// # Panics
    /// On an empty index.
    pub fn nearest(&self, p: &Vector3<f64>) -> (usize, f64) {
        let tree = self.tree.as_ref().expect("nearest on an empty point index");
        let nn = tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        (nn.item as usize, nn.distance.max(0.0).sqrt())
    }

    /// The `k` closest points (fewer if the index is smaller), nearest first.
    pub fn k_nearest(&self, p: &Vector3<f64>, k: usize) -> Vec<(usize, f64)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZero::new(k.min(self.len))) else {
            return Vec::new();
        };
        tree.nearest_n::<SquaredEuclidean>(&[p.x, p.y, p.z], k)
            .into_iter()
            .map(|nn| (nn.item as usize, nn.distance.max(0.0).sqrt()))
            .collect()
    }

    /// Indices of all points within `radius` (inclusive), nearest first.
    pub fn within(&self, p: &Vector3<f64>, radius: f64) -> Vec<usize> {
        let Some(tree) = self.tree.as_ref() else {
            return Vec::new();
        };
        if radius.is_nan() || radius < 0.0 {
            return Vec::new();
        }
        tree.within::<SquaredEuclidean>(&[p.x, p.y, p.z], radius * radius)
            .into_iter()
            .map(|nn| nn.item as usize)
            .collect()
    }
}

/// For every point, the mean distance to its `k` nearest other points (the point itself
/// excluded); 0 where there are no other points.
pub fn mean_knn_distances(points: &[Vector3<f64>], k: usize) -> Vec<f64> {
    if k == 0 {
        return vec![0.0; points.len()];
    }
    let index = PointIndex::new(points);
    points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut nn = index.k_nearest(p, k + 1);
            // Drop the point itself (with duplicates it need not come first).
            match nn.iter().position(|&(j, _)| j == i) {
                Some(at) => {
                    nn.remove(at);
                }
                None => {
                    nn.pop();
                }
            }
            nn.truncate(k);
            if nn.is_empty() {
                0.0
            } else {
                nn.iter().map(|&(_, d)| d).sum::<f64>() / nn.len() as f64
            }
        })
        .collect()
}

/// Statistical outlier removal (Open3D's `remove_statistical_outlier`): with `m_i` the mean
/// distance of point i to its `k` nearest neighbours (self excluded), keeps the points with
/// `m_i <= mean(m) + std_ratio * std(m)` (sample standard deviation). True = keep.
pub fn statistical_outlier_mask(points: &[Vector3<f64>], k: usize, std_ratio: f64) -> Vec<bool> {
    let n = points.len();
    if n < 2 || k == 0 {
        return vec![true; n];
    }
    let m = mean_knn_distances(points, k);
    let mean = m.iter().sum::<f64>() / n as f64;
    let var = m.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let threshold = mean + std_ratio * var.sqrt();
    m.iter().map(|&x| x <= threshold).collect()
}

/// Connected components of the graph joining points closer than or at `radius`; each
/// component's indices ascending, components largest first (ties: smallest first index).
pub fn euclidean_clusters(points: &[Vector3<f64>], radius: f64) -> Vec<Vec<usize>> {
    let n = points.len();
    let index = PointIndex::new(points);
    let neighbours: Vec<Vec<usize>> = points.par_iter().map(|p| index.within(p, radius)).collect();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for (i, nb) in neighbours.iter().enumerate() {
        for &j in nb {
            let (a, b) = (find(&mut parent, i), find(&mut parent, j));
            if a != b {
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let mut slot = vec![usize::MAX; n];
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for i in 0..n {
        let r = find(&mut parent, i);
        if slot[r] == usize::MAX {
            slot[r] = clusters.len();
            clusters.push(Vec::new());
        }
        clusters[slot[r]].push(i);
    }
    // Stable sort keeps first-index order among equal sizes.
    clusters.sort_by_key(|c| std::cmp::Reverse(c.len()));
    clusters
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn random_points(n: usize, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| Vector3::new(rng.random(), rng.random(), rng.random()))
            .collect()
    }

    #[test]
    fn queries_match_brute_force() {
        let pts = random_points(500, 1);
        let index = PointIndex::new(&pts);
        assert_eq!(index.len(), 500);
        for q in random_points(20, 2) {
            let mut brute: Vec<(usize, f64)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (p - q).norm()))
                .collect();
            brute.sort_by(|a, b| a.1.total_cmp(&b.1));
            let (i, d) = index.nearest(&q);
            assert_eq!(i, brute[0].0);
            assert!((d - brute[0].1).abs() < 1e-12);
            let kn = index.k_nearest(&q, 7);
            assert_eq!(kn.len(), 7);
            for (a, b) in kn.iter().zip(&brute) {
                assert!((a.1 - b.1).abs() < 1e-12);
            }
            let mut w = index.within(&q, 0.2);
            w.sort_unstable();
            let mut bw: Vec<usize> = brute.iter().filter(|x| x.1 <= 0.2).map(|x| x.0).collect();
            bw.sort_unstable();
            assert_eq!(w, bw);
        }
        assert_eq!(index.k_nearest(&Vector3::zeros(), 1000).len(), 500);
        let empty = PointIndex::new(&[]);
        assert!(empty.is_empty());
        assert!(empty.k_nearest(&Vector3::zeros(), 3).is_empty());
        assert!(empty.within(&Vector3::zeros(), 3.0).is_empty());
    }

    #[test]
    fn duplicates_do_not_break_the_tree() {
        let mut pts = vec![Vector3::new(1.0, 1.0, 1.0); 200];
        pts.push(Vector3::new(2.0, 1.0, 1.0));
        let index = PointIndex::new(&pts);
        assert_eq!(index.within(&Vector3::new(1.0, 1.0, 1.0), 0.5).len(), 200);
        let m = mean_knn_distances(&pts, 3);
        assert_eq!(m[0], 0.0);
        assert!((m[200] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn mean_distances_exclude_the_point_itself() {
        let pts: Vec<Vector3<f64>> = (0..5)
            .map(|i| Vector3::new(f64::from(i), 0.0, 0.0))
            .collect();
        let m = mean_knn_distances(&pts, 2);
        assert!((m[0] - 1.5).abs() < 1e-12);
        assert!((m[2] - 1.0).abs() < 1e-12);
        assert_eq!(mean_knn_distances(&pts[..1], 3), vec![0.0]);
    }

    #[test]
    fn outliers_are_removed_and_inliers_kept() {
        let mut pts = random_points(400, 3);
        pts.push(Vector3::new(10.0, 10.0, 10.0));
        pts.push(Vector3::new(-8.0, 3.0, 0.0));
        let keep = statistical_outlier_mask(&pts, 10, 2.0);
        assert!(!keep[400] && !keep[401]);
        assert!(keep[..400].iter().filter(|&&k| k).count() > 390);
    }

    #[test]
    fn clusters_are_connected_components_largest_first() {
        let mut pts = Vec::new();
        for i in 0..3 {
            pts.push(Vector3::new(100.0 + f64::from(i) * 0.5, 0.0, 0.0));
        }
        for i in 0..10 {
            pts.push(Vector3::new(f64::from(i) * 0.9, 0.0, 0.0));
        }
        pts.push(Vector3::new(50.0, 0.0, 0.0));
        let c = euclidean_clusters(&pts, 1.0);
        assert_eq!(c.len(), 3);
        assert_eq!(c[0], (3..13).collect::<Vec<_>>());
        assert_eq!(c[1], vec![0, 1, 2]);
        assert_eq!(c[2], vec![13]);
        assert!(euclidean_clusters(&[], 1.0).is_empty());
    }
}

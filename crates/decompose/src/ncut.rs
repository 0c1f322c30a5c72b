//! Normalized Cut on the neural point cloud (paper §3 "NCut", §4.1 eq. 3; DESIGN §4 "NCut").
//!
//! Graph: fully connected on a random (seeded) subsample of at most
//! [`NcutParams::max_points`] points, with
//! `w_ij = exp(-feature_weight (1 - S*(Z_i, Z_j))) · exp(-|x_i - x_j|² / σ_s²)`, where `S*` is
//! the grouped cosine similarity of paper eq. 3 (max over heads of the per-head cosine) and
//! `σ_s = spatial_sigma_factor · median distance of the sample to its centroid`.
//! Shi–Malik: the second-smallest generalised eigenvector of `(D − W) y = λ D y` is
//! `D^-½ v` with `v` the second-largest eigenvector of `D^-½ W D^-½`, found with faer's
//! thick-restart Lanczos (Krylov–Schur) on the matrix shifted by the identity.
//! The split point along `y` is the one with the smallest Ncut value. Labels reach every
//! input point through its nearest sampled point.

use autorecon_geometry::{PointIndex, Vector3};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// NCut graph and solver settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NcutParams {
    /// Size of the random subsample the graph is built on (3000).
    pub max_points: usize,
    /// Sharpness of the feature term: `exp(-feature_weight (1 - S*))` (10).
    pub feature_weight: f64,
    /// Spatial bandwidth relative to the sample's median distance to its centroid; 0 or
    /// less disables the spatial term (the default: on the benchmark scenes a spatial term
    /// made the cut "centre vs. far", object and nearby ground together).
    pub spatial_sigma_factor: f64,
    /// Smallest edge weight, keeping the graph connected (1e-6).
    pub min_affinity: f64,
    /// Lanczos subspace size per restart (80).
    pub lanczos_steps: usize,
    /// Smallest side of the cut as a fraction of the sample (0.01).
    pub min_side_fraction: f64,
}

impl Default for NcutParams {
    fn default() -> Self {
        Self {
            max_points: 3000,
            feature_weight: 10.0,
            spatial_sigma_factor: 0.0,
            min_affinity: 1e-6,
            lanczos_steps: 80,
            min_side_fraction: 0.01,
        }
    }
}

/// Outcome of [`ncut`].
#[derive(Debug, Clone, PartialEq)]
pub struct NcutResult {
    /// One side of the cut for every input point (which side is the object is decided by
    /// [`crate::choose_foreground`]).
    pub labels: Vec<bool>,
    /// The generalised eigenvalue λ of the Fiedler vector (small = well separated).
    pub eigenvalue: f64,
    /// Ncut value of the chosen split.
    pub ncut_value: f64,
    /// Indices of the sampled points the graph was built on, ascending.
    pub sample: Vec<usize>,
}

/// Grouped cosine similarity of paper eq. 3: max over heads of the per-head cosine.
/// `a` and `b` hold `heads` consecutive chunks; an empty head counts as similarity 0.
pub fn grouped_cosine(a: &[f32], b: &[f32], heads: usize) -> f32 {
    if heads == 0 || a.len() != b.len() || a.is_empty() {
        return 0.0;
    }
    let d = a.len() / heads;
    if d == 0 {
        return 0.0;
    }
    (0..heads)
        .map(|h| {
            let (x, y) = (&a[h * d..(h + 1) * d], &b[h * d..(h + 1) * d]);
            let (mut dot, mut nx, mut ny) = (0.0f32, 0.0f32, 0.0f32);
            for (p, q) in x.iter().zip(y) {
                dot += p * q;
                nx += p * p;
                ny += q * q;
            }
            let den = (nx * ny).sqrt();
            if den > 0.0 { dot / den } else { 0.0 }
        })
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Bipartitions the point cloud with NCut. `features` holds `heads * head_dim` values per
/// point. Fewer than 2 points give all-false labels and eigenvalue 1.
///
/// # Panics
/// If `features.len() != xyz.len() * heads * head_dim`.
pub fn ncut(
    xyz: &[Vector3<f64>],
    features: &[f32],
    heads: usize,
    head_dim: usize,
    params: &NcutParams,
    seed: u64,
) -> NcutResult {
    let n = xyz.len();
    let dim = heads * head_dim;
    assert_eq!(
        features.len(),
        n * dim,
        "features must be heads * head_dim per point"
    );
    let mut rng = StdRng::seed_from_u64(seed);
    let mut sample: Vec<usize> = if n <= params.max_points.max(2) {
        (0..n).collect()
    } else {
        rand::seq::index::sample(&mut rng, n, params.max_points.max(2)).into_vec()
    };
    sample.sort_unstable();
    let m = sample.len();
    if m < 2 {
        return NcutResult {
            labels: vec![false; n],
            eigenvalue: 1.0,
            ncut_value: f64::INFINITY,
            sample,
        };
    }
    let pts: Vec<Vector3<f64>> = sample.iter().map(|&i| xyz[i]).collect();
    let feats: Vec<&[f32]> = sample
        .iter()
        .map(|&i| &features[i * dim..(i + 1) * dim])
        .collect();
    let w = affinity(&pts, &feats, heads, params);
    let degree: Vec<f64> = w.par_chunks(m).map(|r| r.iter().sum()).collect();
    let (theta, v) = second_eigenvector(&w, &degree, params.lanczos_steps.max(4), &mut rng);
    let y: Vec<f64> = v
        .iter()
        .zip(&degree)
        .map(|(vi, di)| vi / di.sqrt())
        .collect();
    let (side, ncut_value) = best_split(&w, &degree, &y, params.min_side_fraction);
    let index = PointIndex::new(&pts);
    let labels = xyz.par_iter().map(|p| side[index.nearest(p).0]).collect();
    NcutResult {
        labels,
        eigenvalue: 1.0 - theta,
        ncut_value,
        sample,
    }
}

/// Dense row-major affinity matrix of the sample.
fn affinity(pts: &[Vector3<f64>], feats: &[&[f32]], heads: usize, params: &NcutParams) -> Vec<f64> {
    let m = pts.len();
    let centroid = pts.iter().sum::<Vector3<f64>>() / m as f64;
    let mut dist: Vec<f64> = pts.iter().map(|p| (p - centroid).norm()).collect();
    dist.sort_by(f64::total_cmp);
    let sigma = params.spatial_sigma_factor * dist[m / 2];
    let inv_s2 = if sigma > 0.0 {
        1.0 / (sigma * sigma)
    } else {
        0.0
    };
    let mut w = vec![0.0f64; m * m];
    w.par_chunks_mut(m).enumerate().for_each(|(i, row)| {
        for (j, out) in row.iter_mut().enumerate() {
            let s = f64::from(grouped_cosine(feats[i], feats[j], heads));
            let e = params.feature_weight * (1.0 - s) + (pts[i] - pts[j]).norm_squared() * inv_s2;
            *out = (-e).exp().max(params.min_affinity);
        }
    });
    w
}

/// `(θ, v)`: the second-largest eigenpair of `M = D^-½ W D^-½` (unit `v`), by restarted
/// Lanczos with full reorthogonalisation against the trivial eigenvector `D^½ 1`.
/// The second-largest eigenpair of `D^-½ W D^-½` by faer's thick-restart Lanczos
/// (Krylov–Schur). The operator is shifted by the identity so that its spectrum lies in
/// [0, 2] and "largest magnitude" means "largest"; of the two leading eigenvectors the one
/// least aligned with the trivial `D^½ 1` is returned, with its unshifted eigenvalue.
fn second_eigenvector(
    w: &[f64],
    degree: &[f64],
    steps: usize,
    rng: &mut StdRng,
) -> (f64, Vec<f64>) {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::matrix_free::eigen::{
        PartialEigenParams, partial_self_adjoint_eigen, partial_self_adjoint_eigen_scratch,
    };
    use faer::{Col, Mat, Par};

    let m = degree.len();
    let inv_sqrt: Vec<f64> = degree.iter().map(|d| 1.0 / d.sqrt()).collect();
    let mut trivial: Vec<f64> = degree.iter().map(|d| d.sqrt()).collect();
    normalize(&mut trivial);
    if m < 3 {
        let mut v: Vec<f64> = (0..m).map(|i| if i == 0 { 1.0 } else { -1.0 }).collect();
        orthogonalize(&mut v, std::slice::from_ref(&trivial));
        normalize(&mut v);
        return (0.0, v);
    }
    let shifted = Mat::<f64>::from_fn(m, m, |i, j| {
        let a = inv_sqrt[i] * w[i * m + j] * inv_sqrt[j];
        if i == j { a + 1.0 } else { a }
    });
    let mut start = Col::<f64>::from_fn(m, |_| rng.random::<f64>() - 0.5);
    let norm = start.norm_l2();
    start /= norm;
    let wanted = 2usize;
    let params = PartialEigenParams {
        min_dim: steps.clamp(8, m) / 2,
        max_dim: steps.clamp(8, m),
        max_restarts: 200,
        ..Default::default()
    };
    let par = Par::rayon(0);
    let op = shifted.as_ref();
    let mut mem = MemBuffer::new(partial_self_adjoint_eigen_scratch(&op, wanted, par, params));
    let mut vectors = Mat::<f64>::zeros(m, wanted);
    let mut values = vec![0.0f64; wanted];
    let info = partial_self_adjoint_eigen(
        vectors.as_mut(),
        &mut values,
        &op,
        start.as_ref(),
        1e-10,
        par,
        MemStack::new(&mut mem),
        params,
    );
    let found = info.n_converged_eigen.clamp(1, wanted);
    let (best, _) = (0..found)
        .map(|k| {
            let c: f64 = (0..m).map(|i| vectors[(i, k)] * trivial[i]).sum();
            (k, c.abs())
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, 0.0));
    let mut v: Vec<f64> = (0..m).map(|i| vectors[(i, best)]).collect();
    orthogonalize(&mut v, std::slice::from_ref(&trivial));
    normalize(&mut v);
    (values[best] - 1.0, v)
}

fn best_split(w: &[f64], degree: &[f64], y: &[f64], min_fraction: f64) -> (Vec<bool>, f64) {
    let m = y.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| y[b].total_cmp(&y[a]));
    let total: f64 = degree.iter().sum();
    let min_side = ((m as f64 * min_fraction).ceil() as usize).clamp(1, m / 2);
    let mut in_a = vec![false; m];
    let (mut cut, mut assoc_a) = (0.0, 0.0);
    let mut best = (f64::INFINITY, m / 2);
    for (count, &k) in order.iter().enumerate().take(m - 1) {
        // Move k from B to A: edges k–A stop being cut, edges k–B start.
        let row = &w[k * m..(k + 1) * m];
        let (mut to_a, mut to_b) = (0.0, 0.0);
        for (j, &wj) in row.iter().enumerate() {
            if j == k {
                continue;
            }
            if in_a[j] { to_a += wj } else { to_b += wj }
        }
        cut += to_b - to_a;
        in_a[k] = true;
        assoc_a += degree[k];
        let size = count + 1;
        if size >= min_side && m - size >= min_side {
            let value = cut / assoc_a + cut / (total - assoc_a);
            if value < best.0 {
                best = (value, size);
            }
        }
    }
    let mut side = vec![false; m];
    for &k in &order[..best.1] {
        side[k] = true;
    }
    (side, best.0)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn normalize(v: &mut [f64]) -> f64 {
    let n = dot(v, v).sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    n
}

fn orthogonalize(v: &mut [f64], basis: &[Vec<f64>]) {
    for b in basis {
        let c = dot(v, b);
        v.iter_mut().zip(b).for_each(|(x, y)| *x -= c * y);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scene::{Scene, iou};
    use nalgebra::{DMatrix, SymmetricEigen};

    #[test]
    fn grouped_cosine_takes_the_best_head() {
        let a = [1.0, 0.0, 0.0, 1.0];
        let b = [0.0, 1.0, 0.0, 1.0];
        assert!((grouped_cosine(&a, &b, 2) - 1.0).abs() < 1e-6);
        assert!(grouped_cosine(&a, &b, 1).abs() - 0.5 < 1e-6);
        assert_eq!(grouped_cosine(&[], &[], 2), 0.0);
    }

    #[test]
    fn lanczos_matches_a_dense_solver() {
        let s = Scene::new(300, 3);
        let params = NcutParams::default();
        let feats: Vec<&[f32]> = (0..s.xyz.len()).map(|i| s.feature(i)).collect();
        let w = affinity(&s.xyz, &feats, s.heads, &params);
        let m = s.xyz.len();
        let degree: Vec<f64> = w.chunks(m).map(|r| r.iter().sum()).collect();
        let mut rng = StdRng::seed_from_u64(1);
        let (theta, v) = second_eigenvector(&w, &degree, 80, &mut rng);
        let dense = DMatrix::from_fn(m, m, |i, j| w[i * m + j] / (degree[i] * degree[j]).sqrt());
        let mut ev: Vec<f64> = SymmetricEigen::new(dense.clone())
            .eigenvalues
            .iter()
            .copied()
            .collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        assert!((ev[0] - 1.0).abs() < 1e-8);
        assert!((theta - ev[1]).abs() < 1e-6, "{theta} vs {}", ev[1]);
        let mv = &dense * nalgebra::DVector::from_vec(v.clone());
        let res: f64 = mv
            .iter()
            .zip(&v)
            .map(|(a, b)| (a - theta * b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(res < 1e-4, "residual {res}");
    }

    #[test]
    fn separates_the_object_from_the_ground() {
        let s = Scene::new(3000, 11);
        let r = ncut(
            &s.xyz,
            &s.features,
            s.heads,
            s.head_dim,
            &NcutParams::default(),
            5,
        );
        assert_eq!(r.labels.len(), s.xyz.len());
        assert!(
            r.eigenvalue >= -1e-9 && r.eigenvalue < 0.5,
            "λ = {}",
            r.eigenvalue
        );
        // Either side may be the object here; choosing is tested with choose_foreground.
        let score = iou(&r.labels, &s.is_object).max(iou(
            &r.labels.iter().map(|l| !l).collect::<Vec<_>>(),
            &s.is_object,
        ));
        assert!(score > 0.9, "iou {score}");
    }

    #[test]
    fn subsamples_and_propagates() {
        let s = Scene::new(1500, 12);
        let params = NcutParams {
            max_points: 400,
            ..NcutParams::default()
        };
        let r = ncut(&s.xyz, &s.features, s.heads, s.head_dim, &params, 9);
        assert_eq!(r.sample.len(), 400);
        assert!(r.sample.windows(2).all(|p| p[0] < p[1]));
        let score = iou(&r.labels, &s.is_object).max(iou(
            &r.labels.iter().map(|l| !l).collect::<Vec<_>>(),
            &s.is_object,
        ));
        assert!(score > 0.9, "iou {score}");
        let tiny = ncut(
            &s.xyz[..1],
            &s.features[..s.heads * s.head_dim],
            s.heads,
            s.head_dim,
            &params,
            0,
        );
        assert_eq!(tiny.labels, vec![false]);
    }
}

//! Marching cubes on a regular scalar grid, and mesh connected components.
//!
//! The cube cases are not read from the classic 256-entry table but traced: on each cube
//! face the crossing points are joined by segments (ambiguous faces split by the face's mean
//! value, which depends on that face alone, so neighbouring cubes agree), the segments
//! chained into loops, and each loop fanned into triangles. The surface is closed wherever
//! it does not leave the grid, and triangles wind counter-clockwise seen from the side of
//! larger values (outward for a signed distance that is negative inside).

use std::collections::HashMap;

use nalgebra::Vector3;

use crate::mesh::TriMesh;

/// Cube corners are numbered `x + 2 y + 4 z` by their offsets. Faces list corners
/// counter-clockwise seen from outside the cube.
const CUBE_FACES: [[usize; 4]; 6] = [
    [0, 4, 6, 2],
    [1, 3, 7, 5],
    [0, 1, 5, 4],
    [3, 2, 6, 7],
    [0, 2, 3, 1],
    [4, 5, 7, 6],
];

/// Local edge key from two corner numbers differing in one bit: (low corner, axis).
fn edge_of(a: usize, b: usize) -> (usize, usize) {
    let low = a.min(b);
    let axis = (a ^ b).trailing_zeros() as usize;
    (low, axis)
}

/// Triangulates the iso-surface `value = iso` of a grid (`values[i + nx * (j + ny * k)]` at
/// `origin + (i, j, k) ⊙ spacing`). Values below `iso` are inside; triangle normals point
/// toward increasing value. Vertices on shared cube edges are welded. NaN counts as outside.
///
/// # Panics
/// If `values.len()` is not `nx * ny * nz`.
pub fn marching_cubes(
    values: &[f32],
    dims: [usize; 3],
    origin: Vector3<f64>,
    spacing: Vector3<f64>,
    iso: f32,
) -> TriMesh {
    let [nx, ny, nz] = dims;
    assert_eq!(
        values.len(),
        nx * ny * nz,
        "grid has the wrong number of values"
    );
    let mut mesh = TriMesh::default();
    if nx < 2 || ny < 2 || nz < 2 {
        return mesh;
    }
    let at = |i: usize, j: usize, k: usize| values[i + nx * (j + ny * k)];
    let inside = |v: f32| v < iso;
    // A negative spacing mirrors the grid; flip windings to stay outward.
    let mirrored = (spacing.x * spacing.y * spacing.z) < 0.0;
    let mut cache: HashMap<usize, u32> = HashMap::new();
    let mut corner_vals = [0f32; 8];
    let mut next_of = [usize::MAX; 12 * 8];
    let mut loop_edges: Vec<(usize, usize)> = Vec::with_capacity(12);
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let mut mask = 0u8;
                for (c, v) in corner_vals.iter_mut().enumerate() {
                    *v = at(i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2));
                    if inside(*v) {
                        mask |= 1 << c;
                    }
                }
                if mask == 0 || mask == 0xff {
                    continue;
                }
                // Directed segments between edge crossings: successor of each crossing.
                // Key of a local edge: low * 3 + axis.
                next_of.fill(usize::MAX);
                for face in &CUBE_FACES {
                    let ins = face.map(|c| mask & (1 << c) != 0);
                    // Crossings walking counter-clockwise: entering (outside → inside) and
                    // leaving (inside → outside) the inside region.
                    let mut enter = Vec::with_capacity(2);
                    let mut leave = Vec::with_capacity(2);
                    for e in 0..4 {
                        let (a, b) = (face[e], face[(e + 1) % 4]);
                        if ins[e] != ins[(e + 1) % 4] {
                            let (low, axis) = edge_of(a, b);
                            let key = low * 3 + axis;
                            if ins[(e + 1) % 4] {
                                enter.push((e, key));
                            } else {
                                leave.push((e, key));
                            }
                        }
                    }
                    match enter.len() {
                        1 => next_of[enter[0].1] = leave[0].1,
                        2 => {
                            // Alternating corners: either the inside corners are separate
                            // (pair each entry with the next exit) or joined.
                            let mean = face.iter().map(|&c| corner_vals[c]).sum::<f32>() / 4.0;
                            let joined = inside(mean);
                            for &(e, key) in &enter {
                                // Exits ordered counter-clockwise after this entry.
                                let mut after: Vec<(usize, usize)> =
                                    leave.iter().map(|&(l, lk)| ((l + 4 - e) % 4, lk)).collect();
                                after.sort_unstable();
                                next_of[key] = if joined { after[1].1 } else { after[0].1 };
                            }
                        }
                        _ => {}
                    }
                }
                // Chain the segments into loops and fan them.
                for start in 0..next_of.len() {
                    if next_of[start] == usize::MAX {
                        continue;
                    }
                    loop_edges.clear();
                    let mut cur = start;
                    while next_of[cur] != usize::MAX {
                        loop_edges.push((cur / 3, cur % 3));
                        let nxt = next_of[cur];
                        next_of[cur] = usize::MAX;
                        cur = nxt;
                    }
                    let ids: Vec<u32> = loop_edges
                        .iter()
                        .map(|&(low, axis)| {
                            let (ci, cj, ck) =
                                (i + (low & 1), j + ((low >> 1) & 1), k + (low >> 2));
                            let key = (ci + nx * (cj + ny * ck)) * 3 + axis;
                            *cache.entry(key).or_insert_with(|| {
                                let hi = low | (1 << axis);
                                let (va, vb) = (corner_vals[low], corner_vals[hi]);
                                let t = if vb != va {
                                    f64::from((iso - va) / (vb - va)).clamp(0.0, 1.0)
                                } else {
                                    0.5
                                };
                                let mut p = Vector3::new(ci as f64, cj as f64, ck as f64);
                                p[axis] += t;
                                mesh.vertices.push(origin + p.component_mul(&spacing));
                                (mesh.vertices.len() - 1) as u32
                            })
                        })
                        .collect();
                    fan_loop(&ids, &loop_edges, mirrored, &mut mesh);
                }
            }
        }
    }
    mesh
}

/// Whether two cube edges (low corner, axis) lie on one cube face.
fn share_face(a: (usize, usize), b: (usize, usize)) -> bool {
    let corners = [a.0, a.0 | (1 << a.1), b.0, b.0 | (1 << b.1)];
    (0..3).any(|bit| {
        let v = corners[0] >> bit & 1;
        corners.iter().all(|c| c >> bit & 1 == v)
    })
}

/// Triangulates one loop of crossing vertices. A fan whose diagonals would lie on a cube
/// face (possible next to ambiguous faces) could clash with the neighbouring cube, so the
/// pivot is chosen to avoid that, and a loop with no such pivot is fanned around an added
/// centre vertex.
fn fan_loop(ids: &[u32], edges: &[(usize, usize)], mirrored: bool, mesh: &mut TriMesh) {
    let n = ids.len();
    if n < 3 {
        return;
    }
    let push = |mesh: &mut TriMesh, a: u32, b: u32, c: u32| {
        mesh.faces
            .push(if mirrored { [a, c, b] } else { [a, b, c] });
    };
    let pivot = (0..n).find(|&p| (2..n - 1).all(|off| !share_face(edges[p], edges[(p + off) % n])));
    match pivot {
        Some(p) => {
            for w in 1..n - 1 {
                push(mesh, ids[p], ids[(p + w) % n], ids[(p + w + 1) % n]);
            }
        }
        None => {
            let centre = ids
                .iter()
                .map(|&i| mesh.vertices[i as usize])
                .sum::<Vector3<f64>>()
                / n as f64;
            mesh.vertices.push(centre);
            let c = (mesh.vertices.len() - 1) as u32;
            for w in 0..n {
                push(mesh, c, ids[w], ids[(w + 1) % n]);
            }
        }
    }
}

/// The connected component (faces joined through shared vertices) with the most faces,
/// re-indexed, with its vertex colours and normals; unused vertices are dropped. Ties go to the
/// component whose first face comes first.
pub fn largest_component(mesh: &TriMesh) -> TriMesh {
    let components = face_components(mesh);
    let Some(best) = components
        .iter()
        .max_by(|a, b| a.len().cmp(&b.len()).then(b[0].cmp(&a[0])))
    else {
        return TriMesh {
            colors: mesh.colors.as_ref().map(|_| Vec::new()),
            normals: mesh.normals.as_ref().map(|_| Vec::new()),
            ..TriMesh::default()
        };
    };
    submesh(mesh, best)
}

/// Face indices of every connected component (through shared vertices), each ascending,
/// components in order of their first face.
pub fn face_components(mesh: &TriMesh) -> Vec<Vec<usize>> {
    let n = mesh.vertices.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut i: u32) -> u32 {
        while parent[i as usize] != i {
            parent[i as usize] = parent[parent[i as usize] as usize];
            i = parent[i as usize];
        }
        i
    }
    for f in &mesh.faces {
        let r0 = find(&mut parent, f[0]);
        for &v in &f[1..] {
            let r = find(&mut parent, v);
            let r0 = find(&mut parent, r0);
            if r != r0 {
                parent[r.max(r0) as usize] = r.min(r0);
            }
        }
    }
    let mut slot: HashMap<u32, usize> = HashMap::new();
    let mut out: Vec<Vec<usize>> = Vec::new();
    for (fi, f) in mesh.faces.iter().enumerate() {
        let r = find(&mut parent, f[0]);
        let s = *slot.entry(r).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[s].push(fi);
    }
    out
}

/// The mesh made of the given faces, re-indexed (vertices in order of first use), with
/// their colours and normals.
pub fn submesh(mesh: &TriMesh, faces: &[usize]) -> TriMesh {
    let mut map = vec![u32::MAX; mesh.vertices.len()];
    let mut out = TriMesh {
        colors: mesh.colors.as_ref().map(|_| Vec::new()),
        normals: mesh.normals.as_ref().map(|_| Vec::new()),
        ..TriMesh::default()
    };
    for &fi in faces {
        let f = mesh.faces[fi];
        let g = f.map(|v| {
            if map[v as usize] == u32::MAX {
                map[v as usize] = out.vertices.len() as u32;
                out.vertices.push(mesh.vertices[v as usize]);
                if let (Some(src), Some(dst)) = (&mesh.colors, &mut out.colors) {
                    dst.push(src.get(v as usize).copied().unwrap_or([0, 0, 0]));
                }
                if let (Some(src), Some(dst)) = (&mesh.normals, &mut out.normals) {
                    dst.push(src.get(v as usize).copied().unwrap_or_else(Vector3::zeros));
                }
            }
            map[v as usize]
        });
        out.faces.push(g);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sdf_grid(n: usize, spheres: &[(Vector3<f64>, f64)]) -> Vec<f32> {
        let mut v = Vec::with_capacity(n * n * n);
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let p = Vector3::new(i as f64, j as f64, k as f64);
                    let d = spheres
                        .iter()
                        .map(|(c, r)| (p - c).norm() - r)
                        .fold(f64::INFINITY, f64::min);
                    v.push(d as f32);
                }
            }
        }
        v
    }

    fn signed_volume(m: &TriMesh) -> f64 {
        (0..m.faces.len())
            .map(|i| {
                let [a, b, c] = m.triangle(i);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    fn assert_closed_and_oriented(m: &TriMesh) {
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for f in &m.faces {
            for e in 0..3 {
                *directed.entry((f[e], f[(e + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &count) in &directed {
            assert_eq!(count, 1, "directed edge {a}->{b} used {count} times");
            assert_eq!(
                directed.get(&(b, a)),
                Some(&1),
                "edge {a}-{b} is on the boundary"
            );
        }
    }

    #[test]
    fn sphere_is_closed_outward_and_accurate() {
        let n = 32;
        let r = 11.0;
        let c = Vector3::repeat(15.5);
        let origin = Vector3::new(-1.0, 2.0, 0.5);
        let spacing = 0.1;
        let values: Vec<f32> = sdf_grid(n, &[(c, r)]);
        let m = marching_cubes(&values, [n, n, n], origin, Vector3::repeat(spacing), 0.0);
        assert!(!m.faces.is_empty());
        assert_closed_and_oriented(&m);
        let rr = r * spacing;
        let area = m.area();
        let expected = 4.0 * std::f64::consts::PI * rr * rr;
        assert!(
            (area / expected - 1.0).abs() < 0.02,
            "area {area} vs {expected}"
        );
        let centre = origin + c * spacing;
        for v in &m.vertices {
            assert!(((v - centre).norm() - rr).abs() < 0.5 * spacing);
        }
        let shifted = TriMesh {
            vertices: m.vertices.iter().map(|v| v - centre).collect(),
            ..m.clone()
        };
        let vol = signed_volume(&shifted);
        assert!(vol > 0.0, "normals point inward");
        assert!((vol / (4.0 / 3.0 * std::f64::consts::PI * rr.powi(3)) - 1.0).abs() < 0.03);
        assert_eq!(face_components(&m).len(), 1);
    }

    #[test]
    fn saddles_stay_closed() {
        // Random fields exercise every case, ambiguous faces included.
        use rand::{Rng, SeedableRng, rngs::StdRng};
        let mut rng = StdRng::seed_from_u64(3);
        let n = 12;
        let mut values: Vec<f32> = (0..n * n * n)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        // Positive border so that every surface is closed inside the grid.
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    if [i, j, k].iter().any(|&x| x == 0 || x == n - 1) {
                        values[i + n * (j + n * k)] = 1.0;
                    }
                }
            }
        }
        let m = marching_cubes(
            &values,
            [n, n, n],
            Vector3::zeros(),
            Vector3::repeat(1.0),
            0.0,
        );
        assert!(m.faces.len() > 100);
        assert_closed_and_oriented(&m);
    }

    #[test]
    fn largest_component_keeps_the_bigger_sphere() {
        let n = 40;
        let values = sdf_grid(
            n,
            &[
                (Vector3::new(12.0, 12.0, 12.0), 8.0),
                (Vector3::new(30.0, 30.0, 30.0), 5.0),
            ],
        );
        let mut m = marching_cubes(
            &values,
            [n, n, n],
            Vector3::zeros(),
            Vector3::repeat(1.0),
            0.0,
        );
        m.colors = Some(
            m.vertices
                .iter()
                .map(|v| if v.x < 22.0 { [255, 0, 0] } else { [0, 0, 255] })
                .collect(),
        );
        assert_eq!(face_components(&m).len(), 2);
        let big = largest_component(&m);
        assert_closed_and_oriented(&big);
        assert!(
            big.vertices
                .iter()
                .all(|v| (v - Vector3::repeat(12.0)).norm() < 8.6)
        );
        assert!(
            big.colors
                .as_ref()
                .unwrap()
                .iter()
                .all(|c| *c == [255, 0, 0])
        );
        assert_eq!(big.colors.as_ref().unwrap().len(), big.vertices.len());
        assert!(largest_component(&TriMesh::default()).faces.is_empty());
    }
}

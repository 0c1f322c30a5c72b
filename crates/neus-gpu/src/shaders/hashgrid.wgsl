// Multiresolution hash encoding: one invocation per (point, level). The features per level,
// the gradient's element type and its atomic add are filled in when the pipeline is built.

struct Params {
    points: u32,
    levels: u32,
    width: u32,
    smoothstep: u32,
}

struct Level {
    resolution: u32,
    offset: u32,
    size: u32,
    dense: u32,
}

struct Corner {
    row: u32,
    weight: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<storage, read> positions: array<f32>;

const FEATURES: u32 = FEATURES_PER_LEVELu;

// Clamped to the unit cube; a coordinate that is not finite reads as 0.
fn unit(p: f32) -> f32 {
    if ((bitcast<u32>(p) & 0x7f800000u) == 0x7f800000u) {
        return 0.0;
    }
    return clamp(p, 0.0, 1.0);
}

fn point_of(point: u32) -> vec3<f32> {
    return vec3<f32>(
        unit(positions[3u * point]),
        unit(positions[3u * point + 1u]),
        unit(positions[3u * point + 2u]),
    );
}

fn corner_row(level: Level, c: vec3<u32>) -> u32 {
    if (level.dense != 0u) {
        let r = level.resolution + 1u;
        return level.offset + c.x + r * (c.y + r * c.z);
    }
    let h = c.x ^ (c.y * 2654435761u) ^ (c.z * 805459861u);
    return level.offset + (h & (level.size - 1u));
}

// The k-th of the 8 corners of the cell around p.
fn corner(level: Level, p: vec3<f32>, k: u32) -> Corner {
    let r = f32(level.resolution);
    var c = vec3<u32>(0u);
    var weight = 1.0;
    for (var a = 0u; a < 3u; a++) {
        let x = p[a] * r;
        let cell = min(u32(x), level.resolution - 1u);
        var t = x - f32(cell);
        if (params.smoothstep != 0u) {
            t = t * t * (3.0 - 2.0 * t);
        }
        let bit = (k >> a) & 1u;
        c[a] = cell + bit;
        if (bit == 1u) {
            weight *= t;
        } else {
            weight *= 1.0 - t;
        }
    }
    return Corner(corner_row(level, c), weight);
}

#ifdef FORWARD
@group(0) @binding(3) var<storage, read> table: array<f32>;
@group(0) @binding(4) var<storage, read_write> encoded: array<f32>;

@compute @workgroup_size(64)
fn encode(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.points * params.levels) {
        return;
    }
    let point = i / params.levels;
    let l = i % params.levels;
    let level = levels[l];
    let p = point_of(point);
    var sum: array<f32, FEATURES>;
    for (var k = 0u; k < 8u; k++) {
        let c = corner(level, p, k);
        for (var f = 0u; f < FEATURES; f++) {
            sum[f] += c.weight * table[c.row * FEATURES + f];
        }
    }
    let out = point * params.width + l * FEATURES;
    for (var f = 0u; f < FEATURES; f++) {
        encoded[out + f] = sum[f];
    }
}
#endif

#ifdef BACKWARD
@group(0) @binding(3) var<storage, read> grad_encoded: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_table: array<GRADIENT_ELEMENT>;

ADD_GRADIENT

@compute @workgroup_size(64)
fn scatter(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.points * params.levels) {
        return;
    }
    let point = i / params.levels;
    let l = i % params.levels;
    let column = point * params.width + l * FEATURES;
    var g: array<f32, FEATURES>;
    var touched = false;
    for (var f = 0u; f < FEATURES; f++) {
        g[f] = grad_encoded[column + f];
        touched = touched || g[f] != 0.0;
    }
    if (!touched) {
        return;
    }
    let level = levels[l];
    let p = point_of(point);
    for (var k = 0u; k < 8u; k++) {
        let c = corner(level, p, k);
        for (var f = 0u; f < FEATURES; f++) {
            add_gradient(c.row * FEATURES + f, c.weight * g[f]);
        }
    }
}
#endif

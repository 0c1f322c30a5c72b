#ifdef FIT
// The initial fit's loss at `points` centres, as autorecon_neus::train::Trainer fits the SDF to
// a target surface: mean |sdf - wanted| at the centres plus `eikonal_weight` times the mean
// (|grad sdf| - 1)^2, the gradient by central differences of step `step_h` from the rows after
// the centres (six blocks of `points`: +x, -x, +y, -y, +z, -z). Writes each row's SDF gradient
// into column 0 of `grad_rows` and each centre's two terms into `terms` (fit, then eikonal).

struct Params {
    points: u32,
    stride: u32,
    step_h: f32,
    eikonal_weight: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> rows: array<f32>;
@group(0) @binding(2) var<storage, read> wanted: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_rows: array<f32>;
@group(0) @binding(4) var<storage, read_write> terms: array<f32>;

fn sdf_at(row: u32) -> f32 {
    return rows[row * params.stride];
}

@compute @workgroup_size(64)
fn fit_loss(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    let n = params.points;
    if (i >= n) {
        return;
    }
    let inv_n = 1.0 / f32(n);
    let d = sdf_at(i) - wanted[i];
    grad_rows[i * params.stride] = select(-inv_n, inv_n, d >= 0.0);
    var g = vec3<f32>(0.0);
    for (var a = 0u; a < 3u; a++) {
        let plus = sdf_at(n + 2u * a * n + i);
        let minus = sdf_at(n + (2u * a + 1u) * n + i);
        g[a] = (plus - minus) / (2.0 * params.step_h);
    }
    let norm = sqrt(dot(g, g) + 1e-10);
    let e = norm - 1.0;
    terms[i] = abs(d);
    terms[n + i] = e * e;
    let coefficient = params.eikonal_weight * 2.0 * e / norm * inv_n / (2.0 * params.step_h);
    for (var a = 0u; a < 3u; a++) {
        grad_rows[(n + 2u * a * n + i) * params.stride] = coefficient * g[a];
        grad_rows[(n + (2u * a + 1u) * n + i) * params.stride] = -coefficient * g[a];
    }
}
#endif
#ifdef BLOCK_SUMS
// The sum of each of `blocks` consecutive blocks of `len` values, one workgroup per block.

struct Params {
    len: u32,
    blocks: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> values: array<f32>;
@group(0) @binding(2) var<storage, read_write> sums: array<f32>;

var<workgroup> partial: array<f32, 64>;

@compute @workgroup_size(64)
fn block_sums(@builtin(local_invocation_id) local: vec3<u32>, @builtin(workgroup_id) group: vec3<u32>) {
    let block = group.x;
    var total = 0.0;
    if (block < params.blocks) {
        for (var i = local.x; i < params.len; i += 64u) {
            total += values[block * params.len + i];
        }
    }
    partial[local.x] = total;
    workgroupBarrier();
    for (var width = 32u; width > 0u; width /= 2u) {
        if (local.x < width) {
            partial[local.x] += partial[local.x + width];
        }
        workgroupBarrier();
    }
    if (local.x == 0u && block < params.blocks) {
        sums[block] = partial[0];
    }
}
#endif
#ifdef REGULARISERS
// The trainer's SDF regularisers over rows of one batch: the eikonal term at `eikonal_points`
// centres from the first six blocks of them (+x, -x, +y, -y, +z, -z, step `step_h`), then
// L_fg at `foreground_points` rows (|sdf| beyond its threshold) and L_g at `ground_points`
// rows (|sdf| short of its threshold). Writes each row's SDF gradient into column 0 of
// `grad_rows` and each point's term into three blocks of `block` values of `terms`.

struct Params {
    eikonal_points: u32,
    foreground_points: u32,
    ground_points: u32,
    stride: u32,
    step_h: f32,
    eikonal_weight: f32,
    prior_weight: f32,
    block: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> rows: array<f32>;
@group(0) @binding(2) var<storage, read> thresholds: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_rows: array<f32>;
@group(0) @binding(4) var<storage, read_write> terms: array<f32>;

fn sdf_at(row: u32) -> f32 {
    return rows[row * params.stride];
}

// candle's abs passes +1 at 0, its relu nothing at 0.
fn sign_of(x: f32) -> f32 {
    return select(-1.0, 1.0, x >= 0.0);
}

@compute @workgroup_size(64)
fn regularisers(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.block) {
        return;
    }
    let n = params.eikonal_points;
    var eikonal = 0.0;
    if (i < n) {
        var g = vec3<f32>(0.0);
        for (var a = 0u; a < 3u; a++) {
            g[a] = (sdf_at(2u * a * n + i) - sdf_at((2u * a + 1u) * n + i)) / (2.0 * params.step_h);
        }
        let norm = sqrt(dot(g, g) + 1e-10);
        let e = norm - 1.0;
        eikonal = e * e;
        let coefficient =
            params.eikonal_weight * 2.0 * e / norm / f32(n) / (2.0 * params.step_h);
        for (var a = 0u; a < 3u; a++) {
            grad_rows[(2u * a * n + i) * params.stride] = coefficient * g[a];
            grad_rows[((2u * a + 1u) * n + i) * params.stride] = -coefficient * g[a];
        }
    }
    terms[i] = eikonal;
    var foreground = 0.0;
    if (i < params.foreground_points) {
        let row = 6u * n + i;
        let s = sdf_at(row);
        let excess = abs(s) - thresholds[i];
        foreground = max(excess, 0.0);
        grad_rows[row * params.stride] = select(
            0.0,
            params.prior_weight / f32(params.foreground_points) * sign_of(s),
            excess > 0.0,
        );
    }
    terms[params.block + i] = foreground;
    var ground = 0.0;
    if (i < params.ground_points) {
        let row = 6u * n + params.foreground_points + i;
        let s = sdf_at(row);
        let shortfall = thresholds[params.foreground_points + i] - abs(s);
        ground = max(shortfall, 0.0);
        grad_rows[row * params.stride] = select(
            0.0,
            -params.prior_weight / f32(params.ground_points) * sign_of(s),
            shortfall > 0.0,
        );
    }
    terms[2u * params.block + i] = ground;
}
#endif

#ifdef ASSEMBLE
// The SDF network's input per point: its normalised position, then its hash encoding with
// the columns past `active_columns` switched off, as autorecon_neus::field::ForegroundField does.

struct Params {
    points: u32,
    width: u32,
    active_columns: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> positions: array<f32>;
@group(0) @binding(2) var<storage, read> encoded: array<f32>;
@group(0) @binding(3) var<storage, read_write> network_input: array<f32>;

@compute @workgroup_size(64)
fn assemble(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    let columns = 3u + params.width;
    if (i >= params.points * columns) {
        return;
    }
    let row = i / columns;
    let c = i % columns;
    var value = 0.0;
    if (c < 3u) {
        value = positions[3u * row + c];
    } else if (c - 3u < params.active_columns) {
        value = encoded[row * params.width + c - 3u];
    }
    network_input[i] = value;
}
#endif
#ifdef ASSEMBLE_BACKWARD
// The encoding's gradient from the network input's: its columns after the position's, zero
// past `active_columns`.

struct Params {
    points: u32,
    width: u32,
    active_columns: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> grad_input: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad_encoded: array<f32>;

@compute @workgroup_size(64)
fn assemble_backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.points * params.width) {
        return;
    }
    let row = i / params.width;
    let c = i % params.width;
    var value = 0.0;
    if (c < params.active_columns) {
        value = grad_input[row * (3u + params.width) + 3u + c];
    }
    grad_encoded[i] = value;
}
#endif
#ifdef OPACITY
// A ray's foreground opacity from the SDF at its `samples` points, as
// autorecon_neus::SceneModel::foreground_opacity gives it: NeuS's discrete opacity of each
// interval from the sigmoid of the SDF at its ends, accumulated front to back.

struct Params {
    rays: u32,
    samples: u32,
    // Values per row of `sdf`; the SDF is the row's first.
    stride: u32,
    inv_s: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> sdf: array<f32>;
@group(0) @binding(2) var<storage, read_write> opacity: array<f32>;

fn cdf(s: f32) -> f32 {
    return 1.0 / (1.0 + exp(-(s * params.inv_s)));
}

@compute @workgroup_size(64)
fn ray_opacity(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    let first = ray * params.samples;
    var previous = cdf(sdf[first * params.stride]);
    var transmittance = 1.0;
    for (var k = 1u; k < params.samples; k++) {
        let next = cdf(sdf[(first + k) * params.stride]);
        let alpha = clamp((previous - next) / (previous + 1e-5), 0.0, 1.0);
        transmittance = transmittance * (1.0 - alpha);
        previous = next;
    }
    opacity[ray] = 1.0 - transmittance;
}
#endif

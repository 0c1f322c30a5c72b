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

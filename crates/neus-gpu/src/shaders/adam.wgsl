// One Adam step per element, as autorecon_neus::optim: with `sparse`, an element whose
// gradient is exactly zero keeps its value and moments; with `clear`, the gradient is
// zeroed after use.

struct Params {
    len: u32,
    sparse: u32,
    clear: u32,
    pad0: u32,
    rate: f32,
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    eps: f32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> theta: array<f32>;
@group(0) @binding(2) var<storage, read_write> first: array<f32>;
@group(0) @binding(3) var<storage, read_write> second: array<f32>;
@group(0) @binding(4) var<storage, read_write> gradient: array<f32>;

@compute @workgroup_size(64)
fn adam_step(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.len) {
        return;
    }
    let g = gradient[i];
    if (params.sparse != 0u && g == 0.0) {
        return;
    }
    let m = params.b1 * first[i] + (1.0 - params.b1) * g;
    let v = params.b2 * second[i] + (1.0 - params.b2) * g * g;
    first[i] = m;
    second[i] = v;
    let m_hat = m / params.c1;
    let v_hat = v / params.c2;
    theta[i] -= params.rate * m_hat / (sqrt(v_hat) + params.eps);
    if (params.clear != 0u) {
        gradient[i] = 0.0;
    }
}

// A whole MLP in one kernel: one invocation per row, the row's activations in private
// memory. (A workgroup-tiled forward, 32 rows in workgroup memory, measured two to four times
// slower on lavapipe; not yet measured on a GPU.) Layer l maps `inputs` to `outputs` with W (inputs x outputs, row-major) at
// `weight` and b at `bias` in the network's parameters; every layer but the last has a ReLU.

struct Params {
    rows: u32,
    layers: u32,
    inputs: u32,
    outputs: u32,
    hidden_width: u32,
    delta_width: u32,
    pad0: u32,
    pad1: u32,
}

struct Layer {
    inputs: u32,
    outputs: u32,
    weight: u32,
    bias: u32,
    // First column of the layer's output among the hidden activations (hidden layers) and
    // among the deltas (every layer).
    hidden: u32,
    delta: u32,
    pad0: u32,
    pad1: u32,
}

const WIDTH: u32 = 64u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> layers: array<Layer>;
@group(0) @binding(2) var<storage, read> weights: array<f32>;

#ifdef FORWARD
@group(0) @binding(3) var<storage, read> input: array<f32>;
@group(0) @binding(4) var<storage, read_write> output: array<f32>;
@group(0) @binding(5) var<storage, read_write> hidden: array<f32>;

@compute @workgroup_size(64)
fn forward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = invocation(id, groups);
    if (row >= params.rows) {
        return;
    }
    var a: array<f32, WIDTH>;
    var h: array<f32, WIDTH>;
    for (var i = 0u; i < params.inputs; i++) {
        a[i] = input[row * params.inputs + i];
    }
    for (var l = 0u; l < params.layers; l++) {
        let layer = layers[l];
        let last = l + 1u == params.layers;
        for (var j = 0u; j < layer.outputs; j++) {
            var s = 0.0;
            for (var i = 0u; i < layer.inputs; i++) {
                s += a[i] * weights[layer.weight + i * layer.outputs + j];
            }
            s += weights[layer.bias + j];
            if (!last) {
                s = max(s, 0.0);
                hidden[row * params.hidden_width + layer.hidden + j] = s;
            } else {
                output[row * params.outputs + j] = s;
            }
            h[j] = s;
        }
        for (var j = 0u; j < layer.outputs; j++) {
            a[j] = h[j];
        }
    }
}
#endif

#ifdef BACKWARD
@group(0) @binding(3) var<storage, read> hidden: array<f32>;
@group(0) @binding(4) var<storage, read> grad_output: array<f32>;
@group(0) @binding(5) var<storage, read_write> deltas: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad_input: array<f32>;

// Per row: the gradient of each layer's pre-activation (its delta) and of the input.
@compute @workgroup_size(64)
fn backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = invocation(id, groups);
    if (row >= params.rows) {
        return;
    }
    var d: array<f32, WIDTH>;
    var g: array<f32, WIDTH>;
    for (var j = 0u; j < params.outputs; j++) {
        d[j] = grad_output[row * params.outputs + j];
    }
    for (var back = 0u; back < params.layers; back++) {
        let l = params.layers - 1u - back;
        let layer = layers[l];
        for (var j = 0u; j < layer.outputs; j++) {
            deltas[row * params.delta_width + layer.delta + j] = d[j];
        }
        for (var i = 0u; i < layer.inputs; i++) {
            var s = 0.0;
            for (var j = 0u; j < layer.outputs; j++) {
                s += weights[layer.weight + i * layer.outputs + j] * d[j];
            }
            g[i] = s;
        }
        if (l == 0u) {
            for (var i = 0u; i < layer.inputs; i++) {
                grad_input[row * params.inputs + i] = g[i];
            }
        } else {
            let below = layers[l - 1u];
            for (var i = 0u; i < layer.inputs; i++) {
                let on = hidden[row * params.hidden_width + below.hidden + i] > 0.0;
                d[i] = select(0.0, g[i], on);
            }
        }
    }
}
#endif


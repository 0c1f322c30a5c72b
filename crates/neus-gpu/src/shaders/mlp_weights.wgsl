// The gradient of one layer's parameters (W, then b) from its input and its deltas: WEIGHTS
// sums a chunk of rows per invocation into `partial[chunk][element]`, REDUCE adds the
// chunks into the network's gradient at `offset`.

struct Params {
    rows: u32,
    inputs: u32,
    outputs: u32,
    chunk_rows: u32,
    chunks: u32,
    source_width: u32,
    source_column: u32,
    delta_width: u32,
    delta_column: u32,
    offset: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;

#ifdef WEIGHTS
@group(0) @binding(1) var<storage, read> source: array<f32>;
@group(0) @binding(2) var<storage, read> deltas: array<f32>;
@group(0) @binding(3) var<storage, read_write> partial: array<f32>;

@compute @workgroup_size(64)
fn weights(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let index = invocation(id, groups);
    let matrix = params.inputs * params.outputs;
    let elements = matrix + params.outputs;
    if (index >= elements * params.chunks) {
        return;
    }
    let chunk = index / elements;
    let e = index % elements;
    let start = chunk * params.chunk_rows;
    let end = min(start + params.chunk_rows, params.rows);
    var s = 0.0;
    if (e < matrix) {
        let i = e / params.outputs;
        let j = e % params.outputs;
        for (var r = start; r < end; r++) {
            s += source[r * params.source_width + params.source_column + i]
                * deltas[r * params.delta_width + params.delta_column + j];
        }
    } else {
        let j = e - matrix;
        for (var r = start; r < end; r++) {
            s += deltas[r * params.delta_width + params.delta_column + j];
        }
    }
    partial[index] = s;
}
#endif

#ifdef REDUCE
@group(0) @binding(1) var<storage, read> partial: array<f32>;
@group(0) @binding(2) var<storage, read_write> gradient: array<f32>;

@compute @workgroup_size(64)
fn reduce(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let e = invocation(id, groups);
    let elements = params.inputs * params.outputs + params.outputs;
    if (e >= elements) {
        return;
    }
    var s = 0.0;
    for (var c = 0u; c < params.chunks; c++) {
        s += partial[c * elements + e];
    }
    gradient[params.offset + e] += s;
}
#endif

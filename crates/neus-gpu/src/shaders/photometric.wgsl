// The scene's rendering of autorecon_neus::SceneModel on the device, forward and backward:
// NeuS's opacity of each ray's `samples` intervals from the SDF at their `samples + 1` ends,
// the colour networks' input (a geometry or density feature and the ray's direction
// encoding), the colours' sigmoid, a NeRF's opacity from its density (the background, the
// ground), every sample placed in its column of the composite rows, the L1 photometric loss
// with the opacity prior, and the ground keep-out. SDF rows are the SDF network's output
// rows, `stride` values each: the SDF, then the feature.

// What a clamp to [low, high] passes of its output's gradient: all inside, none outside,
// half where its input equals a bound, as candle's does.
fn pass_through(x: f32, low: f32, high: f32) -> f32 {
    if (x == low || x == high) {
        return 0.5;
    }
    return select(0.0, 1.0, x > low && x < high);
}

#ifdef ALPHA
// Alpha goes to the first `samples` of each composite row of `row_samples`.

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    cap: f32,
    row_samples: u32,
    per_ray: u32,
    use_columns: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> sdf_rows: array<f32>;
@group(0) @binding(2) var<storage, read> variance: array<f32>;
@group(0) @binding(3) var<storage, read_write> alpha: array<f32>;
// 1 for the samples in front of a transmittance of MIN_TRANSMITTANCE, whose colour counts;
// 0 behind it, where the CPU model does not evaluate the colour.
@group(0) @binding(4) var<storage, read_write> visible: array<f32>;
// 1 for the rays still open behind their foreground, whose background counts.
@group(0) @binding(5) var<storage, read_write> open: array<f32>;
@group(0) @binding(6) var<storage, read> columns: array<u32>;

// The column of a ray's row that its foreground sample `k` goes to.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + k];
    }
    return k;
}

const MIN_TRANSMITTANCE: f32 = 1e-3;

@compute @workgroup_size(64)
fn neus_alpha(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    let inv_s = clamp(exp(variance[0] * 10.0), 1.0, params.cap);
    let first = ray * (params.samples + 1u);
    var previous = 1.0 / (1.0 + exp(-(sdf_rows[first * params.stride] * inv_s)));
    var transmittance = 1.0;
    for (var k = 0u; k < params.samples; k++) {
        let next = 1.0 / (1.0 + exp(-(sdf_rows[(first + k + 1u) * params.stride] * inv_s)));
        let a = clamp((previous - next) / (previous + 1e-5), 0.0, 1.0);
        alpha[ray * params.row_samples + column(ray, k)] = a;
        visible[ray * params.samples + k] = select(0.0, 1.0, transmittance >= MIN_TRANSMITTANCE);
        if (transmittance >= MIN_TRANSMITTANCE) {
            transmittance = transmittance * (1.0 - a);
        }
        previous = next;
    }
    open[ray] = select(0.0, 1.0, transmittance >= MIN_TRANSMITTANCE);
}
#endif
#ifdef ALPHA_BACKWARD
// From alpha's gradient (the first value of each sample's four in `grad_samples`, rows of
// `row_samples` samples whose first `samples` are the foreground's): the SDF's gradient into
// column 0 of `grad_rows`, and each ray's share of the variance's gradient.

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    cap: f32,
    row_samples: u32,
    per_ray: u32,
    use_columns: u32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> sdf_rows: array<f32>;
@group(0) @binding(2) var<storage, read> variance: array<f32>;
@group(0) @binding(3) var<storage, read> grad_samples: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_rows: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_variance_shares: array<f32>;
@group(0) @binding(6) var<storage, read> columns: array<u32>;

// The column of a ray's row that its foreground sample `k` goes to.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + k];
    }
    return k;
}

@compute @workgroup_size(64)
fn neus_alpha_backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    let raw = exp(variance[0] * 10.0);
    let inv_s = clamp(raw, 1.0, params.cap);
    let first = ray * (params.samples + 1u);
    var s_prev = sdf_rows[first * params.stride];
    var c_prev = 1.0 / (1.0 + exp(-(s_prev * inv_s)));
    // The gradient reaching the SDF at the interval's start from the interval before it.
    var carried = 0.0;
    var grad_inv_s = 0.0;
    for (var k = 0u; k < params.samples; k++) {
        let s_next = sdf_rows[(first + k + 1u) * params.stride];
        let c_next = 1.0 / (1.0 + exp(-(s_next * inv_s)));
        let u = (c_prev - c_next) / (c_prev + 1e-5);
        let g = grad_samples[4u * (ray * params.row_samples + column(ray, k))] * pass_through(u, 0.0, 1.0);
        let d_prev = g * (1e-5 + c_next) / ((c_prev + 1e-5) * (c_prev + 1e-5));
        let d_next = -g / (c_prev + 1e-5);
        let slope_prev = c_prev * (1.0 - c_prev);
        let slope_next = c_next * (1.0 - c_next);
        grad_rows[(first + k) * params.stride] = carried + d_prev * inv_s * slope_prev;
        carried = d_next * inv_s * slope_next;
        grad_inv_s += d_prev * s_prev * slope_prev + d_next * s_next * slope_next;
        s_prev = s_next;
        c_prev = c_next;
    }
    grad_rows[(first + params.samples) * params.stride] = carried;
    grad_variance_shares[ray] = grad_inv_s * pass_through(raw, 1.0, params.cap) * raw * 10.0;
}
#endif
#ifdef COLOUR_INPUT
// Row `k` of ray `ray` reads the feature of row `ray * ends + k` of `sdf_rows`.

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    features: u32,
    ends: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> sdf_rows: array<f32>;
@group(0) @binding(2) var<storage, read> directions: array<f32>;
@group(0) @binding(3) var<storage, read_write> colour_input: array<f32>;

@compute @workgroup_size(64)
fn colour_input_rows(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    let columns = params.features + 16u;
    if (i >= params.rays * params.samples * columns) {
        return;
    }
    let row = i / columns;
    let c = i % columns;
    let ray = row / params.samples;
    let k = row % params.samples;
    if (c < params.features) {
        colour_input[i] = sdf_rows[(ray * params.ends + k) * params.stride + 1u + c];
    } else {
        colour_input[i] = directions[ray * 16u + c - params.features];
    }
}
#endif
#ifdef COLOUR_INPUT_BACKWARD
// The feature's gradient into columns 1.. of `grad_rows` (zero at rows past a ray's
// `samples`, such as the last end of a foreground ray).

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    features: u32,
    ends: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> grad_colour_input: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad_rows: array<f32>;

@compute @workgroup_size(64)
fn colour_input_backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    let ends = params.ends;
    if (i >= params.rays * ends * params.features) {
        return;
    }
    let row = i / params.features;
    let c = i % params.features;
    let ray = row / ends;
    let k = row % ends;
    var value = 0.0;
    if (k < params.samples) {
        value = grad_colour_input[(ray * params.samples + k) * (params.features + 16u) + c];
    }
    grad_rows[row * params.stride + 1u + c] = value;
}
#endif
#ifdef SIGMOID
// The colour of `rays` x `samples` samples into their places in the composite rows of
// `row_samples` (from sample `offset` on), times their gate: per sample, or per ray.

struct Params {
    rays: u32,
    samples: u32,
    row_samples: u32,
    offset: u32,
    gate_per_ray: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> gate: array<f32>;
@group(0) @binding(3) var<storage, read_write> rgb: array<f32>;
@group(0) @binding(4) var<storage, read> columns: array<u32>;

// The column of a ray's row that its sample `k` goes to: from `columns` (the ray's entries
// from `first` on), or `offset + k`.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + params.first + k];
    }
    return params.offset + k;
}

@compute @workgroup_size(64)
fn sigmoid(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.rays * params.samples * 3u) {
        return;
    }
    let q = i / 3u;
    let ray = q / params.samples;
    let k = q % params.samples;
    let g = gate[select(q, ray, params.gate_per_ray == 1u)];
    rgb[(ray * params.row_samples + column(ray, k)) * 3u + i % 3u] = g / (1.0 + exp(-logits[i]));
}
#endif
#ifdef SIGMOID_BACKWARD
// The logits' gradient from the colour's (values 1 to 3 of each sample's four in
// `grad_samples`), the samples placed as the forward placed them.

struct Params {
    rays: u32,
    samples: u32,
    row_samples: u32,
    offset: u32,
    gate_per_ray: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> rgb: array<f32>;
@group(0) @binding(2) var<storage, read> grad_samples: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_logits: array<f32>;
@group(0) @binding(4) var<storage, read> columns: array<u32>;

// The column of a ray's row that its sample `k` goes to: from `columns` (the ray's entries
// from `first` on), or `offset + k`.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + params.first + k];
    }
    return params.offset + k;
}

@compute @workgroup_size(64)
fn sigmoid_backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.rays * params.samples * 3u) {
        return;
    }
    let q = i / 3u;
    let ray = q / params.samples;
    let sample = ray * params.row_samples + column(ray, q % params.samples);
    let c = i % 3u;
    let y = rgb[3u * sample + c];
    grad_logits[i] = grad_samples[4u * sample + 1u + c] * y * (1.0 - y);
}
#endif
#ifdef BACKGROUND_ALPHA
// A NeRF's (the background's or the ground's) opacity of its `samples` intervals per ray from
// its density rows (the activation before the density in column 0: exp of it less 1,
// clamped to ±15), into their columns of the composite rows; zero for the rays whose `open`
// gate is 0 (the background behind a saturated foreground, the ground off a ray that misses
// its slab).

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    row_samples: u32,
    offset: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> density_rows: array<f32>;
@group(0) @binding(2) var<storage, read> deltas: array<f32>;
@group(0) @binding(3) var<storage, read> open: array<f32>;
@group(0) @binding(4) var<storage, read_write> alpha: array<f32>;
@group(0) @binding(5) var<storage, read> columns: array<u32>;

// The column of a ray's row that its sample `k` goes to: from `columns` (the ray's entries
// from `first` on), or `offset + k`.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + params.first + k];
    }
    return params.offset + k;
}

@compute @workgroup_size(64)
fn background_alpha(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let q = invocation(id, groups);
    if (q >= params.rays * params.samples) {
        return;
    }
    let ray = q / params.samples;
    let density = exp(clamp(density_rows[q * params.stride] - 1.0, -15.0, 15.0));
    let a = 1.0 - exp(-(density * deltas[q]));
    alpha[ray * params.row_samples + column(ray, q % params.samples)] = open[ray] * a;
}
#endif
#ifdef BACKGROUND_ALPHA_BACKWARD
// The density rows' gradient in column 0 from alpha's.

struct Params {
    rays: u32,
    samples: u32,
    stride: u32,
    row_samples: u32,
    offset: u32,
    per_ray: u32,
    first: u32,
    use_columns: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> density_rows: array<f32>;
@group(0) @binding(2) var<storage, read> deltas: array<f32>;
@group(0) @binding(3) var<storage, read> open: array<f32>;
@group(0) @binding(4) var<storage, read> grad_samples: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_density_rows: array<f32>;
@group(0) @binding(6) var<storage, read> columns: array<u32>;

// The column of a ray's row that its sample `k` goes to: from `columns` (the ray's entries
// from `first` on), or `offset + k`.
fn column(ray: u32, k: u32) -> u32 {
    if (params.use_columns == 1u) {
        return columns[ray * params.per_ray + params.first + k];
    }
    return params.offset + k;
}

@compute @workgroup_size(64)
fn background_alpha_backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let q = invocation(id, groups);
    if (q >= params.rays * params.samples) {
        return;
    }
    let ray = q / params.samples;
    let sample = ray * params.row_samples + column(ray, q % params.samples);
    let x = density_rows[q * params.stride] - 1.0;
    let density = exp(clamp(x, -15.0, 15.0));
    let g = grad_samples[4u * sample] * open[ray];
    grad_density_rows[q * params.stride] =
        g * deltas[q] * exp(-(density * deltas[q])) * density * pass_through(x, -15.0, 15.0);
}
#endif
#ifdef L1
// mean |colour - wanted| over the rays' three channels, and `opacity_weight` times the beta
// prior on each ray's foreground opacity o (clamped to [0, 1]): mean log(o + 0.01) +
// log(1 - o + 0.01). Writes their gradient for the composite's rows (colour, opacity,
// foreground opacity) and each ray's two terms (the L1 sum, then the prior) in two blocks.

struct Params {
    rays: u32,
    opacity_weight: f32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> composited: array<f32>;
@group(0) @binding(2) var<storage, read> wanted: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_composited: array<f32>;
@group(0) @binding(4) var<storage, read_write> terms: array<f32>;

@compute @workgroup_size(64)
fn l1_loss(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    let scale = 1.0 / f32(3u * params.rays);
    var total = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let d = composited[5u * ray + c] - wanted[3u * ray + c];
        grad_composited[5u * ray + c] = select(-scale, scale, d >= 0.0);
        total += abs(d);
    }
    grad_composited[5u * ray + 3u] = 0.0;
    let raw = composited[5u * ray + 4u];
    let o = clamp(raw, 0.0, 1.0);
    let eps = 1e-2;
    grad_composited[5u * ray + 4u] = params.opacity_weight / f32(params.rays)
        * (1.0 / (o + eps) - 1.0 / (1.0 - o + eps)) * pass_through(raw, 0.0, 1.0);
    terms[ray] = total;
    terms[params.rays + ray] = log(o + eps) + log(1.0 - o + eps);
}
#endif
#ifdef KEEP_OUT
// The ground keep-out: `weight` times the mean opacity of the ground NeRF over one of its
// sample steps (`step_len`) at `points` points of its slab, from its density rows. Writes the
// rows' gradient in column 0 and each point's opacity.

struct Params {
    points: u32,
    stride: u32,
    step_len: f32,
    weight: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> density_rows: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad_density_rows: array<f32>;
@group(0) @binding(3) var<storage, read_write> terms: array<f32>;

@compute @workgroup_size(64)
fn keep_out(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(id, groups);
    if (i >= params.points) {
        return;
    }
    let x = density_rows[i * params.stride] - 1.0;
    let density = exp(clamp(x, -15.0, 15.0));
    let clear = exp(-(density * params.step_len));
    terms[i] = 1.0 - clear;
    grad_density_rows[i * params.stride] = params.weight / f32(params.points) * params.step_len
        * clear * density * pass_through(x, -15.0, 15.0);
}
#endif

// Front-to-back compositing of fixed-length sample rows, one invocation per ray, as
// autorecon_neus::composite: output (rays, 5) colour, opacity, foreground opacity; the
// backward packs (rays, samples, 4): d alpha, d rgb.

struct Params {
    rays: u32,
    samples: u32,
    // The first `leading` samples of a row are the foreground's, unless `marked`: then
    // marks[ray * samples + i] != 0 says so.
    leading: u32,
    marked: u32,
    min_transmittance: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> alpha: array<f32>;
@group(0) @binding(2) var<storage, read> rgb: array<f32>;
@group(0) @binding(3) var<storage, read> marks: array<u32>;

fn is_foreground(ray: u32, i: u32) -> bool {
    if (params.marked != 0u) {
        return marks[ray * params.samples + i] != 0u;
    }
    return i < params.leading;
}

#ifdef FORWARD
@group(0) @binding(4) var<storage, read_write> composited: array<f32>;

@compute @workgroup_size(64)
fn forward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    var t = 1.0;
    var acc = array<f32, 5>(0.0, 0.0, 0.0, 0.0, 0.0);
    for (var i = 0u; i < params.samples; i++) {
        let s = ray * params.samples + i;
        let a = alpha[s];
        let w = t * a;
        acc[0] += w * rgb[3u * s];
        acc[1] += w * rgb[3u * s + 1u];
        acc[2] += w * rgb[3u * s + 2u];
        acc[3] += w;
        if (is_foreground(ray, i)) {
            acc[4] += w;
        }
        t *= 1.0 - a;
    }
    for (var k = 0u; k < 5u; k++) {
        composited[ray * 5u + k] = acc[k];
    }
}
#endif

#ifdef BACKWARD
@group(0) @binding(4) var<storage, read> grad_composited: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_samples: array<f32>;

@compute @workgroup_size(64)
fn backward(@builtin(global_invocation_id) id: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let ray = invocation(id, groups);
    if (ray >= params.rays) {
        return;
    }
    var g: array<f32, 5>;
    for (var k = 0u; k < 5u; k++) {
        g[k] = grad_composited[ray * 5u + k];
    }
    // Each sample's transmittance goes into its d alpha slot first, read back below.
    var t = 1.0;
    for (var i = 0u; i < params.samples; i++) {
        let s = ray * params.samples + i;
        grad_samples[4u * s] = t;
        t *= 1.0 - alpha[s];
    }
    var suffix = 0.0;
    for (var back = 0u; back < params.samples; back++) {
        let i = params.samples - 1u - back;
        let s = ray * params.samples + i;
        let a = alpha[s];
        var contribution = g[0] * rgb[3u * s] + g[1] * rgb[3u * s + 1u] + g[2] * rgb[3u * s + 2u]
            + g[3];
        if (is_foreground(ray, i)) {
            contribution += g[4];
        }
        let ti = grad_samples[4u * s];
        if (ti >= params.min_transmittance) {
            let w = ti * a;
            grad_samples[4u * s] = ti * (contribution - suffix);
            grad_samples[4u * s + 1u] = w * g[0];
            grad_samples[4u * s + 2u] = w * g[1];
            grad_samples[4u * s + 3u] = w * g[2];
        } else {
            grad_samples[4u * s] = 0.0;
            grad_samples[4u * s + 1u] = 0.0;
            grad_samples[4u * s + 2u] = 0.0;
            grad_samples[4u * s + 3u] = 0.0;
        }
        suffix = a * contribution + (1.0 - a) * suffix;
    }
}
#endif

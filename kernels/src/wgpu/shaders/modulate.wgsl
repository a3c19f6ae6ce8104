// In-place per-channel updates of a `rows × dim` region, one thread per element.
//
// Prepended constant GATED (the variant):
// - false: adaLN modulation, x[i] = x[i] · (1 + a[c]) + b[c] (a = scale, b = shift);
// - true: gated residual, x[i] = x[i] + a[i] · b[c] (a = branch, one value per element,
//   b = gate).
// with c = i mod dim. Elements past 65535 · 256 continue on the grid's y axis.

struct Params {
    n: u32,
    dim: u32,
    x_off: u32,
    a_off: u32,
    b_off: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> a: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let i = (wg.y * nwg.x + wg.x) * 256u + li;
    if (i >= p.n) {
        return;
    }
    let c = i % p.dim;
    let v = x[p.x_off + i];
    if (GATED) {
        x[p.x_off + i] = v + a[p.a_off + i] * b[p.b_off + c];
    } else {
        let g = 1.0 + a[p.a_off + c];
        x[p.x_off + i] = v * g + b[p.b_off + c];
    }
}

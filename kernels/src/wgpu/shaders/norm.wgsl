// Row normalisations: one workgroup of 256 threads per row of `dim` values.
//
// Prepended constants (the variant):
// - LAYER: false = RMSNorm (x̂ = x · 1/sqrt(mean(x²) + eps)); true = LayerNorm, two passes
//   like the CPU kernel: mean = x[0] + Σ(x − x[0]) / n (the shift keeps a large common offset
//   out of the f32 sum), then var = Σ(x − mean)² / n and x̂ = (x − mean) · 1/sqrt(var + eps);
// - GAIN: 0 none, 1 `x̂ · g`, 2 `x̂ · (1 + g)`, g read from `gain` in G_DTYPE (0 f32, 1 bf16,
//   2 f16, two 16-bit values per u32 word) from element `g_off`;
// - HAS_BIAS: then `+ bias[c]` in B_DTYPE from element `b_off`.
// The per-thread partial sums are folded with a shared-memory tree. Rows past 65535
// workgroups continue on the grid's y axis: row = wg.y · num_workgroups.x + wg.x.

struct Params {
    rows: u32,
    dim: u32,
    x_off: u32,
    y_off: u32,
    g_off: u32,
    b_off: u32,
    eps: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gain: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const WG: u32 = 256u;

var<workgroup> partial: array<f32, 256>;

fn load_gain(i: u32) -> f32 {
    return decode(gain[stored_word(i, G_DTYPE)], i, G_DTYPE);
}

fn load_bias(i: u32) -> f32 {
    return decode(bias[stored_word(i, B_DTYPE)], i, B_DTYPE);
}

// The sum of every thread's `v` (all threads call it; every thread gets the result).
fn workgroup_sum(li: u32, v: f32) -> f32 {
    partial[li] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) {
            partial[li] += partial[li + s];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row = wg.y * nwg.x + wg.x;
    if (row >= p.rows) {
        return;
    }
    let n = p.dim;
    let xb = p.x_off + row * n;
    let yb = p.y_off + row * n;
    let nf = f32(n);
    var shift = 0.0;
    var rstd: f32;
    if (LAYER) {
        let x0 = x[xb];
        var s = 0.0;
        for (var c = li; c < n; c += WG) {
            s += x[xb + c] - x0;
        }
        let mean = x0 + workgroup_sum(li, s) / nf;
        var q = 0.0;
        for (var c = li; c < n; c += WG) {
            let d = x[xb + c] - mean;
            q = fma(d, d, q);
        }
        let var_ = workgroup_sum(li, q) / nf;
        rstd = 1.0 / sqrt(var_ + p.eps);
        shift = mean;
    } else {
        var q = 0.0;
        for (var c = li; c < n; c += WG) {
            let v = x[xb + c];
            q = fma(v, v, q);
        }
        let ms = workgroup_sum(li, q) / nf;
        rstd = 1.0 / sqrt(ms + p.eps);
    }
    for (var c = li; c < n; c += WG) {
        var v: f32;
        if (LAYER) {
            v = (x[xb + c] - shift) * rstd;
        } else {
            v = x[xb + c] * rstd;
        }
        if (GAIN == 1u) {
            v = v * load_gain(p.g_off + c);
        } else if (GAIN == 2u) {
            v = v * (1.0 + load_gain(p.g_off + c));
        }
        if (HAS_BIAS) {
            v = v + load_bias(p.b_off + c);
        }
        y[yb + c] = v;
    }
}

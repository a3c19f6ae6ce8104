// One pass over n elements: o[o_off + i] = f(o, a, b) at i (in place, or from inputs a, b).
//
// Prepended constants (the variant): OP selects f, ACT the activation of OP_ACTIVATE
// (0 ReLU, 1 SiLU, 2 GELU-erf, 3 GELU-tanh). Every formula is written in the operation
// order of the CPU kernel it stands for (kernels/src/cpu/elementwise.rs, sampler.rs,
// activation.rs).
// The grid is 2-D (x up to the adapter's per-dimension limit, then rows of it), so any n
// that fits a buffer is covered: element i = (group.y · groups.x + group.x) · 256 + lane.

const OP_ACTIVATE: u32 = 0u;
const OP_SCALE: u32 = 1u;
const OP_FILL: u32 = 2u;
const OP_ADD: u32 = 3u;
const OP_AXPY: u32 = 4u;
const OP_COPY: u32 = 5u;
const OP_ADD_SCALED: u32 = 6u;
const OP_DDIM: u32 = 7u;
const OP_CFG: u32 = 8u;
const OP_COPY_COLS: u32 = 9u;

struct Params {
    n: u32,
    a_off: u32,
    b_off: u32,
    o_off: u32,
    // OP_ADD_SCALED: the period of b (one scale per column);
    // OP_COPY_COLS: the width of a row of a.
    cols: u32,
    // OP_COPY_COLS: the width of a row of o.
    stride: u32,
    _pad0: u32,
    _pad1: u32,
    s0: f32,
    s1: f32,
    s2: f32,
    s3: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> o: array<f32>;

// e^v. The argument is clamped to where f32 results stop changing (e^89 is already inf
// after scaling, e^-110 is 0), split as v = k·ln2 + r with k the nearest integer to
// v/ln2 (ln2 in a high part with few bits, so k·hi is exact, and a low correction), e^r
// taken from its Taylor series to degree 7 (|r| ≤ ln2/2), and 2^k applied as two powers
// of two built from their exponent bits, each in the normal range.
const LOG2_E: f32 = 1.4426950408889634;
const LN2_HI: f32 = 0.693359375;
const LN2_LO: f32 = -2.1219444005469057e-4;

fn pow2i(e: i32) -> f32 {
    return bitcast<f32>(u32(e + 127) << 23u);
}

fn exp_f32(v: f32) -> f32 {
    let x = clamp(v, -110.0, 89.0);
    let k = round(x * LOG2_E);
    let r = (x - k * LN2_HI) - k * LN2_LO;
    var q = 1.0 / 5040.0;
    q = q * r + 1.0 / 720.0;
    q = q * r + 1.0 / 120.0;
    q = q * r + 1.0 / 24.0;
    q = q * r + 1.0 / 6.0;
    q = q * r + 0.5;
    q = (q * r + 1.0) * r + 1.0;
    let ki = i32(k);
    let k1 = ki >> 1u;
    return q * pow2i(k1) * pow2i(ki - k1);
}

const SQRT_2_OVER_PI: f32 = 0.7978846;
const GELU_TANH_C: f32 = 0.044715;
const FRAC_1_SQRT_2: f32 = 0.70710678118654752;

// erfc(z) for z ≥ 0 as t·e^(−z² + P(t)), t = 1/(1 + z/2), with the degree-9 polynomial P
// the CPU kernel fits (the same coefficients, so both backends round alike); the caller
// passes −z² = −x²/2 formed from x, so z itself is never rounded into the exponent.
fn erfc_poly(t: f32) -> f32 {
    var q = 0.14221616;
    q = q * t - 0.666182;
    q = q * t + 1.1226792;
    q = q * t - 0.65161556;
    q = q * t - 0.11648766;
    q = q * t + 0.020039357;
    q = q * t + 0.028409189;
    q = q * t + 0.38788915;
    q = q * t + 0.99849373;
    q = q * t - 1.2654415;
    return q;
}

fn act(x: f32) -> f32 {
    if (ACT == 0u) {
        return select(0.0, x, x > 0.0);
    }
    if (ACT == 1u) {
        return x / (1.0 + exp_f32(-x));
    }
    if (ACT == 2u) {
        // GELU with erf: x·(1 − erfc(z)/2) above zero, x·erfc(z)/2 below (the tail keeps its
        // relative accuracy instead of cancelling 1 − erf).
        let z = abs(x) * FRAC_1_SQRT_2;
        let t = 1.0 / (1.0 + 0.5 * z);
        let e = t * exp_f32(-0.5 * x * x + erfc_poly(t));
        if (x >= 0.0) {
            return x * (1.0 - 0.5 * e);
        }
        return 0.5 * x * e;
    }
    // GELU-tanh through ½(1 + tanh u) = 1/(1 + e^(−2u)).
    let u = SQRT_2_OVER_PI * (x + GELU_TANH_C * x * x * x);
    return x / (1.0 + exp_f32(-2.0 * u));
}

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
    let oi = p.o_off + i;
    if (OP == OP_ACTIVATE) {
        o[oi] = act(o[oi]);
    } else if (OP == OP_SCALE) {
        o[oi] = o[oi] * p.s0;
    } else if (OP == OP_FILL) {
        o[oi] = p.s0;
    } else if (OP == OP_ADD) {
        o[oi] = o[oi] + a[p.a_off + i];
    } else if (OP == OP_AXPY) {
        o[oi] = o[oi] + p.s0 * a[p.a_off + i];
    } else if (OP == OP_COPY) {
        o[oi] = a[p.a_off + i];
    } else if (OP == OP_ADD_SCALED) {
        o[oi] = o[oi] + b[p.b_off + i % p.cols] * a[p.a_off + i];
    } else if (OP == OP_DDIM) {
        // s0..s3 = sqrt(1/ᾱ_t), sqrt(1/ᾱ_t − 1), sqrt(ᾱ_prev), sqrt(1 − ᾱ_prev).
        let ax = p.s0 * o[oi];
        let x0 = ax - p.s1 * a[p.a_off + i];
        let eps = (ax - x0) / p.s1;
        o[oi] = x0 * p.s2 + p.s3 * eps;
    } else if (OP == OP_CFG) {
        // a = cond, b = uncond.
        let u = b[p.b_off + i];
        o[oi] = u + p.s0 * (a[p.a_off + i] - u);
    } else if (OP == OP_COPY_COLS) {
        // Element i of a (rows of `cols`) goes to its row of o (rows of `stride`), from
        // column o_off of that row on.
        let r = i / p.cols;
        let c = i % p.cols;
        o[p.o_off + r * p.stride + c] = a[p.a_off + i];
    }
}

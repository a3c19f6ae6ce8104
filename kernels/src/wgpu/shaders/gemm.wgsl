// y[m × n] = x[m × k] · Wᵀ (+ bias), with copy-free structured sparsity.
//
// Prepended constants (the variant): W_DTYPE (0 f32, 1 bf16, 2 f16: the weight is read as
// stored, two 16-bit elements per u32 word, and converted while the tile is loaded),
// TRANSPOSED, HAS_KEPT, HAS_BIAS, VEC_X, VEC_W (and WVec with decode4, see below).
// - TRANSPOSED = false: W is [N_full, k] as nn.Linear stores it; output column j reads
//   weight row kept[j] (all rows in order without HAS_KEPT) and bias[kept[j]].
// - TRANSPOSED = true: W is stored [K_full, n]; reduction index t reads weight row kept[t]
//   (x holds only the kept channels, in list order) and output column j reads bias[j].
// Tiling: a 16 × 16 workgroup computes a 64 × 64 block of y, each thread 4 × 4 outputs
// strided by 16 (conflict-free reads of the shared tiles), over k in steps of 16.
// Vectorized loads (set by gemm.rs only where the alignment holds; scalar loads otherwise):
// - VEC_X (k % 4 == 0, x_off % 4 == 0): the x tile reads 4 consecutive k of a row as one
//   vec4<f32> through x4, a second binding of x's buffer.
// - VEC_W (w_cols % 4 == 0): the weight tile reads 4 consecutive elements of a stored row
//   (along k, or along n where TRANSPOSED) as one WVec through w4, a second binding of
//   w's buffer: vec4<u32> for f32, vec2<u32> (4 halves) for bf16/f16, decoded by decode4.
//   The contiguous extent (k, or n where TRANSPOSED) is then w_cols, a multiple of 4, and
//   every vector starts at a multiple of 4, so a vector is in bounds where its first
//   element is.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    x_off: u32,
    y_off: u32,
    w_cols: u32,
    bias_off: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> w: array<u32>;
@group(0) @binding(4) var<storage, read> w4: array<WVec>;
@group(0) @binding(5) var<storage, read> kept: array<u32>;
@group(0) @binding(6) var<storage, read> bias: array<f32>;
@group(0) @binding(7) var<storage, read_write> y: array<f32>;

fn load_w(i: u32) -> f32 {
    return decode(w[stored_word(i, W_DTYPE)], i, W_DTYPE);
}

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> xs: array<array<f32, 64>, 16>;
var<workgroup> ws: array<array<f32, 64>, 16>;

// The x tile xs[c][r] = x[row0 + r][k0 + c] (zero outside x), by the 256 threads.
fn load_x_tile(row0: u32, k0: u32, li: u32) {
    if (VEC_X) {
        let r = li / 4u;
        let c = (li % 4u) * 4u;
        let gr = row0 + r;
        let gk = k0 + c;
        var v = vec4<f32>(0.0);
        if (gr < p.m && gk < p.k) {
            v = x4[(p.x_off + gr * p.k + gk) / 4u];
        }
        for (var q = 0u; q < 4u; q++) {
            xs[c + q][r] = v[q];
        }
        return;
    }
    for (var t = 0u; t < 4u; t++) {
        let e = li + 256u * t;
        let r = e / BK;
        let c = e % BK;
        let gr = row0 + r;
        let gk = k0 + c;
        var v = 0.0;
        if (gr < p.m && gk < p.k) {
            v = x[p.x_off + gr * p.k + gk];
        }
        xs[c][r] = v;
    }
}

// The weight tile ws[kk][nn] = W's element for reduction index k0 + kk and output column
// col0 + nn (zero outside), by the 256 threads.
fn load_w_tile(col0: u32, k0: u32, li: u32) {
    if (VEC_W) {
        // One vector of 4 elements contiguous in the stored row per thread.
        var kk: u32;
        var nn: u32;
        if (TRANSPOSED) {
            kk = li / 16u;
            nn = (li % 16u) * 4u;
        } else {
            nn = li / 4u;
            kk = (li % 4u) * 4u;
        }
        let gk = k0 + kk;
        let gn = col0 + nn;
        var v = vec4<f32>(0.0);
        if (gk < p.k && gn < p.n) {
            if (TRANSPOSED) {
                var row = gk;
                if (HAS_KEPT) {
                    row = kept[gk];
                }
                v = decode4(w4[(row * p.w_cols + gn) / 4u]);
            } else {
                var row = gn;
                if (HAS_KEPT) {
                    row = kept[gn];
                }
                v = decode4(w4[(row * p.w_cols + gk) / 4u]);
            }
        }
        for (var q = 0u; q < 4u; q++) {
            if (TRANSPOSED) {
                ws[kk][nn + q] = v[q];
            } else {
                ws[kk + q][nn] = v[q];
            }
        }
        return;
    }
    for (var t = 0u; t < 4u; t++) {
        let e = li + 256u * t;
        var kk: u32;
        var nn: u32;
        if (TRANSPOSED) {
            kk = e / BN;
            nn = e % BN;
        } else {
            nn = e / BK;
            kk = e % BK;
        }
        let gk = k0 + kk;
        let gn = col0 + nn;
        var v = 0.0;
        if (gk < p.k && gn < p.n) {
            if (TRANSPOSED) {
                var row = gk;
                if (HAS_KEPT) {
                    row = kept[gk];
                }
                v = load_w(row * p.w_cols + gn);
            } else {
                var row = gn;
                if (HAS_KEPT) {
                    row = kept[gn];
                }
                v = load_w(row * p.w_cols + gk);
            }
        }
        ws[kk][nn] = v;
    }
}

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        load_x_tile(row0, k0, li);
        load_w_tile(col0, k0, li);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var a: array<f32, 4>;
            var b: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                a[i] = xs[kk][lid.y + 16u * i];
                b[i] = ws[kk][lid.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i][j] = fma(a[i], b[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + lid.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r < p.m && c < p.n) {
                var v = acc[i][j];
                if (HAS_BIAS) {
                    var bi = c;
                    if (HAS_KEPT && !TRANSPOSED) {
                        bi = kept[c];
                    }
                    v += bias[p.bias_off + bi];
                }
                y[p.y_off + r * p.n + c] = v;
            }
        }
    }
}

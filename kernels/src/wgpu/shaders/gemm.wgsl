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

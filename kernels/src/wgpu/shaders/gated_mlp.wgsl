// h[m × c'] = act(x · gateᵀ) ⊙ (x · upᵀ) over the kept channels (rows of gate and up,
// [C, k] as nn.Linear stores them). Prepended constants: W_DTYPE (as gemm.wgsl), HAS_KEPT,
// ACT (0 SiLU, 1 tanh-GELU), VEC_X, VEC_W (gemm.wgsl's vectorized loads; the rows of gate
// and up are k long, so VEC_W needs k % 4 == 0). The tiling is gemm.wgsl's, with two
// weight tiles and two accumulators per output.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    x_off: u32,
    h_off: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> wg_: array<u32>;
@group(0) @binding(4) var<storage, read> wg4: array<WVec>;
@group(0) @binding(5) var<storage, read> wu: array<u32>;
@group(0) @binding(6) var<storage, read> wu4: array<WVec>;
@group(0) @binding(7) var<storage, read> kept: array<u32>;
@group(0) @binding(8) var<storage, read_write> h: array<f32>;

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wid.y * BM;
    let col0 = wid.x * BN;
    var acc_g: array<array<f32, 4>, 4>;
    var acc_u: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        load_x_tile(row0, k0, li);
        load_gu_tile(col0, k0, li);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var a: array<f32, 4>;
            var bg: array<f32, 4>;
            var bu: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                a[i] = xs[kk][lid.y + 16u * i];
                bg[i] = gs[kk][lid.x + 16u * i];
                bu[i] = us[kk][lid.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc_g[i][j] = fma(a[i], bg[j], acc_g[i][j]);
                    acc_u[i][j] = fma(a[i], bu[j], acc_u[i][j]);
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
                h[p.h_off + r * p.n + c] = act(acc_g[i][j]) * acc_u[i][j];
            }
        }
    }
}

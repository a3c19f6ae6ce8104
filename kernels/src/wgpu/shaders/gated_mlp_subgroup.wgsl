// h[m × c'] = act(x · gateᵀ) ⊙ (x · upᵀ): gated_mlp.wgsl's contract (variants W_DTYPE,
// HAS_KEPT, ACT, VEC_X, VEC_W; parameters; block and thread tile), with the x values
// shared through the subgroup as gemm_subgroup.wgsl does it (its header states the layout
// and invariants; the gate and up tiles stay in workgroup memory), and gated_mlp.wgsl's x
// tile where the device runs partial subgroups (or FORCE_PARTIAL, a test's variant
// constant, is set). VEC_X vectorizes that x tile only, VEC_W the gate and up tiles.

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

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_size) sg_size: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(num_subgroups) sg_count: u32,
) {
    let row0 = wid.y * BM;
    let col0 = wid.x * BN;
    let full = !FORCE_PARTIAL && sg_count * sg_size == 256u;
    let t = select(li, sg_id * sg_size + lane, full);
    let tx = t % 16u;
    let ty = t / 16u;
    let g = min(sg_size, BK);
    let lg = lane % g;
    let base = lane - lg;
    var acc_g: array<array<f32, 4>, 4>;
    var acc_u: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        if (!full) {
            load_x_tile(row0, k0, li);
        }
        load_gu_tile(col0, k0, li);
        workgroupBarrier();
        if (full) {
            for (var c = 0u; c < BK; c += g) {
                var xr: array<f32, 4>;
                let gk = k0 + c + lg;
                for (var i = 0u; i < 4u; i++) {
                    let gr = row0 + ty + 16u * i;
                    var v = 0.0;
                    if (gr < p.m && gk < p.k) {
                        v = x[p.x_off + gr * p.k + gk];
                    }
                    xr[i] = v;
                }
                for (var j = 0u; j < g; j++) {
                    var a: array<f32, 4>;
                    var bg: array<f32, 4>;
                    var bu: array<f32, 4>;
                    for (var i = 0u; i < 4u; i++) {
                        a[i] = subgroupShuffle(xr[i], base + j);
                        bg[i] = gs[c + j][tx + 16u * i];
                        bu[i] = us[c + j][tx + 16u * i];
                    }
                    for (var i = 0u; i < 4u; i++) {
                        for (var jj = 0u; jj < 4u; jj++) {
                            acc_g[i][jj] = fma(a[i], bg[jj], acc_g[i][jj]);
                            acc_u[i][jj] = fma(a[i], bu[jj], acc_u[i][jj]);
                        }
                    }
                }
            }
        } else {
            for (var kk = 0u; kk < BK; kk++) {
                var a: array<f32, 4>;
                var bg: array<f32, 4>;
                var bu: array<f32, 4>;
                for (var i = 0u; i < 4u; i++) {
                    a[i] = xs[kk][ty + 16u * i];
                    bg[i] = gs[kk][tx + 16u * i];
                    bu[i] = us[kk][tx + 16u * i];
                }
                for (var i = 0u; i < 4u; i++) {
                    for (var j = 0u; j < 4u; j++) {
                        acc_g[i][j] = fma(a[i], bg[j], acc_g[i][j]);
                        acc_u[i][j] = fma(a[i], bu[j], acc_u[i][j]);
                    }
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + ty + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + tx + 16u * j;
            if (r < p.m && c < p.n) {
                h[p.h_off + r * p.n + c] = act(acc_g[i][j]) * acc_u[i][j];
            }
        }
    }
}

// y[m × n] = x[m × k] · Wᵀ (+ bias): gemm.wgsl's contract (variants W_DTYPE, TRANSPOSED,
// HAS_KEPT, HAS_BIAS; parameters; kept list read while the weight tile is loaded; the
// 64 × 64 block per workgroup, 4 × 4 outputs per thread strided by 16, k in steps of 16),
// with the x values shared through the subgroup instead of a workgroup tile.
//
// Compiled only for a device opened with wgpu::Features::SUBGROUP; naga 30 validates
// subgroup builtins and operations under that capability and rejects `enable subgroups;`
// (gfx-rs/wgpu, naga/src/front/wgsl/parse/directive/enable_extension.rs, lists it as not
// implemented), so the source has no enable directive.
//
// Subgroups. A thread's place in the block is t = subgroup_id · S + lane (S the subgroup
// size, taken to be one for the whole workgroup; lane its subgroup_invocation_id), tx =
// t % 16 its columns, ty = t / 16 its rows. For S a power of two, the G = min(S, 16)
// lanes base .. base + G − 1 (base = lane − lane % G) hold the same ty. Per step of 16
// along k, in chunks of G: lane base + l loads x[rows ty + 16i][k0 + c + l] for its 4 rows
// into registers, and every lane of the group takes the value of column c + j from lane
// base + j with subgroupShuffle; the gathered weight tile stays in workgroup memory. The
// shuffles run in subgroup-uniform control flow: only the loads and stores are guarded,
// and every trip count is uniform (p.k, S).
// This needs every subgroup full (num_subgroups · S = 256, so t covers the block once);
// where a device runs partial subgroups the workgroup takes gemm.wgsl's path instead (a
// workgroup-shared x tile, t = local_invocation_index), the same in every subgroup size.
// The variant constant FORCE_PARTIAL (set by a test only) takes that path everywhere.
// VEC_X and VEC_W are gemm.wgsl's vectorized loads: VEC_W for the weight tile, VEC_X for
// the partial path's x tile (the full path's x loads stay scalar: consecutive lanes read
// consecutive k, which the shuffles then share).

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

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_size) sg_size: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(num_subgroups) sg_count: u32,
) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    let full = !FORCE_PARTIAL && sg_count * sg_size == 256u;
    let t = select(li, sg_id * sg_size + lane, full);
    let tx = t % 16u;
    let ty = t / 16u;
    let g = min(sg_size, BK);
    let lg = lane % g;
    let base = lane - lg;
    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        load_w_tile(col0, k0, li);
        if (!full) {
            load_x_tile(row0, k0, li);
        }
        workgroupBarrier();
        if (full) {
            for (var c = 0u; c < BK; c += g) {
                // This lane's x values: column k0 + c + lg of the thread's 4 rows.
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
                    var b: array<f32, 4>;
                    for (var i = 0u; i < 4u; i++) {
                        a[i] = subgroupShuffle(xr[i], base + j);
                        b[i] = ws[c + j][tx + 16u * i];
                    }
                    for (var i = 0u; i < 4u; i++) {
                        for (var jj = 0u; jj < 4u; jj++) {
                            acc[i][jj] = fma(a[i], b[jj], acc[i][jj]);
                        }
                    }
                }
            }
        } else {
            for (var kk = 0u; kk < BK; kk++) {
                var a: array<f32, 4>;
                var b: array<f32, 4>;
                for (var i = 0u; i < 4u; i++) {
                    a[i] = xs[kk][ty + 16u * i];
                    b[i] = ws[kk][tx + 16u * i];
                }
                for (var i = 0u; i < 4u; i++) {
                    for (var j = 0u; j < 4u; j++) {
                        acc[i][j] = fma(a[i], b[j], acc[i][j]);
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

// Shared by the GEMM and gated-MLP shaders (prepended to each by gemm.rs): the block and
// step sizes, the x tile in workgroup memory and its loader. It reads the including
// shader's `p`, `x`, `x4` and VEC_X (WGSL declarations may come in any order).

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> xs: array<array<f32, 64>, 16>;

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


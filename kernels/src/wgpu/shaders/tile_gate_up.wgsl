// Shared by gated_mlp.wgsl and gated_mlp_subgroup.wgsl (prepended by gemm.rs): the gate
// and up tiles with their loaders, and the activation. It reads the including shader's
// `p`, `wg_`, `wu`, `wg4`, `wu4`, `kept` and the variant constants.

fn load_gate(i: u32) -> f32 {
    return decode(wg_[stored_word(i, W_DTYPE)], i, W_DTYPE);
}

fn load_up(i: u32) -> f32 {
    return decode(wu[stored_word(i, W_DTYPE)], i, W_DTYPE);
}

fn act(v: f32) -> f32 {
    if (ACT == 0u) {
        return v / (1.0 + exp(-v));
    }
    let inner = 0.7978845608028654 * (v + 0.044715 * v * v * v);
    return 0.5 * v * (1.0 + tanh(inner));
}

var<workgroup> gs: array<array<f32, 64>, 16>;
var<workgroup> us: array<array<f32, 64>, 16>;

// The gate and up tiles gs[c][r], us[c][r] = gate, up row kept[col0 + r] (col0 + r without
// HAS_KEPT) at k0 + c (zero outside), by the 256 threads.
fn load_gu_tile(col0: u32, k0: u32, li: u32) {
    if (VEC_W) {
        let r = li / 4u;
        let c = (li % 4u) * 4u;
        let gn = col0 + r;
        let gk = k0 + c;
        var g = vec4<f32>(0.0);
        var u = vec4<f32>(0.0);
        if (gn < p.n && gk < p.k) {
            var row = gn;
            if (HAS_KEPT) {
                row = kept[gn];
            }
            let i = (row * p.k + gk) / 4u;
            g = decode4(wg4[i]);
            u = decode4(wu4[i]);
        }
        for (var q = 0u; q < 4u; q++) {
            gs[c + q][r] = g[q];
            us[c + q][r] = u[q];
        }
        return;
    }
    for (var t = 0u; t < 4u; t++) {
        let e = li + 256u * t;
        let r = e / BK;
        let c = e % BK;
        let gk = k0 + c;
        let gn = col0 + r;
        var g = 0.0;
        var u = 0.0;
        if (gn < p.n && gk < p.k) {
            var row = gn;
            if (HAS_KEPT) {
                row = kept[gn];
            }
            g = load_gate(row * p.k + gk);
            u = load_up(row * p.k + gk);
        }
        gs[c][r] = g;
        us[c][r] = u;
    }
}

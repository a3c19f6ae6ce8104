// Shared by gemm.wgsl and gemm_subgroup.wgsl (prepended by gemm.rs): the weight tile and
// its loader, which reads the kept list while it loads. It reads the including shader's
// `p`, `w`, `w4`, `kept` and the variant constants.

fn load_w(i: u32) -> f32 {
    return decode(w[stored_word(i, W_DTYPE)], i, W_DTYPE);
}

var<workgroup> ws: array<array<f32, 64>, 16>;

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

// FastV's received attention of one query row: out[j] = (1/H) Σ_h P_h[query, j] over the
// present heads h, for every key j (prefix keys first); zeros where a head's row is fully
// masked. Two phases of one source (the variant's PHASE):
// - PHASE 0, one workgroup per present head: the softmax statistics of the row, the max m
//   and normaliser l of its admissible scores, into stats[2h], stats[2h + 1] (l = 0: no
//   admissible key);
// - PHASE 1, one thread per key: the scores again, normalised with the statistics and
//   averaged over the heads.
// Scores are formed as in the attention kernel: (scale · q) · k in f32.
//
// Prepended constants: D, MASK, HAS_VALID, PHASE (see attention.wgsl for the key buffers,
// `info` and the masks).

const WG: u32 = 64u;

struct Params {
    sk: u32,
    sp: u32,
    q_stride: u32,
    kv_stride: u32,
    q_off: u32,
    k_off: u32,
    out_off: u32,
    query: u32,
    causal: u32,
    valid_off: u32,
    qg_off: u32,
    kg_off: u32,
    heads: u32,
    base: u32,
    scale: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> pk: array<f32>;
@group(0) @binding(3) var<storage, read> k: array<f32>;
@group(0) @binding(4) var<storage, read> info: array<u32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

var<workgroup> wm: array<f32, WG>;
var<workgroup> wl: array<f32, WG>;

fn allowed(i: u32, j: u32) -> bool {
    var a = true;
    if (MASK == 1u) {
        a = j <= p.causal + i;
    } else if (MASK == 2u) {
        a = info[p.kg_off + j] <= info[p.qg_off + i];
    }
    if (HAS_VALID) {
        a = a && info[p.valid_off + j] != 0u;
    }
    return a;
}

fn score(head: u32, j: u32) -> f32 {
    let slot = info[head];
    let qa = p.q_off + p.query * p.q_stride + head * D;
    var s = 0.0;
    if (j < p.sp) {
        let ka = j * p.kv_stride + slot * D;
        for (var c = 0u; c < D; c++) {
            s = fma(q[qa + c] * p.scale, pk[ka + c], s);
        }
    } else {
        let ka = p.k_off + (j - p.sp) * p.kv_stride + slot * D;
        for (var c = 0u; c < D; c++) {
            s = fma(q[qa + c] * p.scale, k[ka + c], s);
        }
    }
    return s;
}

// (m, l) of two parts, l = 0 meaning "no admissible key yet".
fn combine(ma: f32, la: f32, mb: f32, lb: f32) -> vec2<f32> {
    if (la == 0.0) {
        return vec2<f32>(mb, lb);
    }
    if (lb == 0.0) {
        return vec2<f32>(ma, la);
    }
    let m = max(ma, mb);
    return vec2<f32>(m, la * exp(ma - m) + lb * exp(mb - m));
}

@compute @workgroup_size(WG)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    if (PHASE == 0u) {
        let head = wg.x;
        var m = 0.0;
        var l = 0.0;
        for (var j = li; j < p.sk; j += WG) {
            if (allowed(p.query, j)) {
                let s = score(head, j);
                if (l == 0.0) {
                    m = s;
                    l = 1.0;
                } else {
                    let mn = max(m, s);
                    l = l * exp(m - mn) + exp(s - mn);
                    m = mn;
                }
            }
        }
        wm[li] = m;
        wl[li] = l;
        for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
            workgroupBarrier();
            if (li < stride) {
                let c = combine(wm[li], wl[li], wm[li + stride], wl[li + stride]);
                wm[li] = c.x;
                wl[li] = c.y;
            }
        }
        if (li == 0u) {
            stats[2u * head] = wm[0];
            stats[2u * head + 1u] = wl[0];
        }
    } else {
        let j = (p.base + wg.x) * WG + li;
        if (j >= p.sk) {
            return;
        }
        var acc = 0.0;
        if (allowed(p.query, j)) {
            for (var h = 0u; h < p.heads; h++) {
                let l = stats[2u * h + 1u];
                if (l > 0.0) {
                    let e = exp(score(h, j) - stats[2u * h]);
                    acc = fma(e, 1.0 / (l * f32(p.heads)), acc);
                }
            }
        }
        out[p.out_off + j] = acc;
    }
}

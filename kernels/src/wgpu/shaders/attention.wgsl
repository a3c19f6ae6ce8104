// out = softmax(scale · q kᵀ + mask) v for one block of ROWS (query, head) rows that read
// one kv head, with an online (flash-style) softmax in f32: keys are visited in tiles of BK
// through workgroup memory, and only the running max, normaliser and output accumulator of
// each row persist between tiles.
//
// Rows (the GQA/MQA sharing): workgroup (x, y) serves head group y, the `count` present
// query heads `first .. first + count` that read kv slot info[first] (a GQA group; every
// head under MQA). Its rows are the group's (query i, head h) pairs numbered query-major,
// t = i · count + h, from t0 = (block0 + x) · ROWS to t0 + ROWS: a block of ROWS / count
// consecutive queries with all the group's heads, which load each K/V tile once. A group
// wider than ROWS heads is cut the same way: one query's heads run on over several
// workgroups, each sharing its tile loads among its ROWS rows. A workgroup past its group's
// sq · count pairs (groups differ once heads are pruned) returns at once.
//
// Prepended constants (the variant): D (head_dim), ROWS (rows per workgroup), BK (keys per
// tile), MASK (0 full, 1 causal, 2 block groups), HAS_VALID (per-key validity).
//
// Keys 0 .. sp come from the prefix buffers pk / pv (token-major, offset 0), keys sp .. sk
// from k / v at their offsets; both have kv_stride floats per token, the kv slot of a head
// at columns slot·D .. slot·D + D. `info` holds u32 words: the kv slot of every present
// head (from 0), then, at their offsets, the key validity, the query groups, the key groups
// and the head groups (first, count) of this kernel's grid.
//
// Threads: TPR threads per row; in the score step thread t of a row computes the keys t,
// t + TPR, …; in the value step it owns the output channels t, t + TPR, ….
// A row with no admissible key is written as zeros.

const TPR: u32 = 8u;
const WG: u32 = ROWS * TPR;
// Row strides of the tiles, one past the row length so that neighbouring rows fall in
// different banks.
const DS: u32 = D + 1u;
const PS: u32 = BK + 1u;
// Output channels per thread.
const NC: u32 = (D + TPR - 1u) / TPR;

struct Params {
    sq: u32,
    sk: u32,
    sp: u32,
    q_stride: u32,
    kv_stride: u32,
    q_off: u32,
    k_off: u32,
    v_off: u32,
    out_off: u32,
    block0: u32,
    causal: u32,
    valid_off: u32,
    qg_off: u32,
    kg_off: u32,
    scale: f32,
    group_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> pk: array<f32>;
@group(0) @binding(3) var<storage, read> pv: array<f32>;
@group(0) @binding(4) var<storage, read> k: array<f32>;
@group(0) @binding(5) var<storage, read> v: array<f32>;
@group(0) @binding(6) var<storage, read> info: array<u32>;
@group(0) @binding(7) var<storage, read_write> out: array<f32>;

var<workgroup> qs: array<f32, ROWS * DS>;
var<workgroup> kvs: array<f32, BK * DS>;
var<workgroup> ss: array<f32, ROWS * PS>;
var<workgroup> ok: array<u32, ROWS * PS>;
var<workgroup> ps: array<f32, ROWS * PS>;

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

fn load_k(j: u32, slot: u32, c: u32) -> f32 {
    if (j < p.sp) {
        return pk[j * p.kv_stride + slot * D + c];
    }
    return k[p.k_off + (j - p.sp) * p.kv_stride + slot * D + c];
}

fn load_v(j: u32, slot: u32, c: u32) -> f32 {
    if (j < p.sp) {
        return pv[j * p.kv_stride + slot * D + c];
    }
    return v[p.v_off + (j - p.sp) * p.kv_stride + slot * D + c];
}

@compute @workgroup_size(WG)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let first = info[p.group_off + 2u * wg.y];
    let count = info[p.group_off + 2u * wg.y + 1u];
    let pairs = p.sq * count;
    let t0 = (p.block0 + wg.x) * ROWS;
    if (t0 >= pairs) {
        return;
    }
    let slot = info[first];
    let r = li / TPR;
    let t = li % TPR;
    let live = t0 + r < pairs;
    let i = (t0 + r) / count;
    let head = first + (t0 + r) % count;

    // The block's queries, pre-scaled (rows past the group's pairs are zero).
    for (var e = li; e < ROWS * D; e += WG) {
        let rr = t0 + e / D;
        let c = e % D;
        var x = 0.0;
        if (rr < pairs) {
            x = q[p.q_off + (rr / count) * p.q_stride + (first + rr % count) * D + c] * p.scale;
        }
        qs[(e / D) * DS + c] = x;
    }

    // Under a causal mask, keys past the block's last query are masked for all its rows.
    var kend = p.sk;
    if (MASK == 1u) {
        let last = (min(t0 + ROWS, pairs) - 1u) / count;
        kend = min(p.causal + last + 1u, p.sk);
    }

    var m = 0.0;
    var l = 0.0;
    var seen = false;
    var acc: array<f32, NC>;
    for (var j0 = 0u; j0 < kend; j0 += BK) {
        // The queries are stored, and every thread is done with the previous tile.
        workgroupBarrier();
        for (var e = li; e < BK * D; e += WG) {
            let kk = e / D;
            let c = e % D;
            let j = j0 + kk;
            var x = 0.0;
            if (j < kend) {
                x = load_k(j, slot, c);
            }
            kvs[kk * DS + c] = x;
        }
        workgroupBarrier();
        for (var kk = t; kk < BK; kk += TPR) {
            let j = j0 + kk;
            var s = 0.0;
            for (var c = 0u; c < D; c++) {
                s = fma(qs[r * DS + c], kvs[kk * DS + c], s);
            }
            ss[r * PS + kk] = s;
            ok[r * PS + kk] = select(0u, 1u, live && j < kend && allowed(i, j));
        }
        workgroupBarrier();
        // The values replace the keys (all scores are taken).
        for (var e = li; e < BK * D; e += WG) {
            let kk = e / D;
            let c = e % D;
            let j = j0 + kk;
            var x = 0.0;
            if (j < kend) {
                x = load_v(j, slot, c);
            }
            kvs[kk * DS + c] = x;
        }
        // The row's tile maximum (every thread of the row computes the same one).
        var tmax = 0.0;
        var has = false;
        for (var kk = 0u; kk < BK; kk++) {
            if (ok[r * PS + kk] != 0u) {
                let s = ss[r * PS + kk];
                tmax = select(s, max(tmax, s), has);
                has = true;
            }
        }
        var m_new = m;
        var corr = 1.0;
        if (has) {
            if (seen) {
                m_new = max(m, tmax);
                corr = exp(m - m_new);
            } else {
                m_new = tmax;
                corr = 0.0;
            }
        }
        for (var kk = t; kk < BK; kk += TPR) {
            var e = 0.0;
            if (ok[r * PS + kk] != 0u) {
                e = exp(ss[r * PS + kk] - m_new);
            }
            ps[r * PS + kk] = e;
        }
        workgroupBarrier();
        if (has) {
            var tsum = 0.0;
            for (var kk = 0u; kk < BK; kk++) {
                tsum += ps[r * PS + kk];
            }
            l = l * corr + tsum;
            m = m_new;
            seen = true;
            for (var u = 0u; u < NC; u++) {
                let c = t + TPR * u;
                if (c < D) {
                    var a = acc[u] * corr;
                    for (var kk = 0u; kk < BK; kk++) {
                        a = fma(ps[r * PS + kk], kvs[kk * DS + c], a);
                    }
                    acc[u] = a;
                }
            }
        }
    }

    if (live) {
        var inv = 0.0;
        if (l > 0.0) {
            inv = 1.0 / l;
        }
        for (var u = 0u; u < NC; u++) {
            let c = t + TPR * u;
            if (c < D) {
                out[p.out_off + i * p.q_stride + head * D + c] = acc[u] * inv;
            }
        }
    }
}

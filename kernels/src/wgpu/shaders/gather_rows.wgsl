// out[out_off + i·cols + c] = src[src_off + ids[i]·cols + c] (× scale with HAS_SCALE), for
// i < rows: a sequence shortened to its kept tokens, or token embeddings looked up in a
// table. With SCATTER the reverse, out[out_off + ids[i]·cols + c] = src[src_off + i·cols + c]:
// recomputed tokens written into a whole sequence. The ids were checked against the row
// count on the host.
//
// Prepended constants (the variant): SRC_DTYPE (0 f32, 1 bf16, 2 f16: the source is read
// as stored, two 16-bit elements per u32 word), HAS_SCALE, SCATTER.
// 2-D grid over the rows · cols outputs, as in elementwise.wgsl.

struct Params {
    rows: u32,
    cols: u32,
    src_off: u32,
    out_off: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read> ids: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn load(i: u32) -> f32 {
    return decode(src[stored_word(i, SRC_DTYPE)], i, SRC_DTYPE);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let e = (wg.y * nwg.x + wg.x) * 256u + li;
    if (e >= p.rows * p.cols) {
        return;
    }
    let r = e / p.cols;
    let c = e % p.cols;
    if (SCATTER) {
        out[p.out_off + ids[r] * p.cols + c] = load(p.src_off + e);
        return;
    }
    var v = load(p.src_off + ids[r] * p.cols + c);
    if (HAS_SCALE) {
        v = v * p.scale;
    }
    out[p.out_off + e] = v;
}

// Rotate-half RoPE in place over x = [positions × heads × d], one thread per rotated pair:
// for i < h = d/2,
//   x[i]     ← x[i]·cos − x[i + h]·sin
//   x[i + h] ← x[i + h]·cos + x[i]·sin
// with cos/sin of the token's position from the table (cos at `cos_off + t·h + i`, sin at
// `sin_off + t·h + i`). Pairs past 65535 · 256 continue on the grid's y axis.

struct Params {
    pairs: u32,
    heads: u32,
    half: u32,
    x_off: u32,
    cos_off: u32,
    sin_off: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> table: array<f32>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let e = (wg.y * nwg.x + wg.x) * 256u + li;
    if (e >= p.pairs) {
        return;
    }
    let per_token = p.heads * p.half;
    let t = e / per_token;
    let r = e - t * per_token;
    let head = r / p.half;
    let i = r - head * p.half;
    let base = p.x_off + (t * p.heads + head) * 2u * p.half;
    let c = table[p.cos_off + t * p.half + i];
    let s = table[p.sin_off + t * p.half + i];
    let x1 = x[base + i];
    let x2 = x[base + i + p.half];
    x[base + i] = x1 * c - x2 * s;
    x[base + i + p.half] = x2 * c + x1 * s;
}

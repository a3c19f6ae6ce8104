// out[o_off + t] = ⟨a_t, b_t⟩ / (‖a_t‖·‖b_t‖) for token (row) t of a and b (dim columns),
// clamped to [−1, 1]; both rows zero → 1, exactly one zero → 0 (the CPU kernel's rules).
// One workgroup per token: each of its 256 threads accumulates the three sums over the
// columns it strides across, then the partial sums are folded pairwise in shared memory.
// Tokens are laid out on a 2-D grid of workgroups (t = group.y · groups.x + group.x).

struct Params {
    n: u32,
    dim: u32,
    a_off: u32,
    b_off: u32,
    o_off: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

const WG: u32 = 256u;

var<workgroup> s_dot: array<f32, 256>;
var<workgroup> s_na: array<f32, 256>;
var<workgroup> s_nb: array<f32, 256>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let t = wg.y * nwg.x + wg.x;
    if (t >= p.n) {
        return;
    }
    let ra = p.a_off + t * p.dim;
    let rb = p.b_off + t * p.dim;
    var d = 0.0;
    var na = 0.0;
    var nb = 0.0;
    for (var j = li; j < p.dim; j += WG) {
        let x = a[ra + j];
        let y = b[rb + j];
        d = fma(x, y, d);
        na = fma(x, x, na);
        nb = fma(y, y, nb);
    }
    s_dot[li] = d;
    s_na[li] = na;
    s_nb[li] = nb;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (li < s) {
            s_dot[li] += s_dot[li + s];
            s_na[li] += s_na[li + s];
            s_nb[li] += s_nb[li + s];
        }
        workgroupBarrier();
    }
    if (li == 0u) {
        let dot = s_dot[0];
        let za = s_na[0] == 0.0;
        let zb = s_nb[0] == 0.0;
        var c: f32;
        if (za && zb) {
            c = 1.0;
        } else if (za || zb) {
            c = 0.0;
        } else {
            c = clamp(dot / (sqrt(s_na[0]) * sqrt(s_nb[0])), -1.0, 1.0);
        }
        out[p.o_off + t] = c;
    }
}

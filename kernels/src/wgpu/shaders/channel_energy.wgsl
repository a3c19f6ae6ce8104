// energy[e_off + c] += Σ_j x[x_off + j·cols + c]² over the rows j (EAP's channel energy):
// one thread per column, rows summed in order.

struct Params {
    rows: u32,
    cols: u32,
    x_off: u32,
    e_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> energy: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.cols) {
        return;
    }
    var s = 0.0;
    for (var j = 0u; j < p.rows; j++) {
        let v = x[p.x_off + j * p.cols + c];
        s = fma(v, v, s);
    }
    energy[p.e_off + c] += s;
}

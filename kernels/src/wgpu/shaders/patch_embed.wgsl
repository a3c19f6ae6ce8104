// ViT patch embedding, Conv2d(C, D, kernel = stride = p) as one GEMM that gathers its
// left operand straight from the image (no im2col buffer):
//   y[n, d] = Σ_t patch(n, t) · W[d, t] (+ bias[d]),
// where patch n = gy·gw + gx (row-major over the grid) and column t = c·p·p + ky·p + kx
// reads image[(c·H + gy·p + ky)·W + gx·p + kx] of the C × H × W image at `img_off`.
// W is the Conv2d weight flattened to [D, C·p·p], row-major, in W_DTYPE (0 f32, 1 bf16,
// 2 f16, two 16-bit values per u32 word); the bias is in B_DTYPE when HAS_BIAS.
// Tiling as the linear GEMM: a 16 × 16 workgroup computes a 64 × 64 block of y, each
// thread 4 × 4 outputs strided by 16, over the reduction in steps of 16.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    img_off: u32,
    y_off: u32,
    gw: u32,
    psize: u32,
    height: u32,
    width: u32,
    b_off: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> img: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn load_w(i: u32) -> f32 {
    return decode(w[stored_word(i, W_DTYPE)], i, W_DTYPE);
}

fn load_bias(i: u32) -> f32 {
    return decode(bias[stored_word(i, B_DTYPE)], i, B_DTYPE);
}

// Element t of patch `n`'s flattened C × p × p window.
fn load_patch(n: u32, t: u32) -> f32 {
    let gy = n / p.gw;
    let gx = n - gy * p.gw;
    let pp = p.psize * p.psize;
    let c = t / pp;
    let r = t - c * pp;
    let ky = r / p.psize;
    let kx = r - ky * p.psize;
    let row = c * p.height + gy * p.psize + ky;
    return img[p.img_off + row * p.width + gx * p.psize + kx];
}

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> xs: array<array<f32, 64>, 16>;
var<workgroup> ws: array<array<f32, 64>, 16>;

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        for (var t = 0u; t < 4u; t++) {
            let e = li + 256u * t;
            let r = e / BK;
            let c = e % BK;
            let gr = row0 + r;
            let gk = k0 + c;
            var v = 0.0;
            if (gr < p.m && gk < p.k) {
                v = load_patch(gr, gk);
            }
            xs[c][r] = v;
        }
        for (var t = 0u; t < 4u; t++) {
            let e = li + 256u * t;
            let nn = e / BK;
            let kk = e % BK;
            let gk = k0 + kk;
            let gn = col0 + nn;
            var v = 0.0;
            if (gk < p.k && gn < p.n) {
                v = load_w(gn * p.k + gk);
            }
            ws[kk][nn] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            var a: array<f32, 4>;
            var b: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                a[i] = xs[kk][lid.y + 16u * i];
                b[i] = ws[kk][lid.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i][j] = fma(a[i], b[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + lid.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r < p.m && c < p.n) {
                var v = acc[i][j];
                if (HAS_BIAS) {
                    v += load_bias(p.b_off + c);
                }
                y[p.y_off + r * p.n + c] = v;
            }
        }
    }
}

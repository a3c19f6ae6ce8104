//! Plain-Rust microkernel: a `4 × 8` tile, auto-vectorized at the crate's baseline target.
//! Generic over the tile so that tests can run the driver with the geometry of the SIMD
//! kernels (in particular AVX-512's, which this development machine cannot execute).

pub(crate) const MR: usize = 4;
pub(crate) const NR: usize = 8;

/// `C[0..MR, 0..NR] (+)= Σ_k A[k, 0..MR]ᵀ · B[k, 0..NR]` over packed panels (`MR`, `NR`
/// are the tile of the packing the driver used).
///
/// # Safety
/// `a` points to `kc · MR` floats, `b` to `kc · NR` floats, and `c` to an `MR × NR` tile
/// with row stride `ldc` that is valid for reads and writes.
pub(crate) unsafe fn kernel<const MR: usize, const NR: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    // SAFETY: the caller guarantees the panel lengths stated above.
    let (a, b) = unsafe {
        (
            std::slice::from_raw_parts(a, kc * MR),
            std::slice::from_raw_parts(b, kc * NR),
        )
    };
    let mut acc = [[0.0f32; NR]; MR];
    for (ak, bk) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        for i in 0..MR {
            let ai = ak[i];
            for j in 0..NR {
                acc[i][j] += ai * bk[j];
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: row `i < MR` of the tile is valid for `NR` floats (caller contract).
        let crow = unsafe { std::slice::from_raw_parts_mut(c.add(i * ldc), NR) };
        if accumulate {
            for (cv, &v) in crow.iter_mut().zip(row) {
                *cv += v;
            }
        } else {
            crow.copy_from_slice(row);
        }
    }
}

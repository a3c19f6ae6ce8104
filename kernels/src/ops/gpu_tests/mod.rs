//! Every op on a GPU (the wgpu backend) against the CPU, on awkward shapes, with the
//! errors for bad operands; one file per kernel family. This module holds what they share:
//! the device, inputs, and the comparison with the CPU.
//!
//! The tests run on the adapter wgpu picks (lavapipe, Mesa's Vulkan software device, on a
//! machine without a GPU). Where wgpu finds no adapter they say so on stderr and return —
//! unless `ECOVLA_REQUIRE_WGPU` is set, as CI sets it, where that is a failure.

use std::sync::OnceLock;

use crate::{DType, Device, Packing, Param, Tensor};

/// The shared GPU device, or `None` (with the reason printed) where there is none.
pub(super) fn gpu() -> Option<&'static Device> {
    static GPU: OnceLock<Option<Device>> = OnceLock::new();
    GPU.get_or_init(|| crate::wgpu::testing::device_or_skip("the GPU kernel tests"))
        .as_ref()
}

pub(super) fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

pub(super) fn stored(shape: Vec<usize>, v: &[f32], dtype: DType) -> Tensor {
    match dtype {
        DType::F32 => Tensor::from_f32(shape, v).unwrap(),
        DType::BF16 => {
            let b: Vec<half::bf16> = v.iter().map(|&x| half::bf16::from_f32(x)).collect();
            Tensor::from_bf16(shape, &b).unwrap()
        }
        _ => {
            let h: Vec<half::f16> = v.iter().map(|&x| half::f16::from_f32(x)).collect();
            Tensor::from_f16(shape, &h).unwrap()
        }
    }
}

pub(super) fn prepared<P: Param>(mut p: P, dev: &Device) -> P {
    p.prepare(dev, Packing::InPlace).unwrap();
    p
}

/// `|a − b| ≤ tol · (1 + |b|)` everywhere: f32 sums in another order.
pub(super) fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{what}: element {i}: gpu {g}, cpu {w}"
        );
    }
}

mod attention;
mod elementwise;
mod gemm;
mod memory;
mod norm;
mod patch;
mod rope;

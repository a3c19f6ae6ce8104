//! What the GPU kernel tests share: the device, inputs, and the comparison with the CPU.
//!
//! The tests run on the adapter wgpu picks (lavapipe, Mesa's Vulkan software device, on a
//! machine without a GPU). Where wgpu finds no adapter they say so on stderr and return —
//! unless `ECOVLA_REQUIRE_WGPU` is set, as CI sets it, where that is a failure.

use std::sync::OnceLock;

use super::AdapterRequest;
use crate::{DType, Device, Packing, Param, Tensor};

/// The shared GPU device, or `None` (with the reason printed) where there is none.
pub(crate) fn gpu() -> Option<&'static Device> {
    static GPU: OnceLock<Result<Device, String>> = OnceLock::new();
    let dev =
        GPU.get_or_init(|| Device::wgpu(&AdapterRequest::default()).map_err(|e| e.to_string()));
    match dev {
        Ok(d) => Some(d),
        Err(e) if std::env::var_os("ECOVLA_REQUIRE_WGPU").is_some() => {
            panic!("ECOVLA_REQUIRE_WGPU is set but no wgpu device opened: {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED: no wgpu device on this machine ({e})");
            None
        }
    }
}

pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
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

pub(crate) fn stored(shape: Vec<usize>, v: &[f32], dtype: DType) -> Tensor {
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

pub(crate) fn prepared<P: Param>(mut p: P, dev: &Device) -> P {
    p.prepare(dev, Packing::InPlace).unwrap();
    p
}

/// `|a − b| ≤ tol · (1 + |b|)` everywhere: f32 sums in another order.
pub(crate) fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{what}: element {i}: gpu {g}, cpu {w}"
        );
    }
}

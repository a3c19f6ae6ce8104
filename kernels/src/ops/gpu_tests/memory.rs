//! The GPU's buffer pool and bind-group cache seen through tensors and ops: a freed buffer
//! is reused (zero-filled where zeros were asked for), a repeated op makes no bind group,
//! and a dropped weight's bind groups go with it. Each test opens a device of its own, so
//! the counts are its own.

use super::{prepared, values};
use crate::ops;
use crate::wgpu::AdapterRequest;
use crate::{Device, Tensor, Weight};

fn own_gpu() -> Option<Device> {
    // Skips (or fails under ECOVLA_REQUIRE_WGPU) as the shared device does.
    super::gpu()?;
    Some(Device::wgpu(&AdapterRequest::default()).unwrap())
}

fn created(dev: &Device) -> (u64, u64) {
    let c = dev.transfer_counts().unwrap();
    (c.buffers_created, c.bind_groups_created)
}

#[test]
fn a_freed_buffer_is_reused_and_zeros_are_zeros() {
    let Some(dev) = own_gpu() else { return };
    let ones = vec![1.0f32; 1000];
    let t = Tensor::from_f32(vec![1000], &ones)
        .unwrap()
        .to_device(&dev)
        .unwrap();
    assert_eq!(t.to_f32_vec().unwrap(), ones);
    drop(t);
    let before = created(&dev);
    // Same size class (1000 and 990 floats both round to 4 KiB): the freed buffer.
    let z = Tensor::zeros(&dev, &[990]).unwrap();
    assert_eq!(
        created(&dev).0,
        before.0,
        "a buffer was created, not reused"
    );
    assert!(z.to_f32_vec().unwrap().iter().all(|&v| v == 0.0));
    // Growing within the class keeps the values and zero-fills the new part.
    let mut z = Tensor::from_f32(vec![3], &[5.0, 6.0, 7.0])
        .unwrap()
        .to_device(&dev)
        .unwrap();
    z.resize(&dev, &[6]).unwrap();
    assert_eq!(z.to_f32_vec().unwrap(), [5.0, 6.0, 7.0, 0.0, 0.0, 0.0]);
    // A clone is a copy in a buffer of its own.
    let c = z.clone();
    z.resize(&dev, &[0]).unwrap();
    z.resize(&dev, &[6]).unwrap();
    assert_eq!(c.to_f32_vec().unwrap(), [5.0, 6.0, 7.0, 0.0, 0.0, 0.0]);
    assert!(z.to_f32_vec().unwrap().iter().all(|&v| v == 0.0));
}

#[test]
fn a_repeated_op_makes_no_buffer_or_bind_group() {
    let Some(dev) = own_gpu() else { return };
    let (m, k, n) = (5, 33, 17);
    let w = prepared(
        Weight::linear(
            "w",
            Tensor::from_f32(vec![n, k], &values(n * k, 1)).unwrap(),
        )
        .unwrap(),
        &dev,
    );
    let step = |seed| {
        // A host input (uploaded for the op), a device output, a read-back.
        let x = Tensor::from_f32(vec![m, k], &values(m * k, seed)).unwrap();
        let mut y = Tensor::zeros(&dev, &[m, n]).unwrap();
        ops::linear(&dev, x.view(), &w, None, None, y.view_mut()).unwrap();
        y.to_f32_vec().unwrap()
    };
    let first = step(2);
    let warm = created(&dev);
    for _ in 0..3 {
        assert_eq!(step(2), first);
    }
    assert_eq!(
        created(&dev),
        warm,
        "(buffers, bind groups) created by repeats"
    );
}

/// Bind groups the device holds in its cache.
fn cached_bind_groups(dev: &Device) -> usize {
    match dev.backend() {
        crate::device::Backend::Wgpu(g) => g.cached_bind_groups(),
        crate::device::Backend::Cpu(_) => unreachable!("a wgpu device"),
    }
}

#[test]
fn dropping_a_weight_drops_its_bind_groups() {
    let Some(dev) = own_gpu() else { return };
    let (m, k, n) = (3, 8, 4);
    let x = Tensor::from_f32(vec![m, k], &values(m * k, 3))
        .unwrap()
        .to_device(&dev)
        .unwrap();
    let mut y = Tensor::zeros(&dev, &[m, n]).unwrap();
    let w = |seed| {
        let v = values(n * k, seed);
        prepared(
            Weight::linear("w", Tensor::from_f32(vec![n, k], &v).unwrap()).unwrap(),
            &dev,
        )
    };
    let (a, b) = (w(4), w(5));
    ops::linear(&dev, x.view(), &a, None, None, y.view_mut()).unwrap();
    ops::linear(&dev, x.view(), &b, None, None, y.view_mut()).unwrap();
    dev.synchronize().unwrap();
    let both = cached_bind_groups(&dev);
    // A cached group holds its buffers: the dropped weight's group must go, or its GPU
    // memory would outlive it.
    drop(a);
    assert_eq!(cached_bind_groups(&dev), both - 1);
    drop(b);
    assert_eq!(cached_bind_groups(&dev), both - 2);
}

/// A GPU tensor's rows do not split into host views: the error says why, and the tensor
/// is unchanged.
#[test]
fn a_gpu_tensor_view_does_not_split() {
    let Some(dev) = own_gpu() else { return };
    let mut t = Tensor::from_f32(vec![2, 2], &[1.0, 2.0, 3.0, 4.0])
        .unwrap()
        .to_device(&dev)
        .unwrap();
    let e = t
        .view_mut()
        .split_rows_at(1)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("split_rows_at") && e.contains("GPU tensor"),
        "{e}"
    );
    assert_eq!(t.to_f32_vec().unwrap(), [1.0, 2.0, 3.0, 4.0]);
}

//! GPU RoPE against the CPU device: odd sequence lengths and head counts, tables from θ and
//! from explicit frequencies, q/k as column-blocks of a row range, a table built for another
//! device, and the CPU's errors.

use super::{assert_close, gpu, values};
use crate::ops::{self, Rope};
use crate::{Device, KernelError, Tensor};

fn on(d: &Device, shape: &[usize], v: &[f32]) -> Tensor {
    Tensor::from_f32(shape.to_vec(), v)
        .unwrap()
        .to_device(d)
        .unwrap()
}

/// Positions with an offset and a repeat, as π0.5's `cumsum(mask) − 1` makes.
fn positions(seq: usize) -> Vec<i64> {
    (0..seq as i64).map(|i| 3 + i - (i > 4) as i64).collect()
}

#[test]
fn rope_matches_the_cpu_on_awkward_shapes_and_row_ranges() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &(seq, heads, d, theta) in &[
        (1usize, 1usize, 2usize, 10_000.0f32),
        (7, 3, 24, 10_000.0),
        (63, 8, 256, 10_000.0),
        (65, 2, 64, 500_000.0),
        (257, 5, 126, 10_000.0),
    ] {
        let pos = positions(seq);
        let width = heads * d;
        let x = values((seq + 3) * width, (seq * d) as u64);
        for explicit in [false, true] {
            let run = |dev: &Device| {
                let rope = if explicit {
                    // bf16-rounded frequencies, as LeRobot's π0.5 forms them.
                    let f: Vec<f32> = (0..d / 2)
                        .map(|i| theta.powf(-2.0 * i as f32 / d as f32))
                        .map(|v| half::bf16::from_f32(v).to_f32())
                        .collect();
                    Rope::with_inv_freq(dev, &pos, &f).unwrap()
                } else {
                    Rope::new(dev, &pos, d, theta).unwrap()
                };
                let mut t = on(dev, &[seq + 3, width], &x);
                ops::apply_rope(dev, t.rows_mut(2..2 + seq).unwrap(), heads, &rope).unwrap();
                t.to_f32_vec().unwrap()
            };
            assert_close(
                &run(gpu),
                &run(&cpu),
                1e-5,
                &format!("rope seq{seq} heads{heads} d{d} explicit={explicit}"),
            );
        }
    }
}

/// A table built for the CPU (or another device) is uploaded for the call; host memory is
/// rotated in place and read back.
#[test]
fn a_table_of_another_device_and_host_memory_work() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (seq, heads, d) = (9, 3, 40);
    let pos = positions(seq);
    let x = values(seq * heads * d, 5);
    let cpu_rope = Rope::new(&cpu, &pos, d, 10_000.0).unwrap();
    let mut want = x.clone();
    ops::apply_rope(
        &cpu,
        crate::ViewMut::host(&mut want, heads * d).unwrap(),
        heads,
        &cpu_rope,
    )
    .unwrap();
    let mut got = on(gpu, &[seq, heads * d], &x);
    ops::apply_rope(gpu, got.view_mut(), heads, &cpu_rope).unwrap();
    assert_close(
        &got.to_f32_vec().unwrap(),
        &want,
        1e-5,
        "cpu table on the gpu",
    );
    let gpu_rope = Rope::new(gpu, &pos, d, 10_000.0).unwrap();
    let mut host = x.clone();
    ops::apply_rope(
        gpu,
        crate::ViewMut::host(&mut host, heads * d).unwrap(),
        heads,
        &gpu_rope,
    )
    .unwrap();
    assert_close(&host, &want, 1e-5, "host memory on the gpu");
    assert_ne!(host, x, "the rotation changed something");
}

#[test]
fn bad_operands_give_the_cpu_errors() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let errors = |dev: &Device| -> Vec<KernelError> {
        let rope = Rope::new(dev, &[0, 1, 7], 16, 10_000.0).unwrap();
        let mut short = Tensor::zeros(dev, &[3, 31]).unwrap();
        let mut wide = Tensor::zeros(dev, &[3, 48]).unwrap();
        let mut few = Tensor::zeros(dev, &[2, 32]).unwrap();
        vec![
            ops::apply_rope(dev, short.view_mut(), 2, &rope).unwrap_err(),
            ops::apply_rope(dev, wide.view_mut(), 2, &rope).unwrap_err(),
            ops::apply_rope(dev, few.view_mut(), 2, &rope).unwrap_err(),
            ops::apply_rope(dev, few.view_mut(), 0, &rope).unwrap_err(),
        ]
    };
    let (got, want) = (errors(gpu), errors(&cpu));
    assert_eq!(got, want);
    assert!(matches!(
        got[0],
        KernelError::Length {
            op: "apply_rope",
            operand: "x",
            ..
        }
    ));
    // No heads and no positions: nothing to rotate, as on the CPU.
    let rope = Rope::new(gpu, &[], 16, 10_000.0).unwrap();
    let mut none = Tensor::zeros(gpu, &[0, 32]).unwrap();
    ops::apply_rope(gpu, none.view_mut(), 2, &rope).unwrap();
    gpu.synchronize().unwrap();
}

//! Tensor construction, conversion and shape errors.

use super::*;
use crate::{Device, FloatDType};

#[test]
fn f32_round_trip_and_view() {
    let t = Tensor::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
    assert_eq!(t.shape(), &[2, 3]);
    assert_eq!(t.numel(), 6);
    assert_eq!(t.bytes().unwrap().len(), 24);
    let v = t.weight_view().unwrap();
    assert_eq!(v.dtype(), FloatDType::F32);
    assert_eq!(v.get(4), 5.0);
    assert_eq!(t.to_f32_vec().unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
}

#[test]
fn bf16_stays_bf16() {
    let data: Vec<half::bf16> = [1.5f32, -2.0, 0.25]
        .iter()
        .map(|&x| half::bf16::from_f32(x))
        .collect();
    let t = Tensor::from_bf16(vec![3], &data).unwrap();
    assert_eq!(t.dtype(), DType::BF16);
    assert_eq!(t.bytes().unwrap().len(), 6);
    assert_eq!(t.weight_view().unwrap().to_f32_vec(), vec![1.5, -2.0, 0.25]);
    let up = t.to_f32().unwrap();
    assert_eq!(up.dtype(), DType::F32);
    assert_eq!(up.to_f32_vec().unwrap(), vec![1.5, -2.0, 0.25]);
}

#[test]
fn integers_convert_and_refuse_weight_view() {
    let t = Tensor::from_i64(vec![3], &[7, -2, 1 << 40]).unwrap();
    assert_eq!(t.to_i64_vec().unwrap(), vec![7, -2, 1 << 40]);
    assert_eq!(t.to_f32_vec().unwrap()[1], -2.0);
    assert!(matches!(
        t.weight_view(),
        Err(TensorError::DType {
            dtype: DType::I64,
            ..
        })
    ));
    let f = Tensor::from_f32(vec![1], &[1.0]).unwrap();
    assert!(f.to_i64_vec().is_err());
}

#[test]
fn length_and_reshape_errors() {
    assert!(matches!(
        Tensor::from_f32(vec![2, 2], &[1.0, 2.0, 3.0]),
        Err(TensorError::Length {
            expected: 16,
            found: 12,
            ..
        })
    ));
    assert!(matches!(
        Tensor::from_bytes(vec![usize::MAX, 2], DType::F32, vec![]),
        Err(TensorError::Overflow { .. })
    ));
    let t = Tensor::from_f32(vec![2, 3], &[0.0; 6]).unwrap();
    assert_eq!(t.reshape(vec![3, 2]).unwrap().shape(), &[3, 2]);
    assert!(matches!(
        t.reshape(vec![4]),
        Err(TensorError::Reshape { .. })
    ));
}

#[test]
fn scalar_has_one_element() {
    let t = Tensor::from_f32(vec![], &[1.5]).unwrap();
    assert_eq!(t.rank(), 0);
    assert_eq!(t.numel(), 1);
}

#[test]
fn buffer_range_is_checked() {
    let buf = Arc::new(Buffer::Owned(vec![0u8; 8]));
    assert!(Tensor::from_buffer(vec![2], DType::F32, buf.clone(), 0, 8).is_ok());
    assert!(Tensor::from_buffer(vec![2], DType::F32, buf.clone(), 4, 8).is_err());
    assert!(Tensor::from_buffer(vec![2], DType::F32, buf, usize::MAX, 8).is_err());
}

#[test]
fn owned_f32_is_writable_and_copied_shared_bytes_are_shared() {
    let dev = Device::cpu(Some(1));
    let mut a = Tensor::zeros(&dev, &[2, 3]).unwrap();
    assert!(a.is_writable());
    a.resize(&dev, &[3, 3]).unwrap();
    assert_eq!((a.shape(), a.numel()), (&[3usize, 3][..], 9));
    let b = a.clone();
    assert_eq!(b.to_f32_vec().unwrap(), vec![0.0; 9]);
    let shared = Tensor::from_bf16(vec![2, 2], &[half::bf16::ONE; 4]).unwrap();
    assert!(!shared.is_writable());
    let row = shared.narrow_rows(1..2).unwrap();
    assert_eq!(row.shape(), &[1, 2]);
    assert_eq!(
        row.bytes().unwrap().as_ptr(),
        shared.bytes().unwrap()[4..].as_ptr(),
        "a row range of shared bytes is not a copy"
    );
    assert!(matches!(
        shared.narrow_rows(1..3),
        Err(TensorError::Rows {
            start: 1,
            end: 3,
            ..
        })
    ));
    // A read-only tensor becomes writable zeros when a workspace reuses it.
    let mut w = shared.clone();
    w.resize(&dev, &[4]).unwrap();
    assert_eq!(
        (w.dtype(), w.to_f32_vec().unwrap()),
        (DType::F32, vec![0.0; 4])
    );
}

#[test]
fn views_select_rows_and_reshape_only_within_their_region() {
    let t = Tensor::from_f32(vec![3, 2], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
    let v = t.rows(1..3).unwrap();
    assert_eq!(v.shape(), (2, 2));
    assert_eq!(v.host_f32("test", "v").unwrap(), &[2.0, 3.0, 4.0, 5.0]);
    assert_eq!(v.reshape(1, 4).unwrap().shape(), (1, 4));
    assert!(v.reshape(3, 2).is_err());
    assert!(t.rows(2..4).is_err());
    let ro = Tensor::from_bytes(vec![2], DType::F32, vec![0; 8]).unwrap();
    let mut ro = ro;
    let e = ro.view_mut().host_f32("op", "y").unwrap_err().to_string();
    assert!(e.contains("op: operand `y`: a read-only tensor"), "{e}");
    let bf = Tensor::from_bf16(vec![2], &[half::bf16::ONE; 2]).unwrap();
    let e = bf.view().host_f32("op", "x").unwrap_err().to_string();
    assert!(e.contains("a BF16 tensor where f32 data is needed"), "{e}");
    let mut host = [1.0f32; 6];
    let mut hv = ViewMut::host(&mut host, 3).unwrap();
    hv.reborrow()
        .rows(1..2)
        .unwrap()
        .host_f32("op", "y")
        .unwrap()
        .fill(7.0);
    assert_eq!(
        hv.as_view().host_f32("op", "y").unwrap(),
        &[1.0, 1.0, 1.0, 7.0, 7.0, 7.0]
    );
    assert!(View::host(&host, 4).is_err());
}

/// A tensor's rows (or some of them) split into two views written at once from two
/// threads: each writes only its own rows; a split past the end, of a read-only tensor or
/// of a GPU tensor is an error that says which.
#[test]
fn split_rows_at_gives_two_views_written_at_once() {
    let dev = Device::cpu(Some(1));
    let mut t = Tensor::zeros(&dev, &[5, 3]).unwrap();
    let (top, bottom) = t.rows_mut(1..5).unwrap().split_rows_at(1).unwrap();
    assert_eq!((top.shape(), bottom.shape()), ((1, 3), (3, 3)));
    std::thread::scope(|s| {
        s.spawn(move || top.host_f32("test", "top").unwrap().fill(1.0));
        s.spawn(move || bottom.host_f32("test", "bottom").unwrap().fill(2.0));
    });
    let want = [[0.0; 3], [1.0; 3], [2.0; 3], [2.0; 3], [2.0; 3]].concat();
    assert_eq!(t.to_f32_vec().unwrap(), want);
    // Either half may be empty.
    let (none, all) = t.view_mut().split_rows_at(0).unwrap();
    assert_eq!((none.shape(), all.shape()), ((0, 3), (5, 3)));
    let mut host = [0.0f32; 6];
    let (a, b) = ViewMut::host(&mut host, 2)
        .unwrap()
        .split_rows_at(3)
        .unwrap();
    assert_eq!((a.len(), b.len()), (6, 0));
    let split_error = |v: ViewMut<'_>, row| v.split_rows_at(row).map(|_| ()).unwrap_err();
    let e = split_error(t.view_mut(), 6).to_string();
    let want = "ViewMut::split_rows_at: rows 6..6 of a tensor of shape [5, 3]";
    assert!(e.contains(want), "{e}");
    let mut ro = Tensor::from_bytes(vec![2, 1], DType::F32, vec![0; 8]).unwrap();
    let e = split_error(ro.view_mut(), 1).to_string();
    assert!(e.contains("read-only tensor"), "{e}");
}

//! Every op against the CPU kernel it dispatches to — bit for bit, since an op must not
//! change a model's numbers — and the errors an op gives for operands it cannot use.

use super::*;
use crate::cpu::{self, Cpu};
use crate::{
    Compute, DType, Device, FloatDType, GateUp, Indices, Isa, KernelError, MatRef, Packing, Param,
    Tensor, Weight,
};

fn values(n: usize, seed: u64) -> Vec<f32> {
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

fn bf16_tensor(shape: Vec<usize>, v: &[f32]) -> Tensor {
    let b: Vec<half::bf16> = v.iter().map(|&x| half::bf16::from_f32(x)).collect();
    Tensor::from_bf16(shape, &b).unwrap()
}

fn devices() -> Vec<(Device, Cpu)> {
    Isa::available()
        .into_iter()
        .map(|isa| {
            (
                Device::cpu_with_isa(isa, Some(2)).unwrap(),
                Cpu::with_isa(isa, Some(2)).unwrap(),
            )
        })
        .collect()
}

fn prepared(mut w: Weight, dev: &Device, packing: Packing) -> Weight {
    w.prepare(dev, packing).unwrap();
    w
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// `PackIfNoLarger` packs a weight exactly where its panels take no more memory than the
/// stored tensor: f32 weights on an f32 context, any weights on a bf16-computing one.
#[test]
fn pack_if_no_larger_packs_only_where_the_panels_are_no_larger_than_the_weight() {
    let f32_cpu = Cpu::new(Some(1));
    assert!(!Packing::InPlace.packs(FloatDType::F32, &f32_cpu));
    assert!(Packing::Pack.packs(FloatDType::BF16, &f32_cpu));
    let (n, k) = (40, 24);
    let vals = values(n * k, 11);
    let f32_weight = Tensor::from_f32(vec![n, k], &vals).unwrap();
    let bf16_weight = bf16_tensor(vec![n, k], &vals);
    let f16_weight = Tensor::from_f16(
        vec![n, k],
        &vals
            .iter()
            .map(|&x| half::f16::from_f32(x))
            .collect::<Vec<_>>(),
    )
    .unwrap();
    for compute in [Compute::F32, Compute::Bf16] {
        let cpu = match Cpu::new(Some(1)).with_compute(compute) {
            Ok(cpu) => cpu,
            Err(e) => {
                println!("skipping compute {compute}: {e}");
                continue;
            }
        };
        let dev = Device::from_cpu(Cpu::new(Some(1)).with_compute(compute).unwrap());
        for (stored, t) in [
            (FloatDType::F32, &f32_weight),
            (FloatDType::BF16, &bf16_weight),
            (FloatDType::F16, &f16_weight),
        ] {
            let want = match compute {
                Compute::F32 => stored == FloatDType::F32,
                Compute::Bf16 => true,
            };
            assert_eq!(Packing::PackIfNoLarger.packs(stored, &cpu), want);
            let linear = prepared(
                Weight::linear("w", t.clone()).unwrap(),
                &dev,
                Packing::PackIfNoLarger,
            );
            let gate_up = {
                let mut g = GateUp::new(
                    Weight::linear("gate", t.clone()).unwrap(),
                    Weight::linear("up", t.clone()).unwrap(),
                )
                .unwrap();
                g.prepare(&dev, Packing::PackIfNoLarger).unwrap();
                g
            };
            for (what, bytes) in [
                ("linear", linear.prepared_bytes()),
                ("gate/up", gate_up.prepared_bytes()),
            ] {
                assert_eq!(
                    bytes > 0,
                    want,
                    "{what} {stored:?} on {compute}: {bytes} bytes"
                );
            }
            assert_eq!(linear.packed_for(&dev), want, "{stored:?} on {compute}");
            // Panels are for one ISA: a device of another reads the stored weight.
            if let Some(other) = Isa::available().into_iter().find(|&i| i != cpu.isa()) {
                let other = Device::cpu_with_isa(other, Some(1)).unwrap();
                assert!(!linear.packed_for(&other), "{stored:?} on {other:?}");
            }
        }
    }
}

#[test]
fn linear_is_the_gemm_it_dispatches_to_for_every_form_of_its_weight() {
    let (m, k, n) = (7, 65, 33);
    let x = Tensor::from_f32(vec![m, k], &values(m * k, 1)).unwrap();
    let w_vals = values(n * k, 2);
    let b_vals = values(n, 3);
    let kept_rows: Vec<u32> = vec![0, 5, 6, 32, 17];
    let kept_cols: Vec<u32> = (0..k as u32).filter(|c| c % 3 != 1).collect();
    for (dev, cpu) in devices() {
        for store in [DType::F32, DType::BF16] {
            let wt = match store {
                DType::F32 => Tensor::from_f32(vec![n, k], &w_vals).unwrap(),
                _ => bf16_tensor(vec![n, k], &w_vals),
            };
            let bias = prepared(
                Weight::values("b", Tensor::from_f32(vec![n], &b_vals).unwrap()).unwrap(),
                &dev,
                Packing::InPlace,
            );
            let view = wt.weight_view().unwrap();
            let mat = MatRef::new(view, n, k).unwrap();
            for packing in [Packing::InPlace, Packing::Pack, Packing::PackIfNoLarger] {
                let w = prepared(Weight::linear("w", wt.clone()).unwrap(), &dev, packing);
                for kept in [None, Some(&kept_rows)] {
                    let cols = kept.map_or(n, |k| k.len());
                    let mut y = Tensor::zeros(&dev, &[m, cols]).unwrap();
                    let idx = kept.map(|k| Indices::new(&dev, k));
                    linear(&dev, x.view(), &w, Some(&bias), idx.as_ref(), y.view_mut()).unwrap();
                    let mut want = vec![0.0; m * cols];
                    let op = cpu::WeightOperand::RowMajor {
                        w: mat,
                        kept_rows: kept.map(|k| k.as_slice()),
                    };
                    cpu::gemm(
                        &cpu,
                        &x.to_f32_vec().unwrap(),
                        m,
                        op,
                        Some(&b_vals),
                        &mut want,
                    )
                    .unwrap();
                    assert_eq!(
                        bits(&y.to_f32_vec().unwrap()),
                        bits(&want),
                        "{store} {packing:?}"
                    );
                }
                // The transposed form with kept input channels.
                let wt_t = prepared(
                    Weight::linear_transposed("o", wt.clone()).unwrap(),
                    &dev,
                    packing,
                );
                let stored_t = cpu::transpose(mat).unwrap();
                for kept in [None, Some(&kept_cols)] {
                    // W is [n, k] (out n, in k): Wᵀ is stored [k, n], kept input channels.
                    let kin = kept.map_or(k, |c| c.len());
                    let xi = Tensor::from_f32(vec![m, kin], &values(m * kin, 4)).unwrap();
                    let mut y = Tensor::zeros(&dev, &[m, n]).unwrap();
                    let idx = kept.map(|c| Indices::new(&dev, c));
                    linear(&dev, xi.view(), &wt_t, None, idx.as_ref(), y.view_mut()).unwrap();
                    let mut want = vec![0.0; m * n];
                    let op = cpu::WeightOperand::Transposed {
                        wt: stored_t.as_mat(),
                        kept_cols: kept.map(|c| c.as_slice()),
                    };
                    cpu::gemm(&cpu, &xi.to_f32_vec().unwrap(), m, op, None, &mut want).unwrap();
                    assert_eq!(bits(&y.to_f32_vec().unwrap()), bits(&want));
                }
            }
        }
    }
}

/// q, k and v over one input give the bits of one `linear` each, on every ISA at two
/// threads, at a size that runs them as one call (packed or read in place, with kept rows
/// and a bias) and at one that runs them one by one; a product's error names its weight.
#[test]
fn linear_shared_input_is_one_linear_each() {
    for (m, k, ns) in [
        (130usize, 512usize, [384usize, 128, 128]),
        (7, 65, [33, 9, 9]),
    ] {
        let x = Tensor::from_f32(vec![m, k], &values(m * k, 11)).unwrap();
        let kept: Vec<u32> = (0..ns[0] as u32).filter(|c| c % 4 != 1).collect();
        for (dev, _) in devices() {
            for packing in [Packing::InPlace, Packing::Pack] {
                let ws: Vec<Weight> = ns
                    .iter()
                    .enumerate()
                    .map(|(i, &n)| {
                        let t = Tensor::from_f32(vec![n, k], &values(n * k, 20 + i as u64));
                        prepared(Weight::linear("w", t.unwrap()).unwrap(), &dev, packing)
                    })
                    .collect();
                let bias_t = Tensor::from_f32(vec![ns[0]], &values(ns[0], 30)).unwrap();
                let bias = prepared(Weight::values("b", bias_t).unwrap(), &dev, packing);
                let idx = Indices::new(&dev, &kept);
                let widths = [kept.len(), ns[1], ns[2]];
                let mut want: Vec<Tensor> = widths
                    .iter()
                    .map(|&n| Tensor::zeros(&dev, &[m, n]).unwrap())
                    .collect();
                let mut got = want.clone();
                linear(
                    &dev,
                    x.view(),
                    &ws[0],
                    Some(&bias),
                    Some(&idx),
                    want[0].view_mut(),
                )
                .unwrap();
                for i in 1..3 {
                    linear(&dev, x.view(), &ws[i], None, None, want[i].view_mut()).unwrap();
                }
                let [g0, g1, g2] = &mut got[..] else {
                    unreachable!()
                };
                let products = vec![
                    LinearProduct {
                        w: &ws[0],
                        bias: Some(&bias),
                        kept: Some(&idx),
                        y: g0.view_mut(),
                    },
                    LinearProduct {
                        w: &ws[1],
                        bias: None,
                        kept: None,
                        y: g1.view_mut(),
                    },
                    LinearProduct {
                        w: &ws[2],
                        bias: None,
                        kept: None,
                        y: g2.view_mut(),
                    },
                ];
                linear_shared_input(&dev, x.view(), products).unwrap();
                for (g, w) in got.iter().zip(&want) {
                    let what = format!("{m}x{k} {dev:?} {packing:?}");
                    assert_eq!(
                        bits(&g.to_f32_vec().unwrap()),
                        bits(&w.to_f32_vec().unwrap()),
                        "{what}"
                    );
                }
            }
        }
    }
    let dev = Device::cpu(Some(2));
    let x = Tensor::zeros(&dev, &[2, 4]).unwrap();
    let w = |name: &str| {
        let t = Tensor::from_f32(vec![3, 4], &[0.5; 12]).unwrap();
        prepared(Weight::linear(name, t).unwrap(), &dev, Packing::InPlace)
    };
    let (q, k) = (w("layers.0.q_proj.weight"), w("layers.0.k_proj.weight"));
    let (mut yq, mut yk) = (
        Tensor::zeros(&dev, &[2, 3]).unwrap(),
        Tensor::zeros(&dev, &[2, 2]).unwrap(),
    );
    let products = vec![
        LinearProduct {
            w: &q,
            bias: None,
            kept: None,
            y: yq.view_mut(),
        },
        LinearProduct {
            w: &k,
            bias: None,
            kept: None,
            y: yk.view_mut(),
        },
    ];
    let e = linear_shared_input(&dev, x.view(), products)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("layers.0.k_proj.weight") && e.contains("`y`"),
        "{e}"
    );
}

#[test]
fn an_unprepared_or_misused_weight_is_an_error_naming_it() {
    let dev = Device::cpu(Some(1));
    let x = Tensor::zeros(&dev, &[2, 4]).unwrap();
    let mut y = Tensor::zeros(&dev, &[2, 3]).unwrap();
    let w = Weight::linear(
        "layers.0.q_proj.weight",
        Tensor::from_f32(vec![3, 4], &[0.5; 12]).unwrap(),
    )
    .unwrap();
    let e = linear(&dev, x.view(), &w, None, None, y.view_mut())
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "linear: weight `layers.0.q_proj.weight` is not prepared for cpu (prepare the model's parameters once after loading)"
    );
    let v = prepared(
        Weight::values("gain", Tensor::from_f32(vec![12], &[1.0; 12]).unwrap()).unwrap(),
        &dev,
        Packing::InPlace,
    );
    let e = linear(&dev, x.view(), &v, None, None, y.view_mut())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("weight `gain`") && e.contains("not a GEMM operand"),
        "{e}"
    );
    let e =
        Weight::linear("emb", Tensor::from_i64(vec![2, 2], &[1, 2, 3, 4]).unwrap()).unwrap_err();
    assert!(e.to_string().contains("weight `emb`: dtype I64"), "{e}");
    let e = Weight::linear("vec", Tensor::from_f32(vec![4], &[1.0; 4]).unwrap()).unwrap_err();
    assert!(
        e.to_string()
            .contains("shape [4] (a linear weight is a matrix)"),
        "{e}"
    );
    // An output that is checkpoint data is refused, not written.
    let mut ro = Tensor::from_bytes(vec![2, 3], DType::F32, vec![0; 24]).unwrap();
    let w = prepared(w, &dev, Packing::InPlace);
    let e = linear(&dev, x.view(), &w, None, None, ro.view_mut())
        .unwrap_err()
        .to_string();
    assert!(e.contains("operand `y`: a read-only tensor"), "{e}");
    // A wrong output shape is the kernel's length error.
    let mut small = Tensor::zeros(&dev, &[2, 2]).unwrap();
    assert!(matches!(
        linear(&dev, x.view(), &w, None, None, small.view_mut()),
        Err(KernelError::Length { .. })
    ));
}

#[test]
fn gated_mlp_packed_or_in_place_gives_the_kernels_bits_and_energies() {
    let (m, d, c) = (9, 40, 24);
    let x = Tensor::from_f32(vec![m, d], &values(m * d, 5)).unwrap();
    let (g, u) = (values(c * d, 6), values(c * d, 7));
    let kept: Vec<u32> = vec![1, 2, 3, 10, 23];
    for (dev, cpu) in devices() {
        let gt = bf16_tensor(vec![c, d], &g);
        let ut = bf16_tensor(vec![c, d], &u);
        let gm = MatRef::new(gt.weight_view().unwrap(), c, d).unwrap();
        let um = MatRef::new(ut.weight_view().unwrap(), c, d).unwrap();
        for packing in [Packing::InPlace, Packing::Pack, Packing::PackIfNoLarger] {
            let mut w = GateUp::new(
                Weight::linear("g", gt.clone()).unwrap(),
                Weight::linear("u", ut.clone()).unwrap(),
            )
            .unwrap();
            w.prepare(&dev, packing).unwrap();
            for keep in [None, Some(&kept)] {
                let cc = keep.map_or(c, |k| k.len());
                let mut h = Tensor::zeros(&dev, &[m, cc]).unwrap();
                let mut e = Tensor::zeros(&dev, &[cc]).unwrap();
                let idx = keep.map(|k| Indices::new(&dev, k));
                let act = GateActivation::GeluTanh;
                gated_mlp(
                    &dev,
                    x.view(),
                    &w,
                    act,
                    idx.as_ref(),
                    h.view_mut(),
                    Some(e.view_mut()),
                )
                .unwrap();
                let (mut wh, mut we) = (vec![0.0; m * cc], vec![0.0; cc]);
                let xs = x.to_f32_vec().unwrap();
                let ks = keep.map(|k| k.as_slice());
                cpu::gated_mlp(&cpu, &xs, m, gm, um, ks, act, &mut wh, Some(&mut we)).unwrap();
                assert_eq!(bits(&h.to_f32_vec().unwrap()), bits(&wh), "{packing:?}");
                assert_eq!(bits(&e.to_f32_vec().unwrap()), bits(&we));
            }
        }
    }
}

#[test]
fn attention_with_and_without_a_packed_prefix_matches_the_kernel() {
    let (sq, sk, sp, hq, hkv, d) = (5, 5, 11, 4, 2, 8);
    let q = Tensor::from_f32(vec![sq, hq * d], &values(sq * hq * d, 8)).unwrap();
    let k = Tensor::from_f32(vec![sk, hkv * d], &values(sk * hkv * d, 9)).unwrap();
    let v = Tensor::from_f32(vec![sk, hkv * d], &values(sk * hkv * d, 10)).unwrap();
    let pk = Tensor::from_f32(vec![sp, hkv * d], &values(sp * hkv * d, 11)).unwrap();
    let pv = Tensor::from_f32(vec![sp, hkv * d], &values(sp * hkv * d, 12)).unwrap();
    let kept_heads = [0u32, 3];
    for (dev, cpu) in devices() {
        let heads_idx = Indices::new(&dev, &kept_heads);
        for kept in [false, true] {
            let nq = if kept { 2 } else { hq };
            let mut heads = Heads::dense(hq, hkv, d);
            if kept {
                heads.q_heads = Some(&heads_idx);
            }
            let params = AttentionParams::new(heads, Mask::Causal { offset: 0 });
            let qv = if kept {
                // The kept heads' columns of q.
                let qs = q.to_f32_vec().unwrap();
                let cols: Vec<f32> = qs
                    .chunks(hq * d)
                    .flat_map(|r| [&r[0..d], &r[3 * d..4 * d]].concat())
                    .collect();
                Tensor::from_f32(vec![sq, nq * d], &cols).unwrap()
            } else {
                q.clone()
            };
            let mut out = Tensor::zeros(&dev, &[sq, nq * d]).unwrap();
            let mut e = Tensor::zeros(&dev, &[nq * d]).unwrap();
            attention(
                &dev,
                &params,
                qv.view(),
                k.view(),
                v.view(),
                out.view_mut(),
                Some(e.view_mut()),
                None,
            )
            .unwrap();
            let cp = cpu::attention::AttentionParams {
                layout: cpu::attention::HeadLayout {
                    n_q_heads: hq,
                    n_kv_heads: hkv,
                    head_dim: d,
                    q_heads: kept.then_some(&kept_heads[..]),
                    kv: KvHeads::All,
                },
                mask: Mask::Causal { offset: 0 },
                key_valid: None,
                scale: None,
            };
            let (mut wo, mut we) = (vec![0.0; sq * nq * d], vec![0.0; nq * d]);
            let (qs, ks, vs) = (
                qv.to_f32_vec().unwrap(),
                k.to_f32_vec().unwrap(),
                v.to_f32_vec().unwrap(),
            );
            cpu::attention::attention(
                &cpu,
                &cp,
                &qs,
                &ks,
                &vs,
                sq,
                sk,
                &mut wo,
                Some(&mut we),
                None,
            )
            .unwrap();
            assert_eq!(bits(&out.to_f32_vec().unwrap()), bits(&wo));
            assert_eq!(bits(&e.to_f32_vec().unwrap()), bits(&we));

            let cache = KvCache::pack(&dev, hkv, d, pk.view(), pv.view()).unwrap();
            assert_eq!(cache.tokens(), sp);
            let params = AttentionParams::new(heads, Mask::Full);
            attention_with_prefix(
                &dev,
                &params,
                qv.view(),
                &cache,
                k.view(),
                v.view(),
                out.view_mut(),
                None,
                None,
            )
            .unwrap();
            let packed = cpu::attention::PackedKv::pack(
                &cpu,
                hkv,
                d,
                &pk.to_f32_vec().unwrap(),
                &pv.to_f32_vec().unwrap(),
                sp,
            )
            .unwrap();
            let cp = cpu::attention::AttentionParams {
                mask: Mask::Full,
                ..cp
            };
            cpu::attention::attention_with_prefix(
                &cpu, &cp, &qs, &packed, &ks, &vs, sq, sk, &mut wo, None, None,
            )
            .unwrap();
            assert_eq!(bits(&out.to_f32_vec().unwrap()), bits(&wo));
        }
    }
}

#[test]
fn norms_rope_and_patches_match_their_kernels() {
    let (rows, dim) = (6, 20);
    let xv = values(rows * dim, 13);
    let x = Tensor::from_f32(vec![rows, dim], &xv).unwrap();
    for (dev, cpu) in devices() {
        let g = prepared(
            Weight::values("g", bf16_tensor(vec![dim], &values(dim, 14))).unwrap(),
            &dev,
            Packing::InPlace,
        );
        let gview = bf16_tensor(vec![dim], &values(dim, 14));
        let mut y = Tensor::zeros(&dev, &[rows, dim]).unwrap();
        let mut want = vec![0.0; rows * dim];
        rms_norm(&dev, x.view(), Gain::OnePlus(&g), 1e-6, y.view_mut()).unwrap();
        cpu::norm::rms_norm(
            &cpu,
            &xv,
            dim,
            cpu::norm::RmsWeight::OnePlus(gview.weight_view().unwrap()),
            1e-6,
            &mut want,
        )
        .unwrap();
        assert_eq!(bits(&y.to_f32_vec().unwrap()), bits(&want));
        layer_norm(&dev, x.view(), Some(&g), Some(&g), 1e-5, y.view_mut()).unwrap();
        let gv = gview.weight_view().unwrap();
        cpu::norm::layer_norm(&cpu, &xv, dim, Some(gv), Some(gv), 1e-5, &mut want).unwrap();
        assert_eq!(bits(&y.to_f32_vec().unwrap()), bits(&want));
        let mods = Tensor::from_f32(vec![3, dim], &values(3 * dim, 15)).unwrap();
        ada_rms_norm(
            &dev,
            x.view(),
            mods.rows(0..1).unwrap(),
            mods.rows(1..2).unwrap(),
            1e-6,
            y.view_mut(),
        )
        .unwrap();
        let mv = mods.to_f32_vec().unwrap();
        cpu::norm::ada_rms_norm(
            &cpu,
            &xv,
            dim,
            &mv[..dim],
            &mv[dim..2 * dim],
            1e-6,
            &mut want,
        )
        .unwrap();
        assert_eq!(bits(&y.to_f32_vec().unwrap()), bits(&want));
        gated_residual_add(&dev, y.view_mut(), x.view(), mods.rows(2..3).unwrap()).unwrap();
        cpu::norm::gated_residual_add(&cpu, &mut want, &xv, &mv[2 * dim..], dim).unwrap();
        assert_eq!(bits(&y.to_f32_vec().unwrap()), bits(&want));

        let positions: Vec<i64> = (0..rows as i64).map(|p| 3 * p + 1).collect();
        let rope = Rope::new(&dev, &positions, 10, 10_000.0).unwrap();
        let mut r = x.clone();
        apply_rope(&dev, r.view_mut(), 2, &rope).unwrap();
        let table = cpu::rope::RopeTable::new(&positions, 10, 10_000.0).unwrap();
        let mut wr = xv.clone();
        cpu::rope::apply_rope(&cpu, &mut wr, 2, &table).unwrap();
        assert_eq!(bits(&r.to_f32_vec().unwrap()), bits(&wr));

        let grid = PatchGrid {
            channels: 3,
            height: 10,
            width: 14,
            patch: 4,
        };
        let img = Tensor::from_f32(vec![3, 10, 14], &values(3 * 140, 16)).unwrap();
        let b = prepared(
            Weight::values("pb", Tensor::from_f32(vec![5], &values(5, 18)).unwrap()).unwrap(),
            &dev,
            Packing::InPlace,
        );
        let np = grid.num_patches();
        let bv = values(5, 18);
        let pv = values(5 * 48, 17);
        let stored = [
            Tensor::from_f32(vec![5, 48], &pv).unwrap(),
            bf16_tensor(vec![5, 48], &pv),
        ];
        for (pw, packing) in stored.iter().flat_map(|t| {
            [Packing::InPlace, Packing::Pack, Packing::PackIfNoLarger].map(|p| (t, p))
        }) {
            let w = prepared(Weight::linear("patch", pw.clone()).unwrap(), &dev, packing);
            let mut out = Tensor::zeros(&dev, &[np, 5]).unwrap();
            patch_embed(&dev, img.view(), &grid, &w, Some(&b), out.view_mut()).unwrap();
            let mut wp = vec![0.0; np * 5];
            cpu::patch_embed::patch_embed(
                &cpu,
                &img.to_f32_vec().unwrap(),
                &grid,
                MatRef::new(pw.weight_view().unwrap(), 5, 48)
                    .unwrap()
                    .into(),
                Some(crate::WeightView::from_f32(&bv)),
                &mut wp,
            )
            .unwrap();
            assert_eq!(
                bits(&out.to_f32_vec().unwrap()),
                bits(&wp),
                "{} {packing:?}",
                pw.dtype()
            );
        }
    }
}

#[test]
fn elementwise_ops_and_reductions() {
    let dev = Device::cpu(Some(2));
    let mut x = Tensor::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
    let y = Tensor::from_f32(vec![2, 3], &[1.0, 1.0, 1.0, 2.0, 2.0, 2.0]).unwrap();
    add(&dev, x.view_mut(), y.view()).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [2.0, 3.0, 4.0, 6.0, 7.0, 8.0]);
    let s = prepared(
        Weight::values("ls", Tensor::from_f32(vec![3], &[0.5, 0.0, 2.0]).unwrap()).unwrap(),
        &dev,
        Packing::InPlace,
    );
    add_scaled(&dev, x.view_mut(), y.view(), &s).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [2.5, 3.0, 6.0, 7.0, 7.0, 12.0]);
    axpy(&dev, -1.0, y.view(), x.view_mut()).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [1.5, 2.0, 5.0, 5.0, 5.0, 10.0]);
    scale(&dev, x.rows_mut(1..2).unwrap(), 0.5).unwrap();
    fill(&dev, x.rows_mut(0..1).unwrap(), -1.0).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [-1.0, -1.0, -1.0, 2.5, 2.5, 5.0]);
    activate(&dev, Activation::Relu, x.view_mut()).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [0.0, 0.0, 0.0, 2.5, 2.5, 5.0]);
    copy_values(&dev, &s, x.rows_mut(0..1).unwrap()).unwrap();
    add_values(&dev, x.rows_mut(1..2).unwrap(), &s).unwrap();
    assert_eq!(x.to_f32_vec().unwrap(), [0.5, 0.0, 2.0, 3.0, 2.5, 7.0]);
    copy(&dev, y.rows(1..2).unwrap(), x.rows_mut(0..1).unwrap()).unwrap();
    assert_eq!(x.to_f32_vec().unwrap()[..3], [2.0, 2.0, 2.0]);

    let mut cat = Tensor::zeros(&dev, &[2, 6]).unwrap();
    concat_cols(&dev, &[x.view(), y.view()], cat.view_mut()).unwrap();
    assert_eq!(
        cat.to_f32_vec().unwrap(),
        [2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 3.0, 2.5, 7.0, 2.0, 2.0, 2.0]
    );
    assert!(concat_cols(&dev, &[x.rows(0..1).unwrap()], cat.view_mut()).is_err());

    let table = prepared(
        Weight::table("embed", bf16_tensor(vec![4, 3], &values(12, 19))).unwrap(),
        &dev,
        Packing::InPlace,
    );
    let mut rows = Tensor::zeros(&dev, &[2, 3]).unwrap();
    embedding(&dev, &table, &[3, 1], Some(2.0), rows.view_mut()).unwrap();
    let tv = table.stored().to_f32_vec().unwrap();
    let want: Vec<f32> = [&tv[9..12], &tv[3..6]]
        .concat()
        .iter()
        .map(|v| v * 2.0)
        .collect();
    assert_eq!(rows.to_f32_vec().unwrap(), want);
    assert!(matches!(
        embedding(&dev, &table, &[4], None, rows.rows_mut(0..1).unwrap()),
        Err(KernelError::IndexOutOfRange {
            index: 4,
            dim: 4,
            ..
        })
    ));

    let cpu = Cpu::new(Some(2));
    let a = Tensor::from_f32(vec![5, 4], &values(20, 20)).unwrap();
    let b = Tensor::from_f32(vec![5, 4], &values(20, 21)).unwrap();
    let mut scratch = Tensor::default();
    let got = token_cosine(&dev, a.view(), b.view(), &mut scratch).unwrap();
    let mut per = vec![0.0; 5];
    let (av, bv) = (a.to_f32_vec().unwrap(), b.to_f32_vec().unwrap());
    let want = cpu::reduce::token_cosine(&cpu, &av, &bv, 4, &mut per).unwrap();
    assert_eq!(got.to_bits(), want.to_bits());
    assert_eq!(bits(&scratch.to_f32_vec().unwrap()), bits(&per));
    let mut e = vec![0.0f32; 4];
    channel_energy(&dev, a.view(), crate::ViewMut::host(&mut e, 4).unwrap()).unwrap();
    let mut we = vec![0.0f32; 4];
    cpu::reduce::channel_energy(&cpu, &av, &mut we).unwrap();
    assert_eq!(bits(&e), bits(&we));
}

#[test]
fn map_parts_runs_every_part_and_keeps_their_order() {
    for threads in [1, 2] {
        let dev = Device::cpu(Some(threads));
        let parts: Vec<usize> = (0..5).collect();
        let out = dev.map_parts(parts, |d, i| (i * 10, d.threads()));
        let want_threads = if threads > 1 { 1 } else { threads };
        assert_eq!(
            out,
            (0..5).map(|i| (i * 10, want_threads)).collect::<Vec<_>>()
        );
    }
}

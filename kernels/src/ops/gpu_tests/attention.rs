//! The GPU attention against the CPU device: shapes around the tiles, head layouts, masks,
//! padding, the prefix cache, the energy and received-attention outputs, and errors.

use super::{assert_close, gpu, values};
use crate::ops::{
    attention, attention_with_prefix, AttentionParams, Heads, KvCache, KvHeads, Mask,
    ReceivedAttention,
};
use crate::{Device, Indices, KernelError, Tensor, View};

const TOL: f32 = 1e-5;

/// One call: `sp` prefix keys (0: plain [`attention`]) and `sk` own keys.
#[derive(Clone, Copy)]
struct Case<'a> {
    sq: usize,
    sk: usize,
    sp: usize,
    nq: usize,
    nkv: usize,
    d: usize,
    q_heads: Option<&'a [u32]>,
    kv: KvHeads,
    mask: Mask<'a>,
    key_valid: Option<&'a [bool]>,
    scale: Option<f32>,
    /// The query row of the received attention, when it is asked for.
    received: Option<usize>,
}

impl<'a> Case<'a> {
    fn new(sq: usize, sk: usize, nq: usize, nkv: usize, d: usize) -> Self {
        Case {
            sq,
            sk,
            sp: 0,
            nq,
            nkv,
            d,
            q_heads: None,
            kv: KvHeads::All,
            mask: Mask::Full,
            key_valid: None,
            scale: None,
            received: Some(sq / 2),
        }
    }

    fn n_q_present(&self) -> usize {
        self.q_heads.map_or(self.nq, <[u32]>::len)
    }

    fn n_kv_present(&self) -> usize {
        match self.kv {
            KvHeads::SameAsQuery => self.n_q_present(),
            KvHeads::All => self.nkv,
        }
    }

    fn label(&self) -> String {
        format!(
            "sq {} sk {} sp {} heads {}/{} d {} q_heads {:?} {:?} {:?} valid {} scale {:?}",
            self.sq,
            self.sk,
            self.sp,
            self.nq,
            self.nkv,
            self.d,
            self.q_heads,
            self.kv,
            self.mask,
            self.key_valid.is_some(),
            self.scale
        )
    }
}

struct Outputs {
    out: Vec<f32>,
    energy: Vec<f32>,
    received: Vec<f32>,
}

fn tensor(dev: &Device, rows: usize, cols: usize, seed: u64, amp: f32) -> Tensor {
    let v: Vec<f32> = values(rows * cols, seed).iter().map(|x| x * amp).collect();
    Tensor::from_f32(vec![rows, cols], &v)
        .unwrap()
        .to_device(dev)
        .unwrap()
}

/// Runs `c` on `dev` with every output asked for; the energy starts from nonzero values
/// (the op adds to it).
fn run(dev: &Device, c: &Case<'_>) -> Result<Outputs, KernelError> {
    let (qs, kvs) = (c.n_q_present() * c.d, c.n_kv_present() * c.d);
    let q_idx = c.q_heads.map(|h| Indices::new(dev, h));
    let heads = Heads {
        n_q_heads: c.nq,
        n_kv_heads: c.nkv,
        head_dim: c.d,
        q_heads: q_idx.as_ref(),
        kv: c.kv,
    };
    let params = AttentionParams {
        heads,
        mask: c.mask,
        key_valid: c.key_valid,
        scale: c.scale,
    };
    let q = tensor(dev, c.sq, qs, 1, 2.0);
    let k = tensor(dev, c.sk, kvs, 2, 1.0);
    let v = tensor(dev, c.sk, kvs, 3, 1.0);
    let mut out = Tensor::zeros(dev, &[c.sq, qs]).unwrap();
    let e0: Vec<f32> = values(qs, 4).iter().map(|x| x.abs()).collect();
    let mut energy = Tensor::from_f32(vec![qs], &e0)
        .unwrap()
        .to_device(dev)
        .unwrap();
    let rows = c.received.map_or(0, |_| 2);
    let mut received = Tensor::zeros(dev, &[rows, c.sp + c.sk]).unwrap();
    let queries = c.received.map(|query| [query, c.sq - 1]);
    let probe = queries.as_ref().map(|queries| ReceivedAttention {
        queries,
        out: received.view_mut(),
    });
    if c.sp == 0 {
        attention(
            dev,
            &params,
            q.view(),
            k.view(),
            v.view(),
            out.view_mut(),
            Some(energy.view_mut()),
            probe,
        )?;
    } else {
        let pk = tensor(dev, c.sp, kvs, 5, 1.0);
        let pv = tensor(dev, c.sp, kvs, 6, 1.0);
        let cache = KvCache::pack(dev, c.n_kv_present(), c.d, pk.view(), pv.view())?;
        assert_eq!(cache.tokens(), c.sp);
        attention_with_prefix(
            dev,
            &params,
            q.view(),
            &cache,
            k.view(),
            v.view(),
            out.view_mut(),
            Some(energy.view_mut()),
            probe,
        )?;
    }
    Ok(Outputs {
        out: out.to_f32_vec().unwrap(),
        energy: energy.to_f32_vec().unwrap(),
        received: received.to_f32_vec().unwrap(),
    })
}

fn compare(gpu: &Device, cpu: &Device, c: &Case<'_>) {
    let what = c.label();
    let want = run(cpu, c).unwrap_or_else(|e| panic!("{what}: cpu: {e}"));
    let got = run(gpu, c).unwrap_or_else(|e| panic!("{what}: gpu: {e}"));
    assert_close(&got.out, &want.out, TOL, &format!("{what}: out"));
    assert_close(&got.energy, &want.energy, TOL, &format!("{what}: energy"));
    assert_close(
        &got.received,
        &want.received,
        TOL,
        &format!("{what}: received"),
    );
}

/// Key validity with every `period`-th key (from `phase`) padding.
fn padding(n: usize, period: usize, phase: usize) -> Vec<bool> {
    (0..n).map(|j| j % period != phase).collect()
}

#[test]
fn attention_matches_the_cpu_across_shapes_and_head_dims() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    // Sq/Sk on and off the tiles, each head_dim (80: not a power of two).
    let shapes = [
        (1, 1),
        (7, 17),
        (17, 7),
        (65, 65),
        (1, 257),
        (257, 17),
        (17, 257),
    ];
    for (n, &(sq, sk)) in shapes.iter().enumerate() {
        for d in [32, 64, 80] {
            // Rotate the head layouts through the shapes: MHA, GQA, MQA.
            let (nq, nkv) = [(2, 2), (4, 2), (3, 1)][(n + d / 16) % 3];
            compare(gpu, &cpu, &Case::new(sq, sk, nq, nkv, d));
        }
    }
    // The biggest call: 257 × 257 with GQA at d = 80.
    compare(gpu, &cpu, &Case::new(257, 257, 4, 2, 80));
}

#[test]
fn every_mask_with_and_without_padding_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &(sq, sk) in &[(7, 17), (65, 65), (17, 257), (257, 17)] {
        let valid = padding(sk, 3, 1);
        let qg: Vec<u32> = (0..sq as u32).map(|i| i / 5).collect();
        let kg: Vec<u32> = (0..sk as u32).map(|j| (j * 3) / 7).collect();
        let masks = [
            Mask::Full,
            Mask::Causal { offset: 0 },
            Mask::Causal {
                offset: sk.saturating_sub(sq),
            },
            Mask::Causal { offset: 3 },
            Mask::Causal { offset: 1 << 40 },
            Mask::Block {
                q_groups: &qg,
                k_groups: &kg,
            },
        ];
        for (n, mask) in masks.into_iter().enumerate() {
            for key_valid in [None, Some(&valid[..])] {
                let d = [32, 64, 80][n % 3];
                let c = Case {
                    mask,
                    key_valid,
                    received: Some((sq * 2) / 3),
                    ..Case::new(sq, sk, 4, 2, d)
                };
                compare(gpu, &cpu, &c);
            }
        }
    }
}

#[test]
fn pruned_heads_and_kv_layouts_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sq, sk) = (17, 65);
    let valid = padding(sk, 5, 2);
    for (nq, nkv, kept) in [
        (6usize, 6usize, vec![0u32, 2, 5]),
        (8, 2, vec![1, 2, 3, 6]),
        (8, 1, vec![0, 7]),
        (4, 4, vec![3]),
        // No query head left: nothing is written.
        (4, 2, vec![]),
    ] {
        let mut kvs = vec![KvHeads::All];
        if nq == nkv {
            kvs.push(KvHeads::SameAsQuery);
        }
        for kv in kvs {
            for (mask, d) in [(Mask::Full, 80), (Mask::Causal { offset: 48 }, 32)] {
                let c = Case {
                    q_heads: Some(&kept),
                    kv,
                    mask,
                    key_valid: Some(&valid),
                    scale: Some(0.3),
                    ..Case::new(sq, sk, nq, nkv, d)
                };
                compare(gpu, &cpu, &c);
            }
        }
    }
}

#[test]
fn the_prefix_cache_path_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let kept = [1u32, 2];
    for &(sq, sp, sk) in &[(1, 17, 1), (7, 65, 7), (17, 257, 17), (65, 7, 65)] {
        let total = sp + sk;
        let valid = padding(total, 4, 3);
        // π0.5's rule: the prefix one group, the block's keys later groups.
        let kg: Vec<u32> = (0..total)
            .map(|j| if j < sp { 0 } else { 1 + (j - sp) as u32 / 3 })
            .collect();
        let qg: Vec<u32> = (0..sq as u32).map(|i| 1 + i / 3).collect();
        let masks = [
            Mask::Full,
            Mask::Causal { offset: sp },
            Mask::Block {
                q_groups: &qg,
                k_groups: &kg,
            },
        ];
        for (n, mask) in masks.into_iter().enumerate() {
            let d = [32, 64, 80][n];
            let base = Case {
                sp,
                mask,
                key_valid: Some(&valid),
                received: Some(sq - 1),
                ..Case::new(sq, sk, 4, 2, d)
            };
            compare(gpu, &cpu, &base);
            // Pruned query heads over all kv heads, and MHA pruned together.
            compare(
                gpu,
                &cpu,
                &Case {
                    q_heads: Some(&kept),
                    key_valid: None,
                    ..base
                },
            );
            compare(
                gpu,
                &cpu,
                &Case {
                    nq: 4,
                    nkv: 4,
                    q_heads: Some(&kept),
                    kv: KvHeads::SameAsQuery,
                    ..base
                },
            );
        }
    }
}

#[test]
fn rows_with_no_admissible_key_are_zero() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sq, sk) = (3, 70);
    let mut first_invalid = vec![true; sk];
    first_invalid[0] = false;
    let none = vec![false; sk];
    let qg = [0u32, 1, 2];
    let kg = vec![1u32; sk];
    let cases = [
        (
            Case {
                mask: Mask::Causal { offset: 0 },
                key_valid: Some(&first_invalid[..]),
                received: Some(0),
                ..Case::new(sq, sk, 2, 2, 32)
            },
            &[0usize][..],
        ),
        (
            Case {
                mask: Mask::Block {
                    q_groups: &qg,
                    k_groups: &kg,
                },
                received: Some(0),
                ..Case::new(sq, sk, 2, 2, 32)
            },
            &[0][..],
        ),
        (
            Case {
                key_valid: Some(&none[..]),
                received: Some(1),
                ..Case::new(sq, sk, 2, 2, 32)
            },
            &[0, 1, 2][..],
        ),
    ];
    for (c, dead) in &cases {
        compare(gpu, &cpu, c);
        let got = run(gpu, c).unwrap();
        let w = 2 * 32;
        for &r in *dead {
            assert!(
                got.out[r * w..(r + 1) * w].iter().all(|&x| x == 0.0),
                "row {r}"
            );
        }
        // The first received row is the case's query; the second the last query.
        if c.received.is_some_and(|q| dead.contains(&q)) {
            assert!(got.received[..c.sp + c.sk].iter().all(|&x| x == 0.0));
        }
    }
    // No keys at all: zeros, from a row of NaNs.
    for dev in [gpu, &cpu] {
        let q = tensor(dev, 2, 32, 1, 1.0);
        let k = Tensor::zeros(dev, &[0, 32]).unwrap();
        let nan = vec![f32::NAN; 64];
        let mut out = Tensor::from_f32(vec![2, 32], &nan)
            .unwrap()
            .to_device(dev)
            .unwrap();
        let p = AttentionParams::new(Heads::dense(1, 1, 32), Mask::Full);
        attention(
            dev,
            &p,
            q.view(),
            k.view(),
            k.view(),
            out.view_mut(),
            None,
            None,
        )
        .unwrap();
        assert!(out.to_f32_vec().unwrap().iter().all(|&x| x == 0.0));
    }
}

#[test]
fn host_operands_and_row_offsets_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sq, sk, nq, nkv, d) = (9, 20, 2, 1, 64);
    let (qs, kvs) = (nq * d, nkv * d);
    // Operands are rows 3.. of larger buffers; the outputs are host memory.
    let qa = values((sq + 3) * qs, 7);
    let ka = values((sk + 3) * kvs, 8);
    let va = values((sk + 3) * kvs, 9);
    let mut results = Vec::new();
    for dev in [gpu, &cpu] {
        let on = |data: &[f32], cols: usize| {
            Tensor::from_f32(vec![data.len() / cols, cols], data)
                .unwrap()
                .to_device(dev)
                .unwrap()
        };
        let (q, k) = (on(&qa, qs), on(&ka, kvs));
        let mut out = Tensor::zeros(dev, &[sq + 5, qs]).unwrap();
        let mut energy = vec![0.5f32; qs];
        let mut received = vec![0.0f32; sk];
        let p = AttentionParams::new(Heads::dense(nq, nkv, d), Mask::Causal { offset: 11 });
        attention(
            dev,
            &p,
            q.rows(3..sq + 3).unwrap(),
            k.rows(3..sk + 3).unwrap(),
            View::host(&va[3 * kvs..], kvs).unwrap(),
            out.rows_mut(2..sq + 2).unwrap(),
            Some(crate::ViewMut::host(&mut energy, qs).unwrap()),
            Some(ReceivedAttention {
                queries: &[4],
                out: crate::ViewMut::host(&mut received, sk).unwrap(),
            }),
        )
        .unwrap();
        results.push((out.to_f32_vec().unwrap(), energy, received));
    }
    let (g, c) = (&results[0], &results[1]);
    assert_close(&g.0, &c.0, TOL, "out");
    assert!(
        g.0[..2 * qs].iter().all(|&x| x == 0.0),
        "rows before the view"
    );
    assert_close(&g.1, &c.1, TOL, "energy");
    assert_close(&g.2, &c.2, TOL, "received");
}

#[test]
fn bad_operands_give_the_cpu_errors() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sq, sk, d) = (2, 3, 8);
    let ok = Case {
        received: None,
        ..Case::new(sq, sk, 2, 2, d)
    };
    assert!(run(gpu, &ok).is_ok());
    let same = |c: &Case<'_>| {
        let (g, w) = (run(gpu, c), run(&cpu, c));
        let (g, w) = (g.err(), w.err());
        assert!(w.is_some(), "{}: the cpu accepts it", c.label());
        assert_eq!(g, w, "{}", c.label());
    };
    let g2 = [0u32; 2];
    let t2 = [true; 2];
    let bad = [
        Case::new(sq, sk, 3, 2, d),
        Case::new(sq, sk, 0, 1, d),
        Case::new(sq, sk, 2, 2, 0),
        Case {
            kv: KvHeads::SameAsQuery,
            ..Case::new(sq, sk, 4, 2, d)
        },
        Case {
            q_heads: Some(&[1, 0]),
            ..ok
        },
        Case {
            q_heads: Some(&[0, 2]),
            ..ok
        },
        Case {
            mask: Mask::Block {
                q_groups: &g2,
                k_groups: &g2,
            },
            ..ok
        },
        Case {
            key_valid: Some(&t2),
            ..ok
        },
        Case {
            scale: Some(f32::INFINITY),
            ..ok
        },
        Case {
            received: Some(sq),
            ..ok
        },
        Case {
            sp: 4,
            mask: Mask::Block {
                q_groups: &g2,
                k_groups: &g2,
            },
            ..ok
        },
    ];
    for c in &bad {
        same(c);
    }

    // Operand lengths, checked against the head layout.
    let heads = Heads::dense(2, 2, d);
    let p = AttentionParams::new(heads, Mask::Full);
    let call = |dev: &Device, qn: usize, kn: usize, on: usize, en: usize, rn: usize| {
        let q = vec![0.1f32; qn];
        let k = vec![0.2f32; kn];
        let mut out = vec![0.0f32; on];
        let mut e = vec![0.0f32; en];
        let mut r = vec![0.0f32; rn];
        attention(
            dev,
            &p,
            View::host(&q, 1).unwrap().reshape(sq, qn / sq).unwrap(),
            View::host(&k, 1).unwrap().reshape(sk, kn / sk).unwrap(),
            View::host(&k, 1).unwrap().reshape(sk, kn / sk).unwrap(),
            crate::ViewMut::host(&mut out, 1).unwrap(),
            Some(crate::ViewMut::host(&mut e, 1).unwrap()),
            Some(ReceivedAttention {
                queries: &[1],
                out: crate::ViewMut::host(&mut r, 1).unwrap(),
            }),
        )
        .err()
    };
    let (q, k, o, e, r) = (sq * 2 * d, sk * 2 * d, sq * 2 * d, 2 * d, sk);
    assert_eq!(call(gpu, q, k, o, e, r), None);
    for args in [
        (sq * d, k, o, e, r),
        (q, sk * d, o, e, r),
        (q, k, o - 1, e, r),
        (q, k, o, e + 1, r),
        (q, k, o, e, r - 1),
    ] {
        let (a, b, c2, d2, e2) = args;
        let want = call(&cpu, a, b, c2, d2, e2);
        assert!(want.is_some(), "{args:?}");
        assert_eq!(call(gpu, a, b, c2, d2, e2), want, "{args:?}");
    }
}

#[test]
fn prefix_caches_are_checked_against_the_call() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sp, sq, d) = (5, 2, 16);
    let mut errors = Vec::new();
    for dev in [gpu, &cpu] {
        let pk = tensor(dev, sp, d, 1, 1.0);
        // Packing checks the lengths and the layout.
        errors.push(
            KvCache::pack(dev, 1, d, pk.rows(0..4).unwrap(), pk.view())
                .unwrap_err()
                .to_string(),
        );
        errors.push(
            KvCache::pack(dev, 0, d, pk.view(), pk.view())
                .unwrap_err()
                .to_string(),
        );
        let cache = KvCache::pack(dev, 1, d, pk.view(), pk.view()).unwrap();
        // A call whose kv heads or head_dim differ from the cache's.
        let q = tensor(dev, sq, 4 * 8, 2, 1.0);
        let k = tensor(dev, sq, 2 * 8, 3, 1.0);
        let mut out = Tensor::zeros(dev, &[sq, 4 * 8]).unwrap();
        let p = AttentionParams::new(Heads::dense(4, 2, 8), Mask::Full);
        errors.push(
            attention_with_prefix(
                dev,
                &p,
                q.view(),
                &cache,
                k.view(),
                k.view(),
                out.view_mut(),
                None,
                None,
            )
            .unwrap_err()
            .to_string(),
        );
    }
    let (g, c) = errors.split_at(3);
    assert_eq!(g, c);
    assert!(g[2].contains("1 kv heads of 16"), "{}", g[2]);

    // A cache of one device given to a call on the other.
    let pk = tensor(&cpu, sp, d, 1, 1.0);
    let on_cpu = KvCache::pack(&cpu, 1, d, pk.view(), pk.view()).unwrap();
    let on_gpu = KvCache::pack(gpu, 1, d, pk.view(), pk.view()).unwrap();
    for (dev, cache) in [(gpu, &on_cpu), (&cpu, &on_gpu)] {
        let q = tensor(dev, sq, d, 2, 1.0);
        let mut out = Tensor::zeros(dev, &[sq, d]).unwrap();
        let p = AttentionParams::new(Heads::dense(1, 1, d), Mask::Full);
        let err = attention_with_prefix(
            dev,
            &p,
            q.view(),
            cache,
            q.view(),
            q.view(),
            out.view_mut(),
            None,
            None,
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                KernelError::Operand {
                    operand: "prefix",
                    ..
                }
            ),
            "{err}"
        );
    }
    // A cloned GPU cache reads the same keys.
    let cloned = on_gpu.clone();
    let q = tensor(gpu, sq, d, 2, 1.0);
    let mut outs = Vec::new();
    for cache in [&on_gpu, &cloned] {
        let mut out = Tensor::zeros(gpu, &[sq, d]).unwrap();
        let p = AttentionParams::new(Heads::dense(1, 1, d), Mask::Full);
        attention_with_prefix(
            gpu,
            &p,
            q.view(),
            cache,
            q.view(),
            q.view(),
            out.view_mut(),
            None,
            None,
        )
        .unwrap();
        outs.push(out.to_f32_vec().unwrap());
    }
    assert_eq!(outs[0], outs[1]);
}

#[test]
fn every_tile_shape_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (sq, sk) = (17, 65);
    let valid = padding(sk + 7, 6, 4);
    for tiles in crate::wgpu::attention::TILE_CHOICES {
        for (d, sp, mask) in [
            (32, 0, Mask::Causal { offset: 40 }),
            (80, 7, Mask::Causal { offset: 7 }),
        ] {
            let c = Case {
                sp,
                mask,
                key_valid: Some(&valid[..sp + sk]),
                received: Some(9),
                ..Case::new(sq, sk, 4, 2, d)
            };
            let knobs = crate::wgpu::attention::Knobs {
                tiles: Some(tiles),
                per_dispatch: None,
            };
            crate::wgpu::attention::with_knobs(knobs, || compare(gpu, &cpu, &c));
        }
    }
}

#[test]
fn grids_split_over_several_dispatches_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    // 65 query rows in blocks of 4 and 257 keys in groups of 64, 2 workgroups a dispatch.
    let knobs = crate::wgpu::attention::Knobs {
        tiles: Some((4, 8)),
        per_dispatch: Some(2),
    };
    for sp in [0, 17] {
        let c = Case {
            sp,
            mask: Mask::Causal { offset: 200 },
            received: Some(64),
            ..Case::new(65, 257, 2, 1, 32)
        };
        crate::wgpu::attention::with_knobs(knobs, || compare(gpu, &cpu, &c));
    }
}

#[test]
fn wide_heads_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    // Gemma's head_dim (π0.5, PaliGemma), with the smaller tiles it needs.
    let c = Case {
        mask: Mask::Causal { offset: 16 },
        ..Case::new(17, 33, 2, 1, 256)
    };
    compare(gpu, &cpu, &c);
}

/// Every mask over `sq` queries and `sk` keys (`sp` of them a prefix), padding last.
fn gqa_masks<'a>(sq: usize, sk: usize, qg: &'a [u32], kg: &'a [u32]) -> [Mask<'a>; 4] {
    [
        Mask::Full,
        Mask::Causal {
            offset: sk.saturating_sub(sq),
        },
        Mask::Causal { offset: 2 },
        Mask::Block {
            q_groups: qg,
            k_groups: kg,
        },
    ]
}

/// Groups (query heads per kv head) of 1, 2, 3, 4 and 8 and MQA, dense and pruned to
/// uneven groups (a kv head left with none), at 1, 7 and 65 queries, head_dim 64 and an odd
/// one, under every mask with and without padding.
#[test]
fn gqa_and_mqa_groups_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let sk = 37;
    let valid = padding(sk, 4, 1);
    let kg: Vec<u32> = (0..sk as u32).map(|j| (j * 3) / 7).collect();
    // (query heads, kv heads, kept query heads).
    let layouts: [(usize, usize, Option<&[u32]>); 9] = [
        (3, 3, None),
        (4, 2, None),
        (6, 2, None),
        (8, 2, None),
        (16, 2, None),
        (6, 1, None),
        // Groups of 3 and 1.
        (8, 2, Some(&[0, 1, 2, 5])),
        // Groups of 1 and 4; kv head 2 has no query head left.
        (12, 3, Some(&[1, 4, 5, 6, 7])),
        // MQA pruned, and a group of 8 beside one of 1.
        (16, 2, Some(&[0, 1, 2, 3, 4, 5, 6, 7, 15])),
    ];
    for (li, (nq, nkv, q_heads)) in layouts.into_iter().enumerate() {
        for (si, sq) in [1, 7, 65].into_iter().enumerate() {
            let qg: Vec<u32> = (0..sq as u32).map(|i| 2 + i / 3).collect();
            for (mi, mask) in gqa_masks(sq, sk, &qg, &kg).into_iter().enumerate() {
                // Padding and head_dim alternate over the layouts for each mask and sq.
                let c = Case {
                    q_heads,
                    mask,
                    key_valid: ((li + si + mi) % 2 == 0).then_some(&valid[..]),
                    received: Some(sq - 1),
                    ..Case::new(sq, sk, nq, nkv, [64, 33][(li + si + mi / 2) % 2])
                };
                compare(gpu, &cpu, &c);
            }
        }
    }
    // MQA over a prefix cache, pruned to an odd count.
    for sq in [1, 7, 65] {
        let c = Case {
            sp: 20,
            q_heads: Some(&[0, 2, 3, 4, 6]),
            mask: Mask::Causal { offset: 20 },
            key_valid: Some(&valid[..]),
            received: Some(0),
            ..Case::new(sq, sk - 20, 8, 1, 33)
        };
        compare(gpu, &cpu, &c);
    }
}

/// Groups wider than a workgroup's rows: their rows run on over several workgroups (a
/// query's heads split among them), with grids over several dispatches.
#[test]
fn groups_wider_than_a_workgroup_are_split_and_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let sk = 29;
    let valid = padding(sk, 5, 0);
    let kg: Vec<u32> = (0..sk as u32).map(|j| j / 4).collect();
    let layouts: [(usize, usize, Option<&[u32]>); 4] = [
        (8, 1, None),
        (8, 2, None),
        (12, 3, Some(&[1, 4, 5, 6, 7])),
        (16, 2, Some(&[0, 1, 2, 3, 4, 5, 6, 7, 15])),
    ];
    let mut n = 0;
    for rows in [1, 3] {
        for per_dispatch in [None, Some(2)] {
            let knobs = crate::wgpu::attention::Knobs {
                tiles: Some((rows, 8)),
                per_dispatch,
            };
            for (nq, nkv, q_heads) in layouts {
                for sq in [1, 7] {
                    let qg: Vec<u32> = (0..sq as u32).map(|i| 1 + i).collect();
                    n += 1;
                    let mask = gqa_masks(sq, sk, &qg, &kg)[n % 4];
                    let c = Case {
                        sp: [0, 9][n % 2],
                        q_heads,
                        mask,
                        key_valid: Some(&valid[..]),
                        received: Some(sq / 2),
                        ..Case::new(sq, sk - [0, 9][n % 2], nq, nkv, [64, 33][(n / 2) % 2])
                    };
                    crate::wgpu::attention::with_knobs(knobs, || compare(gpu, &cpu, &c));
                }
            }
        }
    }
}

#[test]
fn tiles_fit_the_workgroup_memory() {
    use crate::wgpu::attention::{tiles, workgroup_bytes};
    for d in [1, 32, 33, 64, 80, 128, 256, 512, 1000] {
        for rows in [1, 3, 8, 16, 1000] {
            for limit in [16_384, 32_768, 49_152] {
                if let Some((r, bk)) = tiles(d, rows, limit) {
                    assert!(r >= 1 && r <= rows, "d {d} rows {rows}: {r}");
                    assert!(workgroup_bytes(d, r, bk) <= limit);
                    assert!(4 * ((r + bk) * (d + 1) + 3 * r * (bk + 1)) <= limit);
                }
            }
        }
    }
    assert_eq!(tiles(64, 605 * 4, 32_768), Some((16, 32)));
    // A decode step of a 4-head group holds its 4 rows.
    assert_eq!(tiles(64, 4, 32_768), Some((4, 32)));
    assert_eq!(tiles(256, 64, 16_384), Some((4, 8)));
    assert_eq!(tiles(256, 64, 49_152), Some((16, 16)));
    assert_eq!(tiles(4096, 1, 16_384), None);
}

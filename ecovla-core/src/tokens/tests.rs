use super::*;

fn fastv(layer: usize, ratio: f64) -> FastV {
    FastV { layer, ratio }
}

#[test]
fn fastv_keeps_the_most_attended_visual_tokens_and_every_other_position_in_order() {
    // [BOS, cam0: 1..5, cam1: 5..9, text 9, 10, last 11]
    let visual = VisualTokens::new(vec![1..5, 5..9]).unwrap();
    let received = [
        0.3, 0.01, 0.2, 0.02, 0.1, 0.05, 0.06, 0.3, 0.001, 0.5, 0.4, 0.9,
    ];
    let kept = fastv(2, 0.5).select(&visual, &received).unwrap();
    // 8 visual tokens, R = 0.5: keep 4 — 0.3 (7), 0.2 (2), 0.1 (4), 0.06 (6).
    assert_eq!(kept.visual, vec![2, 4, 6, 7]);
    assert_eq!(kept.positions, vec![0, 2, 4, 6, 7, 9, 10, 11]);
    assert_eq!(kept.visual_count(), 8);
    assert_eq!(kept.kept_per_camera(), vec![2, 2]);
    assert_eq!(kept.cameras, vec![1..5, 5..9]);
    // The probe row is at layer K − 1 = 1, over all 12 keys.
    assert_eq!(
        (kept.probe_flops(1, 4, 3), kept.probe_flops(2, 4, 3)),
        (2 * 12 * 4 * 3, 0)
    );
    assert_eq!((kept.seq, kept.layer), (12, 2));
    assert_eq!(kept.row_of(7), Some(4));
    assert_eq!(kept.row_of(5), None);
    assert_eq!((kept.seq_at(1), kept.seq_at(2), kept.seq_at(7)), (12, 8, 8));
}

#[test]
fn fastv_ties_go_to_the_earlier_position_and_the_count_is_n_minus_floor_rn() {
    let visual = VisualTokens::one_camera(0..5).unwrap();
    let received = [0.1, 0.1, 0.1, 0.1, 0.1, 0.5];
    let kept = fastv(1, 0.4).select(&visual, &received).unwrap();
    assert_eq!(kept.visual, vec![0, 1, 2]);
    assert_eq!(fastv(1, 0.0).keep_count(576), 576);
    assert_eq!(fastv(1, 0.5).keep_count(576), 288);
    assert_eq!(fastv(1, 0.875).keep_count(576), 72);
    assert_eq!(fastv(1, 0.99).keep_count(3), 1);
    assert_eq!(fastv(1, 0.5).keep_count(0), 0);
}

#[test]
fn bad_positions_layers_and_scores_are_errors_naming_them() {
    assert!(VisualTokens::new(vec![3..5, 4..6]).is_err());
    assert!(VisualTokens::one_camera(3..3).is_err());
    let visual = VisualTokens::one_camera(1..4).unwrap();
    // The last position may not be visual: FastV reads its row.
    let e = fastv(2, 0.5).select(&visual, &[0.0; 4]).unwrap_err();
    assert!(e.to_string().contains("visual token positions"), "{e}");
    let e = fastv(2, 0.5)
        .select(&visual, &[0.0, f32::NAN, 0.0, 0.0, 1.0])
        .unwrap_err();
    assert!(e.to_string().contains("finite"), "{e}");
    let r = TokenReduction::new(TokenMethod::FastV(fastv(8, 0.5)), visual.clone());
    let e = r.probe(8, 10).unwrap_err();
    assert!(e.to_string().contains("tokens.fastv.layer"), "{e}");
    let r = TokenReduction::new(TokenMethod::FastV(fastv(2, 0.5)), visual);
    assert_eq!(r.probe(8, 10).unwrap(), Some((1, 9)));
    assert_eq!(TokenReduction::none().probe(8, 10).unwrap(), None);
    assert!(TokenReduction::none().select(&[0.0; 3]).is_err());
}

#[test]
fn an_adapter_may_rank_by_another_query_position() {
    let visual = VisualTokens::one_camera(0..3).unwrap().with_query(4);
    let r = TokenReduction::new(TokenMethod::FastV(fastv(1, 0.5)), visual.clone());
    assert_eq!(r.probe(4, 7).unwrap(), Some((0, 4)));
    // The query may not be visual or outside the sequence.
    let bad = VisualTokens::one_camera(0..5).unwrap().with_query(4);
    assert!(fastv(1, 0.5).select(&bad, &[0.0; 7]).is_err());
    assert!(fastv(1, 0.5).select(&visual, &[0.0; 4]).is_err());
}

// VLA-Cache's rules, by hand.

/// A 4×4 frame of 2-pixel patches (a 2×2 grid), patch `i` filled with `fill[i]`.
fn frame(fill: [[u8; 3]; 4]) -> PatchFrame {
    let mut data = vec![0u8; 4 * 4 * 3];
    for y in 0..4 {
        for x in 0..4 {
            let patch = (y / 2) * 2 + x / 2;
            data[(y * 4 + x) * 3..][..3].copy_from_slice(&fill[patch]);
        }
    }
    PatchFrame {
        image: std::sync::Arc::new(crate::observation::RgbImage {
            width: 4,
            height: 4,
            data,
        }),
        patch: 2,
    }
}

#[test]
fn patch_similarity_is_the_cosine_of_each_patchs_pixels() {
    let a = frame([[10, 20, 30], [100, 0, 0], [5, 5, 5], [0, 0, 0]]);
    let b = frame([[20, 40, 60], [0, 100, 0], [5, 5, 6], [0, 0, 0]]);
    let s = a.similarity(&b).unwrap();
    // Same direction (scaled): 1; orthogonal: 0; nearly equal; black: 0 / (0 + 1e-8) = 0.
    assert!((s[0] - 1.0).abs() < 1e-6);
    assert_eq!(s[1], 0.0);
    let want = (25.0 + 25.0 + 30.0) / ((75f64).sqrt() * (86f64).sqrt());
    assert!((f64::from(s[2]) - want).abs() < 1e-6);
    assert_eq!(s[3], 0.0);
    let wrong = PatchFrame {
        patch: 3,
        ..a.clone()
    };
    assert!(wrong.similarity(&b).is_err());
}

#[test]
fn the_reuse_schedule_normalises_entropy_and_damps_rises() {
    // H = [2, 1, 0, 1.5]: r = 1 − H/2 = [0, 0.5, 1, 0.25]; rises damped by 0.5:
    // r1 = 0 + 0.5·0.5 = 0.25, r2 = 0.25 + 0.5·0.75 = 0.625, r3 = 0.25 (a fall).
    let r = vla_cache::layer_reuse(&[2.0, 1.0, 0.0, 1.5], 0.5);
    let want = [0.0, 0.25, 0.625, 0.25];
    for (g, w) in r.iter().zip(want) {
        assert!((g - w).abs() < 1e-9, "{r:?}");
    }
    let v = VlaCache {
        locations: vec![1, 2, 3],
        ..VlaCache::default()
    };
    // 10 reusable: ⌊2.5⌋ = 2, ⌊6.25⌋ = 6, ⌊2.5⌋ = 2 → never fewer than before: 6.
    assert_eq!(v.counts(&r, 10), [2, 6, 6]);
    // At least one while any is reusable, none without.
    assert_eq!(v.counts(&[0.0; 4], 10), [1, 1, 1]);
    assert_eq!(v.counts(&r, 0), [0, 0, 0]);
    // A uniform row over n keys has entropy ln n; a one-hot row 0.
    let h = vla_cache::mean_row_entropy(&[0.25, 0.25, 0.25, 0.25, 1.0, 0.0, 0.0, 0.0], 4);
    assert!((h - (4f64).ln() / 2.0).abs() < 1e-6, "{h}");
}

#[test]
fn reusable_tokens_are_static_minus_relevant_most_similar_first() {
    // [BOS, cam0: 1..5, cam1: 5..9, text 9..11]
    let visual = VisualTokens::new(vec![1..5, 5..9])
        .unwrap()
        .with_text(9..11);
    let prev = [frame([[100, 100, 100]; 4]), frame([[100, 100, 100]; 4])];
    // cam0: patches 0, 1, 3 static (1 exactly, 0 and 3 nearly), 2 changed;
    // cam1: all exactly static.
    let cur = vec![
        frame([[100, 100, 99], [100, 100, 100], [0, 0, 200], [99, 100, 100]]),
        frame([[100, 100, 100]; 4]),
    ];
    let visual = visual.with_frames(cur).unwrap();
    let v = VlaCache {
        similarity: 0.999,
        static_top_k: 3,
        relevant_top_k: 1,
        attention_layer: 0,
        locations: vec![1, 2],
        growth: 0.55,
    };
    // Relevance: position 2 (cam0 patch 1) and 6 (cam1 patch 1) are the most attended.
    let mut relevance = vec![0.0f32; 11];
    relevance[2] = 0.5;
    relevance[6] = 0.4;
    relevance[8] = 0.1;
    let got = v
        .reusable(&prev, visual.frames(), visual.cameras(), &relevance)
        .unwrap();
    // cam0 static top-3: 2 (1.0), then 1 and 4 (equal, earlier first); minus 2.
    // cam1 static top-3: 5, 6, 7 (all 1.0, earlier first); minus 6.
    // Merged, most similar first: 5, 7 (1.0), then 1, 4.
    assert_eq!(got, [5, 7, 1, 4]);

    // The plan: layer reuse from the history's entropies, cuts as position sets.
    let history = VlaCacheHistory {
        frames: prev.to_vec(),
        relevance,
        entropies: vec![1.0, 0.5, 0.0],
        stamp: 3,
        pattern: PassKind::Dense,
    };
    let plan = v.plan(Some(&history), &visual, PassKind::Dense, 4).unwrap();
    // r = [0, 0.5, 1] damped: [0, 0.275, 0.67375]: ⌊1.1⌋ = 1, ⌊2.695⌋ = 2.
    assert_eq!(plan.cuts, vec![(1, vec![5]), (2, vec![5, 7])]);
    assert_eq!(
        (plan.stat_rows.clone(), plan.stamp, plan.reuse_from),
        (vec![9, 10], 4, Some(3))
    );
    // A dense pass's cache holds every head: a sparse pass reads it too ...
    let sparse = PassKind::Sparse { generation: 1 };
    let served = v.plan(Some(&history), &visual, sparse, 5).unwrap();
    assert_eq!((served.cuts, served.reuse_from), (plan.cuts, Some(3)));
    // ... but after a sparse pass, neither a dense pass nor another pattern's reuses.
    let after_sparse = VlaCacheHistory {
        pattern: sparse,
        ..history
    };
    for kind in [PassKind::Dense, PassKind::Sparse { generation: 2 }] {
        let fresh = v.plan(Some(&after_sparse), &visual, kind, 6).unwrap();
        assert!(fresh.cuts.iter().all(|c| c.1.is_empty()) && fresh.reuse_from.is_none());
    }
    let same = v.plan(Some(&after_sparse), &visual, sparse, 7).unwrap();
    assert_eq!(same.reuse_from, Some(3));
}

#[test]
fn the_history_holds_each_layers_entropy_and_the_text_rows_mean_attention() {
    let visual = VisualTokens::one_camera(1..3).unwrap().with_text(3..5);
    let v = VlaCache {
        attention_layer: 1,
        locations: vec![1],
        ..VlaCache::default()
    };
    let mut tokens = TokenReduction::new(TokenMethod::VlaCache(v.clone()), visual);
    let plan = ReusePlan {
        cuts: vec![(1, vec![2])],
        stat_rows: vec![3, 4],
        stamp: 9,
        reuse_from: Some(8),
    };
    // 2 layers × 2 rows × 5 keys: layer 0 uniform, layer 1 peaked on keys 1 and 2.
    let mut maps = vec![0.2f32; 10];
    maps.extend([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0]);
    tokens.record_reuse(&plan, 5, maps);
    let kept = tokens.kept().unwrap();
    assert_eq!(
        (kept.positions.clone(), kept.visual.clone()),
        (vec![0, 1, 3, 4], vec![1])
    );
    let h = VlaCacheHistory::after(&v, &tokens, 2, PassKind::Dense)
        .unwrap()
        .unwrap();
    assert!((h.entropies[0] - (5f64).ln()).abs() < 1e-6);
    assert!((h.entropies[1] - (2f64).ln() / 2.0).abs() < 1e-6);
    assert_eq!(h.relevance, [0.0, 0.75, 0.25, 0.0, 0.0]);
    assert_eq!(h.stamp, 9);
    assert!(VlaCacheHistory::after(&v, &tokens, 3, PassKind::Dense).is_err());
}

#[test]
fn vla_cache_layers_outside_the_model_are_errors_naming_the_key() {
    let e = VlaCache::default().check_layers(8).unwrap_err().to_string();
    assert!(
        e.contains("tokens.vla-cache.locations") && e.contains("[2, 6, 9, 11]"),
        "{e}"
    );
    let v = VlaCache {
        locations: vec![1, 2, 3],
        ..VlaCache::default()
    };
    let e = v.check_layers(8).unwrap_err().to_string();
    assert!(
        e.contains("tokens.vla-cache.attention_layer") && e.contains("15"),
        "{e}"
    );
    let unordered = VlaCache {
        locations: vec![3, 1],
        attention_layer: 4,
        ..VlaCache::default()
    };
    assert!(unordered.check_layers(8).is_err());
    assert!(VlaCache {
        attention_layer: 4,
        ..v
    }
    .check_layers(8)
    .is_ok());
}

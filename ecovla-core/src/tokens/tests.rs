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

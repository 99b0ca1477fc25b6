//! §6.1 edge cases (order, codes, block unchanged), §6.3 aggregation, §6.5 α = 0 / α = 1.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::manifest::{Aggregation, Calibration, Method};
use steermap::{ArtifactBuilder, ErrorCode, Steerer};

fn lcg(state: &mut u64) -> f32 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
}

/// DiMaS, d = 3, M = 2, T = [1, 2], gate always fires (b = 1).
fn steerer(method: Method) -> Steerer {
    let d = 3;
    let mut b = ArtifactBuilder::new(method, d, 2, &[1, 2]);
    for m in 0..2 {
        b.gate(m, vec![0.0; d], 1.0);
        match method {
            Method::Dimas => {
                b.dimas(
                    m,
                    vec![0.0, 0.0, 0.0, 5.0, 5.0, 5.0],
                    vec![-1.0, 2.0, 0.5, 9.0, 8.0, 7.0],
                );
            }
            Method::MeanDifference => {
                b.shift(m, vec![1.0, -2.0, 0.25]);
            }
            Method::Regression => {
                b.regression(m, vec![1.0, 0.5, 0.0], 0.1, 2.0);
            }
        }
    }
    Steerer::new(&b.build().unwrap())
}

fn check_err(
    s: &mut Steerer,
    step: usize,
    block: &[f32],
    n_tokens: usize,
    alpha: f32,
    want: ErrorCode,
) {
    let mut h = block.to_vec();
    let err = s.apply(step, &mut h, n_tokens, alpha).unwrap_err();
    assert_eq!(err.code(), want, "{err}");
    assert!(
        h.iter().zip(block).all(|(a, b)| a.to_bits() == b.to_bits()),
        "block modified on {want}"
    );
}

#[test]
fn apply_errors_in_spec_order_and_block_unchanged() {
    for method in [Method::Dimas, Method::MeanDifference, Method::Regression] {
        let mut s = steerer(method);
        let good = vec![0.5f32; 9];
        // 1. alpha
        for a in [f32::NAN, f32::INFINITY, -0.001, 1.0001, -f32::INFINITY] {
            check_err(&mut s, 0, &good, 3, a, ErrorCode::InvalidAlpha);
        }
        // alpha before everything else
        check_err(&mut s, 99, &[f32::NAN], 0, 2.0, ErrorCode::InvalidAlpha);
        // 2. step
        check_err(&mut s, 2, &good, 3, 0.5, ErrorCode::StepOutOfRange);
        check_err(
            &mut s,
            usize::MAX,
            &[f32::NAN],
            1,
            0.5,
            ErrorCode::StepOutOfRange,
        );
        // 3. length (incl. overflow)
        check_err(&mut s, 0, &good, 4, 0.5, ErrorCode::HiddenSizeMismatch);
        check_err(&mut s, 0, &good[..8], 3, 0.5, ErrorCode::HiddenSizeMismatch);
        check_err(
            &mut s,
            0,
            &good,
            usize::MAX,
            0.5,
            ErrorCode::HiddenSizeMismatch,
        );
        check_err(
            &mut s,
            0,
            &[f32::NAN; 3],
            2,
            0.5,
            ErrorCode::HiddenSizeMismatch,
        );
        // 4. tokens: max(T) = 2 needs n_tokens ≥ 3
        check_err(&mut s, 0, &good[..6], 2, 0.5, ErrorCode::TokenOutOfRange);
        check_err(
            &mut s,
            0,
            &[f32::NAN; 6],
            2,
            0.5,
            ErrorCode::TokenOutOfRange,
        );
        check_err(&mut s, 0, &[], 0, 0.5, ErrorCode::TokenOutOfRange);
        // 5. non-finite anywhere, even in unselected token 0
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut block = good.clone();
            block[0] = bad;
            check_err(&mut s, 0, &block, 3, 0.5, ErrorCode::NonFiniteInput);
            let mut block = good.clone();
            block[8] = bad;
            check_err(&mut s, 1, &block, 3, 0.5, ErrorCode::NonFiniteInput);
        }
        // a valid call still works afterwards
        let mut h = good.clone();
        assert_eq!(s.apply(1, &mut h, 3, 0.5).unwrap(), &[1, 2]);
    }
}

#[test]
fn alpha_zero_is_bit_exact_and_reports_steered() {
    for method in [Method::Dimas, Method::MeanDifference, Method::Regression] {
        let mut s = steerer(method);
        let block = vec![-0.0f32, 1e-40, -3.5, 0.1, -0.0, 7.0, 1e30, -1e-45, 0.3];
        let mut h = block.clone();
        assert_eq!(s.apply(0, &mut h, 3, 0.0).unwrap(), &[1, 2]);
        assert!(
            h.iter()
                .zip(&block)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{method:?}"
        );
        let mut h = block.clone();
        assert_eq!(s.apply(0, &mut h, 3, -0.0).unwrap(), &[1, 2]);
        assert!(
            h.iter()
                .zip(&block)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
    }
}

#[test]
fn dimas_alpha_one_gives_exactly_y_and_untouched_other_tokens() {
    let mut s = steerer(Method::Dimas);
    // token 1 near row 1 (5,5,5), token 2 near row 0; token 0 is not selected.
    let mut h = vec![4.0f32, 4.0, 4.0, 4.0, 4.5, 6.0, 0.1, -0.2, 0.3];
    assert_eq!(s.apply(0, &mut h, 3, 1.0).unwrap(), &[1, 2]);
    assert_eq!(&h[..3], &[4.0, 4.0, 4.0]);
    assert_eq!(&h[3..6], &[9.0, 8.0, 7.0]);
    assert_eq!(&h[6..], &[-1.0, 2.0, 0.5]);
    // extra tokens beyond max(T) are fine and untouched
    let mut h = vec![0.0f32; 15];
    h[12] = 42.0;
    s.apply(1, &mut h, 5, 1.0).unwrap();
    assert_eq!(h[12], 42.0);
    assert_eq!(&h[3..6], &[-1.0, 2.0, 0.5]);
}

#[test]
fn linear_maps() {
    let mut s = steerer(Method::MeanDifference);
    let mut h = vec![0.0f32, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
    s.apply(0, &mut h, 3, 0.5).unwrap();
    assert_eq!(h, vec![0.0, 0.0, 0.0, 1.5, 0.0, 1.125, 2.5, 1.0, 2.125]);

    let mut s = steerer(Method::Regression);
    let mut h = vec![0.0f32, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 0.0, 5.0];
    s.apply(0, &mut h, 3, 1.0).unwrap();
    // after a full step the regression score equals s* = 2
    for p in [1, 2] {
        let score = h[3 * p] as f64 + 0.5 * h[3 * p + 1] as f64 + 0.1;
        assert!((score - 2.0).abs() < 1e-6, "{score}");
    }
    assert_eq!(h[3 * 2 + 2], 5.0); // w_r has 0 in dim 2
}

#[test]
fn aggregation_modes() {
    let d = 2;
    let build = |agg: Aggregation, method: Method| {
        let mut b = ArtifactBuilder::new(method, d, 1, &[0, 1, 2, 3]);
        b.manifest_mut().gate.aggregation = agg;
        b.gate(0, vec![1.0, 0.0], 0.0);
        match method {
            Method::Regression => {
                b.regression(0, vec![0.0, 1.0], 0.0, 10.0);
            }
            _ => {
                b.shift(0, vec![0.0, 1.0]);
            }
        }
        Steerer::new(&b.build().unwrap())
    };
    // fires on tokens 0 and 3 only; token 4 is outside T.
    let block = vec![1.0f32, 0.0, -1.0, 0.0, -2.0, 0.0, 0.5, 0.0, 9.0, 0.0];
    let mut s = build(Aggregation::PerToken, Method::MeanDifference);
    let mut h = block.clone();
    assert_eq!(s.apply(0, &mut h, 5, 1.0).unwrap(), &[0, 3]);
    assert_eq!(h[1], 1.0);
    assert_eq!(h[3], 0.0);
    assert_eq!(h[9], 0.0);
    // majority: 2·2 > 4 is false
    let mut s = build(Aggregation::Majority, Method::MeanDifference);
    let mut h = block.clone();
    assert!(s.apply(0, &mut h, 5, 1.0).unwrap().is_empty());
    assert_eq!(h, block);
    // three of four fire → all
    let mut h = block.clone();
    h[2] = 3.0;
    assert_eq!(s.apply(0, &mut h, 5, 1.0).unwrap(), &[0, 1, 2, 3]);
    // token-mean: mean of x over T = (1 - 1 - 2 + 0.5)/4 < 0 → none
    let mut s = build(Aggregation::TokenMean, Method::MeanDifference);
    let mut h = block.clone();
    assert!(s.apply(0, &mut h, 5, 1.0).unwrap().is_empty());
    let mut h = block.clone();
    h[4] = 2.0; // mean = (1 - 1 + 2 + 0.5)/4 > 0
    assert_eq!(s.apply(0, &mut h, 5, 1.0).unwrap(), &[0, 1, 2, 3]);
    assert_eq!(h[9], 0.0);
    // token-mean regression: one δ computed on h̄ for every token
    let mut s = build(Aggregation::TokenMean, Method::Regression);
    let mut h = vec![1.0f32, 1.0, 1.0, 3.0, 1.0, 5.0, 1.0, 7.0, 0.0, 0.0];
    assert_eq!(s.apply(0, &mut h, 5, 1.0).unwrap(), &[0, 1, 2, 3]);
    // h̄_y = 4, ŝ = 4, δ = (10 − 4)·(0,1)/1 = (0, 6)
    assert_eq!(h, vec![1.0, 7.0, 1.0, 9.0, 1.0, 11.0, 1.0, 13.0, 0.0, 0.0]);
}

#[test]
fn platt_threshold_boundary() {
    // p > t ⇔ A·s + B < ln(1/t − 1); t = 0.8 → ln(0.25) ≈ −1.386
    let mut b = ArtifactBuilder::new(Method::MeanDifference, 1, 1, &[0]);
    b.manifest_mut().gate.calibration = Calibration::Platt;
    b.manifest_mut().gate.threshold = 0.8;
    b.gate(0, vec![1.0], 0.0)
        .platt(0, -1.0, 0.0)
        .shift(0, vec![1.0]);
    let mut s = Steerer::new(&b.build().unwrap());
    let mut h = vec![1.3f32];
    assert!(s.apply(0, &mut h, 1, 1.0).unwrap().is_empty());
    let mut h = vec![1.5f32];
    assert_eq!(s.apply(0, &mut h, 1, 1.0).unwrap(), &[0]);
}

#[test]
fn gate_not_firing_skips_search_and_leaves_block() {
    let d = 64;
    let mut st = 3u64;
    let mut b = ArtifactBuilder::new(Method::Dimas, d, 1, &[0]);
    let src: Vec<f32> = (0..200 * d).map(|_| lcg(&mut st)).collect();
    b.gate(0, vec![0.0; d], -1.0).dimas(0, src.clone(), src);
    let mut s = Steerer::new(&b.build().unwrap());
    let block: Vec<f32> = (0..d).map(|_| lcg(&mut st)).collect();
    let mut h = block.clone();
    assert!(s.apply(0, &mut h, 1, 1.0).unwrap().is_empty());
    assert_eq!(h, block);
    assert_eq!(s.last_search_stats(0).unwrap().exact_evaluations, 0);
}

#[test]
fn gate_scores_match_the_gate_of_apply() {
    let d = 2;
    let build = |agg: Aggregation, platt: bool| {
        let mut b = ArtifactBuilder::new(Method::MeanDifference, d, 1, &[0, 1, 2, 3]);
        b.manifest_mut().gate.aggregation = agg;
        if platt {
            b.manifest_mut().gate.calibration = Calibration::Platt;
            b.manifest_mut().gate.threshold = 0.8;
            b.platt(0, -1.0, 0.25);
        }
        b.gate(0, vec![1.0, 0.5], -0.25).shift(0, vec![0.0, 1.0]);
        Steerer::new(&b.build().unwrap())
    };
    let block = vec![1.0f32, 0.0, -1.0, 0.0, -2.0, 4.0, 0.5, 0.0, 9.0, 0.0];
    for agg in [Aggregation::PerToken, Aggregation::Majority] {
        let s = build(agg, false);
        let g = s.gate_scores(0, &block, 5).unwrap();
        assert_eq!(
            g.iter().map(|x| x.token).collect::<Vec<_>>(),
            [0, 1, 2, 3].map(Some)
        );
        let scores: Vec<f64> = g.iter().map(|x| x.score).collect();
        assert_eq!(scores, vec![0.75, -1.25, -0.25, 0.25]);
        assert!(
            g.iter()
                .all(|x| x.probability.is_none() && x.fires == (x.score > 0.0))
        );
    }
    // Platt: p = 1 / (1 + exp(−s + 0.25)); fires when p > 0.8 ⇔ s > 0.25 + ln 4.
    let mut s = build(Aggregation::PerToken, true);
    let g = s.gate_scores(0, &block, 5).unwrap();
    for x in &g {
        let p = 1.0 / (1.0 + (-x.score + 0.25).exp());
        assert!((x.probability.unwrap() - p).abs() < 1e-15);
        assert_eq!(x.fires, p > 0.8);
    }
    let fired: Vec<usize> = g
        .iter()
        .filter(|x| x.fires)
        .filter_map(|x| x.token)
        .collect();
    let mut h = block.clone();
    assert_eq!(s.apply(0, &mut h, 5, 1.0).unwrap(), &fired[..]);
    // token-mean: one score of the mean over T, token None.
    let s = build(Aggregation::TokenMean, false);
    let g = s.gate_scores(0, &block, 5).unwrap();
    assert_eq!(g.len(), 1);
    assert_eq!(g[0].token, None);
    assert!((g[0].score - (-0.125)).abs() < 1e-15);
    // the same §6.1 checks as apply
    assert_eq!(
        s.gate_scores(1, &block, 5).unwrap_err().code(),
        ErrorCode::StepOutOfRange
    );
    assert_eq!(
        s.gate_scores(0, &block, 4).unwrap_err().code(),
        ErrorCode::HiddenSizeMismatch
    );
}

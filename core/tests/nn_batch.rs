//! The blocked multi-query paths: `NnIndex::search_many` and `Prepared::apply_batch` equal brute
//! force / one `apply` per call on adversarial data, and the prepared index's extra memory is
//! bounded.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use proptest::prelude::*;
use steermap::manifest::{Aggregation, Method};
use steermap::nn::{NnIndex, QUERY_BLOCK, Strategy, brute_force};
use steermap::synth::Rng;
use steermap::{ArtifactBuilder, Prepared};

const STRATEGIES: [Strategy; 5] = [
    Strategy::Auto,
    Strategy::AutoF32,
    Strategy::QuantFilter,
    Strategy::GemvFilter,
    Strategy::BruteForce,
];

fn check_many(rows: &[f32], d: usize, queries: &[f32]) {
    let m = queries.len() / d;
    let want: Vec<Option<usize>> = queries
        .chunks_exact(d)
        .map(|q| brute_force(rows, d, q))
        .collect();
    let mut idx = NnIndex::new(rows.to_vec(), d);
    let mut scratch = idx.scratch();
    for strategy in STRATEGIES {
        idx.set_strategy(strategy);
        let mut got = vec![None; m];
        idx.search_many(queries, d, &[], &mut got, &mut scratch);
        assert_eq!(got, want, "{strategy:?}");
        for (j, q) in queries.chunks_exact(d).enumerate() {
            assert_eq!(idx.search(q, &mut scratch), want[j], "{strategy:?} single");
        }
    }
}

/// Adversarial row sets: ties (duplicates, equidistant queries), near-ties (rows one ulp apart),
/// isotropic data, huge and tiny scales.
#[test]
fn adversarial_batches() {
    let mut rng = Rng::new(41);
    let d = 64;
    for scale in [1.0f32, 1e-20, 1e15, 1e17, 1e19] {
        let n = 300;
        let mut rows: Vec<f32> = (0..n * d).map(|_| rng.normal() * scale).collect();
        // duplicates 3 == 100 == 299
        let r3 = rows[3 * d..4 * d].to_vec();
        rows[100 * d..101 * d].copy_from_slice(&r3);
        rows[299 * d..300 * d].copy_from_slice(&r3);
        // near-tie: row 7 is row 6 with one coordinate one ulp up
        let mut r6 = rows[6 * d..7 * d].to_vec();
        r6[0] = f32::from_bits(r6[0].to_bits() + 1);
        rows[7 * d..8 * d].copy_from_slice(&r6);
        let mut queries: Vec<f32> = Vec::new();
        queries.extend_from_slice(&r3);
        queries.extend_from_slice(&rows[6 * d..7 * d]);
        queries.extend_from_slice(&r6);
        // midpoint of rows 10 and 11 (an exact or near tie)
        queries.extend((0..d).map(|j| 0.5 * rows[10 * d + j] + 0.5 * rows[11 * d + j]));
        // fresh isotropic queries and source rows, more than one GEMM block
        for t in 0..(QUERY_BLOCK + 9) {
            if t % 3 == 0 {
                queries.extend_from_slice(&rows[(t * 13 % n) * d..(t * 13 % n + 1) * d]);
            } else {
                queries.extend((0..d).map(|_| rng.normal() * scale));
            }
        }
        check_many(&rows, d, &queries);
    }
    // integer lattice with many exact ties
    let rows: Vec<f32> = (0..256)
        .flat_map(|i| (0..d).map(move |j| ((i % 5) * (j % 4)) as f32))
        .collect();
    let queries: Vec<f32> = (0..40)
        .flat_map(|t| (0..d).map(move |j| ((t % 5) * (j % 4)) as f32 + 0.5))
        .collect();
    check_many(&rows, d, &queries);
    // all rows identical
    check_many(&vec![2.5f32; 100 * d], d, &vec![0.0f32; 3 * d]);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// Random small-integer data (dense ties) and queries, any dimension and row count.
    #[test]
    fn search_many_is_brute_force(
        seed in 0u64..1000, n in 1usize..200, d in 1usize..100, m in 1usize..40, levels in 1u32..6
    ) {
        let mut rng = Rng::new(seed);
        let mut q = |_| (rng.next_u64() % u64::from(levels)) as f32 - 1.0;
        let rows: Vec<f32> = (0..n * d).map(&mut q).collect();
        let queries: Vec<f32> = (0..m * d).map(&mut q).collect();
        check_many(&rows, d, &queries);
    }
}

fn artifact(agg: Aggregation, d: usize, n: usize, tokens: &[usize]) -> steermap::Artifact {
    let mut rng = Rng::new(7);
    let mut b = ArtifactBuilder::new(Method::Dimas, d, 2, tokens);
    b.manifest_mut().gate.aggregation = agg;
    for m in 0..2 {
        // A gate that fires on about half of the tokens.
        b.gate(m, rng.normal_vec(d), 0.0);
        b.dimas(m, rng.normal_vec(n * d), rng.normal_vec(n * d));
    }
    b.build().unwrap()
}

/// `apply_batch` equals one `apply` per call, bit for bit, and returns the same steered rows.
#[test]
fn apply_batch_equals_apply_per_call() {
    let (d, n, n_tokens, n_calls) = (64, 400, 12, 9);
    let tokens: Vec<usize> = (0..10).collect();
    for agg in [
        Aggregation::PerToken,
        Aggregation::Majority,
        Aggregation::TokenMean,
    ] {
        let a = artifact(agg, d, n, &tokens);
        let mut p = Prepared::new(&a);
        for strategy in STRATEGIES {
            p.set_nn_strategy(strategy);
            let mut rng = Rng::new(3);
            for alpha in [0.0f32, 0.5, 1.0] {
                let blocks = rng.normal_vec(n_calls * n_tokens * d);
                let mut want = blocks.clone();
                let mut want_rows = Vec::new();
                let mut s = p.scratch();
                for (c, block) in want.chunks_exact_mut(n_tokens * d).enumerate() {
                    let steered = p.apply(&mut s, 1, block, n_tokens, alpha).unwrap();
                    want_rows.extend(steered.iter().map(|&t| c * n_tokens + t));
                }
                let mut got = blocks.clone();
                let mut s = p.scratch_for_batch(n_calls);
                let rows = p
                    .apply_batch(&mut s, 1, &mut got, n_calls, n_tokens, alpha)
                    .unwrap()
                    .to_vec();
                assert_eq!(rows, want_rows, "{agg:?} {strategy:?} {alpha}");
                assert!(
                    got.iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{agg:?} {strategy:?} {alpha}"
                );
            }
        }
    }
}

#[test]
fn apply_batch_errors_change_nothing() {
    let (d, n_tokens) = (64, 10);
    let tokens: Vec<usize> = (0..10).collect();
    let p = Prepared::new(&artifact(Aggregation::PerToken, d, 100, &tokens));
    let mut s = p.scratch();
    let mut rng = Rng::new(1);
    let mut blocks = rng.normal_vec(3 * n_tokens * d);
    blocks[2 * n_tokens * d + 5] = f32::NAN;
    let before = blocks.clone();
    assert!(
        p.apply_batch(&mut s, 0, &mut blocks, 3, n_tokens, 0.5)
            .is_err()
    );
    assert!(
        p.apply_batch(&mut s, 0, &mut blocks[..10], 3, n_tokens, 0.5)
            .is_err()
    );
    assert!(
        p.apply_batch(&mut s, 5, &mut blocks, 3, n_tokens, 0.5)
            .is_err()
    );
    assert!(
        p.apply_batch(&mut s, 0, &mut blocks, 3, n_tokens, 1.5)
            .is_err()
    );
    assert!(
        blocks
            .iter()
            .zip(&before)
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
    assert!(
        p.apply_batch(&mut s, 0, &mut [], 0, n_tokens, 0.5)
            .unwrap()
            .is_empty()
    );
}

/// The prepared runtime's own buffers stay within 1.5× the artifact's sample bytes.
#[test]
fn extra_memory_is_bounded() {
    for (d, n) in [(720, 3500), (64, 400), (48, 64), (8, 10)] {
        let a = artifact(Aggregation::Majority, d, n, &[0]);
        let p = Prepared::new(&a);
        // source + image per step, f32 in memory
        let sample_bytes = 2 * 2 * n * d * 4;
        let extra = p.extra_bytes();
        assert!(extra > 0);
        assert!(
            2 * extra <= 3 * sample_bytes,
            "d = {d}, n = {n}: extra {extra} > 1.5 x {sample_bytes}"
        );
    }
}

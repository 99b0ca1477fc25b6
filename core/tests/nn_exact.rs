//! The pruned nearest-neighbour search equals brute force exactly.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::nn::{NnIndex, NnScratch, Strategy, brute_force};
use steermap::synth::Rng;

/// Low-rank (rank r, decaying spectrum) plus isotropic noise, with an offset mean.
fn structured(rng: &mut Rng, n: usize, d: usize, r: usize, noise: f32) -> Vec<f32> {
    let basis: Vec<f32> = (0..r * d)
        .map(|_| rng.normal() / (d as f32).sqrt())
        .collect();
    let offset: Vec<f32> = (0..d).map(|_| rng.normal() * 3.0).collect();
    let mut out = vec![0.0f32; n * d];
    for row in out.chunks_exact_mut(d) {
        for j in 0..r {
            let c = rng.normal() * 10.0 / (1.0 + j as f32);
            for (o, &b) in row.iter_mut().zip(&basis[j * d..(j + 1) * d]) {
                *o += c * b;
            }
        }
        for (o, &m) in row.iter_mut().zip(&offset) {
            *o += m + noise * rng.normal();
        }
    }
    out
}

/// Checks every strategy against brute force; returns the mean exact evaluations of `Auto`.
fn check(rows: &[f32], d: usize, queries: &[Vec<f32>]) -> usize {
    let mut idx = NnIndex::new(rows.to_vec(), d);
    let mut scratch = idx.scratch();
    let mut evals = 0;
    for q in queries {
        let want = brute_force(rows, d, q);
        // `Strategy::BruteForce` for a single query *is* `brute_force` (comparing them would test
        // nothing); the pruned strategies are checked against it here, and `brute_force` itself
        // against hand-derived answers in nn.rs's unit tests.
        for strategy in [
            Strategy::GemvFilter,
            Strategy::QuantFilter,
            Strategy::AutoF32,
            Strategy::Auto,
        ] {
            idx.set_strategy(strategy);
            assert_eq!(idx.search(q, &mut scratch), want, "{strategy:?}");
        }
        evals += scratch.last_stats().exact_evaluations;
    }
    // The blocked multi-query search (one GEMM per block of undecided queries) agrees too, on
    // all queries at once (more than one block) and on a reversed selection.
    let flat: Vec<f32> = queries.iter().flatten().copied().collect();
    let want: Vec<Option<usize>> = queries.iter().map(|q| brute_force(rows, d, q)).collect();
    let reversed: Vec<usize> = (0..queries.len()).rev().collect();
    for strategy in [
        Strategy::GemvFilter,
        Strategy::QuantFilter,
        Strategy::AutoF32,
        Strategy::BruteForce,
        Strategy::Auto,
    ] {
        idx.set_strategy(strategy);
        let mut got = vec![Some(usize::MAX); queries.len()];
        idx.search_many(&flat, d, &[], &mut got, &mut scratch);
        assert_eq!(got, want, "search_many {strategy:?}");
        idx.search_many(&flat, d, &reversed, &mut got, &mut scratch);
        let want_rev: Vec<Option<usize>> = reversed.iter().map(|&j| want[j]).collect();
        assert_eq!(got, want_rev, "search_many reversed {strategy:?}");
    }
    evals / queries.len().max(1)
}

#[test]
fn isotropic_random() {
    let mut rng = Rng::new(1);
    for (n, d) in [(64, 48), (500, 64), (1500, 200)] {
        let rows: Vec<f32> = (0..n * d).map(|_| rng.normal()).collect();
        let queries: Vec<Vec<f32>> = (0..40)
            .map(|_| (0..d).map(|_| rng.normal()).collect())
            .collect();
        check(&rows, d, &queries);
    }
}

#[test]
fn structured_low_rank() {
    let mut rng = Rng::new(2);
    let (n, d) = (3000, 256);
    let rows = structured(&mut rng, n, d, 8, 0.05);
    let mut queries: Vec<Vec<f32>> = Vec::new();
    // fresh samples from the same distribution
    let fresh = structured(&mut Rng::new(99), 60, d, 8, 0.05);
    queries.extend(fresh.chunks_exact(d).map(<[f32]>::to_vec));
    // perturbed copies of source rows
    for i in (0..n).step_by(97) {
        let mut q = rows[i * d..(i + 1) * d].to_vec();
        q.iter_mut().for_each(|v| *v += 0.01 * rng.normal());
        queries.push(q);
    }
    let idx = NnIndex::new(rows.clone(), d);
    assert!(idx.has_pruning());
    let avg = check(&rows, d, &queries);
    // the pruning must actually prune on structured data
    assert!(avg < n / 4, "average exact evaluations {avg} of {n}");
    let _ = idx.search(&queries[0], &mut idx.scratch());
}

#[test]
fn ties_duplicates_and_exact_copies() {
    let mut rng = Rng::new(3);
    let (n, d) = (400, 64);
    let mut rows = structured(&mut rng, n, d, 4, 0.1);
    // duplicate rows: 10 == 200 == 399
    let r10 = rows[10 * d..11 * d].to_vec();
    rows[200 * d..201 * d].copy_from_slice(&r10);
    rows[399 * d..400 * d].copy_from_slice(&r10);
    let mut queries = vec![r10.clone()];
    let mut q = r10.clone();
    q[0] += 1e-3;
    queries.push(q);
    // a query equidistant to two rows: midpoint of rows 5 and 6
    let mid: Vec<f32> = (0..d)
        .map(|j| 0.5 * (rows[5 * d + j] + rows[6 * d + j]))
        .collect();
    queries.push(mid);
    for i in 0..n {
        if i % 37 == 0 {
            queries.push(rows[i * d..(i + 1) * d].to_vec());
        }
    }
    check(&rows, d, &queries);
    let idx = NnIndex::new(rows.clone(), d);
    assert_eq!(idx.search(&r10, &mut NnScratch::default()), Some(10));
}

#[test]
fn degenerate_data() {
    let d = 64;
    // all rows identical
    let rows = vec![1.5f32; 100 * d];
    let q = vec![0.0f32; d];
    check(&rows, d, std::slice::from_ref(&q));
    assert_eq!(
        NnIndex::new(rows, d).search(&q, &mut NnScratch::default()),
        Some(0)
    );
    // exactly rank-1 data with integer coordinates (many exact ties)
    let rows: Vec<f32> = (0..200)
        .flat_map(|i| (0..d).map(move |j| ((i % 7) * (j % 3)) as f32))
        .collect();
    let queries: Vec<Vec<f32>> = (0..10)
        .map(|t| (0..d).map(|j| ((t % 7) * (j % 3)) as f32 + 0.5).collect())
        .collect();
    check(&rows, d, &queries);
    // huge and tiny scales fall back to or stay exact
    let mut rng = Rng::new(4);
    for scale in [1e-20f32, 1e-3, 1e15, 1e18] {
        let rows: Vec<f32> = (0..100 * d).map(|_| rng.normal() * scale).collect();
        let queries: Vec<Vec<f32>> = (0..5)
            .map(|_| (0..d).map(|_| rng.normal() * scale).collect())
            .collect();
        check(&rows, d, &queries);
    }
}

#[test]
fn far_queries_and_small_sets() {
    let mut rng = Rng::new(5);
    for (n, d) in [(1, 64), (2, 64), (63, 64), (64, 47), (80, 1), (100, 3)] {
        let rows: Vec<f32> = (0..n * d).map(|_| rng.normal()).collect();
        let queries: Vec<Vec<f32>> = (0..10)
            .map(|t| {
                (0..d)
                    .map(|_| rng.normal() * (1.0 + 100.0 * t as f32))
                    .collect()
            })
            .collect();
        check(&rows, d, &queries);
    }
}

//! The integer prefilter (`Strategy::QuantFilter`, and `Strategy::Auto` where the PCA bound gives
//! up) equals brute force on data built to break its error bound: differences below the code
//! resolution, rounding ties of the codes, outlier coordinates, mixed and extreme scales
//! (1e-40 … 1e37), integer lattices with exact ties, zero rows and queries, odd dimensions.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use proptest::prelude::*;
use steermap::nn::{NnIndex, Strategy, brute_force};
use steermap::synth::Rng;

const STRATEGIES: [Strategy; 2] = [Strategy::QuantFilter, Strategy::Auto];

/// Every query, single and blocked (in order and reversed), equals brute force.
fn check(rows: &[f32], d: usize, queries: &[f32]) {
    let m = queries.len() / d;
    let want: Vec<Option<usize>> = queries
        .chunks_exact(d)
        .map(|q| brute_force(rows, d, q))
        .collect();
    let mut idx = NnIndex::new(rows.to_vec(), d);
    let mut scratch = idx.scratch();
    let reversed: Vec<usize> = (0..m).rev().collect();
    for strategy in STRATEGIES {
        idx.set_strategy(strategy);
        for (j, q) in queries.chunks_exact(d).enumerate() {
            assert_eq!(
                idx.search(q, &mut scratch),
                want[j],
                "{strategy:?} query {j}"
            );
        }
        let mut got = vec![Some(usize::MAX); m];
        idx.search_many(queries, d, &[], &mut got, &mut scratch);
        assert_eq!(got, want, "{strategy:?} many");
        idx.search_many(queries, d, &reversed, &mut got, &mut scratch);
        let want_rev: Vec<Option<usize>> = reversed.iter().map(|&j| want[j]).collect();
        assert_eq!(got, want_rev, "{strategy:?} many reversed");
    }
}

/// Adversarial rows for the codes, at `scale`, plus queries aimed at them.
fn adversarial(rng: &mut Rng, n: usize, d: usize, scale: f32) -> (Vec<f32>, Vec<f32>) {
    let mut rows: Vec<f32> = (0..n * d).map(|_| rng.normal() * scale).collect();
    let row = |rows: &Vec<f32>, i: usize| rows[i * d..(i + 1) * d].to_vec();
    // Rows 1 and 2: row 0 with one coordinate one ulp up / down (the same codes as row 0).
    for (t, delta) in [(1usize, 1i32), (2, -1)] {
        let mut r = row(&rows, 0);
        r[d / 2] = f32::from_bits((r[d / 2].to_bits() as i32 + delta) as u32);
        rows[t * d..(t + 1) * d].copy_from_slice(&r);
    }
    // Row 3: coordinates on the rounding ties of the codes (k + 1/2 code steps).
    let step = scale / 127.0 * 2.0;
    for (l, v) in rows[3 * d..4 * d].iter_mut().enumerate() {
        *v = ((l % 200) as f32 - 100.0 + 0.5) * step;
    }
    rows[3 * d] = 127.0 * step;
    // Row 4: one outlier coordinate (every other code is zero: a large row error).
    for v in &mut rows[4 * d..5 * d] {
        *v *= 1e-3;
    }
    rows[4 * d] = scale * 50.0;
    // Row 5: zero. Rows 6 and 7: duplicates of row 8.
    rows[5 * d..6 * d].iter_mut().for_each(|v| *v = 0.0);
    let r8 = row(&rows, 8);
    rows[6 * d..7 * d].copy_from_slice(&r8);
    rows[7 * d..8 * d].copy_from_slice(&r8);
    let mut queries = Vec::new();
    for i in 0..9 {
        queries.extend(row(&rows, i));
    }
    // Midpoints (exact or one-ulp ties) and a zero query.
    let (r0, r1) = (row(&rows, 0), row(&rows, 1));
    queries.extend(r0.iter().zip(&r1).map(|(a, b)| 0.5 * a + 0.5 * b));
    queries.extend(std::iter::repeat_n(0.0f32, d));
    // A row plus noise far below the code resolution, and fresh isotropic queries.
    let r9 = row(&rows, 9);
    queries.extend(r9.iter().map(|&v| v + 1e-6 * scale * rng.normal()));
    for _ in 0..12 {
        queries.extend((0..d).map(|_| rng.normal() * scale));
    }
    (rows, queries)
}

#[test]
fn adversarial_scales_and_dimensions() {
    let mut rng = Rng::new(5);
    for d in [1, 31, 33, 100, 720] {
        for scale in [1.0f32, 1e-40, 1e-20, 1e-5, 1e15, 1e19, 1e37] {
            let n = if d == 720 { 300 } else { 200 };
            let (rows, queries) = adversarial(&mut rng, n, d, scale);
            check(&rows, d, &queries);
        }
    }
}

#[test]
fn mixed_row_scales() {
    let mut rng = Rng::new(6);
    let (n, d) = (240, 64);
    let mut rows: Vec<f32> = rng.normal_vec(n * d);
    for (i, r) in rows.chunks_exact_mut(d).enumerate() {
        let s = 10f32.powi((i % 60) as i32 - 30);
        r.iter_mut().for_each(|v| *v *= s);
    }
    let mut queries = Vec::new();
    for t in 0..30 {
        let s = 10f32.powi((t % 60) as i32 * 2 - 30);
        queries.extend((0..d).map(|_| rng.normal() * s));
        queries.extend_from_slice(&rows[(t * 7 % n) * d..(t * 7 % n + 1) * d]);
    }
    check(&rows, d, &queries);
}

#[test]
fn integer_lattice_exact_ties() {
    let d = 48;
    let rows: Vec<f32> = (0..300)
        .flat_map(|i| (0..d).map(move |j| (((i * 7 + j * 3) % 5) as f32) - 2.0))
        .collect();
    let queries: Vec<f32> = (0..60)
        .flat_map(|t| {
            (0..d)
                .map(move |j| (((t * 3 + j) % 5) as f32) - 2.0 + if t % 2 == 0 { 0.5 } else { 0.0 })
        })
        .collect();
    check(&rows, d, &queries);
    // every row identical
    check(&vec![1.25f32; 100 * d], d, &vec![0.0f32; 3 * d]);
}

/// Near ties below the coarse query resolution (1/63 of the largest coordinate) but above or
/// below the fine one: the coarse bracket keeps many rows, the fine bracket and the exact
/// distance decide. Also a query whose coarse codes are all zero but one (an outlier
/// coordinate), and more queries than one coarse block (full blocks and a remainder).
#[test]
fn cascade_near_ties() {
    let mut rng = Rng::new(21);
    for d in [7, 64, 257] {
        let base = rng.normal_vec(d);
        for eps in [1e-2f32, 1e-4, 1e-7] {
            let n = 150;
            let rows: Vec<f32> = (0..n * d)
                .map(|t| base[t % d] + eps * rng.normal())
                .collect();
            let mut queries: Vec<f32> = (0..37 * d)
                .map(|t| base[t % d] + eps * rng.normal())
                .collect();
            // Exact midpoints of two rows and a row itself.
            let (r0, r1) = (&rows[..d], &rows[d..2 * d]);
            queries.extend(r0.iter().zip(r1).map(|(a, b)| 0.5 * a + 0.5 * b));
            queries.extend_from_slice(&rows[5 * d..6 * d]);
            let mut outlier = base.iter().map(|v| v * 1e-3).collect::<Vec<f32>>();
            outlier[d / 2] = 1e3;
            queries.extend(outlier);
            check(&rows, d, &queries);
        }
    }
}

/// The prefilter is not vacuous: on isotropic data it decides the query and re-ranks few rows.
#[test]
fn prefilter_prunes_isotropic_queries() {
    let mut rng = Rng::new(9);
    let (n, d) = (2000, 256);
    let rows = rng.normal_vec(n * d);
    let mut idx = NnIndex::new(rows.clone(), d);
    assert!(idx.has_quant());
    idx.set_strategy(Strategy::QuantFilter);
    let mut scratch = idx.scratch();
    let mut total = 0;
    for _ in 0..20 {
        let q = rng.normal_vec(d);
        assert_eq!(idx.search(&q, &mut scratch), brute_force(&rows, d, &q));
        let st = scratch.last_stats();
        assert_eq!(st.strategy, Strategy::QuantFilter);
        total += st.exact_evaluations;
    }
    assert!(
        total < 20 * n / 20,
        "{total} exact evaluations for 20 queries"
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    /// Random data at a random scale, few code levels (dense ties) or Gaussian.
    #[test]
    fn quant_is_brute_force(
        seed in 0u64..10_000, n in 33usize..160, d in 1usize..80, m in 1usize..40,
        exp in -38i32..37, levels in 0u32..6
    ) {
        let mut rng = Rng::new(seed);
        let s = 10f32.powi(exp);
        let mut draw = |_| if levels == 0 {
            rng.normal() * s
        } else {
            ((rng.next_u64() % u64::from(levels)) as f32 - 1.0) * s
        };
        let rows: Vec<f32> = (0..n * d).map(&mut draw).collect();
        let queries: Vec<f32> = (0..m * d).map(&mut draw).collect();
        check(&rows, d, &queries);
    }
}

use super::*;
use proptest::prelude::*;

fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for p in permutations(n - 1) {
        for pos in 0..n {
            let mut q = p.clone();
            q.insert(pos, n - 1);
            out.push(q);
        }
    }
    out
}

fn brute_assignment(cost: &[f64], n: usize) -> f64 {
    permutations(n)
        .iter()
        .map(|p| {
            p.iter()
                .enumerate()
                .map(|(i, &j)| cost[i * n + j])
                .sum::<f64>()
        })
        .fold(f64::INFINITY, f64::min)
        / n as f64
}

/// Optimality certificate: feasible plan, feasible duals, complementary slackness.
fn check_certificate(cost: &[f64], n: usize, m: usize, a: &[f64], b: &[f64], s: &ExactSolution) {
    let scale = cost.iter().fold(1.0f64, |x, c| x.max(c.abs()));
    let mut rows = vec![0.0; n];
    let mut cols = vec![0.0; m];
    for ((&i, &j), &x) in s.plan.rows.iter().zip(&s.plan.cols).zip(&s.plan.values) {
        assert!(x > 0.0);
        rows[i] += x;
        cols[j] += x;
        let rc = cost[i * m + j] - s.u[i] - s.v[j];
        assert!(
            rc.abs() <= 1e-9 * scale,
            "support entry ({i},{j}) has reduced cost {rc}"
        );
    }
    for (r, w) in rows.iter().zip(a) {
        assert!((r - w).abs() <= 1e-12, "row mass {r} vs {w}");
    }
    for (c, w) in cols.iter().zip(b) {
        assert!((c - w).abs() <= 1e-12, "column mass {c} vs {w}");
    }
    assert!(
        s.max_dual_violation <= 1e-9 * scale,
        "dual violation {}",
        s.max_dual_violation
    );
    assert!(
        (s.cost - s.dual_value).abs() <= 1e-9 * scale,
        "gap {} vs {}",
        s.cost,
        s.dual_value
    );
}

fn opts(algorithm: Algorithm) -> ExactOptions {
    ExactOptions {
        algorithm,
        ..ExactOptions::default()
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn assignment_matches_brute_force(n in 1usize..=6, seed in proptest::collection::vec(0u8..8, 36)) {
        // Small integer costs: many ties.
        let cost: Vec<f64> = seed.iter().take(n * n).map(|&v| f64::from(v)).collect();
        let best = brute_assignment(&cost, n);
        for alg in [Algorithm::Assignment, Algorithm::NetworkSimplex] {
            let s = emd(&cost, n, n, None, None, &opts(alg))?;
            prop_assert!((s.cost - best).abs() <= 1e-12 * (1.0 + best), "{alg:?}: {} vs {best}", s.cost);
            let u = vec![1.0 / n as f64; n];
            check_certificate(&cost, n, n, &u, &u, &s);
        }
    }

    #[test]
    fn float_assignment_matches_brute_force(n in 1usize..=6, seed in proptest::collection::vec(-1e3f64..1e3, 36)) {
        let cost: Vec<f64> = seed.iter().take(n * n).copied().collect();
        let best = brute_assignment(&cost, n);
        let s = emd(&cost, n, n, None, None, &ExactOptions::default())?;
        prop_assert!((s.cost - best).abs() <= 1e-12 * (1.0 + best.abs()), "{} vs {best}", s.cost);
    }

    #[test]
    fn network_simplex_certificate(
        n in 1usize..=9,
        m in 1usize..=9,
        costs in proptest::collection::vec(0u8..5, 81),
        wa in proptest::collection::vec(0u32..6, 9),
        wb in proptest::collection::vec(0u32..6, 9),
    ) {
        let cost: Vec<f64> = costs.iter().take(n * m).map(|&v| f64::from(v) * 0.37).collect();
        let mut a: Vec<f64> = wa.iter().take(n).map(|&w| f64::from(w)).collect();
        let mut b: Vec<f64> = wb.iter().take(m).map(|&w| f64::from(w)).collect();
        a[0] += 1.0;
        b[0] += 1.0;
        let (sa, sb) = (a.iter().sum::<f64>(), b.iter().sum::<f64>());
        a.iter_mut().for_each(|x| *x /= sa);
        b.iter_mut().for_each(|x| *x /= sb);
        let s = emd(&cost, n, m, Some(&a), Some(&b), &ExactOptions::default())?;
        prop_assert!(s.converged);
        let b_scaled: Vec<f64> = b.iter().map(|x| x * s.b_rescaled_by).collect();
        check_certificate(&cost, n, m, &a, &b_scaled, &s);
    }
}

fn lcg_costs(n: usize, m: usize, seed: u64) -> Vec<f64> {
    let mut state = seed;
    (0..n * m)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 100.0
        })
        .collect()
}

#[test]
fn algorithms_agree_on_larger_uniform_problems() -> Result<()> {
    for (n, seed) in [(50, 1), (120, 2), (200, 3)] {
        let cost = lcg_costs(n, n, seed);
        let jv = emd(&cost, n, n, None, None, &opts(Algorithm::Assignment))?;
        let ns = emd(&cost, n, n, None, None, &opts(Algorithm::NetworkSimplex))?;
        assert!(
            (jv.cost - ns.cost).abs() <= 1e-12 * jv.cost,
            "{} vs {}",
            jv.cost,
            ns.cost
        );
        let u = vec![1.0 / n as f64; n];
        check_certificate(&cost, n, n, &u, &u, &jv);
        check_certificate(&cost, n, n, &u, &u, &ns);
    }
    Ok(())
}

#[test]
fn rectangular_uniform_uses_network_simplex() -> Result<()> {
    let (n, m) = (70, 45);
    let cost = lcg_costs(n, m, 9);
    let s = emd(&cost, n, m, None, None, &ExactOptions::default())?;
    assert_eq!(s.algorithm, "network_simplex");
    check_certificate(
        &cost,
        n,
        m,
        &vec![1.0 / n as f64; n],
        &vec![1.0 / m as f64; m],
        &s,
    );
    Ok(())
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cost = [1.0, 2.0, 3.0, 4.0];
    let o = ExactOptions::default();
    let code = |r: Result<ExactSolution>| r.err().map(|e| e.code());
    assert_eq!(
        code(emd(&cost, 2, 3, None, None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&cost, 0, 4, None, None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&[1.0, f64::NAN, 0.0, 1.0], 2, 2, None, None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&cost, 2, 2, Some(&[0.5, 0.6]), None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&cost, 2, 2, Some(&[-0.5, 1.5]), None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&cost, 2, 2, Some(&[0.5]), None, &o)),
        Some("invalid_argument")
    );
    assert_eq!(
        code(emd(&cost, 2, 2, Some(&[0.0, 0.0]), Some(&[0.0, 0.0]), &o)),
        Some("invalid_argument")
    );
    let ab = [0.3, 0.7];
    assert_eq!(
        code(emd(
            &cost,
            2,
            2,
            Some(&ab),
            None,
            &opts(Algorithm::Assignment)
        )),
        Some("invalid_argument")
    );
    assert!(emd(&cost, usize::MAX, 2, None, None, &o).is_err());
}

/// The candidate-subgraph solver, where it answers, reaches the dense solver's optimum; on
/// these problems it must answer (so the path is exercised), including a clustered point cloud
/// where many rows share near columns.
#[test]
fn candidate_subgraph_matches_dense_assignment() {
    let clustered = |n: usize| -> Vec<f64> {
        let pts = |seed: u64, shift: f64| -> Vec<(f64, f64)> {
            let r = lcg_costs(n, 2, seed);
            (0..n)
                .map(|i| {
                    let cluster = (i % 3) as f64;
                    (r[2 * i] + 3.0 * cluster + shift, r[2 * i + 1] - cluster)
                })
                .collect()
        };
        let (a, b) = (pts(11, 0.0), pts(12, 1.5));
        a.iter()
            .flat_map(|p| {
                b.iter()
                    .map(move |q| (p.0 - q.0).powi(2) + (p.1 - q.1).powi(2))
            })
            .collect()
    };
    for (n, cost) in [
        (150, lcg_costs(150, 150, 4)),
        (300, lcg_costs(300, 300, 5)),
        (240, clustered(240)),
    ] {
        let dense = super::assignment::solve(&cost, n);
        let sparse = super::sparse_assignment::solve(&cost, n);
        assert!(sparse.is_some(), "candidate subgraph gave up at n = {n}");
        let Some(sparse) = sparse else { return };
        let total = |x: &[usize]| {
            x.iter()
                .enumerate()
                .map(|(i, &j)| cost[i * n + j])
                .sum::<f64>()
        };
        let (d, s) = (total(&dense.col_of_row), total(&sparse.col_of_row));
        assert!(
            (d - s).abs() <= 1e-12 * d.abs().max(1.0),
            "n = {n}: {s} vs {d}"
        );
        let mut seen = vec![false; n];
        for &j in &sparse.col_of_row {
            assert!(!seen[j], "column {j} used twice");
            seen[j] = true;
        }
    }
}

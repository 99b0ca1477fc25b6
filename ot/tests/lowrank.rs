//! Low-rank Sinkhorn on tiny problems: marginals, determinism (also across thread counts),
//! factored barycentric images equal to the dense computation, and typed errors on bad input.
//! Agreement with POT itself is tested from Python (bindings/python/tests/test_ot_lowrank.py).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap_ot::OtError;
use steermap_ot::lowrank::{
    GammaInit, Init, LowRankParams, LowRankResult, OUTER_ITERATIONS, Products, barycentric_images,
    lowrank_sinkhorn,
};

fn cloud(n: usize, d: usize, seed: u64, shift: f64) -> Vec<f64> {
    // A small deterministic LCG: test data only.
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n * d)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0 + shift
        })
        .collect()
}

fn params(reg: f64, rank: Option<usize>) -> LowRankParams {
    LowRankParams {
        reg,
        rank,
        num_iter_max: 5000,
        threads: 1,
        ..LowRankParams::default()
    }
}

fn row_sums(f: &[f64], rank: usize) -> Vec<f64> {
    f.chunks_exact(rank).map(|r| r.iter().sum()).collect()
}

fn col_sums(f: &[f64], rank: usize) -> Vec<f64> {
    let mut s = vec![0.0; rank];
    for row in f.chunks_exact(rank) {
        for (a, b) in s.iter_mut().zip(row) {
            *a += b;
        }
    }
    s
}

fn l1(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(a, b)| (a - b).abs()).sum()
}

fn solve(n: usize, m: usize, d: usize, p: &LowRankParams) -> LowRankResult {
    let xs = cloud(n, d, 1, 0.0);
    let xt = cloud(m, d, 2, 0.7);
    match lowrank_sinkhorn(&xs, n, &xt, m, d, None, None, p) {
        Ok(res) => res,
        Err(e) => panic!("solver failed: {e}"),
    }
}

#[test]
fn factors_satisfy_the_marginal_constraints() {
    for (reg, rank, init) in [
        (1e-4, None, Init::Random { seed: 49 }),
        (0.1, Some(3), Init::Random { seed: 7 }),
        (1e-2, Some(5), Init::Deterministic),
    ] {
        let (n, m) = (14, 11);
        let p = LowRankParams {
            init,
            ..params(reg, rank)
        };
        let res = solve(n, m, 3, &p);
        let r = res.rank;
        assert_eq!(r, rank.unwrap_or(11).min(11));
        assert_eq!((res.q.len(), res.r.len(), res.g.len()), (n * r, m * r, r));
        assert_eq!(res.inner_iterations.len(), OUTER_ITERATIONS);
        assert!(res.converged, "{:?}", res.inner_iterations);
        let a = vec![1.0 / n as f64; n];
        let b = vec![1.0 / m as f64; m];
        // Dykstra's own stopping quantity, on the returned factors.
        let row_err = l1(&row_sums(&res.q, r), &a) + l1(&row_sums(&res.r, r), &b);
        assert!(row_err <= 1e-7 + 1e-12, "row marginals off by {row_err}");
        // The coupling constraints Q^T 1 = R^T 1 = g hold to Dykstra's accuracy too.
        assert!(l1(&col_sums(&res.q, r), &res.g) < 1e-6);
        assert!(l1(&col_sums(&res.r, r), &res.g) < 1e-6);
        assert!(res.g.iter().all(|g| *g >= p.alpha));
        assert!(
            res.marginal_error < 1e-6,
            "plan marginal error {}",
            res.marginal_error
        );
        assert!(
            res.q
                .iter()
                .chain(&res.r)
                .all(|v| v.is_finite() && *v > 0.0)
        );
        assert!(res.value.is_finite() && res.value_linear > 0.0);
    }
}

#[test]
fn deterministic_and_independent_of_the_thread_count() {
    let one = solve(150, 130, 6, &params(1e-3, Some(40)));
    let again = solve(150, 130, 6, &params(1e-3, Some(40)));
    let three = solve(
        150,
        130,
        6,
        &LowRankParams {
            threads: 3,
            ..params(1e-3, Some(40))
        },
    );
    assert_eq!(one, again);
    assert_eq!(one, three);
    let other_seed = solve(
        150,
        130,
        6,
        &LowRankParams {
            init: Init::Random { seed: 50 },
            ..params(1e-3, Some(40))
        },
    );
    assert_ne!(one.q, other_seed.q);
}

#[test]
fn float32_products_stay_close_and_are_thread_independent() {
    let (n, m, d) = (150, 130, 6);
    let xt = cloud(m, d, 2, 0.7);
    for (reg, rank) in [(1e-4, None), (1e-3, Some(40))] {
        let f32_params = |threads| LowRankParams {
            products: Products::F32,
            threads,
            ..params(reg, rank)
        };
        let exact = solve(n, m, d, &params(reg, rank));
        let one = solve(n, m, d, &f32_params(1));
        let three = solve(n, m, d, &f32_params(3));
        assert_eq!(one, three, "thread count changed the float32 result");
        assert_ne!(one.q, exact.q, "float32 products changed nothing");
        assert!(one.converged && one.marginal_error < 1e-6);
        let images = |r: &LowRankResult| barycentric_images(&r.q, &r.r, &r.g, &xt, d, 1).unwrap();
        let (y, y64) = (images(&one), images(&exact));
        let diff: f64 = y
            .chunks_exact(d)
            .zip(y64.chunks_exact(d))
            .map(|(a, b)| {
                let num: f64 = a.iter().zip(b).map(|(x, z)| (x - z).powi(2)).sum();
                (num / b.iter().map(|z| z * z).sum::<f64>()).sqrt()
            })
            .sum::<f64>()
            / n as f64;
        assert!(diff < 0.05, "float32 images differ by {diff} (reg {reg})");
    }
}

#[test]
fn given_init_is_used_as_is() {
    let (n, m, d) = (10, 8, 2);
    let det = solve(
        n,
        m,
        d,
        &LowRankParams {
            init: Init::Deterministic,
            ..params(1e-2, Some(4))
        },
    );
    // Rebuild POT's deterministic init by hand and pass it in: same answer.
    let r = 4;
    let ramp = |len: usize| -> Vec<f64> {
        let t = (len * (len + 1)) as f64 / 2.0;
        (1..=len).map(|i| i as f64 / t).collect()
    };
    let g = vec![0.25; r];
    let lambda = (1.0 / n as f64).min(1.0 / m as f64).min(0.25) / 2.0;
    let g1 = ramp(r);
    let g2: Vec<f64> = g
        .iter()
        .zip(&g1)
        .map(|(x, y)| (x - lambda * y) / (1.0 - lambda))
        .collect();
    let factor = |len: usize| -> Vec<f64> {
        let w1 = ramp(len);
        let w: Vec<f64> = w1
            .iter()
            .map(|x| (1.0 / len as f64 - lambda * x) / (1.0 - lambda))
            .collect();
        let mut f = Vec::new();
        for (p1, p2) in w1.iter().zip(&w) {
            for (h1, h2) in g1.iter().zip(&g2) {
                f.push(lambda * (p1 * h1) + (1.0 - lambda) * (p2 * h2));
            }
        }
        f
    };
    let given = Init::Given {
        q: factor(n),
        r: factor(m),
        g,
    };
    let res = solve(
        n,
        m,
        d,
        &LowRankParams {
            init: given,
            ..params(1e-2, Some(4))
        },
    );
    assert_eq!(res, det);
}

#[test]
fn theory_step_size_runs_and_keeps_the_marginals() {
    let p = LowRankParams {
        gamma_init: GammaInit::Theory,
        alpha: 1e-2,
        ..params(0.1, Some(3))
    };
    let res = solve(9, 7, 2, &p);
    assert!(res.marginal_error < 1e-6);
}

#[test]
fn factored_images_equal_the_dense_plan_images() {
    let (n, m, d) = (13, 9, 4);
    let res = solve(n, m, d, &params(1e-2, Some(5)));
    let xt = cloud(m, d, 2, 0.7);
    let y = match barycentric_images(&res.q, &res.r, &res.g, &xt, d, 2) {
        Ok(y) => y,
        Err(e) => panic!("{e}"),
    };
    let r = res.rank;
    for i in 0..n {
        let mut num = vec![0.0; d];
        let mut mass = 0.0;
        for j in 0..m {
            let pij: f64 = (0..r)
                .map(|k| res.q[i * r + k] * res.r[j * r + k] / res.g[k])
                .sum();
            mass += pij;
            for (c, v) in num.iter_mut().enumerate() {
                *v += pij * xt[j * d + c];
            }
        }
        for c in 0..d {
            let want = num[c] / mass;
            assert!(
                (y[i * d + c] - want).abs() < 1e-12 * (1.0 + want.abs()),
                "row {i} col {c}"
            );
        }
    }
}

fn code_of(r: Result<LowRankResult, OtError>) -> &'static str {
    match r {
        Ok(_) => "ok",
        Err(e) => e.code(),
    }
}

#[test]
fn bad_input_is_a_typed_error() {
    let xs = cloud(5, 2, 1, 0.0);
    let xt = cloud(4, 2, 2, 0.0);
    let ok = params(0.1, None);
    let run =
        |xs: &[f64],
         n,
         xt: &[f64],
         m,
         d,
         a: Option<&[f64]>,
         b: Option<&[f64]>,
         p: &LowRankParams| { code_of(lowrank_sinkhorn(xs, n, xt, m, d, a, b, p)) };
    assert_eq!(run(&xs, 5, &xt, 4, 2, None, None, &ok), "ok");
    assert_eq!(run(&[], 0, &xt, 4, 2, None, None, &ok), "invalid_argument");
    assert_eq!(run(&xs, 5, &xt, 4, 3, None, None, &ok), "invalid_argument");
    let mut nan = xs.clone();
    nan[3] = f64::NAN;
    assert_eq!(run(&nan, 5, &xt, 4, 2, None, None, &ok), "invalid_argument");
    assert_eq!(
        run(&xs, 5, &xt, 4, 2, Some(&[0.2; 4]), None, &ok),
        "invalid_argument"
    );
    assert_eq!(
        run(&xs, 5, &xt, 4, 2, Some(&[0.5; 5]), None, &ok),
        "invalid_argument"
    );
    assert_eq!(
        run(
            &xs,
            5,
            &xt,
            4,
            2,
            Some(&[0.3, 0.3, 0.3, 0.3, -0.2]),
            None,
            &ok
        ),
        "invalid_argument"
    );
    for bad in [
        LowRankParams {
            rank: Some(0),
            ..ok.clone()
        },
        LowRankParams {
            reg: -1.0,
            ..ok.clone()
        },
        LowRankParams {
            reg: f64::INFINITY,
            ..ok.clone()
        },
        LowRankParams {
            alpha: 0.3,
            ..ok.clone()
        },
        LowRankParams {
            num_iter_max: 0,
            ..ok.clone()
        },
        LowRankParams {
            stop_thr: 1.0,
            ..ok.clone()
        },
        LowRankParams {
            init: Init::Given {
                q: vec![0.05; 20],
                r: vec![0.0625; 16],
                g: vec![0.2; 3],
            },
            ..ok.clone()
        },
        LowRankParams {
            init: Init::Given {
                q: vec![0.0; 20],
                r: vec![0.0625; 16],
                g: vec![0.25; 4],
            },
            ..ok.clone()
        },
    ] {
        assert_eq!(
            run(&xs, 5, &xt, 4, 2, None, None, &bad),
            "invalid_argument",
            "{bad:?}"
        );
    }
    // A size whose factors would exceed the limit is refused before allocating them.
    let huge = 1usize << 40;
    assert_eq!(
        run(&xs, huge, &xt, 4, 2, None, None, &ok),
        "invalid_argument"
    );
    assert!(barycentric_images(&[1.0; 6], &[1.0; 4], &[0.5, 0.5], &[1.0; 3], 2, 1).is_err());
    assert!(barycentric_images(&[1.0; 6], &[1.0; 4], &[0.5, 0.0], &[1.0; 4], 2, 1).is_err());
}

//! The native gate's SVM: KKT conditions at the returned point (checked from the Gram matrix, not
//! from the solver's state), the scheme's folds, thread independence, and typed errors.
//! Agreement with scikit-learn is tested from Python (bindings/python/tests/test_gate.py,
//! python-export/tests/test_gate_native.py).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap_ot::Mat;
use steermap_ot::gate::{GateError, GateOptions, Gram, fit_linear_svm_gate, fit_svm};

/// Deterministic test data: two Gaussian-ish clouds (sum of uniforms), shifted along axis 0.
fn clouds(n1: usize, n0: usize, d: usize, shift: f64, seed: u64) -> (Vec<f64>, Vec<bool>) {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut unif = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut x = Vec::with_capacity((n1 + n0) * d);
    let mut labels = Vec::with_capacity(n1 + n0);
    for r in 0..n1 + n0 {
        let pos = r < n1;
        for k in 0..d {
            let z = (0..4).map(|_| unif()).sum::<f64>() - 2.0;
            x.push(z + if pos && k == 0 { shift } else { 0.0 });
        }
        labels.push(pos);
    }
    (x, labels)
}

fn folds(labels: &[bool], k: usize) -> Vec<usize> {
    // stratified round robin per class
    let (mut c0, mut c1) = (0, 0);
    labels
        .iter()
        .map(|&p| {
            let c = if p { &mut c1 } else { &mut c0 };
            *c += 1;
            (*c - 1) % k
        })
        .collect()
}

/// KKT check of a fit on `rows` from the f32 Gram entries the solver used, in f64: with
/// `s_i = Σ_j coef_j K_ij + b` and `ỹ_i = ±1`, the margins `ỹ_i s_i` must be ≥ 1 − tol at
/// α = 0, ≤ 1 + tol at α = C and = 1 ± tol in between; Σ coef = 0; 0 ≤ α ≤ C.
fn check_kkt(gram: &Gram, rows: &[usize], labels: &[bool], coef: &[f64], b: f64, c: f64, tol: f64) {
    let sum: f64 = coef.iter().sum();
    assert!(sum.abs() < 1e-9, "y^T alpha = {sum}");
    let mut worst = 0.0f64;
    for (k, &ri) in rows.iter().enumerate() {
        let yi = if labels[ri] { 1.0 } else { -1.0 };
        let alpha = coef[k] * yi;
        assert!(alpha >= 0.0 && alpha <= c, "alpha {alpha} outside [0, {c}]");
        let s: f64 = rows
            .iter()
            .zip(coef)
            .map(|(&rj, &cj)| cj * f64::from(gram.get(ri, rj)))
            .sum::<f64>()
            + b;
        let margin = yi * s;
        let viol = if alpha <= 0.0 {
            (1.0 - margin).max(0.0)
        } else if alpha >= c {
            (margin - 1.0).max(0.0)
        } else {
            (margin - 1.0).abs()
        };
        worst = worst.max(viol);
    }
    assert!(worst <= tol, "worst KKT violation {worst} > {tol}");
}

#[test]
fn kkt_holds_at_the_optimum() {
    for (n1, n0, d, shift, c) in [
        (60, 70, 5, 1.0, 0.1),  // overlapping
        (40, 40, 3, 6.0, 1.0),  // separable
        (30, 25, 80, 0.5, 0.1), // d > n
        (90, 20, 4, 1.5, 10.0), // imbalanced, large C
    ] {
        let (x, labels) = clouds(n1, n0, d, shift, 7);
        let n = n1 + n0;
        let gram = Gram::new(Mat::new(&x, n, d).unwrap(), 1).unwrap();
        let rows: Vec<usize> = (0..n).collect();
        for eps in [1e-3, 1e-8] {
            let opts = GateOptions {
                c,
                eps,
                ..GateOptions::default()
            };
            let fit = fit_svm(&gram, &rows, &labels, &opts).unwrap();
            assert!(fit.converged);
            assert!(fit.gap < eps, "gap {} >= eps {eps}", fit.gap);
            // libsvm's stopping rule bounds the spread of y_i G_i, i.e. the margin errors, by eps
            // (half of it on each side of the bias); rounding adds a little.
            check_kkt(&gram, &rows, &labels, &fit.coef, fit.bias, c, eps + 1e-9);
            assert!(fit.n_support > 0 && fit.iterations > 0);
        }
    }
}

#[test]
fn shrinking_changes_the_path_not_the_optimum() {
    let (x, labels) = clouds(80, 90, 6, 1.0, 3);
    let n = labels.len();
    let gram = Gram::new(Mat::new(&x, n, 6).unwrap(), 1).unwrap();
    let rows: Vec<usize> = (0..n).collect();
    let fit = |shrinking| {
        let opts = GateOptions {
            eps: 1e-10,
            shrinking,
            ..GateOptions::default()
        };
        fit_svm(&gram, &rows, &labels, &opts).unwrap()
    };
    let (a, b) = (fit(true), fit(false));
    // the dual optimum is unique here up to the tolerance; the objective certainly is
    assert!((a.objective - b.objective).abs() < 1e-9 * a.objective.abs());
    assert!((a.bias - b.bias).abs() < 1e-6, "{} vs {}", a.bias, b.bias);
}

#[test]
fn the_gate_scheme_is_thread_independent_and_consistent() {
    let (x, labels) = clouds(70, 65, 8, 1.2, 11);
    let n = labels.len();
    let f = folds(&labels, 5);
    let m = Mat::new(&x, n, 8).unwrap();
    let run = |threads| {
        let opts = GateOptions {
            threads,
            ..GateOptions::default()
        };
        fit_linear_svm_gate(m, &labels, &f, &opts).unwrap()
    };
    let (g1, g3) = (run(1), run(3));
    assert_eq!(g1.weight, g3.weight);
    assert_eq!(g1.bias.to_bits(), g3.bias.to_bits());
    assert_eq!(g1.a.to_bits(), g3.a.to_bits());
    assert_eq!(g1.oof_decision, g3.oof_decision);
    assert!(g1.converged());
    assert_eq!(g1.fits.len(), 6);
    // fold k's fit never saw the rows it scores
    for (k, fit) in g1.fits.iter().take(5).enumerate() {
        assert!(fit.rows.iter().all(|&r| f[r] != k));
        assert_eq!(fit.rows.len(), f.iter().filter(|&&g| g != k).count());
    }
    // decision values: w·x + b with w = Σ coef x
    let full = &g1.fits[5];
    for r in [0, 17, n - 1] {
        let s: f64 = full
            .rows
            .iter()
            .zip(&full.coef)
            .map(|(&j, &c)| {
                c * x[j * 8..j * 8 + 8]
                    .iter()
                    .zip(&x[r * 8..r * 8 + 8])
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
            })
            .sum::<f64>()
            + full.bias;
        assert!((s - g1.train_decision[r]).abs() < 1e-10);
    }
    // the sigmoid decreases with the score: label 1 has the larger decision values
    assert!(g1.a < 0.0);
}

fn code(r: Result<impl std::fmt::Debug, GateError>) -> &'static str {
    r.err().map(|e| e.code()).unwrap_or("ok")
}

#[test]
fn typed_errors() {
    let (x, labels) = clouds(12, 12, 3, 1.0, 5);
    let n = labels.len();
    let m = Mat::new(&x, n, 3).unwrap();
    let f = folds(&labels, 3);
    let o = GateOptions::default();
    assert_eq!(code(fit_linear_svm_gate(m, &labels, &f, &o)), "ok");
    // one class
    let ones = vec![true; n];
    assert_eq!(code(fit_linear_svm_gate(m, &ones, &f, &o)), "single_class");
    // fewer rows of a class than folds
    let f13: Vec<usize> = (0..n).map(|r| r % 13).collect();
    assert_eq!(
        code(fit_linear_svm_gate(m, &labels, &f13, &o)),
        "too_few_samples"
    );
    // a fold holding out every row of a class
    let fclass: Vec<usize> = labels.iter().map(|&p| usize::from(p)).collect();
    assert_eq!(
        code(fit_linear_svm_gate(m, &labels, &fclass, &o)),
        "too_few_samples"
    );
    // a fold number with no rows
    let gap: Vec<usize> = f.iter().map(|&k| if k == 1 { 3 } else { k }).collect();
    assert_eq!(
        code(fit_linear_svm_gate(m, &labels, &gap, &o)),
        "invalid_argument"
    );
    // one fold only
    assert_eq!(
        code(fit_linear_svm_gate(m, &labels, &vec![0; n], &o)),
        "invalid_argument"
    );
    // lengths
    assert_eq!(
        code(fit_linear_svm_gate(m, &labels[1..], &f, &o)),
        "invalid_argument"
    );
    // non-finite input
    for v in [f64::NAN, f64::INFINITY] {
        let mut bad = x.clone();
        bad[7] = v;
        let mb = Mat::new(&bad, n, 3).unwrap();
        assert_eq!(
            code(fit_linear_svm_gate(mb, &labels, &f, &o)),
            "input_non_finite"
        );
    }
    // options
    for bad_o in [
        GateOptions { c: 0.0, ..o },
        GateOptions { c: f64::NAN, ..o },
        GateOptions { eps: -1.0, ..o },
        GateOptions { max_iter: 0, ..o },
    ] {
        assert_eq!(
            code(fit_linear_svm_gate(m, &labels, &f, &bad_o)),
            "invalid_argument"
        );
    }
    // max_iter reached: an error, or a reported non-convergence
    let tight = GateOptions { max_iter: 3, ..o };
    let e = fit_linear_svm_gate(m, &labels, &f, &tight).unwrap_err();
    assert_eq!(e.code(), "not_converged");
    assert!(e.to_string().contains("max_iter = 3"), "{e}");
    let lax = GateOptions {
        max_iter: 3,
        require_convergence: false,
        ..o
    };
    let g = fit_linear_svm_gate(m, &labels, &f, &lax).unwrap();
    assert!(!g.converged());
    assert!(g.fits.iter().all(|f| f.iterations <= 3));
    // too many rows: refused before allocating the Gram matrix
    let huge = vec![0.0; 16_385];
    let mh = Mat::new(&huge, 16_385, 1).unwrap();
    assert_eq!(code(Gram::new(mh, 1)), "invalid_argument");
}

#[test]
fn duplicated_rows_are_fine() {
    let (mut x, mut labels) = clouds(30, 30, 4, 0.8, 9);
    let copy = x[..40].to_vec(); // rows 0..10 again, with their labels
    x.extend_from_slice(&copy);
    labels.extend_from_within(..10);
    let n = labels.len();
    let gram = Gram::new(Mat::new(&x, n, 4).unwrap(), 1).unwrap();
    let rows: Vec<usize> = (0..n).collect();
    let opts = GateOptions::default();
    let fit = fit_svm(&gram, &rows, &labels, &opts).unwrap();
    check_kkt(
        &gram,
        &rows,
        &labels,
        &fit.coef,
        fit.bias,
        opts.c,
        1e-3 + 1e-9,
    );
}

//! The DiMaS feature gate, natively: a linear C-SVC with Platt-calibrated probabilities, fitted
//! as scikit-learn fits `CalibratedClassifierCV(SVC(kernel="linear", C), method="sigmoid",
//! ensemble=False, cv=folds)` (the exporter's gate, python-export/steermap_export/fit/gate.py):
//!
//! 1. one Gram matrix `K = X Xᵀ` (faer GEMM over fixed row blocks, lower triangle mirrored, so
//!    it is symmetric and the same for any thread count), held in float32 like libsvm's `Q`;
//! 2. for each fold, the SVM on the fold's training rows (the fold's rows of `K`, no
//!    recomputation), and its decision values on the fold's held-out rows (out-of-fold values);
//! 3. Platt's sigmoid fitted to the out-of-fold values ([`platt`]);
//! 4. the SVM on every row, whose `w = Σ α_i ỹ_i x_i` and `b` are the stored gate.
//!
//! The SVMs are solved by libsvm's algorithm ([`smo`]); the folds come from the caller
//! (scikit-learn's `StratifiedKFold`), as a fold number per row. Rows are grouped per class as
//! libsvm groups them (label-0 rows first, in the given order, then label-1 rows), and the
//! libsvm label +1 is class 0, as in scikit-learn; decision values are returned with
//! scikit-learn's sign (positive for label 1). The SVM fits run in parallel, one per thread;
//! results do not depend on the thread count.

mod platt;
mod smo;

use faer::{Accum, MatMut, Par};

use crate::cost::Mat;
use crate::par;

/// Largest number of rows the gate accepts: its float32 Gram matrix (`n²` entries) plus one
/// problem's copy per thread must fit comfortably in memory (2 × 1 GiB at the limit).
pub const MAX_ROWS: usize = 16_384;

/// Rows of the Gram matrix per GEMM block (fixed: results do not depend on the thread count).
const ROW_BLOCK: usize = 128;

/// A gate failure, with a stable code (the exporter's `ExportError` codes where one exists).
#[derive(Debug, thiserror::Error)]
pub enum GateError {
    /// Shapes, labels, folds or options that cannot be used.
    #[error("{0}")]
    InvalidArgument(String),
    /// A NaN or infinity in the rows.
    #[error("{0}")]
    NonFinite(String),
    /// Only one class in the rows (or in a fold's training rows).
    #[error("{0}")]
    SingleClass(String),
    /// Fewer rows of a class than folds.
    #[error("{0}")]
    TooFewSamples(String),
    /// An SVM fit reached `max_iter` before libsvm's stopping rule held.
    #[error(
        "{fit}: the SVM did not converge in max_iter = {max_iter} iterations (KKT gap {gap:.3e}, eps {eps:.1e})"
    )]
    NotConverged {
        /// Which fit (`fold k` or `all rows`).
        fit: String,
        /// The limit that stopped it.
        max_iter: u64,
        /// `m(α) − M(α)` where it stopped.
        gap: f64,
        /// The stopping tolerance.
        eps: f64,
    },
    /// The fit produced non-finite parameters.
    #[error("{0}")]
    SolverFailed(String),
}

impl GateError {
    /// The stable code.
    pub fn code(&self) -> &'static str {
        match self {
            GateError::InvalidArgument(_) => "invalid_argument",
            GateError::NonFinite(_) => "input_non_finite",
            GateError::SingleClass(_) => "single_class",
            GateError::TooFewSamples(_) => "too_few_samples",
            GateError::NotConverged { .. } => "not_converged",
            GateError::SolverFailed(_) => "solver_failed",
        }
    }
}

/// Result of a gate function.
pub type GateResult<T> = std::result::Result<T, GateError>;

/// Options of [`fit_linear_svm_gate`]; the defaults are scikit-learn's `SVC` defaults and the
/// exporter's `C`.
#[derive(Debug, Clone, Copy)]
pub struct GateOptions {
    /// SVM regularisation C (> 0).
    pub c: f64,
    /// libsvm's stopping tolerance (`tol`): stop when `m(α) − M(α) < eps`.
    pub eps: f64,
    /// libsvm's shrinking heuristic (it changes the path, not the stopping rule).
    pub shrinking: bool,
    /// Iteration limit per SVM fit ([`GateError::NotConverged`] when reached and
    /// `require_convergence`).
    pub max_iter: u64,
    /// Fail when an SVM reaches `max_iter` (else return with `converged = false`).
    pub require_convergence: bool,
    /// Threads (0 = every core): the Gram GEMM blocks and the SVM fits are spread over them.
    pub threads: usize,
}

impl Default for GateOptions {
    fn default() -> Self {
        GateOptions {
            c: 0.1,
            eps: 1e-3,
            shrinking: true,
            max_iter: 100_000_000,
            require_convergence: true,
            threads: 0,
        }
    }
}

/// One SVM fit of the scheme.
#[derive(Debug, Clone)]
pub struct SvmFit {
    /// Training rows (indices into the gate's rows, increasing).
    pub rows: Vec<usize>,
    /// Dual coefficients `α_i ỹ_i` per training row (ỹ = +1 for label 1), scikit-learn's
    /// `dual_coef_` over every row (zero off the support).
    pub coef: Vec<f64>,
    /// Intercept (scikit-learn's `intercept_`, libsvm's ρ).
    pub bias: f64,
    /// SMO iterations (scikit-learn's `n_iter_`).
    pub iterations: u64,
    /// `m(α) − M(α)` at the returned point.
    pub gap: f64,
    /// Dual objective `½ αᵀQα − Σ α`.
    pub objective: f64,
    /// Rows with `α > 0`.
    pub n_support: usize,
    /// The stopping rule held (not stopped by `max_iter`).
    pub converged: bool,
}

/// The fitted gate.
#[derive(Debug, Clone)]
pub struct GateFit {
    /// `w = Σ α_i ỹ_i x_i` of the SVM on every row (f64).
    pub weight: Vec<f64>,
    /// `b`: decision value `s = w·x + b`, positive for label 1.
    pub bias: f64,
    /// Platt slope: `p(label 1) = 1 / (1 + exp(A s + B))`.
    pub a: f64,
    /// Platt offset.
    pub b: f64,
    /// `w·x_i + b` for every row.
    pub train_decision: Vec<f64>,
    /// Out-of-fold decision values (each row scored by the SVM of the fold that held it out).
    pub oof_decision: Vec<f64>,
    /// The fold fits in fold order, then the fit on every row.
    pub fits: Vec<SvmFit>,
    /// Newton iterations of the sigmoid fit.
    pub platt_iterations: usize,
    /// max |gradient| of the sigmoid's loss at (A, B) (on the scaled decision values).
    pub platt_gradient: f64,
}

impl GateFit {
    /// Every SVM fit met the stopping rule.
    pub fn converged(&self) -> bool {
        self.fits.iter().all(|f| f.converged)
    }
}

/// The linear-kernel Gram matrix of the rows, as the solver holds it.
#[derive(Debug, Clone)]
pub struct Gram {
    n: usize,
    /// `K_ij` in float32, row-major `n × n` (exactly symmetric).
    k32: Vec<f32>,
    /// `K_ii` in f64.
    diag: Vec<f64>,
}

impl Gram {
    /// `K = X Xᵀ` for the rows of `x`.
    pub fn new(x: Mat<'_>, threads: usize) -> GateResult<Gram> {
        let n = x.rows;
        if n > MAX_ROWS {
            return Err(GateError::InvalidArgument(format!(
                "the gate accepts at most {MAX_ROWS} rows, got {n}"
            )));
        }
        check_finite(x.data)?;
        let mut k32 = vec![0.0f32; n * n];
        let xf = x.faer();
        par::for_each_chunk_off_thread(
            &mut k32,
            ROW_BLOCK * n.max(1),
            par::thread_count(threads),
            |blk, chunk| {
                let r0 = blk * ROW_BLOCK;
                let rows = chunk.len() / n.max(1);
                let cols = r0 + rows; // lower triangle (and the diagonal block) only
                let mut tmp = vec![0.0f64; rows * cols];
                faer::linalg::matmul::matmul(
                    MatMut::from_row_major_slice_mut(&mut tmp, rows, cols),
                    Accum::Replace,
                    xf.subrows(r0, rows),
                    xf.subrows(0, cols).transpose(),
                    1.0,
                    Par::Seq,
                );
                for (r, (dst, src)) in chunk
                    .chunks_exact_mut(n)
                    .zip(tmp.chunks_exact(cols))
                    .enumerate()
                {
                    let upto = r0 + r + 1;
                    for (d, &s) in dst[..upto].iter_mut().zip(&src[..upto]) {
                        *d = s as f32;
                    }
                }
            },
        );
        for i in 0..n {
            for j in i + 1..n {
                k32[i * n + j] = k32[j * n + i];
            }
        }
        let diag = (0..n)
            .map(|i| x.row(i).iter().map(|v| v * v).sum::<f64>())
            .collect();
        Ok(Gram { n, k32, diag })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.n
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// `K_ij` as the solver sees it (float32).
    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.k32.get(i * self.n + j).copied().unwrap_or(0.0)
    }
}

fn check_finite(values: &[f64]) -> GateResult<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(GateError::NonFinite(format!(
            "the gate rows have a non-finite value at flat index {i}"
        ))),
    }
}

fn check_options(o: &GateOptions) -> GateResult<()> {
    if !(o.c.is_finite() && o.c > 0.0) {
        return Err(GateError::InvalidArgument(format!(
            "C must be a finite number > 0, got {}",
            o.c
        )));
    }
    if !(o.eps.is_finite() && o.eps > 0.0) {
        return Err(GateError::InvalidArgument(format!(
            "eps must be a finite number > 0, got {}",
            o.eps
        )));
    }
    if o.max_iter == 0 {
        return Err(GateError::InvalidArgument("max_iter must be >= 1".into()));
    }
    Ok(())
}

/// Fits the SVM on `rows` (indices into the Gram matrix, any order) with `labels` per Gram row
/// (`true` = label 1). Returns coefficients in the order of `rows`.
pub fn fit_svm(
    gram: &Gram,
    rows: &[usize],
    labels: &[bool],
    options: &GateOptions,
) -> GateResult<SvmFit> {
    check_options(options)?;
    if labels.len() != gram.n {
        return Err(GateError::InvalidArgument(format!(
            "{} labels for {} Gram rows",
            labels.len(),
            gram.n
        )));
    }
    if let Some(&r) = rows.iter().find(|&&r| r >= gram.n) {
        return Err(GateError::InvalidArgument(format!(
            "training row {r} is outside the {} Gram rows",
            gram.n
        )));
    }
    let n1 = rows.iter().filter(|&&r| labels[r]).count();
    if n1 == 0 || n1 == rows.len() {
        return Err(GateError::SingleClass(format!(
            "the SVM training rows have one class only ({n1} of {} rows have label 1)",
            rows.len()
        )));
    }
    // libsvm's grouping: class 0 (its +1) first, then class 1 (its −1), each in the given order.
    let grouped: Vec<usize> = (0..rows.len())
        .filter(|&k| !labels[rows[k]])
        .chain((0..rows.len()).filter(|&k| labels[rows[k]]))
        .collect();
    let l = grouped.len();
    let g_rows: Vec<usize> = grouped.iter().map(|&k| rows[k]).collect();
    let y: Vec<f64> = g_rows
        .iter()
        .map(|&r| if labels[r] { -1.0 } else { 1.0 })
        .collect();
    let mut q = vec![0.0f32; l * l];
    for (t, (dst, &rt)) in q.chunks_exact_mut(l).zip(&g_rows).enumerate() {
        let src = &gram.k32[rt * gram.n..(rt + 1) * gram.n];
        let yt = y[t];
        for ((d, &ru), &yu) in dst.iter_mut().zip(&g_rows).zip(&y) {
            // (Qfloat)(y_t y_u K): the sign commutes with the rounding to f32
            let v = src[ru];
            *d = if yt * yu > 0.0 { v } else { -v };
        }
    }
    let qd: Vec<f64> = g_rows.iter().map(|&r| gram.diag[r]).collect();
    let s = smo::solve(
        q,
        qd,
        y.clone(),
        options.c,
        options.eps,
        options.shrinking,
        options.max_iter,
    );
    let mut coef = vec![0.0; rows.len()];
    for (t, &k) in grouped.iter().enumerate() {
        // scikit-learn's binary sign: dual_coef_ = −α y (libsvm's y), intercept_ = ρ
        coef[k] = -(s.alpha[t] * y[t]);
    }
    let n_support = s.alpha.iter().filter(|&&a| a > 0.0).count();
    if !(s.rho.is_finite() && coef.iter().all(|c| c.is_finite())) {
        return Err(GateError::SolverFailed(
            "the SVM produced non-finite coefficients".into(),
        ));
    }
    Ok(SvmFit {
        rows: rows.to_vec(),
        coef,
        bias: s.rho,
        iterations: s.iterations,
        gap: s.gap,
        objective: s.objective,
        n_support,
        converged: !s.hit_max_iter,
    })
}

/// `w = Σ coef_i x_i` over the fit's rows, support rows in libsvm's order (class 0, then 1).
fn weights(x: Mat<'_>, fit: &SvmFit, labels: &[bool]) -> Vec<f64> {
    let mut w = vec![0.0f64; x.cols];
    for class in [false, true] {
        for (&r, &c) in fit.rows.iter().zip(&fit.coef) {
            if c != 0.0 && labels[r] == class {
                for (wk, &xk) in w.iter_mut().zip(x.row(r)) {
                    *wk += c * xk;
                }
            }
        }
    }
    w
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Fits the gate on the rows of `x` with `labels` (`true` = label 1, the source tail) and the
/// cross-validation folds `folds` (the fold that holds each row out, `0..k`, `k >= 2`).
pub fn fit_linear_svm_gate(
    x: Mat<'_>,
    labels: &[bool],
    folds: &[usize],
    options: &GateOptions,
) -> GateResult<GateFit> {
    check_options(options)?;
    let n = x.rows;
    if labels.len() != n || folds.len() != n {
        return Err(GateError::InvalidArgument(format!(
            "{n} rows but {} labels and {} fold numbers",
            labels.len(),
            folds.len()
        )));
    }
    if x.cols == 0 {
        return Err(GateError::InvalidArgument(
            "the gate rows have no features (d = 0)".into(),
        ));
    }
    let n1 = labels.iter().filter(|&&p| p).count();
    if n1 == 0 || n1 == n {
        return Err(GateError::SingleClass(format!(
            "the gate training set has only one class ({n1} rows of label 1, {} of label 0)",
            n - n1
        )));
    }
    let k = folds.iter().copied().max().map_or(0, |m| m + 1);
    if k < 2 {
        return Err(GateError::InvalidArgument(format!(
            "the gate needs at least 2 folds, got {k}"
        )));
    }
    if k > n {
        return Err(GateError::InvalidArgument(format!(
            "fold number {} is out of range for {n} rows",
            k - 1
        )));
    }
    if n1.min(n - n1) < k {
        return Err(GateError::TooFewSamples(format!(
            "the gate's {k}-fold calibration needs >= {k} rows per class (label 1: {n1}, label 0: {})",
            n - n1
        )));
    }
    for f in 0..k {
        let held = folds.iter().filter(|&&g| g == f).count();
        let held1 = folds
            .iter()
            .zip(labels)
            .filter(|&(&g, &p)| g == f && p)
            .count();
        if held == 0 {
            return Err(GateError::InvalidArgument(format!(
                "fold {f} holds out no rows"
            )));
        }
        if held1 == n1 || held - held1 == n - n1 {
            return Err(GateError::TooFewSamples(format!(
                "fold {f} holds out every row of a class: its training rows have one class"
            )));
        }
    }
    check_finite(x.data)?;
    let gram = Gram::new(x, options.threads)?;
    // the fit on every row first (the largest), then the folds
    let mut tasks: Vec<Vec<usize>> = vec![(0..n).collect()];
    for f in 0..k {
        tasks.push((0..n).filter(|&r| folds[r] != f).collect());
    }
    let mut results: Vec<Option<GateResult<SvmFit>>> = (0..tasks.len()).map(|_| None).collect();
    let threads = par::thread_count(options.threads).min(tasks.len());
    let serial = GateOptions {
        threads: 1,
        ..*options
    };
    par::for_each_chunk(&mut results, 1, threads, |t, slot| {
        if let (Some(out), Some(rows)) = (slot.first_mut(), tasks.get(t)) {
            *out = Some(fit_svm(&gram, rows, labels, &serial));
        }
    });
    let mut fits = Vec::with_capacity(tasks.len());
    for (t, r) in results.into_iter().enumerate() {
        let fit = match r {
            Some(Ok(f)) => f,
            Some(Err(e)) => return Err(e),
            None => {
                return Err(GateError::SolverFailed(format!("SVM fit {t} did not run")));
            }
        };
        if !fit.converged && options.require_convergence {
            return Err(GateError::NotConverged {
                fit: if t == 0 {
                    "all rows".into()
                } else {
                    format!("fold {}", t - 1)
                },
                max_iter: options.max_iter,
                gap: fit.gap,
                eps: options.eps,
            });
        }
        fits.push(fit);
    }
    // folds in fold order, then the fit on every row
    fits.rotate_left(1);
    let mut oof = vec![0.0f64; n];
    for (f, fit) in fits.iter().take(k).enumerate() {
        let w = weights(x, fit, labels);
        for r in (0..n).filter(|&r| folds[r] == f) {
            oof[r] = dot(&w, x.row(r)) + fit.bias;
        }
    }
    let full = fits
        .last()
        .ok_or_else(|| GateError::SolverFailed("no full fit".into()))?;
    let weight = weights(x, full, labels);
    let bias = full.bias;
    let train_decision: Vec<f64> = (0..n).map(|r| dot(&weight, x.row(r)) + bias).collect();
    let sig = platt::fit(&oof, labels);
    if !(sig.a.is_finite() && sig.b.is_finite() && weight.iter().all(|v| v.is_finite())) {
        return Err(GateError::SolverFailed(
            "the gate SVM or its calibration produced non-finite parameters".into(),
        ));
    }
    Ok(GateFit {
        weight,
        bias,
        a: sig.a,
        b: sig.b,
        train_decision,
        oof_decision: oof,
        fits,
        platt_iterations: sig.iterations,
        platt_gradient: sig.gradient,
    })
}

//! Low-rank Sinkhorn (Scetbon, Cuturi & Peyré 2021, "Low-rank Sinkhorn factorization"),
//! reproducing POT's `ot.lowrank.lowrank_sinkhorn` (POT 0.9.5): the squared-Euclidean cost in
//! its rank-(d + 2) factorisation `C = M1 M2^T` (optionally rescaled), the initialisation of
//! (Q, R, g), 100 mirror-descent steps (POT's fixed count) with POT's step size `gamma`
//! ("rescale" or "theory"), and in each step POT's LR-Dykstra projection with its stopping rule
//! (stop when `||u1 (eps1 v1) - a||_1 + ||u2 (eps2 v2) - b||_1 <= stopThr`, at most
//! `numItermax` iterations). The plan is `P = Q diag(1/g) R^T`; no n x m matrix is formed.
//!
//! What differs from POT, on purpose:
//! * The "random" initialisation draws from [`rng`](self) (SplitMix64 + Box–Muller) unless the
//!   caller passes the initial factors ([`Init::Given`]). The Python wrapper
//!   (`steermap.ot.lowrank_sinkhorn`) draws them with numpy's `RandomState(seed_init)` exactly as
//!   POT does, so from Python the initialisation is POT's. "kmeans" is done by the wrapper
//!   (scikit-learn) and passed in the same way.
//! * A numerical breakdown (NaN or infinity in the iterates) is an error
//!   ([`OtError::SolverFailed`]); POT returns NaN factors (its `err > stopThr` test is false on
//!   NaN, so it even stops "converged").
//! * Products are blocked and parallel over a fixed partition, so results are bitwise the same
//!   for any thread count (not bitwise POT's: summation orders differ from numpy/BLAS).
//!
//! Storage: every n x k matrix here is row-major (point-major), as numpy C order.

mod kernels;
mod rng;

use faer::MatRef;

use crate::{OtError, Result};
use kernels::{
    DykstraSide, GemmScalar, convert, dykstra_step, gradient_pass, kernel_pass, matmul_par,
    scale_pass,
};

/// POT's fixed number of outer (mirror-descent) iterations.
pub const OUTER_ITERATIONS: usize = 100;
/// Largest accepted size of one n x rank (or n x d) matrix, in elements (1 GiB of f64). Checked
/// before anything is allocated; the solver holds about six such matrices.
pub const MAX_MATRIX_ELEMENTS: usize = 1 << 27;

/// How the initial (Q, R, g) are made.
#[derive(Debug, Clone, PartialEq)]
pub enum Init {
    /// POT's "random": `g = |z| + 1` normalised to sum 1; `Q_ij = (|z_ij| + 1) a_i / sum_j(..)`,
    /// `R` likewise with `b`; `z` standard normal, drawn g, then Q (row-major), then R, from
    /// the native generator seeded with the seed.
    Random { seed: u64 },
    /// POT's "deterministic" initialisation (a mixture of two rank-one couplings).
    Deterministic,
    /// Initial factors given by the caller (row-major Q: n x rank, R: m x rank, g: rank),
    /// e.g. POT's "random" init drawn with numpy, or its "kmeans" init. All entries must be
    /// finite and > 0.
    Given {
        q: Vec<f64>,
        r: Vec<f64>,
        g: Vec<f64>,
    },
}

/// POT's `gamma_init`: the mirror-descent step size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GammaInit {
    /// `gamma = 10 / max(||grad_Q||_inf^2, ||grad_R||_inf^2, ||grad_g||_inf^2)`, every step.
    Rescale,
    /// `gamma = 1 / (2 L)` from the smoothness bound of the paper (fixed).
    Theory,
}

/// Precision of the four factor products of each outer step (`M2^T R`, `M1^T Q`,
/// `M1 (M2^T R)`, `M2 (M1^T Q)`), the solver's dominant cost (2 n (d + 2) r FLOP each).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Products {
    /// float64, as POT with float64 inputs.
    #[default]
    F64,
    /// float32 operands and accumulation (about twice the GEMM rate); the products are widened
    /// back to float64 and everything else (gradient, kernels, Dykstra, the returned factors)
    /// stays float64. Not POT's arithmetic: images differ from POT's by the products' rounding.
    F32,
}

/// Parameters, in POT's meaning (POT's names in brackets).
#[derive(Debug, Clone, PartialEq)]
pub struct LowRankParams {
    /// Entropic regularisation `reg` (>= 0).
    pub reg: f64,
    /// Nonnegative rank `rank`; `None` is `min(n, m)`, larger values are clipped to it.
    pub rank: Option<usize>,
    /// Lower bound `alpha` of g (0 <= alpha <= 1/rank).
    pub alpha: f64,
    /// `rescale_cost`: divide M1 and M2 by the square roots of their largest entries.
    pub rescale_cost: bool,
    /// `init` (and `seed_init` for the random one).
    pub init: Init,
    /// `gamma_init`.
    pub gamma_init: GammaInit,
    /// `numItermax`: the most Dykstra iterations per outer step (>= 1).
    pub num_iter_max: usize,
    /// `stopThr`: Dykstra's stopping threshold on the L1 marginal error (0 <= stopThr < 1).
    pub stop_thr: f64,
    /// Worker threads (0: all available). Results do not depend on it.
    pub threads: usize,
    /// Precision of the factor products (not a POT parameter).
    pub products: Products,
}

impl Default for LowRankParams {
    /// POT's defaults (`reg=0`, `numItermax=2000`, ...); the paper uses `reg=1e-4`,
    /// `numItermax=5000`.
    fn default() -> Self {
        LowRankParams {
            reg: 0.0,
            rank: None,
            alpha: 1e-10,
            rescale_cost: true,
            init: Init::Random { seed: 49 },
            gamma_init: GammaInit::Rescale,
            num_iter_max: 2000,
            stop_thr: 1e-7,
            threads: 0,
            products: Products::F64,
        }
    }
}

/// The factored plan `P = Q diag(1/g) R^T` and how the solver got there.
#[derive(Debug, Clone, PartialEq)]
pub struct LowRankResult {
    /// Number of source points n.
    pub n: usize,
    /// Number of target points m.
    pub m: usize,
    /// Rank r actually used (`min(n, m, rank)`).
    pub rank: usize,
    /// Q, n x r, row-major (includes POT's `+ 1e-16`).
    pub q: Vec<f64>,
    /// R, m x r, row-major.
    pub r: Vec<f64>,
    /// g, length r.
    pub g: Vec<f64>,
    /// Dykstra iterations of each of the [`OUTER_ITERATIONS`] outer steps.
    pub inner_iterations: Vec<usize>,
    /// Every Dykstra call stopped on `stopThr` before `numItermax` (POT warns otherwise).
    pub converged: bool,
    /// Dykstra's error `||Q 1 - a||_1 + ||R 1 - b||_1` at the end of the last outer step.
    pub dykstra_error: f64,
    /// `||P 1 - a||_1 + ||P^T 1 - b||_1` of the returned plan.
    pub marginal_error: f64,
    /// POT's `log["value_linear"]` (computed as POT does, with the `1/g` of the last step's
    /// input).
    pub value_linear: f64,
    /// POT's `log["value"]`: `value_linear + reg (sum Q ln Q + sum g ln g + sum R ln R)`.
    pub value: f64,
}

fn invalid(msg: impl Into<String>) -> OtError {
    OtError::InvalidArgument(msg.into())
}

fn failed(msg: impl Into<String>) -> OtError {
    OtError::SolverFailed(msg.into())
}

fn checked_elements(rows: usize, cols: usize, what: &str) -> Result<usize> {
    match rows.checked_mul(cols) {
        Some(e) if e <= MAX_MATRIX_ELEMENTS => Ok(e),
        _ => Err(invalid(format!(
            "{what} would have {rows} x {cols} entries, more than the limit of {MAX_MATRIX_ELEMENTS}"
        ))),
    }
}

fn check_cloud(x: &[f64], n: usize, d: usize, name: &str) -> Result<()> {
    if n == 0 || d == 0 {
        return Err(invalid(format!(
            "{name} must have at least one sample and one dimension, got {n} x {d}"
        )));
    }
    let len = checked_elements(n, d, name)?;
    if x.len() != len {
        return Err(invalid(format!(
            "{name} has {} values, expected {n} x {d}",
            x.len()
        )));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "{name} has a non-finite value at row {}",
            i / d
        )));
    }
    Ok(())
}

fn weights(w: Option<&[f64]>, n: usize, name: &str) -> Result<Vec<f64>> {
    let Some(w) = w else {
        return Ok(vec![1.0 / n as f64; n]);
    };
    if w.len() != n {
        return Err(invalid(format!(
            "{name} has {} weights for {n} samples",
            w.len()
        )));
    }
    if let Some(i) = w.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
        return Err(invalid(format!(
            "{name}[{i}] = {} is not a finite weight >= 0",
            w[i]
        )));
    }
    let total: f64 = w.iter().sum();
    if total.is_nan() || total <= 0.0 {
        return Err(invalid(format!("{name} sums to 0")));
    }
    Ok(w.to_vec())
}

/// `rank = min(n, m, rank)` and POT's checks on it and on the other scalars.
fn resolve_rank(params: &LowRankParams, n: usize, m: usize) -> Result<usize> {
    let rank = match params.rank {
        Some(0) => return Err(invalid("rank must be >= 1")),
        Some(k) => k.min(n).min(m),
        None => n.min(m),
    };
    if !(params.reg.is_finite() && params.reg >= 0.0) {
        return Err(invalid(format!(
            "reg must be finite and >= 0, got {}",
            params.reg
        )));
    }
    if !(params.alpha.is_finite() && params.alpha >= 0.0) {
        return Err(invalid(format!(
            "alpha must be finite and >= 0, got {}",
            params.alpha
        )));
    }
    if 1.0 / (rank as f64) < params.alpha {
        return Err(invalid(format!(
            "alpha ({}) must not exceed 1/rank ({}) for Dykstra to converge",
            params.alpha,
            1.0 / rank as f64
        )));
    }
    if !(params.stop_thr >= 0.0 && params.stop_thr < 1.0) {
        return Err(invalid(format!(
            "stopThr must be in [0, 1), got {}",
            params.stop_thr
        )));
    }
    if params.num_iter_max == 0 {
        return Err(invalid("numItermax must be >= 1"));
    }
    Ok(rank)
}

/// POT's `compute_lr_sqeuclidean_matrix`: `M1 = [|x|^2, 1, -2x]`, `M2 = [1, |y|^2, y]`
/// (row-major, n x (d + 2)), each divided by the square root of its largest entry when
/// `rescale`.
fn cost_factors(xs: &[f64], xt: &[f64], d: usize, rescale: bool) -> (Vec<f64>, Vec<f64>) {
    let width = d + 2;
    let mut m1 = Vec::with_capacity(xs.len() / d * width);
    for x in xs.chunks_exact(d) {
        m1.push(x.iter().map(|v| v * v).sum());
        m1.push(1.0);
        m1.extend(x.iter().map(|v| -2.0 * v));
    }
    let mut m2 = Vec::with_capacity(xt.len() / d * width);
    for y in xt.chunks_exact(d) {
        m2.push(1.0);
        m2.push(y.iter().map(|v| v * v).sum());
        m2.extend_from_slice(y);
    }
    if rescale {
        for m in [&mut m1, &mut m2] {
            let scale = m.iter().copied().fold(f64::NEG_INFINITY, f64::max).sqrt();
            m.iter_mut().for_each(|v| *v /= scale);
        }
    }
    (m1, m2)
}

fn random_init(a: &[f64], b: &[f64], rank: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut stream = rng::NormalStream::new(seed);
    let mut draw =
        |len: usize| -> Vec<f64> { (0..len).map(|_| stream.normal().abs() + 1.0).collect() };
    let mut g = draw(rank);
    let total: f64 = g.iter().sum();
    g.iter_mut().for_each(|v| *v /= total);
    let mut rows = |w: &[f64]| -> Vec<f64> {
        let mut f = draw(w.len() * rank);
        for (row, wi) in f.chunks_exact_mut(rank).zip(w) {
            let scale = wi / row.iter().sum::<f64>();
            row.iter_mut().for_each(|v| *v *= scale);
        }
        f
    };
    let q = rows(a);
    let r = rows(b);
    (q, r, g)
}

/// POT's "deterministic" init: `Q = l a1 g1^T + (1 - l) a2 g2^T` with `a1 ~ 1..n` normalised,
/// `a2 = (a - l a1) / (1 - l)`, `l = min(a, g, b) / 2`; R likewise; `g = 1/r`.
fn deterministic_init(a: &[f64], b: &[f64], rank: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let g = vec![1.0 / rank as f64; rank];
    let min = |w: &[f64]| w.iter().copied().fold(f64::INFINITY, f64::min);
    let lambda = min(a).min(min(&g)).min(min(b)) / 2.0;
    let ramp = |len: usize| -> Vec<f64> {
        let total = (len * (len + 1)) as f64 / 2.0;
        (1..=len).map(|i| i as f64 / total).collect()
    };
    let mix = |w: &[f64], w1: &[f64]| -> Vec<f64> {
        w.iter()
            .zip(w1)
            .map(|(wi, w1i)| (wi - lambda * w1i) / (1.0 - lambda))
            .collect()
    };
    let g1 = ramp(rank);
    let g2 = mix(&g, &g1);
    let factor = |w: &[f64]| -> Vec<f64> {
        let w1 = ramp(w.len());
        let w2 = mix(w, &w1);
        let mut f = Vec::with_capacity(w.len() * rank);
        for (p1, p2) in w1.iter().zip(&w2) {
            for (h1, h2) in g1.iter().zip(&g2) {
                f.push(lambda * (p1 * h1) + (1.0 - lambda) * (p2 * h2));
            }
        }
        f
    };
    (factor(a), factor(b), g)
}

fn check_given(q: &[f64], r: &[f64], g: &[f64], n: usize, m: usize, rank: usize) -> Result<()> {
    for (name, f, len) in [("Q", q, n * rank), ("R", r, m * rank), ("g", g, rank)] {
        if f.len() != len {
            return Err(invalid(format!(
                "initial {name} has {} values, expected {len}",
                f.len()
            )));
        }
        if f.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(invalid(format!("initial {name} must be finite and > 0")));
        }
    }
    Ok(())
}

fn frobenius(m: &[f64]) -> f64 {
    m.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// `dst (column-major rank x width) = factor^T M`, i.e. POT's `M.T @ factor` transposed, with
/// `factor` row-major (n x rank) and `m_cols` the cost factor M stored column-major (n x width),
/// so that both operands are read contiguously.
fn factor_t_times<T: GemmScalar>(
    dst: &mut [T],
    factor: &[T],
    rank: usize,
    m_cols: &[T],
    width: usize,
    threads: usize,
) {
    let n = factor.len() / rank;
    let f = MatRef::from_column_major_slice(factor, rank, n);
    let mc = MatRef::from_column_major_slice(m_cols, n, width);
    matmul_par(dst, f, mc, threads);
}

/// The row-major (n x width) matrix `m` stored column-major.
fn column_major(m: &[f64], width: usize) -> Vec<f64> {
    let n = m.len() / width;
    let mut out = vec![0.0; m.len()];
    for (i, row) in m.chunks_exact(width).enumerate() {
        for (l, v) in row.iter().enumerate() {
            out[i + l * n] = *v;
        }
    }
    out
}

/// `dst (row-major n x rank) = M W` where `w` is column-major (rank x width), i.e.
/// `M (M'^T factor)`: POT's `M1 @ (M2.T @ R)`.
fn m_times<T: GemmScalar>(
    dst: &mut [T],
    w: &[T],
    rank: usize,
    m: &[T],
    width: usize,
    threads: usize,
) {
    let n = m.len() / width;
    let wv = MatRef::from_column_major_slice(w, rank, width);
    let mv = MatRef::from_column_major_slice(m, width, n);
    matmul_par(dst, wv, mv, threads);
}

/// The float32 copies and buffers of [`Products::F32`]: the cost factors (made once), the
/// plan factors (rounded each step) and the four products (widened to f64 after each step).
struct SingleProducts {
    m1: Vec<f32>,
    m2: Vec<f32>,
    m1_cols: Vec<f32>,
    m2_cols: Vec<f32>,
    q: Vec<f32>,
    r: Vec<f32>,
    cq: Vec<f32>,
    cr: Vec<f32>,
    grad_q: Vec<f32>,
    grad_r: Vec<f32>,
    rank: usize,
    width: usize,
}

impl SingleProducts {
    #[allow(clippy::too_many_arguments)]
    fn new(
        m1: &[f64],
        m2: &[f64],
        m1_cols: &[f64],
        m2_cols: &[f64],
        n: usize,
        m: usize,
        rank: usize,
        width: usize,
    ) -> Self {
        let single = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        SingleProducts {
            m1: single(m1),
            m2: single(m2),
            m1_cols: single(m1_cols),
            m2_cols: single(m2_cols),
            q: vec![0.0; n * rank],
            r: vec![0.0; m * rank],
            cq: vec![0.0; rank * width],
            cr: vec![0.0; rank * width],
            grad_q: vec![0.0; n * rank],
            grad_r: vec![0.0; m * rank],
            rank,
            width,
        }
    }

    /// `[cq, cr, grad_q, grad_r]` (f64) of the f64 factors `q`, `r`, by float32 products.
    fn products(&mut self, q: &[f64], r: &[f64], out: [&mut [f64]; 4], threads: usize) {
        let (rank, width) = (self.rank, self.width);
        let narrow = |x: f64| x as f32;
        convert(&mut self.q, q, narrow, threads);
        convert(&mut self.r, r, narrow, threads);
        factor_t_times(&mut self.cr, &self.r, rank, &self.m2_cols, width, threads);
        factor_t_times(&mut self.cq, &self.q, rank, &self.m1_cols, width, threads);
        m_times(&mut self.grad_q, &self.cr, rank, &self.m1, width, threads);
        m_times(&mut self.grad_r, &self.cq, rank, &self.m2, width, threads);
        let [cq, cr, grad_q, grad_r] = out;
        let widen = f64::from;
        convert(cq, &self.cq, widen, threads);
        convert(cr, &self.cr, widen, threads);
        convert(grad_q, &self.grad_q, widen, threads);
        convert(grad_r, &self.grad_r, widen, threads);
    }
}

fn thread_count(threads: usize) -> usize {
    if threads > 0 {
        threads
    } else {
        std::thread::available_parallelism().map_or(1, |t| t.get())
    }
}

struct DykstraOutcome {
    iterations: usize,
    converged: bool,
    error: f64,
}

/// POT's `_LR_Dysktra` on the kernels held in `eps1` (n x r), `eps2` (m x r), `eps3` (r).
/// On return `eps1`/`eps2` hold Q and R (with POT's `+ 1e-16`) and `g` holds g (+ 1e-16).
#[allow(clippy::too_many_arguments)]
fn lr_dykstra(
    eps1: &mut [f64],
    eps2: &mut [f64],
    eps3: &[f64],
    p1: &[f64],
    p2: &[f64],
    params: &LowRankParams,
    threads: usize,
    g: &mut [f64],
) -> Result<DykstraOutcome> {
    let rank = eps3.len();
    let (n, m) = (p1.len(), p2.len());
    let ones = vec![1.0; rank];
    let mut g_tilde = eps3.to_vec();
    let (mut q3_1, mut q3_2) = (ones.clone(), ones.clone());
    let (mut v1, mut v2) = (ones.clone(), ones.clone());
    let (mut q1, mut q2) = (ones.clone(), ones);
    let (mut u1, mut u2) = (vec![0.0; n], vec![0.0; m]);
    let (mut u1_new, mut u2_new) = (vec![0.0; n], vec![0.0; m]);
    let (mut t1, mut t2) = (vec![0.0; rank], vec![0.0; rank]);
    let mut partial = Vec::new();
    let mut err = 1.0f64;
    let mut iterations = 0usize;
    loop {
        // u = p / (eps v) and t = eps^T u of the next iteration; the same eps v gives the
        // error of the last one (POT computes `eps1 @ v1` twice).
        let first = iterations == 0;
        let prev1 = (!first).then_some(u1.as_slice());
        let prev2 = (!first).then_some(u2.as_slice());
        let e = dykstra_step(
            [
                DykstraSide {
                    eps: eps1,
                    v: &v1,
                    p: p1,
                    u_prev: prev1,
                    u_new: &mut u1_new,
                    t: &mut t1,
                },
                DykstraSide {
                    eps: eps2,
                    v: &v2,
                    p: p2,
                    u_prev: prev2,
                    u_new: &mut u2_new,
                    t: &mut t2,
                },
            ],
            rank,
            &mut partial,
            threads,
        );
        if !first {
            err = e;
        }
        if err.is_nan() {
            return Err(failed(format!(
                "Dykstra's marginal error became NaN after {iterations} iterations"
            )));
        }
        if err <= params.stop_thr || iterations == params.num_iter_max {
            break;
        }
        std::mem::swap(&mut u1, &mut u1_new);
        std::mem::swap(&mut u2, &mut u2_new);
        // under the SIMD dispatch, like the passes: the build's baseline is SSE2
        crate::fastmath::simd(
            #[inline(always)]
            || {
                for k in 0..rank {
                    let gk = (g_tilde[k] * q3_1[k]).max(params.alpha);
                    q3_1[k] = (g_tilde[k] * q3_1[k]) / gk;
                    g_tilde[k] = gk;
                    let prod1 = (v1[k] * q1[k]) * t1[k];
                    let prod2 = (v2[k] * q2[k]) * t2[k];
                    let gk = (g_tilde[k] * q3_2[k] * prod1 * prod2).powf(1.0 / 3.0);
                    let v1k = gk / t1[k];
                    let v2k = gk / t2[k];
                    q1[k] = (v1[k] * q1[k]) / v1k;
                    q2[k] = (v2[k] * q2[k]) / v2k;
                    q3_2[k] = (g_tilde[k] * q3_2[k]) / gk;
                    v1[k] = v1k;
                    v2[k] = v2k;
                    g_tilde[k] = gk;
                }
            },
        );
        iterations += 1;
    }
    if !err.is_finite() || g_tilde.iter().any(|v| !v.is_finite()) {
        return Err(failed(format!("Dykstra diverged (marginal error {err})")));
    }
    scale_pass(eps1, &u1, &v1, threads);
    scale_pass(eps2, &u2, &v2, threads);
    for (gk, gt) in g.iter_mut().zip(&g_tilde) {
        *gk = gt + 1e-16;
    }
    Ok(DykstraOutcome {
        iterations,
        converged: iterations < params.num_iter_max,
        error: err,
    })
}

/// Solves the low-rank OT problem between `xs` (n x d, row-major) and `xt` (m x d) with
/// weights `a`, `b` (uniform when `None`), as POT's `lowrank_sinkhorn`.
#[allow(clippy::too_many_arguments)]
pub fn lowrank_sinkhorn(
    xs: &[f64],
    n: usize,
    xt: &[f64],
    m: usize,
    d: usize,
    a: Option<&[f64]>,
    b: Option<&[f64]>,
    params: &LowRankParams,
) -> Result<LowRankResult> {
    check_cloud(xs, n, d, "X_s")?;
    check_cloud(xt, m, d, "X_t")?;
    let a = weights(a, n, "a")?;
    let b = weights(b, m, "b")?;
    let (sa, sb): (f64, f64) = (a.iter().sum(), b.iter().sum());
    if (sa - sb).abs() > 1e-6 * sa.max(sb) {
        return Err(invalid(format!(
            "a and b must have the same total mass, got {sa} and {sb}"
        )));
    }
    let rank = resolve_rank(params, n, m)?;
    let width = d + 2;
    checked_elements(n.max(m), width, "the cost factors")?;
    checked_elements(n.max(m), rank, "the plan factors")?;
    let threads = thread_count(params.threads);

    let (m1, m2) = cost_factors(xs, xt, d, params.rescale_cost);
    let (m1_cols, m2_cols) = (column_major(&m1, width), column_major(&m2, width));
    let (mut q, mut r, mut g) = match &params.init {
        Init::Random { seed } => random_init(&a, &b, rank, *seed),
        Init::Deterministic => deterministic_init(&a, &b, rank),
        Init::Given { q, r, g } => {
            check_given(q, r, g, n, m, rank)?;
            (q.clone(), r.clone(), g.clone())
        }
    };

    let theory_gamma = {
        let (f1, f2) = (frobenius(&m1), frobenius(&m2));
        let alpha = params.alpha;
        let l = (3.0 * (2.0 / alpha.powi(4)) * (f1 * f2).powi(2)
            + (params.reg + (2.0 / alpha.powi(3)) * (f1 * f2)).powi(2))
        .sqrt();
        1.0 / (2.0 * l)
    };

    let mut single = (params.products == Products::F32)
        .then(|| SingleProducts::new(&m1, &m2, &m1_cols, &m2_cols, n, m, rank, width));
    let mut cr = vec![0.0; rank * width]; // (M2^T R)^T, column-major rank x width
    let mut cq = vec![0.0; rank * width]; // (M1^T Q)^T
    let mut grad_q = vec![0.0; n * rank]; // M1 M2^T R, then scaled by 1/g
    let mut grad_r = vec![0.0; m * rank];
    let mut inv_g = vec![0.0; rank];
    let mut eps3 = vec![0.0; rank];
    let mut inner_iterations = Vec::with_capacity(OUTER_ITERATIONS);
    let mut converged = true;
    let mut dykstra_error = f64::NAN;

    // Profiling builds may cut the run short (STEERMAP_OT_PROFILE_OUTER) to time a few steps.
    #[cfg(feature = "profile")]
    let outer = std::env::var("STEERMAP_OT_PROFILE_OUTER")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(OUTER_ITERATIONS);
    #[cfg(not(feature = "profile"))]
    let outer = OUTER_ITERATIONS;
    for step in 0..outer {
        let span = crate::prof::span("lowrank: 4 gemms");
        match single.as_mut() {
            None => {
                factor_t_times(&mut cr, &r, rank, &m2_cols, width, threads);
                factor_t_times(&mut cq, &q, rank, &m1_cols, width, threads);
                m_times(&mut grad_q, &cr, rank, &m1, width, threads);
                m_times(&mut grad_r, &cq, rank, &m2, width, threads);
            }
            Some(s) => s.products(
                &q,
                &r,
                [&mut cq, &mut cr, &mut grad_q, &mut grad_r],
                threads,
            ),
        }
        drop(span);
        let span = crate::prof::span("lowrank: gradient+kernel");
        // omega = diag(Q^T M1 M2^T R) = sum_l CQ[l, k] CR[l, k].
        let omega: Vec<f64> = (0..rank)
            .map(|k| {
                (0..width)
                    .map(|l| cq[k + l * rank] * cr[k + l * rank])
                    .sum()
            })
            .collect();
        for (ig, gk) in inv_g.iter_mut().zip(&g) {
            *ig = 1.0 / gk;
        }
        let gspan = crate::prof::span("lowrank: gradient passes");
        let max_q = gradient_pass(&mut grad_q, &mut q, &inv_g, params.reg, threads);
        let max_r = gradient_pass(&mut grad_r, &mut r, &inv_g, params.reg, threads);
        drop(gspan);
        let gamma = match params.gamma_init {
            GammaInit::Theory => theory_gamma,
            GammaInit::Rescale => {
                let max_g = omega
                    .iter()
                    .zip(&inv_g)
                    .map(|(o, ig)| (-o * ig).abs())
                    .fold(0.0, f64::max);
                10.0 / (max_q * max_q).max(max_r * max_r).max(max_g * max_g)
            }
        };
        if !(gamma.is_finite() && gamma > 0.0) {
            return Err(failed(format!(
                "step size gamma = {gamma} at outer step {step}"
            )));
        }
        let kspan = crate::prof::span("lowrank: kernel passes");
        kernel_pass(&grad_q, &mut q, gamma, params.reg, threads);
        kernel_pass(&grad_r, &mut r, gamma, params.reg, threads);
        drop(kspan);
        let shift = gamma * params.reg - 1.0;
        for ((e, o), gk) in eps3.iter_mut().zip(&omega).zip(&g) {
            *e = ((gamma * o) / (gk * gk) - shift * gk.ln()).exp();
        }
        drop(span);
        let _span = crate::prof::span("lowrank: dykstra");
        // On a fresh thread: the calling thread may carry the dirty upper vector state of
        // faer's AVX-512 products (no vzeroupper), which slows Dykstra's non-VEX code.
        let outcome = std::thread::scope(|scope| {
            scope
                .spawn(|| lr_dykstra(&mut q, &mut r, &eps3, &a, &b, params, threads, &mut g))
                .join()
        })
        .map_err(|_| failed(format!("outer step {step}: the Dykstra thread failed")))?
        .map_err(|e| failed(format!("outer step {step}: {e}")))?;
        inner_iterations.push(outcome.iterations);
        converged &= outcome.converged;
        dykstra_error = outcome.error;
    }

    // POT's value_linear = sum((M1^T Q) * (M2^T (R diag(1/g_last_input)))).
    factor_t_times(&mut cq, &q, rank, &m1_cols, width, threads);
    factor_t_times(&mut cr, &r, rank, &m2_cols, width, threads);
    let value_linear: f64 = (0..width)
        .map(|l| {
            (0..rank)
                .map(|k| cq[k + l * rank] * cr[k + l * rank] * inv_g[k])
                .sum::<f64>()
        })
        .sum();
    let entropy = |f: &[f64]| f.iter().map(|v| v * (v + 1e-16).ln()).sum::<f64>();
    let value = value_linear + params.reg * (entropy(&q) + entropy(&g) + entropy(&r));
    let marginal_error = plan_marginal_error(&q, &r, &g, &a, &b);
    Ok(LowRankResult {
        n,
        m,
        rank,
        q,
        r,
        g,
        inner_iterations,
        converged,
        dykstra_error,
        marginal_error,
        value_linear,
        value,
    })
}

fn column_sums(f: &[f64], rank: usize) -> Vec<f64> {
    let mut s = vec![0.0; rank];
    for row in f.chunks_exact(rank) {
        for (sk, v) in s.iter_mut().zip(row) {
            *sk += v;
        }
    }
    s
}

/// `||P 1 - a||_1 + ||P^T 1 - b||_1` for `P = Q diag(1/g) R^T`, via `P 1 = Q (R^T 1 / g)`.
fn plan_marginal_error(q: &[f64], r: &[f64], g: &[f64], a: &[f64], b: &[f64]) -> f64 {
    let rank = g.len();
    let side = |f: &[f64], other: &[f64], w: &[f64]| -> f64 {
        let s: Vec<f64> = column_sums(other, rank)
            .iter()
            .zip(g)
            .map(|(s, gk)| s / gk)
            .collect();
        f.chunks_exact(rank)
            .zip(w)
            .map(|(row, wi)| (kernels::dot(row, &s) - wi).abs())
            .sum()
    };
    side(q, r, a) + side(r, q, b)
}

/// Barycentric images of the source points under `P = Q diag(1/g) R^T`:
/// `Y = (Q diag(1/g)) (R^T T)`, row i divided by `(P 1)_i = Q_i . (R^T 1 / g)`, without
/// forming P. `q` n x rank, `r` m x rank, `targets` m x d, all row-major; returns n x d.
pub fn barycentric_images(
    q: &[f64],
    r: &[f64],
    g: &[f64],
    targets: &[f64],
    d: usize,
    threads: usize,
) -> Result<Vec<f64>> {
    let rank = g.len();
    if rank == 0 || d == 0 {
        return Err(invalid("rank and d must be >= 1"));
    }
    if q.len() % rank != 0 || r.len() % rank != 0 || q.is_empty() || r.is_empty() {
        return Err(invalid(format!(
            "Q ({} values) and R ({} values) must be non-empty with {rank} columns",
            q.len(),
            r.len()
        )));
    }
    let (n, m) = (q.len() / rank, r.len() / rank);
    checked_elements(n, d, "the images")?;
    if targets.len() != checked_elements(m, d, "the targets")? {
        return Err(invalid(format!(
            "targets have {} values, expected {m} x {d}",
            targets.len()
        )));
    }
    let finite = |f: &[f64]| f.iter().all(|v| v.is_finite());
    if !(finite(q) && finite(r) && finite(targets) && g.iter().all(|v| v.is_finite() && *v > 0.0)) {
        return Err(invalid(
            "Q, R and targets must be finite and g finite and > 0",
        ));
    }
    let threads = thread_count(threads);
    // Z (column-major rank x d) = R^T T / g.
    let mut z = vec![0.0; rank * d];
    let rv = MatRef::from_column_major_slice(r, rank, m);
    let tv = MatRef::from_column_major_slice(targets, d, m);
    matmul_par(&mut z, rv, tv.transpose(), threads);
    for col in z.chunks_exact_mut(rank) {
        for (v, gk) in col.iter_mut().zip(g) {
            *v /= gk;
        }
    }
    // Y^T (column-major d x n) = Z^T Q^T.
    let mut y = vec![0.0; n * d];
    let zv = MatRef::from_column_major_slice(&z, rank, d);
    let qv = MatRef::from_column_major_slice(q, rank, n);
    matmul_par(&mut y, zv.transpose(), qv, threads);
    let s: Vec<f64> = column_sums(r, rank)
        .iter()
        .zip(g)
        .map(|(s, gk)| s / gk)
        .collect();
    for (row, qrow) in y.chunks_exact_mut(d).zip(q.chunks_exact(rank)) {
        let mass = kernels::dot(qrow, &s);
        if mass.is_nan() || mass <= 0.0 {
            return Err(invalid("a source row of the plan has no mass"));
        }
        row.iter_mut().for_each(|v| *v /= mass);
    }
    Ok(y)
}

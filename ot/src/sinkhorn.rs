//! Entropic OT by log-domain Sinkhorn with ε-scaling, stopping on the marginal error.
//!
//! Potentials `f`, `g` (cost units) give the plan `P_ij = exp((f_i + g_j - C_ij) / ε)`. One
//! iteration updates `g` (columns exact) then `f` (rows exact), as POT's `sinkhorn_log`. The
//! log-sum-exps are shifted by the current potentials (a single pass per update: the terms are
//! `P_ij <= 1` near the solution); a pass that under- or overflows is redone with an exact max
//! shift. Each column/row sum is taken in one fixed order by one thread, so the result does not
//! depend on the thread count. The column sums of the `g` update are the column marginals of the
//! current plan, so the stopping test `||P^T 1 - b||_1 < stop_thr` (rows are exact after the `f`
//! update) costs nothing extra.

use crate::error::{OtError, Result};
use crate::exact::{check_cost, marginals};
use crate::par;

/// Options of [`sinkhorn`].
#[derive(Debug, Clone, Copy)]
pub struct SinkhornOptions {
    /// Stop when `||P 1 - a||_1 + ||P^T 1 - b||_1 < stop_thr` at the final ε.
    pub stop_thr: f64,
    /// Iteration budget over all ε levels.
    pub max_iter: usize,
    /// Number of extra ε levels before the target one: `reg * factor^k`, `k = levels..1`.
    pub eps_scaling: usize,
    /// Ratio between consecutive ε levels (> 1).
    pub eps_scaling_factor: f64,
    /// Threads (0 = all cores); results do not depend on it.
    pub threads: usize,
}

impl Default for SinkhornOptions {
    fn default() -> Self {
        SinkhornOptions {
            stop_thr: 1e-9,
            max_iter: 10_000,
            eps_scaling: 0,
            eps_scaling_factor: 4.0,
            threads: 0,
        }
    }
}

/// Result of [`sinkhorn`].
#[derive(Debug, Clone)]
pub struct SinkhornSolution {
    /// Dense row-major `n x m` plan.
    pub plan: Vec<f64>,
    /// Row potentials (cost units): `log u = f / reg`.
    pub f: Vec<f64>,
    /// Column potentials (cost units).
    pub g: Vec<f64>,
    /// Iterations over all levels.
    pub iterations: usize,
    /// Iterations at the target ε.
    pub final_iterations: usize,
    /// `||P 1 - a||_1 + ||P^T 1 - b||_1` of the returned plan.
    pub marginal_error: f64,
    /// The stopping test passed at the target ε within the budget.
    pub converged: bool,
    /// Passes that needed the exact max shift.
    pub rescued_passes: usize,
}

const ROW_BLOCK: usize = 64;
const COL_BLOCK: usize = 512;
const LOG2E: f64 = std::f64::consts::LOG2_E;
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // ln 2, high 32 bits (exact k * LN2_HI)
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // ln 2 - LN2_HI
const SHIFT: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52

/// `exp(x)` to ~1 ulp for `x <= 709`, 0 below -700; branch-free so loops vectorise.
#[inline(always)]
fn exp(x: f64) -> f64 {
    let xc = x.clamp(-700.0, 709.0);
    let t = xc * LOG2E + SHIFT;
    let k = t - SHIFT;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    // No mul_add: without FMA in the target it is a slow libm call.
    // Taylor to degree 12 on |r| <= ln2 / 2 (truncation < 3e-16).
    let mut p: f64 = 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let kbits = t.to_bits().wrapping_sub(SHIFT.to_bits()) << 52;
    let y = f64::from_bits(p.to_bits().wrapping_add(kbits));
    if x < -700.0 { 0.0 } else { y }
}

fn arch() -> pulp::Arch {
    static ARCH: std::sync::OnceLock<pulp::Arch> = std::sync::OnceLock::new();
    *ARCH.get_or_init(pulp::Arch::new)
}

/// `sum_j exp((fi + g_j - c_j) * inv)` in eight interleaved partial sums (vectorisable; a fixed
/// order, so the same on every machine with the same instruction set).
#[inline(always)]
fn row_sum(row: &[f64], g: &[f64], fi: f64, inv: f64) -> f64 {
    let mut acc = [0.0f64; 8];
    let (rc, gc) = (row.chunks_exact(8), g.chunks_exact(8));
    let (rr, gr) = (rc.remainder(), gc.remainder());
    for (c8, g8) in rc.zip(gc) {
        for k in 0..8 {
            acc[k] += exp((fi + g8[k] - c8[k]) * inv);
        }
    }
    let mut tail = 0.0;
    for (&c, &gj) in rr.iter().zip(gr) {
        tail += exp((fi + gj - c) * inv);
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

#[inline(always)]
fn col_accumulate(sums: &mut [f64], row: &[f64], g: &[f64], fi: f64, inv: f64) {
    for ((s, &c), &gj) in sums.iter_mut().zip(row).zip(g) {
        *s += exp((fi + gj - c) * inv);
    }
}

fn sum_ok(s: f64) -> bool {
    s.is_finite() && s > 1e-290
}

/// For every row i: `sum_j exp((f_i + g_j - C_ij) / eps)` (shift = current potentials).
fn row_sums(
    cost: &[f64],
    m: usize,
    f: &[f64],
    g: &[f64],
    inv: f64,
    threads: usize,
    out: &mut [f64],
) {
    par::for_each_chunk(out, ROW_BLOCK, threads, |blk, chunk| {
        for (r, s) in chunk.iter_mut().enumerate() {
            let i = blk * ROW_BLOCK + r;
            let fi = f.get(i).copied().unwrap_or(f64::NEG_INFINITY);
            if fi == f64::NEG_INFINITY {
                *s = 0.0;
                continue;
            }
            let row = cost.get(i * m..(i + 1) * m).unwrap_or(&[]);
            *s = arch().dispatch(|| row_sum(row, g, fi, inv));
        }
    });
}

/// For every column j: `sum_i exp((f_i + g_j - C_ij) / eps)`, rows in order.
fn col_sums(
    cost: &[f64],
    m: usize,
    f: &[f64],
    g: &[f64],
    inv: f64,
    threads: usize,
    out: &mut [f64],
) {
    par::for_each_chunk(out, COL_BLOCK, threads, |blk, chunk| {
        let j0 = blk * COL_BLOCK;
        let w = chunk.len();
        chunk.iter_mut().for_each(|s| *s = 0.0);
        let gb = g.get(j0..j0 + w).unwrap_or(&[]);
        for (i, &fi) in f.iter().enumerate() {
            if fi == f64::NEG_INFINITY {
                continue;
            }
            let row = cost.get(i * m + j0..i * m + j0 + w).unwrap_or(&[]);
            arch().dispatch(|| col_accumulate(chunk, row, gb, fi, inv));
        }
    });
}

/// Exact-max-shift log-sum-exp along rows (`by_rows`) or columns, as `log(sum)` relative to the
/// potentials, i.e. the value whose `exp` the fast pass would have returned.
fn robust_log_sums(
    cost: &[f64],
    n: usize,
    m: usize,
    f: &[f64],
    g: &[f64],
    inv: f64,
    by_rows: bool,
) -> Vec<f64> {
    let term = |i: usize, j: usize| (f[i] + g[j] - cost[i * m + j]) * inv;
    let (outer, inner) = if by_rows { (n, m) } else { (m, n) };
    (0..outer)
        .map(|o| {
            let at = |k: usize| if by_rows { term(o, k) } else { term(k, o) };
            let mx = (0..inner).map(at).fold(f64::NEG_INFINITY, f64::max);
            if mx == f64::NEG_INFINITY {
                return f64::NEG_INFINITY;
            }
            mx + (0..inner).map(|k| (at(k) - mx).exp()).sum::<f64>().ln()
        })
        .collect()
}

/// Entropic OT with regularisation `reg` between weights `a`, `b` (default uniform) for the
/// row-major `n x m` cost.
pub fn sinkhorn(
    cost: &[f64],
    n: usize,
    m: usize,
    a: Option<&[f64]>,
    b: Option<&[f64]>,
    reg: f64,
    options: &SinkhornOptions,
) -> Result<SinkhornSolution> {
    check_cost(cost, n, m)?;
    if !(reg.is_finite() && reg > 0.0) {
        return Err(OtError::InvalidArgument(format!(
            "sinkhorn reg must be finite and > 0, got {reg}"
        )));
    }
    if !(options.stop_thr.is_finite() && options.stop_thr >= 0.0) {
        return Err(OtError::InvalidArgument(
            "sinkhorn stop_thr must be finite and >= 0".into(),
        ));
    }
    if options.eps_scaling > 0
        && !(options.eps_scaling_factor.is_finite() && options.eps_scaling_factor > 1.0)
    {
        return Err(OtError::InvalidArgument(
            "sinkhorn eps_scaling_factor must be > 1".into(),
        ));
    }
    if options.eps_scaling > 64 {
        return Err(OtError::InvalidArgument(
            "sinkhorn eps_scaling must be <= 64 levels".into(),
        ));
    }
    let mg = marginals(a, b, n, m)?;
    let threads = par::thread_count(options.threads);
    let ln_a: Vec<f64> = mg.a.iter().map(|x| x.ln()).collect();
    let ln_b: Vec<f64> = mg.b.iter().map(|x| x.ln()).collect();
    let mut f: Vec<f64> = ln_a
        .iter()
        .map(|&l| if l == f64::NEG_INFINITY { l } else { 0.0 })
        .collect();
    let mut g: Vec<f64> = ln_b
        .iter()
        .map(|&l| if l == f64::NEG_INFINITY { l } else { 0.0 })
        .collect();
    let mut rs = vec![0.0f64; n];
    let mut cs = vec![0.0f64; m];
    let (mut iterations, mut final_iterations, mut rescued) = (0usize, 0usize, 0usize);
    let mut converged = false;
    let levels = options.eps_scaling;
    for level in (0..=levels).rev() {
        let eps = reg * options.eps_scaling_factor.powi(level as i32);
        let inv = 1.0 / eps;
        let last = level == 0;
        // Coarse levels only warm-start the potentials.
        let thr = if last {
            options.stop_thr
        } else {
            options.stop_thr.max(1e-4)
        };
        let mut level_iter = 0usize;
        loop {
            col_sums(cost, m, &f, &g, inv, threads, &mut cs);
            let mut fast = cs
                .iter()
                .zip(&ln_b)
                .all(|(&s, &l)| l == f64::NEG_INFINITY || sum_ok(s));
            if level_iter > 0 && fast {
                let err: f64 = cs.iter().zip(&mg.b).map(|(s, b)| (s - b).abs()).sum();
                if err < thr {
                    converged = last;
                    break;
                }
            }
            if iterations >= options.max_iter {
                break;
            }
            iterations += 1;
            level_iter += 1;
            if last {
                final_iterations += 1;
            }
            if !fast {
                rescued += 1;
                let ls = robust_log_sums(cost, n, m, &f, &g, inv, false);
                for ((gj, &lb), l) in g.iter_mut().zip(&ln_b).zip(ls) {
                    if lb != f64::NEG_INFINITY {
                        *gj += eps * (lb - l);
                    }
                }
            } else {
                for ((gj, &lb), &s) in g.iter_mut().zip(&ln_b).zip(&cs) {
                    if lb != f64::NEG_INFINITY {
                        *gj += eps * (lb - s.ln());
                    }
                }
            }
            row_sums(cost, m, &f, &g, inv, threads, &mut rs);
            fast = rs
                .iter()
                .zip(&ln_a)
                .all(|(&s, &l)| l == f64::NEG_INFINITY || sum_ok(s));
            if !fast {
                rescued += 1;
                let ls = robust_log_sums(cost, n, m, &f, &g, inv, true);
                for ((fi, &la), l) in f.iter_mut().zip(&ln_a).zip(ls) {
                    if la != f64::NEG_INFINITY {
                        *fi += eps * (la - l);
                    }
                }
            } else {
                for ((fi, &la), &s) in f.iter_mut().zip(&ln_a).zip(&rs) {
                    if la != f64::NEG_INFINITY {
                        *fi += eps * (la - s.ln());
                    }
                }
            }
        }
        if iterations >= options.max_iter && !converged {
            break;
        }
    }
    if f.iter()
        .chain(&g)
        .any(|x| x.is_nan() || *x == f64::INFINITY)
    {
        return Err(OtError::SolverFailed(
            "sinkhorn potentials became non-finite".into(),
        ));
    }
    let len = crate::cost::dense_len(n, m)?;
    let mut plan = vec![0.0f64; len];
    let inv = 1.0 / reg;
    par::for_each_chunk(&mut plan, ROW_BLOCK * m, threads, |blk, chunk| {
        for (r, row) in chunk.chunks_exact_mut(m).enumerate() {
            let i = blk * ROW_BLOCK + r;
            let fi = f.get(i).copied().unwrap_or(f64::NEG_INFINITY);
            let crow = cost.get(i * m..(i + 1) * m).unwrap_or(&[]);
            for ((p, &c), &gj) in row.iter_mut().zip(crow).zip(&g) {
                *p = if fi == f64::NEG_INFINITY || gj == f64::NEG_INFINITY {
                    0.0
                } else {
                    ((fi + gj - c) * inv).exp()
                };
            }
        }
    });
    let mut col = vec![0.0f64; m];
    let mut err = 0.0;
    for (row, &ai) in plan.chunks_exact(m).zip(&mg.a) {
        err += (row.iter().sum::<f64>() - ai).abs();
        col.iter_mut().zip(row).for_each(|(c, &p)| *c += p);
    }
    err += col
        .iter()
        .zip(&mg.b)
        .map(|(c, b)| (c - b).abs())
        .sum::<f64>();
    if !err.is_finite() {
        return Err(OtError::SolverFailed(
            "sinkhorn produced a non-finite plan".into(),
        ));
    }
    Ok(SinkhornSolution {
        plan,
        f,
        g,
        iterations,
        final_iterations,
        marginal_error: err,
        converged,
        rescued_passes: rescued,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -700.0;
        while x < 700.0 {
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 4e-16, "worst relative error {worst}");
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    fn lcg(len: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect()
    }

    /// Plain probability-domain Sinkhorn, run to convergence, as the reference.
    fn reference(cost: &[f64], n: usize, m: usize, a: &[f64], b: &[f64], reg: f64) -> Vec<f64> {
        let k: Vec<f64> = cost.iter().map(|c| (-c / reg).exp()).collect();
        let (mut u, mut v) = (vec![1.0; n], vec![1.0; m]);
        for _ in 0..20_000 {
            for j in 0..m {
                let s: f64 = (0..n).map(|i| k[i * m + j] * u[i]).sum();
                v[j] = b[j] / s;
            }
            for i in 0..n {
                let s: f64 = (0..m).map(|j| k[i * m + j] * v[j]).sum();
                u[i] = a[i] / s;
            }
        }
        (0..n * m).map(|e| u[e / m] * k[e] * v[e % m]).collect()
    }

    #[test]
    fn matches_reference_and_is_thread_independent() -> Result<()> {
        let (n, m) = (37, 23);
        let cost: Vec<f64> = lcg(n * m, 5).iter().map(|x| 3.0 * x).collect();
        let a: Vec<f64> = lcg(n, 6).iter().map(|x| x + 0.1).collect();
        let sa: f64 = a.iter().sum();
        let a: Vec<f64> = a.iter().map(|x| x / sa).collect();
        let b = vec![1.0 / m as f64; m];
        let reg = 0.3;
        let want = reference(&cost, n, m, &a, &b, reg);
        let mut runs = Vec::new();
        for (threads, levels) in [(1, 0), (1, 3), (3, 3)] {
            let o = SinkhornOptions {
                stop_thr: 1e-13,
                threads,
                eps_scaling: levels,
                ..SinkhornOptions::default()
            };
            let s = sinkhorn(&cost, n, m, Some(&a), Some(&b), reg, &o)?;
            assert!(
                s.converged,
                "not converged after {} iterations",
                s.iterations
            );
            assert!(s.marginal_error < 1e-12, "{}", s.marginal_error);
            let diff = s
                .plan
                .iter()
                .zip(&want)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            assert!(diff < 1e-12, "plan differs by {diff}");
            runs.push(s);
        }
        assert_eq!(runs[1].plan, runs[2].plan, "thread count changed the plan");
        Ok(())
    }

    #[test]
    fn small_eps_survives_via_rescue() -> Result<()> {
        let (n, m) = (20, 30);
        let cost: Vec<f64> = lcg(n * m, 8).iter().map(|x| 1000.0 * x).collect();
        let o = SinkhornOptions {
            stop_thr: 1e-9,
            eps_scaling: 0,
            ..SinkhornOptions::default()
        };
        let s = sinkhorn(&cost, n, m, None, None, 0.5, &o)?;
        assert!(s.plan.iter().all(|p| p.is_finite()));
        assert!(s.marginal_error < 1e-6 || !s.converged);
        Ok(())
    }

    #[test]
    fn bad_inputs() {
        let cost = [1.0; 6];
        let o = SinkhornOptions::default();
        for reg in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(sinkhorn(&cost, 2, 3, None, None, reg, &o).is_err());
        }
        assert!(sinkhorn(&cost, 3, 3, None, None, 1.0, &o).is_err());
        let o2 = SinkhornOptions {
            eps_scaling: 2,
            eps_scaling_factor: 0.5,
            ..o
        };
        assert!(sinkhorn(&cost, 2, 3, None, None, 1.0, &o2).is_err());
    }
}

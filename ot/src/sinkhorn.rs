//! Entropic OT by Sinkhorn with ε-scaling, stopping on the marginal error.
//!
//! Potentials `f`, `g` (cost units) give the plan `P_ij = exp((f_i + g_j - C_ij) / ε)`. One
//! iteration updates `g` (columns exact) then `f` (rows exact), as POT's `sinkhorn_log`. The
//! iterations run in the stabilised kernel form (POT's `sinkhorn_stabilized`): with
//! `K_ij = exp((f_i + g_j - C_ij) / ε)` for the current potentials, the plan is
//! `diag(u) K diag(v)` and an iteration is `v = b / K^T u`, `u = a / K v` — two matrix-vector
//! products, no exp; the same iterates as the log-domain update in exact arithmetic. When `u` or
//! `v` leave `[e^-50, e^50]` they are absorbed (`f += ε ln u`, ...) and K is rebuilt, so entries
//! that underflowed in K (< e^-745) stay negligible; a product that under- or overflows is redone
//! by an exact-max-shift log-sum-exp on the potentials (`rescued_passes`). Each column/row sum is
//! taken in one fixed order by one thread, so the result does not depend on the thread count. The
//! column sums of the `g` update times `v` are the column marginals of the current plan, so the
//! stopping test `||P^T 1 - b||_1 < stop_thr` (rows are exact after the `f` update) costs nothing
//! extra.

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
    /// Times the scalings were folded into the potentials and the kernel rebuilt.
    pub absorptions: usize,
}

const ROW_BLOCK: usize = 64;
const COL_BLOCK: usize = 512;
use crate::fastmath::{exp, simd};

/// Dot product in eight interleaved partial sums (vectorisable; a fixed order, so the same on
/// every machine with the same instruction set).
#[inline(always)]
fn dot8(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (x8, y8) in xc.zip(yc) {
        for k in 0..8 {
            acc[k] += x8[k] * y8[k];
        }
    }
    let mut tail = 0.0;
    for (&a, &b) in xr.iter().zip(yr) {
        tail += a * b;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

#[inline(always)]
fn exp_row(out: &mut [f64], crow: &[f64], g: &[f64], fi: f64, inv: f64) {
    for ((o, &c), &gj) in out.iter_mut().zip(crow).zip(g) {
        *o = exp((fi + gj - c) * inv);
    }
}

fn sum_ok(s: f64) -> bool {
    s.is_finite() && s > 1e-290
}

/// The kernel `K_ij = exp((f_i + g_j - C_ij) / eps)` of the current potentials (0 where either
/// potential is -inf: the exp of -inf is 0), row blocks over threads.
fn build_kernel(
    kernel: &mut [f64],
    cost: &[f64],
    m: usize,
    f: &[f64],
    g: &[f64],
    inv: f64,
    threads: usize,
) {
    let _span = crate::prof::span("sinkhorn: kernel build");
    par::for_each_chunk(kernel, ROW_BLOCK * m, threads, |blk, chunk| {
        for (r, krow) in chunk.chunks_exact_mut(m).enumerate() {
            let i = blk * ROW_BLOCK + r;
            let fi = f.get(i).copied().unwrap_or(f64::NEG_INFINITY);
            if fi == f64::NEG_INFINITY {
                krow.iter_mut().for_each(|x| *x = 0.0);
                continue;
            }
            let crow = cost.get(i * m..(i + 1) * m).unwrap_or(&[]);
            simd(
                #[inline(always)]
                || exp_row(krow, crow, g, fi, inv),
            );
        }
    });
}

/// One pass over K for a whole iteration: `rs_i = sum_j K_ij v_j`, `u_i = a_i / rs_i`, and the
/// column sums `cs_j = sum_i u_i K_ij` of the next `g` update. Row blocks over threads; each
/// block's column sums go to its own slot of `partial` and are added in block order, so the
/// result does not depend on the thread count.
#[allow(clippy::too_many_arguments)]
fn fused_pass(
    kernel: &[f64],
    m: usize,
    v: &[f64],
    a: &[f64],
    threads: usize,
    rs: &mut [f64],
    u: &mut [f64],
    cs: &mut [f64],
    partial: &mut Vec<f64>,
) {
    let _span = crate::prof::span("sinkhorn: fused pass");
    let n = rs.len();
    let blocks = n.div_ceil(ROW_BLOCK);
    partial.clear();
    partial.resize(blocks * m, 0.0);
    let items: Vec<_> = rs
        .chunks_mut(ROW_BLOCK)
        .zip(u.chunks_mut(ROW_BLOCK))
        .zip(partial.chunks_mut(m))
        .enumerate()
        .collect();
    par::for_each_item(items, threads, |(blk, ((rb, ub), acc))| {
        let i0 = blk * ROW_BLOCK;
        let rows = kernel.get(i0 * m..(i0 + rb.len()) * m).unwrap_or(&[]);
        let ab = a.get(i0..i0 + rb.len()).unwrap_or(&[]);
        simd(
            #[inline(always)]
            || {
                for (((s, ui), &ai), krow) in rb
                    .iter_mut()
                    .zip(ub.iter_mut())
                    .zip(ab)
                    .zip(rows.chunks_exact(m))
                {
                    *s = dot8(krow, v);
                    *ui = if ai > 0.0 { ai / *s } else { 1.0 };
                    let w = if ai > 0.0 && sum_ok(*s) { *ui } else { 0.0 };
                    for (c, &k) in acc.iter_mut().zip(krow) {
                        *c += w * k;
                    }
                }
            },
        );
    });
    cs.iter_mut().for_each(|c| *c = 0.0);
    for acc in partial.chunks_exact(m) {
        for (c, &x) in cs.iter_mut().zip(acc) {
            *c += x;
        }
    }
}

/// `out_j = sum_i u_i K_ij` (column sums of `diag(u) K`), rows in order, column blocks over
/// threads.
fn kernel_t_times(kernel: &[f64], m: usize, u: &[f64], threads: usize, out: &mut [f64]) {
    let _span = crate::prof::span("sinkhorn: K^T u");
    par::for_each_chunk(out, COL_BLOCK, threads, |blk, chunk| {
        let j0 = blk * COL_BLOCK;
        let w = chunk.len();
        simd(
            #[inline(always)]
            || {
                chunk.iter_mut().for_each(|s| *s = 0.0);
                for (krow, &ui) in kernel.chunks_exact(m).zip(u) {
                    let part = krow.get(j0..j0 + w).unwrap_or(&[]);
                    for (s, &k) in chunk.iter_mut().zip(part) {
                        *s += ui * k;
                    }
                }
            },
        );
    });
}

/// Scalings beyond `e^±ABSORB_LOG` are folded into the potentials and the kernel rebuilt, so a
/// kernel entry that underflowed (< e^-745) stays below e^-645 in the plan.
const ABSORB_LOG: f64 = 50.0;

fn needs_absorb(scale: &[f64]) -> bool {
    let (lo, hi) = ((-ABSORB_LOG).exp(), ABSORB_LOG.exp());
    scale.iter().any(|&x| !(lo..=hi).contains(&x))
}

/// `pot += eps ln(scale)`, `scale = 1` (skipping -inf potentials).
fn absorb(pot: &mut [f64], scale: &mut [f64], eps: f64) {
    for (p, s) in pot.iter_mut().zip(scale.iter_mut()) {
        if *p != f64::NEG_INFINITY {
            *p += eps * s.ln();
        }
        *s = 1.0;
    }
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
    let len = crate::cost::dense_len(n, m)?;
    let ln_a: Vec<f64> = mg.a.iter().map(|x| x.ln()).collect();
    let ln_b: Vec<f64> = mg.b.iter().map(|x| x.ln()).collect();
    let start = |l: &f64| if *l == f64::NEG_INFINITY { *l } else { 0.0 };
    let mut f: Vec<f64> = ln_a.iter().map(start).collect();
    let mut g: Vec<f64> = ln_b.iter().map(start).collect();
    // Kernel form: the plan is diag(u) K diag(v) with K built from (f, g); every iteration is
    // two matrix-vector products over K (no exp), and u, v are folded back into f, g (and K
    // rebuilt) when they leave [e^-50, e^50].
    let mut kernel = vec![0.0f64; len];
    let (mut u, mut v) = (vec![1.0f64; n], vec![1.0f64; m]);
    let mut rs = vec![0.0f64; n];
    let mut cs = vec![0.0f64; m];
    let mut partial = Vec::new();
    let (mut iterations, mut final_iterations, mut rescued) = (0usize, 0usize, 0usize);
    let mut absorptions = 0usize;
    let mut converged = false;
    let levels = options.eps_scaling;
    let mut eps = reg;
    for level in (0..=levels).rev() {
        let prev_eps = eps;
        eps = reg * options.eps_scaling_factor.powi(level as i32);
        let inv = 1.0 / eps;
        let last = level == 0;
        // Coarse levels only warm-start the potentials.
        let thr = if last {
            options.stop_thr
        } else {
            options.stop_thr.max(1e-4)
        };
        absorb(&mut f, &mut u, prev_eps);
        absorb(&mut g, &mut v, prev_eps);
        build_kernel(&mut kernel, cost, m, &f, &g, inv, threads);
        let mut level_iter = 0usize;
        // Column sums of diag(u) K: times v they are the plan's column marginals.
        kernel_t_times(&kernel, m, &u, threads, &mut cs);
        loop {
            let fast = cs
                .iter()
                .zip(&ln_b)
                .all(|(&s, &l)| l == f64::NEG_INFINITY || sum_ok(s));
            if level_iter > 0 && fast {
                let err: f64 = cs
                    .iter()
                    .zip(&v)
                    .zip(&mg.b)
                    .map(|((s, vj), b)| (s * vj - b).abs())
                    .sum();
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
            if fast {
                for ((vj, &b), &s) in v.iter_mut().zip(&mg.b).zip(&cs) {
                    *vj = if b > 0.0 { b / s } else { 1.0 };
                }
            } else {
                // Sums out of range: the exact-max-shift log-sum-exp on the potentials.
                rescued += 1;
                absorb(&mut f, &mut u, eps);
                absorb(&mut g, &mut v, eps);
                let ls = robust_log_sums(cost, n, m, &f, &g, inv, false);
                for ((gj, &lb), l) in g.iter_mut().zip(&ln_b).zip(ls) {
                    if lb != f64::NEG_INFINITY {
                        *gj += eps * (lb - l);
                    }
                }
                build_kernel(&mut kernel, cost, m, &f, &g, inv, threads);
            }
            if needs_absorb(&v) {
                absorptions += 1;
                absorb(&mut f, &mut u, eps);
                absorb(&mut g, &mut v, eps);
                build_kernel(&mut kernel, cost, m, &f, &g, inv, threads);
            }
            // u = a / K v, and K^T u for the next iteration, in one pass.
            fused_pass(
                &kernel,
                m,
                &v,
                &mg.a,
                threads,
                &mut rs,
                &mut u,
                &mut cs,
                &mut partial,
            );
            let fast = rs
                .iter()
                .zip(&ln_a)
                .all(|(&s, &l)| l == f64::NEG_INFINITY || sum_ok(s));
            if !fast {
                rescued += 1;
                u.iter_mut().for_each(|x| *x = 1.0);
                absorb(&mut g, &mut v, eps);
                let ls = robust_log_sums(cost, n, m, &f, &g, inv, true);
                for ((fi, &la), l) in f.iter_mut().zip(&ln_a).zip(ls) {
                    if la != f64::NEG_INFINITY {
                        *fi += eps * (la - l);
                    }
                }
                build_kernel(&mut kernel, cost, m, &f, &g, inv, threads);
                kernel_t_times(&kernel, m, &u, threads, &mut cs);
            } else if needs_absorb(&u) {
                absorptions += 1;
                absorb(&mut f, &mut u, eps);
                absorb(&mut g, &mut v, eps);
                build_kernel(&mut kernel, cost, m, &f, &g, inv, threads);
                kernel_t_times(&kernel, m, &u, threads, &mut cs);
            }
        }
        if iterations >= options.max_iter && !converged {
            break;
        }
    }
    if f.iter()
        .chain(&g)
        .chain(&u)
        .chain(&v)
        .any(|x| x.is_nan() || *x == f64::INFINITY)
    {
        return Err(OtError::SolverFailed(
            "sinkhorn potentials became non-finite".into(),
        ));
    }
    // The plan diag(u) K diag(v), in place of K; the scalings go into the returned potentials.
    let _span = crate::prof::span("sinkhorn: plan + check");
    // Scaling, row errors and column sums in one parallel pass (per-block column slots added
    // in block order, so the result does not depend on the thread count).
    let mut plan = kernel;
    let blocks = n.div_ceil(ROW_BLOCK);
    partial.clear();
    partial.resize(blocks * m, 0.0);
    let mut row_err = vec![0.0f64; blocks];
    let items: Vec<_> = plan
        .chunks_mut(ROW_BLOCK * m)
        .zip(partial.chunks_mut(m))
        .zip(row_err.iter_mut())
        .enumerate()
        .collect();
    par::for_each_item(items, threads, |(blk, ((chunk, cols), rerr))| {
        for (r, row) in chunk.chunks_exact_mut(m).enumerate() {
            let i = blk * ROW_BLOCK + r;
            let ui = u.get(i).copied().unwrap_or(0.0);
            let mut sum = 0.0;
            for ((p, &vj), c) in row.iter_mut().zip(&v).zip(cols.iter_mut()) {
                *p *= ui * vj;
                sum += *p;
                *c += *p;
            }
            *rerr += (sum - mg.a.get(i).copied().unwrap_or(0.0)).abs();
        }
    });
    absorb(&mut f, &mut u, eps);
    absorb(&mut g, &mut v, eps);
    let mut col = vec![0.0f64; m];
    for part in partial.chunks_exact(m) {
        col.iter_mut().zip(part).for_each(|(c, &p)| *c += p);
    }
    let err = row_err.iter().sum::<f64>()
        + col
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
        absorptions,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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

//! Exact optimal transport on a given cost matrix, returning a sparse plan.
//!
//! Two algorithms, chosen by [`Algorithm::Auto`]: uniform marginals with `n == m` are an
//! assignment problem (the optimum is a permutation scaled by `1/n`), solved by Jonker–Volgenant
//! shortest augmenting paths; everything else by a primal network simplex. Both keep dual
//! potentials `u`, `v`; the returned [`ExactSolution::max_dual_violation`] is
//! `max(0, -min_ij (c_ij - u_i - v_j))`, recomputed over every entry after solving, and
//! `cost - dual_value <= max_dual_violation * mass` bounds how far the plan can be from the
//! optimum (weak duality), so exactness on float64 costs is checked, not assumed.

mod assignment;
mod network_simplex;
mod sparse_assignment;

use crate::error::{OtError, Result};

/// Which exact algorithm to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algorithm {
    /// Assignment when marginals are uniform and `n == m`, network simplex otherwise.
    Auto,
    /// Jonker–Volgenant assignment (needs uniform marginals and `n == m`).
    Assignment,
    /// Network simplex (any marginals).
    NetworkSimplex,
}

/// Options of [`emd`].
#[derive(Debug, Clone, Copy)]
pub struct ExactOptions {
    /// Algorithm choice.
    pub algorithm: Algorithm,
    /// Pivot limit of the network simplex (the assignment always finishes).
    pub max_iter: u64,
}

impl Default for ExactOptions {
    fn default() -> Self {
        ExactOptions {
            algorithm: Algorithm::Auto,
            max_iter: 100_000_000,
        }
    }
}

/// A sparse plan (COO), sorted by row then column, positive values only.
#[derive(Debug, Clone, Default)]
pub struct SparsePlan {
    /// Number of rows (sources).
    pub n: usize,
    /// Number of columns (targets).
    pub m: usize,
    /// Row index of each entry.
    pub rows: Vec<usize>,
    /// Column index of each entry.
    pub cols: Vec<usize>,
    /// Mass of each entry.
    pub values: Vec<f64>,
}

/// Result of [`emd`].
#[derive(Debug, Clone)]
pub struct ExactSolution {
    /// The optimal plan.
    pub plan: SparsePlan,
    /// `sum_ij c_ij P_ij`.
    pub cost: f64,
    /// Row potentials.
    pub u: Vec<f64>,
    /// Column potentials.
    pub v: Vec<f64>,
    /// `sum_i a_i u_i + sum_j b_j v_j`.
    pub dual_value: f64,
    /// `max(0, -min_ij (c_ij - u_i - v_j))` over all entries.
    pub max_dual_violation: f64,
    /// `"assignment"` or `"network_simplex"`.
    pub algorithm: &'static str,
    /// Pivots (network simplex) or augmentations (assignment).
    pub iterations: u64,
    /// False when the pivot limit stopped the network simplex.
    pub converged: bool,
    /// The target weights after rescaling to the source mass (as POT does).
    pub b_rescaled_by: f64,
}

/// Validated weights: given or uniform, non-negative, finite, equal total mass.
pub(crate) struct Marginals {
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    pub uniform: bool,
    pub b_scale: f64,
}

fn one_marginal(name: &str, w: Option<&[f64]>, len: usize) -> Result<(Vec<f64>, bool)> {
    match w {
        None => Ok((vec![1.0 / len as f64; len], true)),
        Some(w) => {
            if w.len() != len {
                return Err(OtError::InvalidArgument(format!(
                    "{name} has {} weights for {len} samples",
                    w.len()
                )));
            }
            if let Some(i) = w.iter().position(|x| !x.is_finite() || *x < 0.0) {
                return Err(OtError::InvalidArgument(format!(
                    "{name}[{i}] = {} is not a finite non-negative weight",
                    w[i]
                )));
            }
            let sum: f64 = w.iter().sum();
            if !(sum > 0.0 && sum.is_finite()) {
                return Err(OtError::InvalidArgument(format!(
                    "{name} has total mass {sum}; it must be > 0"
                )));
            }
            let first = w.first().copied().unwrap_or(0.0);
            Ok((w.to_vec(), w.iter().all(|&x| x == first)))
        }
    }
}

/// Checks the weights; `b` is rescaled to the mass of `a` when they agree to 1e-6 relative.
pub(crate) fn marginals(
    a: Option<&[f64]>,
    b: Option<&[f64]>,
    n: usize,
    m: usize,
) -> Result<Marginals> {
    if n == 0 || m == 0 {
        return Err(OtError::InvalidArgument(format!(
            "transport needs non-empty sides, got {n} x {m}"
        )));
    }
    let (a, ua) = one_marginal("a", a, n)?;
    let (mut b, ub) = one_marginal("b", b, m)?;
    let (sa, sb) = (a.iter().sum::<f64>(), b.iter().sum::<f64>());
    if (sa - sb).abs() > 1e-6 * sa.max(sb) {
        return Err(OtError::InvalidArgument(format!(
            "the marginals have different total mass: sum(a) = {sa}, sum(b) = {sb}"
        )));
    }
    let b_scale = sa / sb;
    if b_scale != 1.0 {
        b.iter_mut().for_each(|x| *x *= b_scale);
    }
    Ok(Marginals {
        a,
        b,
        uniform: ua && ub,
        b_scale,
    })
}

/// Checks a row-major `n x m` cost matrix.
pub(crate) fn check_cost(cost: &[f64], n: usize, m: usize) -> Result<()> {
    let len = crate::cost::dense_len(n, m)?;
    if cost.len() != len {
        return Err(OtError::InvalidArgument(format!(
            "cost matrix {n} x {m} needs {len} values, got {}",
            cost.len()
        )));
    }
    crate::cost::check_finite("cost matrix", cost)
}

/// Exact OT between weights `a` (n, default uniform) and `b` (m, default uniform) for the
/// row-major `n x m` cost matrix.
pub fn emd(
    cost: &[f64],
    n: usize,
    m: usize,
    a: Option<&[f64]>,
    b: Option<&[f64]>,
    options: &ExactOptions,
) -> Result<ExactSolution> {
    check_cost(cost, n, m)?;
    let mg = marginals(a, b, n, m)?;
    let use_assignment = match options.algorithm {
        Algorithm::Auto => mg.uniform && n == m,
        Algorithm::Assignment => {
            if !(mg.uniform && n == m) {
                return Err(OtError::InvalidArgument(
                    "the assignment algorithm needs n == m and uniform marginals".into(),
                ));
            }
            true
        }
        Algorithm::NetworkSimplex => false,
    };
    let (plan, u, v, algorithm, iterations, converged) = if use_assignment {
        // The candidate subgraph first (certified on the full matrix), dense JV otherwise.
        let sol = {
            let _span = crate::prof::span("jv: candidate subgraph");
            sparse_assignment::solve(cost, n)
        }
        .unwrap_or_else(|| assignment::solve(cost, n));
        let mass = mg.a.first().copied().unwrap_or(0.0);
        if sol.col_of_row.iter().any(|&j| j >= n) {
            return Err(OtError::SolverFailed(
                "the assignment left a row unassigned".into(),
            ));
        }
        let plan = SparsePlan {
            n,
            m,
            rows: (0..n).collect(),
            cols: sol.col_of_row.clone(),
            values: vec![mass; n],
        };
        (plan, sol.u, sol.v, "assignment", n as u64, true)
    } else {
        let sol = network_simplex::solve(cost, n, m, &mg.a, &mg.b, options.max_iter);
        let total: f64 = mg.a.iter().sum();
        if sol.converged && sol.artificial_flow > 1e-9 * total {
            return Err(OtError::SolverFailed(format!(
                "network simplex ended with mass {} on artificial arcs (infeasible marginals?)",
                sol.artificial_flow
            )));
        }
        let mut plan = SparsePlan {
            n,
            m,
            ..SparsePlan::default()
        };
        for (i, j, f) in sol.flows {
            plan.rows.push(i);
            plan.cols.push(j);
            plan.values.push(f);
        }
        (
            plan,
            sol.u,
            sol.v,
            "network_simplex",
            sol.pivots,
            sol.converged,
        )
    };
    let total_cost: f64 = plan
        .rows
        .iter()
        .zip(&plan.cols)
        .zip(&plan.values)
        .map(|((&i, &j), &x)| cost.get(i * m + j).copied().unwrap_or(0.0) * x)
        .sum();
    let dual_value = mg.a.iter().zip(&u).map(|(x, y)| x * y).sum::<f64>()
        + mg.b.iter().zip(&v).map(|(x, y)| x * y).sum::<f64>();
    let mut min_rc = 0.0f64;
    for (row, &ui) in cost.chunks_exact(m).zip(&u) {
        for (&c, &vj) in row.iter().zip(&v) {
            min_rc = min_rc.min(c - ui - vj);
        }
    }
    Ok(ExactSolution {
        plan,
        cost: total_cost,
        u,
        v,
        dual_value,
        max_dual_violation: -min_rc,
        algorithm,
        iterations,
        converged,
        b_rescaled_by: mg.b_scale,
    })
}

#[cfg(test)]
mod tests;

//! Dense linear assignment by shortest augmenting paths (Jonker & Volgenant 1987): column
//! reduction, reduction transfer, two passes of augmenting row reduction, then Dijkstra
//! augmentation for the remaining free rows. Exact on float costs: it keeps column potentials
//! `v` with reduced costs `c_ij - u_i - v_j >= 0` (up to rounding) and zero on the assignment.

use crate::fastmath::simd;

const NONE: usize = usize::MAX;
const ARR_PASSES: usize = 2;

/// Result: `col_of_row[i]` and the duals `u`, `v`.
#[derive(Debug)]
pub(crate) struct Assignment {
    pub col_of_row: Vec<usize>,
    pub u: Vec<f64>,
    pub v: Vec<f64>,
}

const LANES: usize = 8;

/// Combines per-lane (minimum, first index) pairs: the smallest value, the first index on ties.
#[inline(always)]
/// Augments along the shortest path found from free row `f` to the free column `end`: every
/// column on it takes its predecessor row (`pred`), which gives up its old column (`x` row →
/// column, `y` column → row), until `f` is reached.
pub(crate) fn flip_path(pred: &[usize], x: &mut [usize], y: &mut [usize], end: usize, f: usize) {
    let mut j = end;
    loop {
        let i = pred[j];
        y[j] = i;
        let prev = x[i];
        x[i] = j;
        if i == f {
            break;
        }
        j = prev;
    }
}

fn combine(best: [f64; LANES], arg: [usize; LANES]) -> (f64, usize) {
    let (mut m, mut a) = (f64::INFINITY, NONE);
    for k in 0..LANES {
        if best[k] < m || (best[k] == m && arg[k] < a) {
            m = best[k];
            a = arg[k];
        }
    }
    (m, a)
}

/// Smallest unfinished entry (finished columns hold -inf) and its first index; (+inf, NONE)
/// when every column is finished.
#[inline(always)]
fn min_unfinished(dist: &[f64]) -> (f64, usize) {
    let mut best = [f64::INFINITY; LANES];
    let mut arg = [NONE; LANES];
    let chunks = dist.chunks_exact(LANES);
    let rest = chunks.remainder();
    for (c, d8) in chunks.enumerate() {
        for k in 0..LANES {
            let x = if d8[k] == f64::NEG_INFINITY {
                f64::INFINITY
            } else {
                d8[k]
            };
            let better = x < best[k];
            best[k] = if better { x } else { best[k] };
            arg[k] = if better { c * LANES + k } else { arg[k] };
        }
    }
    let (mut m, mut a) = combine(best, arg);
    let base = dist.len() - rest.len();
    for (k, &x) in rest.iter().enumerate() {
        if x != f64::NEG_INFINITY && x < m {
            m = x;
            a = base + k;
        }
    }
    (m, a)
}

/// `dist[j] = min(dist[j], c_ij - v_j - h)`, recording row `i` as predecessor where it improves;
/// returns the new minimum over unfinished columns and its first index (as
/// [`min_unfinished`]), in the same pass. Eight lanes, so that it vectorises.
#[inline(always)]
fn relax(
    dist: &mut [f64],
    pred: &mut [usize],
    crow: &[f64],
    v: &[f64],
    h: f64,
    i: usize,
) -> (f64, usize) {
    let mut best = [f64::INFINITY; LANES];
    let mut arg = [NONE; LANES];
    let len = dist.len().min(pred.len()).min(crow.len()).min(v.len());
    let body = len - len % LANES;
    let (dh, dt) = dist.split_at_mut(body);
    let (ph, pt) = pred.split_at_mut(body);
    let (ch, ct) = crow.split_at(body);
    let (vh, vt) = v.split_at(body);
    for (c, (((d8, p8), c8), v8)) in dh
        .chunks_exact_mut(LANES)
        .zip(ph.chunks_exact_mut(LANES))
        .zip(ch.chunks_exact(LANES))
        .zip(vh.chunks_exact(LANES))
        .enumerate()
    {
        for k in 0..LANES {
            let red = c8[k] - v8[k] - h;
            let better = red < d8[k];
            d8[k] = if better { red } else { d8[k] };
            p8[k] = if better { i } else { p8[k] };
            let key = if d8[k] == f64::NEG_INFINITY {
                f64::INFINITY
            } else {
                d8[k]
            };
            let lower = key < best[k];
            best[k] = if lower { key } else { best[k] };
            arg[k] = if lower { c * LANES + k } else { arg[k] };
        }
    }
    let (mut m, mut a) = combine(best, arg);
    for (k, (((dj, pj), &c), &vj)) in dt.iter_mut().zip(pt.iter_mut()).zip(ct).zip(vt).enumerate() {
        let red = c - vj - h;
        if red < *dj {
            *dj = red;
            *pj = i;
        }
        if *dj != f64::NEG_INFINITY && *dj < m {
            m = *dj;
            a = body + k;
        }
    }
    (m, a)
}

/// `v_j = min_i c_ij` and the first row reaching it, rows read in order (vectorisable).
#[inline(always)]
fn column_minima(cost: &[f64], n: usize, v: &mut [f64], argmin: &mut [usize]) {
    for (i, row) in cost.chunks_exact(n).enumerate() {
        for ((vj, aj), &c) in v.iter_mut().zip(argmin.iter_mut()).zip(row) {
            let better = c < *vj;
            *vj = if better { c } else { *vj };
            *aj = if better { i } else { *aj };
        }
    }
}

#[inline]
fn at(cost: &[f64], n: usize, i: usize, j: usize) -> f64 {
    cost.get(i * n + j).copied().unwrap_or(f64::INFINITY)
}

/// Jonker–Volgenant's start-up on the full matrix: a partial assignment `x` (column of each
/// row), `y` (row of each column), column potentials `v` with `c_ij - v_j >= u_i` on every entry
/// (`u_i = c_{i,x_i} - v_{x_i}` on assigned rows), and the rows left free.
pub(crate) struct Start {
    pub x: Vec<usize>,
    pub y: Vec<usize>,
    pub v: Vec<f64>,
    pub free: Vec<usize>,
}

/// Solves the `n x n` assignment on the row-major `cost`.
pub(crate) fn solve(cost: &[f64], n: usize) -> Assignment {
    let start = start(cost, n);
    augment(cost, n, start)
}

/// Column reduction, reduction transfer and augmenting row reduction.
pub(crate) fn start(cost: &[f64], n: usize) -> Start {
    let _span = crate::prof::span("jv: init");
    let mut x = vec![NONE; n]; // column of each row
    let mut y = vec![NONE; n]; // row of each column
    let mut v = vec![f64::INFINITY; n];
    let mut argmin = vec![0usize; n];
    // Column reduction, read row by row (the matrix is row-major).
    simd(
        #[inline(always)]
        || column_minima(cost, n, &mut v, &mut argmin),
    );
    let mut matches = vec![0u32; n];
    for j in (0..n).rev() {
        let i = argmin[j];
        if matches[i] == 0 {
            x[i] = j;
            y[j] = i;
        }
        matches[i] += 1;
    }
    // Reduction transfer from rows that got exactly one column.
    let mut free: Vec<usize> = Vec::new();
    for i in 0..n {
        if matches[i] == 0 {
            free.push(i);
        } else if matches[i] == 1 {
            let j1 = x[i];
            let row = &cost[i * n..(i + 1) * n];
            let mut mu = f64::INFINITY;
            for (j, (&c, &vj)) in row.iter().zip(&v).enumerate() {
                if j != j1 && c - vj < mu {
                    mu = c - vj;
                }
            }
            if mu.is_finite() {
                v[j1] -= mu;
            }
        }
    }
    // Augmenting row reduction: each pass is cheap next to the augmentations it saves.
    for _ in 0..ARR_PASSES {
        if free.is_empty() {
            break;
        }
        let mut k = 0usize;
        let mut next_free: Vec<usize> = Vec::with_capacity(free.len());
        let mut budget = 8 * n + 16; // guards against endless re-processing on float ties
        while k < free.len() && budget > 0 {
            budget -= 1;
            let i = free[k];
            k += 1;
            let row = &cost[i * n..(i + 1) * n];
            let (mut u1, mut u2) = (f64::INFINITY, f64::INFINITY);
            let (mut j1, mut j2) = (0usize, NONE);
            for (j, (&c, &vj)) in row.iter().zip(&v).enumerate() {
                let h = c - vj;
                if h < u2 {
                    if h >= u1 {
                        u2 = h;
                        j2 = j;
                    } else {
                        u2 = u1;
                        j2 = j1;
                        u1 = h;
                        j1 = j;
                    }
                }
            }
            let mut i0 = y[j1];
            if u1 < u2 {
                v[j1] -= u2 - u1;
            } else if i0 != NONE && j2 != NONE {
                j1 = j2;
                i0 = y[j1];
            }
            x[i] = j1;
            y[j1] = i;
            if i0 != NONE {
                x[i0] = NONE;
                if u1 < u2 && k > 0 {
                    k -= 1;
                    free[k] = i0;
                } else {
                    next_free.push(i0);
                }
            }
        }
        next_free.extend_from_slice(free.get(k..).unwrap_or(&[]));
        free = next_free;
    }
    Start { x, y, v, free }
}

/// Augmentation: Dijkstra from each free row over the dense reduced costs, in natural column
/// order (contiguous, vectorisable). `dist[j]` is the tentative distance of an unfinished
/// column and -inf once it is finished (so no later relaxation can touch it); `done` lists
/// the finished columns with their final distances.
fn augment(cost: &[f64], n: usize, start: Start) -> Assignment {
    let _span = crate::prof::span("jv: augment");
    let Start {
        mut x,
        mut y,
        mut v,
        free,
    } = start;
    let mut dist = vec![0.0f64; n];
    let mut pred = vec![0usize; n];
    let mut done: Vec<(usize, f64)> = Vec::with_capacity(n);
    for &f in &free {
        let row = &cost[f * n..(f + 1) * n];
        for ((dj, pj), (&c, &vj)) in dist.iter_mut().zip(pred.iter_mut()).zip(row.iter().zip(&v)) {
            *dj = c - vj;
            *pj = f;
        }
        done.clear();
        let end;
        let mut mind;
        let mut next = simd(
            #[inline(always)]
            || min_unfinished(&dist),
        );
        loop {
            // The closest unfinished column (first one on ties).
            let j1;
            (mind, j1) = next;
            if j1 == NONE {
                end = NONE;
                break;
            }
            dist[j1] = f64::NEG_INFINITY;
            done.push((j1, mind));
            if y[j1] == NONE {
                end = j1;
                break;
            }
            // Relax through the row assigned to j1.
            let i = y[j1];
            let crow = &cost[i * n..(i + 1) * n];
            let h = crow[j1] - v[j1] - mind;
            // The column just finished is excluded from the minimum by its -inf.
            next = simd(
                #[inline(always)]
                || relax(&mut dist, &mut pred, crow, &v, h, i),
            );
        }
        if end == NONE {
            break; // cannot happen on finite costs: every row reaches a free column
        }
        // Dual update on the finished columns, then flip the path.
        for &(j, dj) in &done {
            v[j] += dj - mind;
        }
        flip_path(&pred, &mut x, &mut y, end, f);
    }
    let u: Vec<f64> = (0..n)
        .map(|i| at(cost, n, i, x[i]) - v.get(x[i]).copied().unwrap_or(0.0))
        .collect();
    Assignment {
        col_of_row: x,
        u,
        v,
    }
}

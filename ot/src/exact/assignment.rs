//! Dense linear assignment by shortest augmenting paths (Jonker & Volgenant 1987): column
//! reduction, reduction transfer, two passes of augmenting row reduction, then Dijkstra
//! augmentation for the remaining free rows. Exact on float costs: it keeps column potentials
//! `v` with reduced costs `c_ij - u_i - v_j >= 0` (up to rounding) and zero on the assignment.

const NONE: usize = usize::MAX;

/// Result: `col_of_row[i]` and the duals `u`, `v`.
#[derive(Debug)]
pub(crate) struct Assignment {
    pub col_of_row: Vec<usize>,
    pub u: Vec<f64>,
    pub v: Vec<f64>,
}

#[inline]
fn at(cost: &[f64], n: usize, i: usize, j: usize) -> f64 {
    cost.get(i * n + j).copied().unwrap_or(f64::INFINITY)
}

/// Solves the `n x n` assignment on the row-major `cost`.
pub(crate) fn solve(cost: &[f64], n: usize) -> Assignment {
    let mut x = vec![NONE; n]; // column of each row
    let mut y = vec![NONE; n]; // row of each column
    let mut v = vec![f64::INFINITY; n];
    let mut argmin = vec![0usize; n];
    // Column reduction, read row by row (the matrix is row-major).
    for (i, row) in cost.chunks_exact(n).enumerate() {
        for ((vj, aj), &c) in v.iter_mut().zip(argmin.iter_mut()).zip(row) {
            if c < *vj {
                *vj = c;
                *aj = i;
            }
        }
    }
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
    // Augmenting row reduction, two passes.
    for _ in 0..2 {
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
    // Augmentation: Dijkstra from each free row over the dense reduced costs.
    let mut d = vec![0.0f64; n];
    let mut pred = vec![0usize; n];
    let mut cols: Vec<usize> = (0..n).collect();
    for &f in &free {
        let row = &cost[f * n..(f + 1) * n];
        for (j, (dj, (&c, &vj))) in d.iter_mut().zip(row.iter().zip(&v)).enumerate() {
            *dj = c - vj;
            pred[j] = f;
            cols[j] = j;
        }
        let (mut lo, mut hi) = (0usize, 0usize); // ready = cols[..lo], scan = cols[lo..hi], todo = cols[hi..]
        let mut mind = 0.0f64;
        let end;
        'search: loop {
            if lo == hi {
                // The next layer: every todo column at the minimum distance.
                hi = lo;
                mind = d[cols[hi]];
                hi += 1;
                for k in hi..n {
                    let j = cols[k];
                    let dj = d[j];
                    if dj <= mind {
                        if dj < mind {
                            hi = lo;
                            mind = dj;
                        }
                        cols.swap(k, hi);
                        hi += 1;
                    }
                }
                for &j in &cols[lo..hi] {
                    if y[j] == NONE {
                        end = j;
                        break 'search;
                    }
                }
            }
            let j1 = cols[lo];
            lo += 1;
            let i = y[j1];
            let crow = &cost[i * n..(i + 1) * n];
            let u1 = crow[j1] - v[j1] - mind;
            let mut k = hi;
            while k < n {
                let j = cols[k];
                let red = crow[j] - v[j] - u1;
                if red < d[j] {
                    d[j] = red;
                    pred[j] = i;
                    if red == mind {
                        if y[j] == NONE {
                            end = j;
                            break 'search;
                        }
                        cols.swap(k, hi);
                        hi += 1;
                    }
                }
                k += 1;
            }
        }
        // Dual update on the finalised columns, then flip the path.
        for &j in &cols[..lo] {
            v[j] += d[j] - mind;
        }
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
    let u: Vec<f64> = (0..n)
        .map(|i| at(cost, n, i, x[i]) - v.get(x[i]).copied().unwrap_or(0.0))
        .collect();
    Assignment {
        col_of_row: x,
        u,
        v,
    }
}

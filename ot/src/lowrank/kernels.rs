//! Parallel building blocks of the low-rank solver, each with a fixed work partition so that
//! results do not depend on the number of threads: work is cut into blocks whose size is a
//! constant, every block is computed the same way whichever thread runs it, and block results
//! are combined in block order.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// Points (rows of an n x r factor) per block of the elementwise and Dykstra passes.
pub(crate) const POINT_BLOCK: usize = 64;
/// Output columns per block of a parallel matrix product.
const GEMM_BLOCK: usize = 128;

/// Runs `f` on every item, spreading contiguous groups of items over up to `threads` scoped
/// threads. The grouping only decides who computes an item, never how.
pub(crate) fn for_each_par<T: Send, F>(items: Vec<T>, threads: usize, f: F)
where
    F: Fn(T) + Sync,
{
    if threads <= 1 || items.len() <= 1 {
        items.into_iter().for_each(f);
        return;
    }
    let per_thread = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        let mut rest = items.into_iter();
        loop {
            let group: Vec<T> = rest.by_ref().take(per_thread).collect();
            if group.is_empty() {
                break;
            }
            scope.spawn(move || group.into_iter().for_each(f));
        }
    });
}

/// `dst = lhs * rhs`, `dst` a column-major `lhs.nrows() x rhs.ncols()` buffer. Columns of `dst`
/// are computed in fixed blocks (faer, sequential per block) spread over `threads`.
pub(crate) fn matmul_par(
    dst: &mut [f64],
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    threads: usize,
) {
    let rows = lhs.nrows();
    let cols = rhs.ncols();
    debug_assert_eq!(dst.len(), rows * cols);
    if rows == 0 || cols == 0 {
        return;
    }
    let items: Vec<(usize, &mut [f64])> = dst
        .chunks_mut(rows * GEMM_BLOCK)
        .enumerate()
        .map(|(block, chunk)| (block * GEMM_BLOCK, chunk))
        .collect();
    for_each_par(items, threads, |(start, chunk)| {
        let width = chunk.len() / rows;
        let out: MatMut<'_, f64> = MatMut::from_column_major_slice_mut(chunk, rows, width);
        matmul(
            out,
            Accum::Replace,
            lhs,
            rhs.subcols(start, width),
            1.0,
            Par::Seq,
        );
    });
}

/// Dot product in a fixed summation order (four interleaved partial sums).
#[inline]
pub(crate) fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let xc = x.chunks_exact(4);
    let yc = y.chunks_exact(4);
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        acc[0] += a[0] * b[0];
        acc[1] += a[1] * b[1];
        acc[2] += a[2] * b[2];
        acc[3] += a[3] * b[3];
    }
    let mut tail = 0.0;
    for (a, b) in xr.iter().zip(yr) {
        tail += a * b;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// One fused Dykstra half-step on a factor `eps` (n points x r, point-major):
/// `s = eps v`, `u_new = p / s`, `t = eps^T u_new`, and, when `u_prev` is given, the marginal
/// error of the previous iterate `sum_i |u_prev_i s_i - p_i|` (POT's `err1`/`err2`, which is
/// measured with the same `eps v`). Returns that error (0 without `u_prev`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn dykstra_pass(
    eps: &[f64],
    rank: usize,
    v: &[f64],
    p: &[f64],
    u_prev: Option<&[f64]>,
    u_new: &mut [f64],
    t: &mut [f64],
    partial: &mut Vec<f64>,
    threads: usize,
) -> f64 {
    let n = p.len();
    let blocks = n.div_ceil(POINT_BLOCK);
    partial.clear();
    partial.resize(blocks * rank, 0.0);
    let mut errors = vec![0.0f64; blocks];
    let items: Vec<_> = eps
        .chunks(POINT_BLOCK * rank)
        .zip(u_new.chunks_mut(POINT_BLOCK))
        .zip(partial.chunks_mut(rank))
        .zip(errors.iter_mut())
        .enumerate()
        .collect();
    for_each_par(items, threads, |(block, (((eps_b, u_b), acc), err))| {
        let first = block * POINT_BLOCK;
        let mut e = 0.0;
        for (local, (row, u)) in eps_b.chunks_exact(rank).zip(u_b.iter_mut()).enumerate() {
            let i = first + local;
            let s = dot(row, v);
            if let Some(prev) = u_prev {
                e += (prev[i] * s - p[i]).abs();
            }
            let ui = p[i] / s;
            *u = ui;
            for (a, x) in acc.iter_mut().zip(row) {
                *a += ui * x;
            }
        }
        *err = e;
    });
    t.iter_mut().for_each(|x| *x = 0.0);
    for acc in partial.chunks_exact(rank) {
        for (tk, a) in t.iter_mut().zip(acc) {
            *tk += a;
        }
    }
    errors.iter().sum()
}

/// Gradient pass of one side: `grad <- grad * inv_g` (POT's `CR_ * diag_g`),
/// `factor <- ln(factor)`, and returns `max |grad + reg ln(factor)|` (NaN if any is NaN).
pub(crate) fn gradient_pass(
    grad: &mut [f64],
    factor: &mut [f64],
    inv_g: &[f64],
    reg: f64,
    threads: usize,
) -> f64 {
    let rank = inv_g.len();
    let block = POINT_BLOCK * rank;
    let blocks = grad.len().div_ceil(block);
    let mut maxima = vec![0.0f64; blocks];
    let items: Vec<_> = grad
        .chunks_mut(block)
        .zip(factor.chunks_mut(block))
        .zip(maxima.iter_mut())
        .collect();
    for_each_par(items, threads, |((gb, fb), mx)| {
        let mut m = 0.0f64;
        for (grow, frow) in gb.chunks_exact_mut(rank).zip(fb.chunks_exact_mut(rank)) {
            for ((gr, fr), ig) in grow.iter_mut().zip(frow.iter_mut()).zip(inv_g) {
                let a = *gr * ig;
                let lf = fr.ln();
                let x = (a + reg * lf).abs();
                m = if x > m || x.is_nan() { x } else { m };
                *gr = a;
                *fr = lf;
            }
        }
        *mx = m;
    });
    maxima
        .into_iter()
        .fold(0.0, |m, x| if x > m || x.is_nan() { x } else { m })
}

/// Kernel pass of one side: `factor <- exp(-gamma grad - (gamma reg - 1) factor)`, with `factor`
/// holding `ln` of the current iterate and `grad` the scaled gradient (POT's `eps1`/`eps2`).
pub(crate) fn kernel_pass(grad: &[f64], factor: &mut [f64], gamma: f64, reg: f64, threads: usize) {
    let shift = gamma * reg - 1.0;
    let block = POINT_BLOCK * 1024;
    let items: Vec<_> = grad.chunks(block).zip(factor.chunks_mut(block)).collect();
    for_each_par(items, threads, |(gb, fb)| {
        for (g, f) in gb.iter().zip(fb.iter_mut()) {
            *f = (-gamma * g - shift * *f).exp();
        }
    });
}

/// `factor[i, k] <- u_i factor[i, k] v_k + 1e-16` (POT's Q = u eps v, then Q + 1e-16).
pub(crate) fn scale_pass(factor: &mut [f64], u: &[f64], v: &[f64], threads: usize) {
    let rank = v.len();
    let items: Vec<_> = factor
        .chunks_mut(POINT_BLOCK * rank)
        .zip(u.chunks(POINT_BLOCK))
        .collect();
    for_each_par(items, threads, |(fb, ub)| {
        for (row, ui) in fb.chunks_exact_mut(rank).zip(ub) {
            for (x, vk) in row.iter_mut().zip(v) {
                *x = ui * *x * vk + 1e-16;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_par_matches_sequential_bitwise() {
        let (m, k, n) = (7, 13, 300);
        let a: Vec<f64> = (0..m * k)
            .map(|i| ((i * 37) % 11) as f64 / 7.0 - 0.3)
            .collect();
        let b: Vec<f64> = (0..k * n)
            .map(|i| ((i * 17) % 23) as f64 / 9.0 - 1.1)
            .collect();
        let lhs = MatRef::from_column_major_slice(&a, m, k);
        let rhs = MatRef::from_column_major_slice(&b, k, n);
        let mut one = vec![0.0; m * n];
        let mut two = vec![0.0; m * n];
        matmul_par(&mut one, lhs, rhs, 1);
        matmul_par(&mut two, lhs, rhs, 3);
        assert_eq!(one, two);
        let mut reference = faer::Mat::<f64>::zeros(m, n);
        matmul(reference.as_mut(), Accum::Replace, lhs, rhs, 1.0, Par::Seq);
        for j in 0..n {
            for i in 0..m {
                assert!((reference[(i, j)] - one[i + j * m]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn dot_is_exact_on_small_integers() {
        let x: Vec<f64> = (0..11).map(f64::from).collect();
        let y = vec![2.0; 11];
        assert_eq!(dot(&x, &y), 110.0);
    }
}

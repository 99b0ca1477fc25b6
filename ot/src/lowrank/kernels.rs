//! Parallel building blocks of the low-rank solver, each with a fixed work partition so that
//! results do not depend on the number of threads: work is cut into blocks whose size is a
//! constant, every block is computed the same way whichever thread runs it, and block results
//! are combined in block order.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::fastmath::{exp, ln_exact, ln_normal, ln_ok, simd};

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

/// Element types of the factor products (f64, or f32 for [`Products::F32`](super::Products)).
pub(crate) trait GemmScalar: faer::traits::ComplexField + Copy + Send + Sync {}
impl GemmScalar for f64 {}
impl GemmScalar for f32 {}

/// `dst = lhs * rhs`, `dst` a column-major `lhs.nrows() x rhs.ncols()` buffer. Columns of `dst`
/// are computed in fixed blocks (faer, sequential per block) spread over `threads`.
pub(crate) fn matmul_par<T: GemmScalar>(
    dst: &mut [T],
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    threads: usize,
) {
    let rows = lhs.nrows();
    let cols = rhs.ncols();
    debug_assert_eq!(dst.len(), rows * cols);
    if rows == 0 || cols == 0 {
        return;
    }
    #[cfg(feature = "profile")]
    let gemm_block = std::env::var("STEERMAP_OT_GEMM_BLOCK")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(GEMM_BLOCK);
    #[cfg(not(feature = "profile"))]
    let gemm_block = GEMM_BLOCK;
    let items: Vec<(usize, &mut [T])> = dst
        .chunks_mut(rows * gemm_block)
        .enumerate()
        .map(|(block, chunk)| (block * gemm_block, chunk))
        .collect();
    let work = |(start, chunk): (usize, &mut [T])| {
        let width = chunk.len() / rows;
        let out: MatMut<'_, T> = MatMut::from_column_major_slice_mut(chunk, rows, width);
        matmul(
            out,
            Accum::Replace,
            lhs,
            rhs.subcols(start, width),
            T::one_impl(),
            Par::Seq,
        );
    };
    if threads <= 1 {
        // Off the calling thread, as `par::for_each_chunk_off_thread` (faer's AVX-512 kernels
        // leave the upper vector state dirty: the single-thread gradient pass ran ~4x slower).
        std::thread::scope(|scope| {
            scope.spawn(|| items.into_iter().for_each(work));
        });
    } else {
        for_each_par(items, threads, work);
    }
}

/// `dst[i] = src[i]` converted (f64 -> f32 rounds to nearest, f32 -> f64 is exact), in
/// parallel blocks.
pub(crate) fn convert<S: Copy + Sync, D: Copy + Send>(
    dst: &mut [D],
    src: &[S],
    cast: impl Fn(S) -> D + Sync,
    threads: usize,
) {
    let block = POINT_BLOCK * 1024;
    let threads = if src.len() < PARALLEL_MIN_ELEMENTS {
        1
    } else {
        threads
    };
    let items: Vec<_> = dst.chunks_mut(block).zip(src.chunks(block)).collect();
    for_each_par(items, threads, |(d, s)| {
        for (x, &y) in d.iter_mut().zip(s) {
            *x = cast(y);
        }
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

/// Below this many factor entries a pass runs on the calling thread (spawning costs more).
const PARALLEL_MIN_ELEMENTS: usize = 1 << 16;
/// Below this many kernel entries (both sides) a Dykstra step runs on one thread.
const DYKSTRA_PARALLEL_MIN_ELEMENTS: usize = 1 << 23;

/// One side of a fused Dykstra step: the kernel `eps` (n points x r, point-major), the current
/// `v`, the marginal `p`, the accepted `u` of the last iteration (if any), and outputs.
pub(crate) struct DykstraSide<'a> {
    pub eps: &'a [f64],
    pub v: &'a [f64],
    pub p: &'a [f64],
    pub u_prev: Option<&'a [f64]>,
    pub u_new: &'a mut [f64],
    pub t: &'a mut [f64],
}

/// Dot product in a fixed summation order (eight interleaved partial sums, so that it
/// vectorises; inlined into the SIMD-dispatched callers).
#[inline(always)]
fn dot8(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let xc = x.chunks_exact(8);
    let yc = y.chunks_exact(8);
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    let mut tail = 0.0;
    for (a, b) in xr.iter().zip(yr) {
        tail += a * b;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// One block of points of a Dykstra side: `s_i = eps_i . v`, error term `|u_prev_i s_i - p_i|`,
/// `u_i = p_i / s_i`, `acc += u_i eps_i`.
#[inline(always)]
fn dykstra_block(
    eps_b: &[f64],
    rank: usize,
    v: &[f64],
    p_b: &[f64],
    prev_b: Option<&[f64]>,
    u_b: &mut [f64],
    acc: &mut [f64],
) -> f64 {
    let mut e = 0.0;
    for (local, (row, u)) in eps_b.chunks_exact(rank).zip(u_b.iter_mut()).enumerate() {
        let s = dot8(row, v);
        if let Some(prev) = prev_b {
            e += (prev[local] * s - p_b[local]).abs();
        }
        let ui = p_b[local] / s;
        *u = ui;
        for (a, x) in acc.iter_mut().zip(row) {
            *a += ui * x;
        }
    }
    e
}

/// A fused Dykstra step on both sides at once (one parallel region): for each side
/// `s = eps v`, `u_new = p / s`, `t = eps^T u_new`, and, when `u_prev` is given, the marginal
/// error of the previous iterate `sum_i |u_prev_i s_i - p_i|` (POT's `err1 + err2`, measured
/// with the same `eps v`). Returns that error summed over both sides (0 without `u_prev`).
pub(crate) fn dykstra_step(
    sides: [DykstraSide<'_>; 2],
    rank: usize,
    partial: &mut Vec<f64>,
    threads: usize,
) -> f64 {
    let blocks: Vec<usize> = sides
        .iter()
        .map(|s| s.p.len().div_ceil(POINT_BLOCK))
        .collect();
    let total_blocks = blocks[0] + blocks[1];
    partial.clear();
    partial.resize(total_blocks * rank, 0.0);
    let mut errors = vec![0.0f64; total_blocks];
    let elements = (sides[0].p.len() + sides[1].p.len()) * rank;
    // Dykstra runs tens of thousands of these steps per outer step on real tails: spawning
    // threads for each costs more than the pass below this size (n = m = rank = 600, 2 threads:
    // 2x the wall time of 1, measured)
    let threads = if elements < DYKSTRA_PARALLEL_MIN_ELEMENTS {
        1
    } else {
        threads
    };
    let (partial0, partial1) = partial.split_at_mut(blocks[0] * rank);
    let (errors0, errors1) = errors.split_at_mut(blocks[0]);
    let mut items = Vec::with_capacity(total_blocks);
    let [side0, side1] = sides;
    let mut ts = Vec::with_capacity(2);
    for (side, part, errs) in [(side0, partial0, errors0), (side1, partial1, errors1)] {
        let DykstraSide {
            eps,
            v,
            p,
            u_prev,
            u_new,
            t,
        } = side;
        ts.push(t);
        for (block, (((eps_b, u_b), acc), err)) in eps
            .chunks(POINT_BLOCK * rank)
            .zip(u_new.chunks_mut(POINT_BLOCK))
            .zip(part.chunks_mut(rank))
            .zip(errs.iter_mut())
            .enumerate()
        {
            let range = block * POINT_BLOCK..(block * POINT_BLOCK + u_b.len());
            let p_b = &p[range.clone()];
            let prev_b = u_prev.map(|u| &u[range]);
            items.push((eps_b, v, p_b, prev_b, u_b, acc, err));
        }
    }
    for_each_par(items, threads, |(eps_b, v, p_b, prev_b, u_b, acc, err)| {
        *err = simd(
            #[inline(always)]
            || dykstra_block(eps_b, rank, v, p_b, prev_b, &mut *u_b, &mut *acc),
        );
    });
    let (partial0, partial1) = partial.split_at(blocks[0] * rank);
    for (t, part) in ts.into_iter().zip([partial0, partial1]) {
        simd(
            #[inline(always)]
            || {
                t.iter_mut().for_each(|x| *x = 0.0);
                for acc in part.chunks_exact(rank) {
                    for (tk, a) in t.iter_mut().zip(acc) {
                        *tk += a;
                    }
                }
            },
        );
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
        // Fast ln when every entry of the block is a positive normal number, libm otherwise.
        let fast = fb.iter().all(|&x| ln_ok(x));
        *mx = if fast {
            simd(
                #[inline(always)]
                || gradient_block(gb, fb, inv_g, reg, ln_normal),
            )
        } else {
            let _span = crate::prof::span("lowrank: gradient block, libm ln");
            gradient_block(gb, fb, inv_g, reg, ln_exact)
        };
    });
    maxima
        .into_iter()
        .fold(0.0, |m, x| if x > m || x.is_nan() { x } else { m })
}

#[inline(always)]
fn gradient_block(
    gb: &mut [f64],
    fb: &mut [f64],
    inv_g: &[f64],
    reg: f64,
    ln: impl Fn(f64) -> f64,
) -> f64 {
    let rank = inv_g.len();
    // The update first (elementwise, vectorises), then the maximum in eight lanes with a
    // separate NaN flag: a maximum does not depend on the order, so the value is the serial
    // loop's, but the loop-carried `if x > m` no longer keeps the `ln` loop scalar.
    let mut lanes = [0.0f64; 8];
    let mut nan = false;
    for (grow, frow) in gb.chunks_exact_mut(rank).zip(fb.chunks_exact_mut(rank)) {
        for ((gr, fr), ig) in grow.iter_mut().zip(frow.iter_mut()).zip(inv_g) {
            *gr *= ig;
            *fr = ln(*fr);
        }
        let (gc, fc) = (grow.chunks_exact(8), frow.chunks_exact(8));
        let (gt, ft) = (gc.remainder(), fc.remainder());
        for (g8, f8) in gc.zip(fc) {
            for l in 0..8 {
                let x = (g8[l] + reg * f8[l]).abs();
                nan |= x.is_nan();
                lanes[l] = if x > lanes[l] { x } else { lanes[l] };
            }
        }
        for (g, f) in gt.iter().zip(ft) {
            let x = (g + reg * f).abs();
            nan |= x.is_nan();
            lanes[0] = if x > lanes[0] { x } else { lanes[0] };
        }
    }
    if nan {
        return f64::NAN;
    }
    lanes.iter().copied().fold(0.0, f64::max)
}

/// Kernel pass of one side: `factor <- exp(-gamma grad - (gamma reg - 1) factor)`, with `factor`
/// holding `ln` of the current iterate and `grad` the scaled gradient (POT's `eps1`/`eps2`).
pub(crate) fn kernel_pass(grad: &[f64], factor: &mut [f64], gamma: f64, reg: f64, threads: usize) {
    let shift = gamma * reg - 1.0;
    let block = POINT_BLOCK * 1024;
    let items: Vec<_> = grad.chunks(block).zip(factor.chunks_mut(block)).collect();
    for_each_par(items, threads, |(gb, fb)| {
        // The fast exp is exact to ~1 ulp on [-700, 700]; a block with arguments outside (an
        // overflow, or subnormal results) takes libm's, as POT's numpy would compute them.
        let big = gb.iter().zip(fb.iter()).any(|(g, f)| {
            (-gamma * g - shift * f).abs() > 700.0 || (-gamma * g - shift * f).is_nan()
        });
        if big {
            let _span = crate::prof::span("lowrank: kernel block, libm exp");
            for (g, f) in gb.iter().zip(fb.iter_mut()) {
                *f = (-gamma * g - shift * *f).exp();
            }
        } else {
            simd(
                #[inline(always)]
                || {
                    for (g, f) in gb.iter().zip(fb.iter_mut()) {
                        *f = exp(-gamma * g - shift * *f);
                    }
                },
            );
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

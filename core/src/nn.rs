//! Exact nearest-neighbour search over a step's source rows (spec §6.4, §6.7).
//!
//! The result is always `argmin_i dist(h, X_i)` with ties to the lowest index, where `dist` is
//! [`sq_dist`] (differences and sum in f64 over the original coordinates). The faster stages
//! only skip rows that provably cannot win, so every [`Strategy`] returns the brute-force answer.
//!
//! **PCA lower bound.** At prepare time the rows are centred on their mean μ and a
//! k-dimensional orthonormal basis U (k ≤ 32) of their dominant subspace is found by randomised
//! subspace iteration on a row sample. Every row stores p_i = Uᵀ(x_i − μ) and the norm ρ_i of
//! its residual (I − UUᵀ)(x_i − μ). Because U is orthonormal,
//!
//! ```text
//! ‖h − x_i‖² = ‖p_h − p_i‖² + ‖r_h − r_i‖² ≥ ‖p_h − p_i‖² + (ρ_h − ρ_i)² =: L_i .
//! ```
//!
//! The same holds for the first k₁ = 8 components alone with the residual ρ'_i beyond them
//! (a weaker bound L'_i ≤ L_i). At apply time L'_i is computed for every row (8 + 1 f32 values
//! per row, column-major, instead of n × k), the row with the smallest L'_i gives an initial
//! best distance D, and rows are scanned in increasing index; a row's full bound L_i is
//! computed only when `L'_i ≤ thr`, and its exact distance only when also `L_i ≤ thr`, with
//! `thr = D·(1 + 1e-4) + slack`, where `slack` bounds the rounding error of the bounds (f32
//! storage and arithmetic, f64 projections and the cancellation in ρ² = ‖x − μ‖² − ‖p‖²)
//! relative to the scale (‖h − μ‖ + max‖x_i − μ‖)². The true winner always passes both tests.
//! When the coarse bound keeps more than n/8 rows, L_i is computed for every row instead.
//!
//! **GEMV filter.** When the bound cannot prune (isotropic data), one f32 GEMV gives
//! `‖x_i‖² − 2x_i·h + ‖h‖²` for all rows with a rigorous error bound γ_d(‖x_i‖² + ‖h‖²);
//! exact distances are computed only for rows whose lower bound is below the smallest upper
//! bound.
//!
//! **Integer prefilter** ([`quant`]). An i8 copy of the rows with per-row scales and proven
//! per-row error bounds; one integer GEMV (a quarter of the bytes of the f32 rows) brackets
//! every distance, and only rows the bracket cannot exclude get the exact f64 distance. It is
//! valid at every f32 scale (the bounds are evaluated in f64), so it replaces the GEMV filter in
//! [`Strategy::Auto`].
//!
//! Data whose scale risks f32 overflow or underflow falls back to brute force in the f32
//! stages (PCA bound, GEMV/GEMM filter).

use std::sync::Arc;

mod quant;

use faer::{Accum, MatMut, MatRef, Par};

/// Rows below which pruning is not worth it.
const MIN_ROWS: usize = 64;
/// Hidden sizes below which pruning is not worth it.
const MIN_DIM: usize = 48;
/// Subspace dimension (a multiple of [`LANES`]).
const MAX_K: usize = 32;
/// SIMD-friendly lane count for the f32 bound loop.
const LANES: usize = 8;

/// Rows sampled to learn the subspace.
const SAMPLE_ROWS: usize = 1024;
/// Subspace iterations.
const ITERATIONS: usize = 2;
/// Rows projected per GEMM block at prepare time.
const PROJECT_BLOCK: usize = 512;

/// Queries per blocked GEMM of [`NnIndex::search_many`]: the source rows are streamed from
/// memory once per block instead of once per query.
pub const QUERY_BLOCK: usize = 128;

/// Queries per blocked coarse integer pass of [`NnIndex::search_many`] (each row's codes are
/// read once for them; the codes of this many queries stay in L1).
pub const QUANT_BLOCK: usize = 16;

/// Exact squared Euclidean distance used for every nearest-neighbour decision.
#[inline]
pub fn sq_dist(a: &[f32], b: &[f32]) -> f64 {
    sq_dist_inline(a, b)
}

/// [`sq_dist`], always inlined (so that it compiles at the caller's dispatched SIMD level; the
/// lanes are the same, so are the bits).
#[inline(always)]
fn sq_dist_inline(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for q in 0..8 {
            let t = f64::from(x[q]) - f64::from(y[q]);
            acc[q] += t * t;
        }
    }
    let mut tail = 0.0f64;
    for (x, y) in ra.iter().zip(rb) {
        let t = f64::from(*x) - f64::from(*y);
        tail += t * t;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Brute-force nearest neighbour (ties to the lowest index); `None` when there are no rows.
pub fn brute_force(rows: &[f32], d: usize, h: &[f32]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    if d == 0 {
        return None;
    }
    for (i, x) in rows.chunks_exact(d).enumerate() {
        let dist = sq_dist(h, x);
        if best.is_none_or(|(_, b)| dist < b) {
            best = Some((i, dist));
        }
    }
    best.map(|(i, _)| i)
}

/// Statistics of the last search (for benchmarks and tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SearchStats {
    /// Exact distances evaluated.
    pub exact_evaluations: usize,
    /// Which stage decided the result.
    pub strategy: Strategy,
}

/// How [`NnIndex::search`] finds the nearest row. Every strategy returns the same (exact)
/// result; they differ only in speed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum Strategy {
    /// PCA lower bound first; if it cannot prune enough, the integer prefilter (one query at a
    /// time, also in [`NnIndex::search_many`]).
    #[default]
    Auto,
    /// The previous default (kept for comparison): the single-level PCA bound (all kp
    /// components for every row), then the f32 GEMV filter (one query) or the blocked f32 GEMM
    /// filter ([`NnIndex::search_many`]).
    AutoF32,
    /// The integer prefilter alone (i8 rows × i16 query, proven error bounds, exact re-ranking).
    QuantFilter,
    /// One f32 GEMV `‖x‖² − 2x·h + ‖h‖²` over all rows with a rigorous rounding-error band,
    /// then exact distances for the rows inside the band.
    GemvFilter,
    /// Exact f64 distance to every row.
    BruteForce,
}

/// A prepared nearest-neighbour index over the source rows of one step. Immutable after
/// [`NnIndex::new`] (apart from the strategy), so one index serves any number of threads, each
/// with its own [`NnScratch`].
#[derive(Debug, Clone)]
pub struct NnIndex {
    n: usize,
    d: usize,
    /// Shared with the artifact's `source` matrix.
    rows: Arc<[f32]>,
    /// ‖x_i‖² (f64 of the f32 rows).
    row_norms: Vec<f64>,
    max_row_norm: f64,
    // Boxed: keeps the index (and the runtime's per-step enum) small.
    pruner: Option<Box<Pruner>>,
    quant: Option<Box<quant::Quant>>,
    strategy: Strategy,
}

/// Per-caller working memory of [`NnIndex::search`]. Sized by [`NnIndex::scratch`] (or grown to
/// fit on first use), so searches allocate nothing.
#[derive(Debug, Clone, Default)]
pub struct NnScratch {
    /// n GEMV results.
    dots: Vec<f32>,
    /// d: h − μ.
    centred: Vec<f64>,
    /// kp: Uᵀ(h − μ), in f64 and f32.
    ph: Vec<f64>,
    ph32: Vec<f32>,
    /// n lower bounds L_i.
    bounds: Vec<f32>,
    /// [`QUERY_BLOCK`] × n GEMM results of [`NnIndex::search_many`] (column j: query j).
    block_dots: Vec<f32>,
    /// [`QUERY_BLOCK`] × d gathered queries (row-major) that the GEMM filter must decide.
    block_q: Vec<f32>,
    /// Which query of the current chunk each gathered row is.
    block_ids: Vec<usize>,
    /// [`QUANT_BLOCK`] coarse (i8) query codes of the integer prefilter (chunks each).
    hc: Vec<quant::CoarseChunk>,
    /// The coarse codes interleaved in blocks of [`quant::BLOCK`] queries.
    hb: Vec<[quant::CoarseChunk; quant::BLOCK]>,
    /// [`QUANT_BLOCK`] fine (i16) query codes (chunks each).
    hf: Vec<quant::FineChunk>,
    /// The codings of the [`QUANT_BLOCK`] queries.
    coded: Vec<quant::Coded>,
    /// Which query each coded slot is.
    coded_ids: Vec<usize>,
    /// [`QUANT_BLOCK`] × n coarse integer dot products (query-major).
    idots: Vec<i32>,
    /// n coarse lower bounds of the integer prefilter.
    qlower: Vec<f64>,
    /// The rows the coarse bracket keeps, with their fine lower bounds.
    cand: Vec<(usize, f64)>,
    last: SearchStats,
}

impl NnScratch {
    /// Statistics of the last search that used this scratch.
    pub fn last_stats(&self) -> SearchStats {
        self.last
    }

    /// Grows the buffers to hold a search over n rows of dimension d with a kp-dimensional
    /// subspace (no-op, and no allocation, once they are large enough).
    pub fn fit(&mut self, n: usize, d: usize, kp: usize) {
        fn grow<T: Copy + Default>(v: &mut Vec<T>, len: usize) {
            if v.len() < len {
                v.resize(len, T::default());
            }
        }
        grow(&mut self.dots, n);
        grow(&mut self.bounds, n);
        grow(&mut self.centred, d);
        grow(&mut self.ph, kp);
        grow(&mut self.ph32, kp);
        grow(&mut self.block_dots, QUERY_BLOCK * n);
        grow(&mut self.block_q, QUERY_BLOCK * d);
        grow(&mut self.block_ids, QUERY_BLOCK);
        grow(&mut self.hc, QUANT_BLOCK * quant::chunks(d));
        grow(&mut self.hf, QUANT_BLOCK * quant::chunks(d));
        grow(&mut self.hb, QUANT_BLOCK / quant::BLOCK * quant::chunks(d));
        grow(&mut self.coded, QUANT_BLOCK);
        grow(&mut self.coded_ids, QUANT_BLOCK);
        grow(&mut self.idots, QUANT_BLOCK * n);
        grow(&mut self.cand, n);
        grow(&mut self.qlower, n);
    }
}

/// Working memory of one decision of the integer prefilter (parts of [`NnScratch`]).
struct QuantWork<'a> {
    /// n coarse lower bounds.
    lower: &'a mut [f64],
    /// The rows the coarse bracket keeps, with their fine lower bounds.
    cand: &'a mut [(usize, f64)],
}

#[derive(Debug, Clone)]
struct Pruner {
    /// Padded subspace dimension (multiple of LANES; padding columns are zero).
    kp: usize,
    mean: Vec<f64>,
    /// d × kp, row-major: basis[l·kp + j] = U_lj.
    basis: Vec<f64>,
    /// The first [`COARSE_K`] projections, column-major (coarse[j·n + i] = (p_i)_j): the
    /// coarse bound is COARSE_K contiguous passes over n.
    coarse: Vec<f32>,
    /// n residual norms beyond the coarse components, ‖(x_i − μ) − U₈U₈ᵀ(x_i − μ)‖ (f32).
    coarse_resid: Vec<f32>,
    /// n × kp, row-major projections p_i (f32): the full bound of one row is contiguous.
    proj: Vec<f32>,
    /// n residual norms ρ_i (f32).
    resid: Vec<f32>,
    /// max_i ‖x_i − μ‖.
    r_max: f64,
    /// Relative slack coefficient (see module docs).
    slack_coef: f64,
}

/// When more than n / PRUNE_FRACTION rows pass the PCA bound, the GEMV filter is used instead.
const PRUNE_FRACTION: usize = 32;
/// Components of the coarse PCA bound (read for every row; the full kp-component bound is
/// evaluated only for the rows the coarse bound keeps).
const COARSE_K: usize = 8;
/// When more than n / COARSE_FRACTION rows pass the coarse bound, the full bound is evaluated
/// for every row instead.
const COARSE_FRACTION: usize = 8;
/// When more than n − n / COARSE_GIVE_UP rows pass the coarse bound, the PCA bound gives up
/// without the full bound (the integer prefilter decides).
const COARSE_GIVE_UP: usize = 4;

impl NnIndex {
    /// Prepares the index; `rows` is n × d row-major (shared, not copied).
    pub fn new(rows: impl Into<Arc<[f32]>>, d: usize) -> NnIndex {
        let rows: Arc<[f32]> = rows.into();
        let n = rows.len().checked_div(d).unwrap_or(0);
        let pruner = if n >= MIN_ROWS && d >= MIN_DIM {
            Pruner::build(&rows, n, d).map(Box::new)
        } else {
            None
        };
        let row_norms: Vec<f64> = rows
            .chunks_exact(d.max(1))
            .map(|x| x.iter().map(|&v| f64::from(v) * f64::from(v)).sum())
            .collect();
        let max_row_norm = row_norms.iter().copied().fold(0.0, f64::max);
        // The integer prefilter, natively (AVX2 through pulp) and in wasm32, where the pass over
        // every row is the fine one (`i32x4.dot_i16x8_s`, `quant::FINE_PASS`; the portable
        // coarse kernel measured slower than the f32 filters there, docs/apply-performance.md).
        let quant = if n > PRUNE_FRACTION {
            quant::Quant::build(&rows, n, d).map(Box::new)
        } else {
            None
        };
        NnIndex {
            n,
            d,
            rows,
            row_norms,
            max_row_norm,
            pruner,
            quant,
            strategy: Strategy::Auto,
        }
    }

    /// A scratch sized for this index.
    pub fn scratch(&self) -> NnScratch {
        let mut s = NnScratch::default();
        s.fit(self.n, self.d, self.subspace_dim());
        s
    }

    /// The padded subspace dimension kp of the pruning structure (0 without one).
    pub fn subspace_dim(&self) -> usize {
        self.pruner.as_ref().map_or(0, |p| p.kp)
    }

    /// The hidden size d.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Chooses the search strategy (benchmarks and tests; the result never changes).
    pub fn set_strategy(&mut self, strategy: Strategy) {
        self.strategy = strategy;
    }

    /// Whether a PCA pruning structure was built.
    pub fn has_pruning(&self) -> bool {
        self.pruner.is_some()
    }

    /// The nearest row to `h` (length d), ties to the lowest index; the statistics go to
    /// `scratch`. Allocates nothing once `scratch` fits this index.
    pub fn search(&self, h: &[f32], scratch: &mut NnScratch) -> Option<usize> {
        if h.len() != self.d || self.n == 0 {
            return None;
        }
        scratch.fit(self.n, self.d, self.subspace_dim());
        let auto = matches!(self.strategy, Strategy::Auto | Strategy::AutoF32);
        if auto && self.n <= PRUNE_FRACTION {
            return self.brute(h, scratch);
        }
        if auto {
            if let Some(p) = self.pruner.as_ref() {
                if let Some((i, evals)) = p.search(
                    &self.rows,
                    self.d,
                    h,
                    self.n / PRUNE_FRACTION,
                    self.strategy == Strategy::Auto,
                    scratch,
                ) {
                    scratch.last = SearchStats {
                        exact_evaluations: evals,
                        strategy: Strategy::Auto,
                    };
                    return Some(i);
                }
            }
        }
        if matches!(self.strategy, Strategy::Auto | Strategy::QuantFilter) {
            if let Some(i) = self.quant_search(h, scratch) {
                return Some(i);
            }
        }
        let f32_filter = match self.strategy {
            Strategy::AutoF32 | Strategy::GemvFilter => true,
            Strategy::Auto => self.quant.is_none(),
            _ => false,
        };
        if f32_filter {
            if let Some((i, evals)) = self.gemv_filter(h, &mut scratch.dots) {
                scratch.last = SearchStats {
                    exact_evaluations: evals,
                    strategy: Strategy::GemvFilter,
                };
                return Some(i);
            }
        }
        self.brute(h, scratch)
    }

    fn brute(&self, h: &[f32], scratch: &mut NnScratch) -> Option<usize> {
        self.settle(None, Strategy::BruteForce, h, &mut scratch.last)
    }

    /// The answer `found` (index, exact evaluations) of `strategy`, recorded in `last`; brute
    /// force (recorded as such) where the strategy could not decide.
    fn settle(
        &self,
        found: Option<(usize, usize)>,
        strategy: Strategy,
        h: &[f32],
        last: &mut SearchStats,
    ) -> Option<usize> {
        match found {
            Some((i, evals)) => {
                *last = SearchStats {
                    exact_evaluations: evals,
                    strategy,
                };
                Some(i)
            }
            None => {
                *last = SearchStats {
                    exact_evaluations: self.n,
                    strategy: Strategy::BruteForce,
                };
                brute_force(&self.rows, self.d, h)
            }
        }
    }

    /// The integer prefilter with its statistics; `None` without a prefilter (tiny n or d).
    fn quant_search(&self, h: &[f32], scratch: &mut NnScratch) -> Option<usize> {
        let (i, evals) = self.quant_filter(h, scratch)?;
        scratch.last = SearchStats {
            exact_evaluations: evals,
            strategy: Strategy::QuantFilter,
        };
        Some(i)
    }

    /// The integer prefilter for one query: its codes, the coarse dots over every row, then
    /// [`NnIndex::quant_finish`]. Returns (index, exact evaluations).
    fn quant_filter(&self, h: &[f32], scratch: &mut NnScratch) -> Option<(usize, usize)> {
        let q = self.quant.as_ref()?;
        let c = q.chunks();
        let hc = scratch.hc.get_mut(..c)?;
        let hf = scratch.hf.get_mut(..c)?;
        let code = q.code_query(h, hc, hf)?;
        let idots = scratch.idots.get_mut(..self.n)?;
        q.pass_dots(hc, hf, 1, &mut scratch.hb, idots);
        self.quant_finish(
            q,
            h,
            &code,
            hf,
            idots,
            QuantWork {
                lower: &mut scratch.qlower,
                cand: &mut scratch.cand,
            },
        )
    }

    /// The exact decision from the coarse dots of one query (see [`quant`]): the coarse bracket
    /// of every row, the fine bracket for the rows it cannot exclude, the exact distance for
    /// the rows the fine bracket cannot exclude. Returns (index, exact evaluations).
    fn quant_finish(
        &self,
        q: &quant::Quant,
        h: &[f32],
        code: &quant::Coded,
        hf: &[quant::FineChunk],
        idots: &[i32],
        work: QuantWork<'_>,
    ) -> Option<(usize, usize)> {
        // Under pulp's runtime-detected SIMD level (the exact distances vectorise; lane-wise,
        // so the bits do not depend on it).
        let mut work = Some(work);
        simd(
            #[inline(always)]
            || {
                work.take()
                    .and_then(|work| self.quant_finish_impl(q, h, code, hf, idots, work))
            },
        )
    }

    #[inline(always)]
    fn quant_finish_impl(
        &self,
        q: &quant::Quant,
        h: &[f32],
        code: &quant::Coded,
        hf: &[quant::FineChunk],
        idots: &[i32],
        work: QuantWork<'_>,
    ) -> Option<(usize, usize)> {
        let QuantWork { lower, cand } = work;
        // Every f64 rounding (norms, scales, products, the combination, and the exact distance
        // sq_dist itself) is below γ(‖x‖² + ‖h‖²).
        let gamma = 8.0 * (self.d as f64 + 16.0) * f64::EPSILON;
        let tiny = 1e-300;
        let h2 = code.fine.sq_norm;
        let bracket = |i: usize, dot: i64, rn: f64, qc: &quant::QueryCode| {
            let (s, ex, an) = q.row(i);
            let approx = rn + h2 - 2.0 * (s * qc.scale) * (dot as f64);
            let err = 2.0 * (an * qc.err + ex * qc.norm) + gamma * (rn + h2) + tiny;
            (approx, err)
        };
        // The coarse bracket of every row (AVX f64 lanes where available): lower bounds into
        // `lower`, the smallest upper bound into `upper` (the same terms as `bracket`,
        // associated for the lanes; the margin γ covers either order).
        let (qc, bias) = if q.fine_pass() {
            (&code.fine, 0.0)
        } else {
            (&code.coarse, code.bias as f64)
        };
        let coefs = quant::BracketCoefs {
            h2,
            ks: 2.0 * qc.scale,
            ka: 2.0 * qc.err,
            ke: 2.0 * qc.norm,
            bias,
            gamma,
            c0: gamma * h2 + tiny,
        };
        let n = self.n;
        let (Some(lower), Some(idots), Some(rn)) =
            (lower.get_mut(..n), idots.get(..n), self.row_norms.get(..n))
        else {
            return None;
        };
        let upper = q.coarse_bracket(idots, rn, &coefs, lower);
        // The rows the coarse bracket keeps, with their fine brackets (in increasing index).
        // The rows the coarse bracket keeps (blocks of 8 rows none of which passes are skipped
        // with one vectorised test).
        const SKIP: usize = 8;
        let mut kept = 0usize;
        for (b, lo) in lower.chunks(SKIP).enumerate() {
            if !lo.iter().fold(false, |any, &lw| any | (lw <= upper)) {
                continue;
            }
            for (t, &lw) in lo.iter().enumerate() {
                if lw <= upper {
                    if let Some(slot) = cand.get_mut(kept) {
                        *slot = (b * SKIP + t, lw);
                        kept += 1;
                    }
                }
            }
        }
        let cand = cand.get_mut(..kept)?;
        // Their fine brackets; the fine codes of the candidate FETCH_AHEAD places on are
        // requested from the cache meanwhile (they are scattered over the codes: each one was
        // a cache miss).
        const FETCH_AHEAD: usize = 4;
        let mut upper_fine = upper;
        for k in 0..cand.len() {
            if let Some(&(j, _)) = cand.get(k + FETCH_AHEAD) {
                q.prefetch_fine(j);
            }
            let Some((i, lw)) = cand.get_mut(k) else {
                continue;
            };
            let r = rn.get(*i).copied().unwrap_or(f64::INFINITY);
            let (approx, err) = bracket(*i, q.fine_dot(*i, hf), r, &code.fine);
            upper_fine = upper_fine.min(approx + err);
            *lw = approx - err;
        }
        // The source rows that still need their exact distance, requested all at once.
        let d = self.d;
        for &(i, lw) in cand.iter() {
            if lw <= upper_fine {
                if let Some(x) = self.rows.get(i * d..(i + 1) * d) {
                    quant::prefetch(x);
                }
            }
        }
        self.rerank(h, upper_fine, cand.iter().copied())
    }

    /// Decides the `m` queries coded in `scratch` (slots 0..m, see [`NnIndex::search_many`]):
    /// one coarse integer pass over the codes for all of them, then each query's brackets and
    /// exact re-ranking.
    fn quant_block(
        &self,
        queries: &[f32],
        stride: usize,
        select: &[usize],
        m: usize,
        out: &mut [Option<usize>],
        scratch: &mut NnScratch,
    ) {
        let Some(q) = self.quant.as_ref() else { return };
        let (n, d, c) = (self.n, self.d, q.chunks());
        let (Some(hc), Some(hf), Some(idots)) = (
            scratch.hc.get(..m * c),
            scratch.hf.get(..m * c),
            scratch.idots.get_mut(..m * n),
        ) else {
            return;
        };
        q.pass_dots(hc, hf, m, &mut scratch.hb, idots);
        for g in 0..m {
            let (Some(&j), Some(code), Some(hf), Some(dots)) = (
                scratch.coded_ids.get(g),
                scratch.coded.get(g),
                scratch.hf.get(g * c..(g + 1) * c),
                scratch.idots.get(g * n..(g + 1) * n),
            ) else {
                continue;
            };
            let qi = select.get(j).copied().unwrap_or(j);
            let Some(h) = queries.get(qi * stride..qi * stride + d) else {
                continue;
            };
            let decided = self.quant_finish(
                q,
                h,
                code,
                hf,
                dots,
                QuantWork {
                    lower: &mut scratch.qlower,
                    cand: &mut scratch.cand,
                },
            );
            let found = self.settle(decided, Strategy::QuantFilter, h, &mut scratch.last);
            if let Some(o) = out.get_mut(j) {
                *o = found;
            }
        }
    }

    /// The exact winner among the candidate rows `(i, lower bound)` (in increasing index) whose
    /// lower bound is not above `upper` (the smallest upper bound of any row, so the true
    /// nearest row is among them): exact f64 distances for those rows only, ties to the lowest
    /// index. Returns (index, exact evaluations).
    #[inline(always)]
    fn rerank(
        &self,
        h: &[f32],
        upper: f64,
        cands: impl Iterator<Item = (usize, f64)>,
    ) -> Option<(usize, usize)> {
        let d = self.d.max(1);
        let mut best: Option<(usize, f64)> = None;
        let mut evals = 0usize;
        for (i, lower) in cands {
            if lower > upper {
                continue;
            }
            let Some(x) = self.rows.get(i * d..(i + 1) * d) else {
                continue;
            };
            evals += 1;
            let dist = sq_dist_inline(h, x);
            if best.is_none_or(|(_, b)| dist < b) {
                best = Some((i, dist));
            }
        }
        best.map(|(i, _)| (i, evals))
    }

    /// f32 GEMV `X·h`, then exact distances only for rows whose approximate distance is within
    /// its rounding-error bound of the smallest upper bound. `None` when the scale risks f32
    /// overflow (the caller then uses brute force).
    fn gemv_filter(&self, h: &[f32], dots: &mut [f32]) -> Option<(usize, usize)> {
        let (n, d) = (self.n, self.d);
        let dots = dots.get_mut(..n)?;
        let h2 = self.gemm_safe(h)?;
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(&mut *dots, n, 1),
            Accum::Replace,
            MatRef::from_row_major_slice(&self.rows, n, d),
            MatRef::from_column_major_slice(h, d, 1),
            1.0f32,
            Par::Seq,
        );
        self.filter_dots(h, h2, dots)
    }

    /// ‖h‖² when the f32 dot products `x_i·h` cannot overflow; `None` otherwise (and for NaN).
    fn gemm_safe(&self, h: &[f32]) -> Option<f64> {
        let h2: f64 = h.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        let scale = self.max_row_norm.sqrt() + h2.sqrt();
        if scale * scale < 1e34 { Some(h2) } else { None }
    }

    /// The exact decision from f32 dot products `dots[i] ≈ x_i·h` (GEMV or GEMM, any summation
    /// order or blocking): |x·h − fl(x·h)| ≤ γ_d Σ|x_l h_l| ≤ γ_d (‖x‖² + ‖h‖²)/2, plus the f64
    /// combination and the f64 rounding of the exact distance itself. Every row whose lower
    /// bound is not above the smallest upper bound gets its exact distance; the true winner is
    /// one of them.
    fn filter_dots(&self, h: &[f32], h2: f64, dots: &[f32]) -> Option<(usize, usize)> {
        let d = self.d;
        let gamma = (d as f64 + 4.0) * f64::from(f32::EPSILON) * 0.5 * 1.1 + 1e-12;
        let tiny = (d as f64 + 4.0) * 1e-44;
        let mut upper = f64::INFINITY;
        for (&dot, &rn) in dots.iter().zip(&self.row_norms) {
            let approx = rn + h2 - 2.0 * f64::from(dot);
            let err = gamma * (rn + h2) + tiny;
            upper = upper.min(approx + err);
        }
        let lower = dots.iter().zip(&self.row_norms).map(|(&dot, &rn)| {
            let approx = rn + h2 - 2.0 * f64::from(dot);
            approx - (gamma * (rn + h2) + tiny)
        });
        self.rerank(h, upper, lower.enumerate())
    }

    /// [`NnIndex::search`] for `m` queries at once: `queries` holds m rows of length d at
    /// stride `stride` (≥ d; e.g. the tokens of a hidden block), `select[j]` is the row of the
    /// j-th search (an empty `select` means rows 0..out.len()), and `out[j]` receives its result.
    /// Each result equals [`NnIndex::search`]'s (exact, ties to the lowest index).
    ///
    /// Queries the PCA bound decides (strategy `Auto`) are answered one by one as before; the
    /// rest are gathered in blocks of [`QUERY_BLOCK`] and filtered with one f32 GEMM
    /// `X·[h_1 … h_b]` per block (the same rigorous error band as the GEMV filter, which does
    /// not depend on the summation order), so the n × d source rows are read once per block
    /// instead of once per query. `scratch.last_stats()` afterwards describes the last query.
    /// Allocates nothing once `scratch` fits this index.
    pub fn search_many(
        &self,
        queries: &[f32],
        stride: usize,
        select: &[usize],
        out: &mut [Option<usize>],
        scratch: &mut NnScratch,
    ) {
        let (n, d) = (self.n, self.d);
        out.iter_mut().for_each(|o| *o = None);
        if n == 0 || stride < d {
            return;
        }
        scratch.fit(n, d, self.subspace_dim());
        let query = |q: usize| queries.get(q * stride..q * stride + d);
        let auto = matches!(self.strategy, Strategy::Auto | Strategy::AutoF32);
        let use_gemm = self.strategy != Strategy::BruteForce && !(auto && n <= PRUNE_FRACTION);
        let use_quant =
            matches!(self.strategy, Strategy::Auto | Strategy::QuantFilter) && self.quant.is_some();
        let mut start = 0usize;
        let mut misses = 0usize;
        let mut coded = 0usize;
        while start < out.len() {
            let end = (start + QUERY_BLOCK).min(out.len());
            // Pass 1: per-query PCA bound (Auto) or brute force; collect the rest for the GEMM.
            let mut gathered = 0usize;
            for j in start..end {
                let q = select.get(j).copied().unwrap_or(j);
                let Some(h) = query(q) else { continue };
                if use_gemm {
                    // After four PCA misses in a row the bound is probably useless for this
                    // batch (isotropic data): it is retried only every 16th query (speed only;
                    // every path is exact).
                    let try_pca = self.strategy == Strategy::AutoF32 || misses < 4 || j % 16 == 0;
                    if auto && try_pca {
                        if let Some(p) = self.pruner.as_ref() {
                            if let Some((i, evals)) = p.search(
                                &self.rows,
                                d,
                                h,
                                n / PRUNE_FRACTION,
                                self.strategy == Strategy::Auto,
                                scratch,
                            ) {
                                misses = 0;
                                scratch.last = SearchStats {
                                    exact_evaluations: evals,
                                    strategy: Strategy::Auto,
                                };
                                if let Some(o) = out.get_mut(j) {
                                    *o = Some(i);
                                }
                                continue;
                            }
                            misses += 1;
                        }
                    }
                    if let Some(q) = self.quant.as_ref().filter(|_| use_quant) {
                        // The integer prefilter, QUANT_BLOCK queries per pass over the codes:
                        // code this query now, decide the block when it is full.
                        let c = q.chunks();
                        let slot = (
                            scratch.hc.get_mut(coded * c..(coded + 1) * c),
                            scratch.hf.get_mut(coded * c..(coded + 1) * c),
                        );
                        if let (Some(hc), Some(hf)) = slot {
                            if let Some(code) = q.code_query(h, hc, hf) {
                                if let (Some(cs), Some(id)) = (
                                    scratch.coded.get_mut(coded),
                                    scratch.coded_ids.get_mut(coded),
                                ) {
                                    *cs = code;
                                    *id = j;
                                    coded += 1;
                                }
                                if coded == QUANT_BLOCK {
                                    self.quant_block(queries, stride, select, coded, out, scratch);
                                    coded = 0;
                                }
                                continue;
                            }
                        }
                    } else if self.gemm_safe(h).is_some() {
                        if let (Some(dst), Some(id)) = (
                            scratch.block_q.get_mut(gathered * d..(gathered + 1) * d),
                            scratch.block_ids.get_mut(gathered),
                        ) {
                            dst.copy_from_slice(h);
                            *id = j;
                            gathered += 1;
                            continue;
                        }
                    }
                }
                let found = self.brute(h, scratch);
                if let Some(o) = out.get_mut(j) {
                    *o = found;
                }
            }
            if coded > 0 {
                self.quant_block(queries, stride, select, coded, out, scratch);
                coded = 0;
            }
            // Pass 2: one GEMM for the gathered queries, then the exact band per query.
            if gathered > 0 {
                let (Some(dots), Some(qs)) = (
                    scratch.block_dots.get_mut(..gathered * n),
                    scratch.block_q.get(..gathered * d),
                ) else {
                    return;
                };
                faer::linalg::matmul::matmul(
                    MatMut::from_column_major_slice_mut(dots, n, gathered),
                    Accum::Replace,
                    MatRef::from_row_major_slice(&self.rows, n, d),
                    MatRef::from_column_major_slice(qs, d, gathered),
                    1.0f32,
                    Par::Seq,
                );
                for g in 0..gathered {
                    let (Some(h), Some(dots), Some(&j)) = (
                        scratch.block_q.get(g * d..(g + 1) * d),
                        scratch.block_dots.get(g * n..(g + 1) * n),
                        scratch.block_ids.get(g),
                    ) else {
                        continue;
                    };
                    let found = match self.gemm_safe(h) {
                        Some(h2) => self.filter_dots(h, h2, dots),
                        None => None,
                    };
                    let found = self.settle(found, Strategy::GemvFilter, h, &mut scratch.last);
                    if let Some(o) = out.get_mut(j) {
                        *o = found;
                    }
                }
            }
            start = end;
        }
    }

    /// Bytes of this index's own buffers (row norms, the PCA pruning structure and the integer
    /// prefilter), beyond the shared source rows.
    pub fn extra_bytes(&self) -> usize {
        let p = self.pruner.as_ref().map_or(0, |p| {
            8 * (p.mean.len() + p.basis.len())
                + 4 * (p.proj.len() + p.coarse.len() + p.coarse_resid.len() + p.resid.len())
        });
        let q = self.quant.as_ref().map_or(0, |q| q.bytes());
        8 * self.row_norms.len() + p + q
    }

    /// Whether the integer prefilter was built.
    pub fn has_quant(&self) -> bool {
        self.quant.is_some()
    }
}

/// splitmix64, for a deterministic random start of the subspace iteration.
fn splitmix(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    // uniform in [-1, 1)
    (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

/// Orthonormalises the columns of `z` (d × k, column-major) by modified Gram–Schmidt, twice;
/// returns the number of columns kept (dependent columns are dropped, survivors compacted).
fn orthonormalise(z: &mut [f64], d: usize, k: usize) -> usize {
    let mut kept = 0;
    for j in 0..k {
        let (done, rest) = z.split_at_mut(j * d);
        let Some(col) = rest.get_mut(..d) else { break };
        let original: f64 = col.iter().map(|v| v * v).sum::<f64>().sqrt();
        for _ in 0..2 {
            for q in 0..kept {
                let Some(prev) = done.get(q * d..(q + 1) * d) else {
                    break;
                };
                let dot: f64 = prev.iter().zip(col.iter()).map(|(a, b)| a * b).sum();
                col.iter_mut().zip(prev).for_each(|(c, p)| *c -= dot * p);
            }
        }
        let norm: f64 = col.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm > 1e-10 * original && norm.is_finite()) {
            continue;
        }
        col.iter_mut().for_each(|v| *v /= norm);
        if kept != j {
            let src: Vec<f64> = col.to_vec();
            if let Some(dst) = done.get_mut(kept * d..(kept + 1) * d) {
                dst.copy_from_slice(&src);
            }
        }
        kept += 1;
    }
    kept
}

impl Pruner {
    fn build(rows: &[f32], n: usize, d: usize) -> Option<Pruner> {
        // Mean.
        let mut mean = vec![0.0f64; d];
        for x in rows.chunks_exact(d) {
            mean.iter_mut()
                .zip(x)
                .for_each(|(m, &v)| *m += f64::from(v));
        }
        let inv_n = 1.0 / n as f64;
        mean.iter_mut().for_each(|m| *m *= inv_n);
        if !mean.iter().all(|m| m.is_finite()) {
            return None;
        }

        // Centred row sample, s × d row-major.
        let s = n.min(SAMPLE_ROWS);
        let mut sample = vec![0.0f64; s * d];
        for (t, dst) in sample.chunks_exact_mut(d).enumerate() {
            let i = (t as u64 * n as u64 / s as u64) as usize;
            let src = rows.get(i * d..(i + 1) * d)?;
            dst.iter_mut()
                .zip(src.iter().zip(&mean))
                .for_each(|(o, (&x, &m))| *o = f64::from(x) - m);
        }
        let k = MAX_K.min(d).min(s);
        let mut z = vec![0.0f64; d * k]; // column-major d × k
        let mut state = 0x005E_ED0F_57EE_u64 ^ ((n as u64) << 32) ^ d as u64;
        z.iter_mut().for_each(|v| *v = splitmix(&mut state));
        let mut y = vec![0.0f64; s * k]; // column-major s × k
        let mut k_eff = orthonormalise(&mut z, d, k);
        for _ in 0..ITERATIONS {
            if k_eff == 0 {
                break;
            }
            let a = MatRef::from_row_major_slice(&sample, s, d);
            faer::linalg::matmul::matmul(
                MatMut::from_column_major_slice_mut(&mut y[..s * k_eff], s, k_eff),
                Accum::Replace,
                a,
                MatRef::from_column_major_slice(&z[..d * k_eff], d, k_eff),
                1.0,
                Par::Seq,
            );
            faer::linalg::matmul::matmul(
                MatMut::from_column_major_slice_mut(&mut z[..d * k_eff], d, k_eff),
                Accum::Replace,
                a.transpose(),
                MatRef::from_column_major_slice(&y[..s * k_eff], s, k_eff),
                1.0,
                Par::Seq,
            );
            // Normalise columns first so tiny singular values do not look dependent.
            for col in z.chunks_exact_mut(d).take(k_eff) {
                let norm: f64 = col.iter().map(|v| v * v).sum::<f64>().sqrt();
                if norm > 0.0 && norm.is_finite() {
                    col.iter_mut().for_each(|v| *v /= norm);
                }
            }
            k_eff = orthonormalise(&mut z, d, k_eff);
        }
        if k_eff == 0 {
            return None;
        }
        let kp = k_eff.div_ceil(LANES) * LANES;
        let mut basis = vec![0.0f64; d * kp];
        for (j, col) in z.chunks_exact(d).take(k_eff).enumerate() {
            for (l, &v) in col.iter().enumerate() {
                if let Some(b) = basis.get_mut(l * kp + j) {
                    *b = v;
                }
            }
        }

        // Project every row: P = (X − μ) U, in f64 blocks.
        let k1 = COARSE_K.min(kp);
        let mut proj = vec![0.0f32; n * kp];
        let mut coarse = vec![0.0f32; n * k1];
        let mut coarse_resid = vec![0.0f32; n];
        let mut resid = vec![0.0f32; n];
        let mut r_max = 0.0f64;
        let block = PROJECT_BLOCK.min(n);
        let mut xc = vec![0.0f64; block * d];
        let mut pb = vec![0.0f64; block * kp];
        let u = MatRef::from_row_major_slice(&basis, d, kp);
        let mut start = 0;
        while start < n {
            let b = block.min(n - start);
            let src = rows.get(start * d..(start + b) * d)?;
            for (dst, x) in xc.chunks_exact_mut(d).zip(src.chunks_exact(d)) {
                dst.iter_mut()
                    .zip(x.iter().zip(&mean))
                    .for_each(|(o, (&v, &m))| *o = f64::from(v) - m);
            }
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(&mut pb[..b * kp], b, kp),
                Accum::Replace,
                MatRef::from_row_major_slice(&xc[..b * d], b, d),
                u,
                1.0,
                Par::Seq,
            );
            for r in 0..b {
                let i = start + r;
                let (Some(xr), Some(pr)) =
                    (xc.get(r * d..(r + 1) * d), pb.get(r * kp..(r + 1) * kp))
                else {
                    return None;
                };
                let c2: f64 = xr.iter().map(|v| v * v).sum();
                let p2: f64 = pr.iter().map(|v| v * v).sum();
                let p2_coarse: f64 = pr.iter().take(k1).map(|v| v * v).sum();
                r_max = r_max.max(c2.sqrt());
                if let Some(rho) = resid.get_mut(i) {
                    *rho = (c2 - p2).max(0.0).sqrt() as f32;
                }
                if let Some(rho) = coarse_resid.get_mut(i) {
                    *rho = (c2 - p2_coarse).max(0.0).sqrt() as f32;
                }
                for (j, &v) in pr.iter().enumerate() {
                    if let Some(o) = proj.get_mut(i * kp + j) {
                        *o = v as f32;
                    }
                    if let Some(o) = coarse.get_mut(j * n + i).filter(|_| j < k1) {
                        *o = v as f32;
                    }
                }
            }
            start += b;
        }
        if !r_max.is_finite() {
            return None;
        }
        // Rounding-error budget of L_i relative to S² (see module docs): f32 storage and
        // arithmetic (≈ (k + 6)·2⁻²⁴ ≤ 2.3e-6 for k = 32, budgeted 2e-5) plus the f64
        // cancellation in ρ² (≈ 8·sqrt(4(d + k)·ε₆₄)).
        let eta = 4.0 * (d + kp + 16) as f64 * f64::EPSILON;
        let slack_coef = 2e-5 + 8.0 * eta.sqrt();
        Some(Pruner {
            kp,
            mean,
            basis,
            coarse,
            coarse_resid,
            proj,
            resid,
            r_max,
            slack_coef,
        })
    }

    /// Pruned search; `None` when the query's scale is unsafe for the f32 bounds or more than
    /// `max_evals` rows would need an exact distance (the caller then uses the GEMV filter).
    /// Returns (index, exact evaluations). The passes over n run under pulp's runtime-detected
    /// SIMD level (the build targets baseline x86-64 = SSE2); lane-wise loops, so the bits do
    /// not depend on it.
    fn search(
        &self,
        rows: &[f32],
        d: usize,
        h: &[f32],
        max_evals: usize,
        coarse_first: bool,
        scratch: &mut NnScratch,
    ) -> Option<(usize, usize)> {
        simd(
            #[inline(always)]
            || self.search_impl(rows, d, h, max_evals, coarse_first, &mut *scratch),
        )
    }

    #[inline(always)]
    fn search_impl(
        &self,
        rows: &[f32],
        d: usize,
        h: &[f32],
        max_evals: usize,
        coarse_first: bool,
        scratch: &mut NnScratch,
    ) -> Option<(usize, usize)> {
        let kp = self.kp;
        let n = self.resid.len();
        let centred = scratch.centred.get_mut(..d)?;
        let ph = scratch.ph.get_mut(..kp)?;
        let ph32 = scratch.ph32.get_mut(..kp)?;
        let bounds = scratch.bounds.get_mut(..n)?;
        // c = h − μ, ‖c‖², p_h = Uᵀc (f64).
        let mut c2 = 0.0f64;
        for ((c, &hv), &m) in centred.iter_mut().zip(h).zip(&self.mean) {
            *c = f64::from(hv) - m;
            c2 += *c * *c;
        }
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(ph, kp, 1),
            Accum::Replace,
            MatRef::from_row_major_slice(&self.basis, d, kp).transpose(),
            MatRef::from_column_major_slice(centred, d, 1),
            1.0f64,
            Par::Seq,
        );
        let p2: f64 = ph.iter().map(|v| v * v).sum();
        let rho_h = (c2 - p2).max(0.0).sqrt() as f32;
        let scale = c2.sqrt() + self.r_max;
        let scale2 = scale * scale;
        if !(scale2 < 1e34 && scale2 > 1e-28) {
            return None;
        }
        ph32.iter_mut()
            .zip(ph.iter())
            .for_each(|(o, &v)| *o = v as f32);
        let k1 = COARSE_K.min(kp);
        let p2_coarse: f64 = ph.iter().take(k1).map(|v| v * v).sum();
        let rho1_h = (c2 - p2_coarse).max(0.0).sqrt() as f32;

        // Coarse bound L'_i = ‖p_h − p_i‖² over the first k1 components + (ρ'_h − ρ'_i)²
        // (ρ' the residual beyond them): a lower bound on ‖h − x_i‖² for the same reason as
        // L_i, from k1 + 1 values per row (column-major: contiguous passes over n).
        bounds
            .iter_mut()
            .zip(&self.coarse_resid)
            .for_each(|(l, &rho)| {
                let dr = rho1_h - rho;
                *l = dr * dr;
            });
        for (col, &pj) in self.coarse.chunks_exact(n).zip(ph32.iter()).take(k1) {
            bounds.iter_mut().zip(col).for_each(|(l, &p)| {
                let t = pj - p;
                *l += t * t;
            });
        }
        let full = |i: usize| -> f32 {
            let Some(p) = self.proj.get(i * kp..(i + 1) * kp) else {
                return 0.0;
            };
            let mut acc = [0.0f32; LANES];
            for (pc, hc) in p.chunks_exact(LANES).zip(ph32.chunks_exact(LANES)) {
                for q in 0..LANES {
                    let t = hc[q] - pc[q];
                    acc[q] += t * t;
                }
            }
            let dr = rho_h - self.resid.get(i).copied().unwrap_or(0.0);
            acc.iter().sum::<f32>() + dr * dr
        };
        // The smallest bound (lane-wise, vectorisable), then its first index.
        let mut lane_min = [f32::INFINITY; LANES];
        let lanes = bounds.chunks_exact(LANES);
        let tail_min = lanes
            .remainder()
            .iter()
            .fold(f32::INFINITY, |m, &l| if l < m { l } else { m });
        for chunk in lanes {
            for (m, &l) in lane_min.iter_mut().zip(chunk) {
                *m = if l < *m { l } else { *m };
            }
        }
        let best_l = lane_min
            .iter()
            .fold(tail_min, |m, &l| if l < m { l } else { m });
        let mut best_i = bounds.iter().position(|&l| l == best_l).unwrap_or(0);
        let slack = self.slack_coef * scale2 + 1e-37;
        let mut best_d = sq_dist(h, rows.get(best_i * d..(best_i + 1) * d)?);
        let mut thr = (best_d * (1.0 + 1e-4) + slack) as f32;
        // Too many rows pass the coarse bound: the full bound for every row instead.
        let coarse_pass = bounds.iter().filter(|&&l| l <= thr).count();
        // Nearly every row passes the coarse bound (isotropic data): the full bound would not
        // prune enough either, so give up before its n × kp pass (speed only).
        if coarse_first && coarse_pass > n - n / COARSE_GIVE_UP {
            return None;
        }
        let refined = !coarse_first || coarse_pass > n / COARSE_FRACTION;
        if refined {
            for (i, l) in bounds.iter_mut().enumerate() {
                *l = full(i);
            }
            // Give up early (before any further exact distance) when the bound cannot prune.
            if bounds.iter().filter(|&&l| l <= thr).count() > max_evals {
                return None;
            }
        }
        let mut evals = 1usize;
        let mut checked = 0usize;
        for (i, (&l, x)) in bounds.iter().zip(rows.chunks_exact(d)).enumerate() {
            if l > thr || i == best_i {
                continue;
            }
            if !refined {
                if full(i) > thr {
                    continue;
                }
                checked += 1;
                if checked > max_evals {
                    return None;
                }
            }
            let dist = sq_dist(h, x);
            evals += 1;
            if dist < best_d || (dist == best_d && i < best_i) {
                best_d = dist;
                best_i = i;
                thr = (best_d * (1.0 + 1e-4) + slack) as f32;
            }
        }
        Some((best_i, evals))
    }
}

/// Runs `f` compiled for the best SIMD level of this CPU (pulp's run-time dispatch; the build
/// targets baseline x86-64 = SSE2); mark the closure `#[inline(always)]`.
///
/// Not `Arch::new().dispatch(f)` directly: pulp calls a closure through `FnOnce::call_once`, a
/// shim that LLVM does not inline into the target-feature function once the body is large, so
/// the search compiled for SSE2 anyway. Called through `FnMut`, the closure's own body is what
/// gets inlined there.
#[inline(always)]
fn simd<R>(f: impl FnMut() -> R) -> R {
    struct ByMut<F>(F);
    impl<R, F: FnMut() -> R> faer::traits::pulp::WithSimd for ByMut<F> {
        type Output = R;
        #[inline(always)]
        fn with_simd<S: faer::traits::pulp::Simd>(mut self, _simd: S) -> R {
            (self.0)()
        }
    }
    faer::traits::pulp::Arch::new().dispatch(ByMut(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(state: &mut u64) -> f32 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn brute_force_ties_to_lowest_index() {
        let rows = vec![1.0, 0.0, 3.0, 0.0, 1.0, 0.0];
        assert_eq!(brute_force(&rows, 2, &[2.0, 0.0]), Some(0));
        assert_eq!(brute_force(&rows, 2, &[2.9, 0.2]), Some(1));
        assert_eq!(brute_force(&[], 2, &[2.9, 0.2]), None);
    }

    #[test]
    fn pruned_equals_brute_force_small_random() {
        let mut s = 7u64;
        let (n, d) = (300, 64);
        let rows: Vec<f32> = (0..n * d).map(|_| lcg(&mut s)).collect();
        let idx = NnIndex::new(rows.clone(), d);
        let mut scratch = idx.scratch();
        assert!(idx.has_pruning());
        for _ in 0..50 {
            let h: Vec<f32> = (0..d).map(|_| lcg(&mut s)).collect();
            assert_eq!(idx.search(&h, &mut scratch), brute_force(&rows, d, &h));
        }
        // exact copies of rows, including duplicates
        let mut rows2 = rows.clone();
        let (a, b) = rows2.split_at_mut(10 * d);
        b[..d].copy_from_slice(&a[3 * d..4 * d]);
        let idx = NnIndex::new(rows2.clone(), d);
        let q = rows2[3 * d..4 * d].to_vec();
        assert_eq!(idx.search(&q, &mut NnScratch::default()), Some(3));
        assert_eq!(brute_force(&rows2, d, &q), Some(3));
    }

    /// The wasm32 variant of the integer prefilter (the pass over every row with the fine
    /// coding), run natively: the same answers as brute force, one query at a time and in
    /// blocks (full blocks and a remainder), with duplicate rows and queries on rows.
    #[test]
    fn fine_pass_equals_brute_force() {
        let mut s = 11u64;
        for (n, d) in [(300usize, 64usize), (200, 100), (90, 720)] {
            let mut rows: Vec<f32> = (0..n * d).map(|_| lcg(&mut s)).collect();
            let (a, b) = rows.split_at_mut(7 * d);
            b[..d].copy_from_slice(&a[2 * d..3 * d]);
            let mut idx = NnIndex::new(rows.clone(), d);
            idx.quant = quant::Quant::build_with(&rows, n, d, true).map(Box::new);
            assert!(idx.quant.as_ref().is_some_and(|q| q.fine_pass()));
            idx.set_strategy(Strategy::QuantFilter);
            let mut scratch = idx.scratch();
            let mut qs: Vec<f32> = (0..37 * d).map(|_| lcg(&mut s)).collect();
            qs[..d].copy_from_slice(&rows[2 * d..3 * d]);
            for (t, v) in qs[d..2 * d].iter_mut().enumerate() {
                *v = 0.5 * (rows[t] + rows[d + t]);
            }
            let want: Vec<Option<usize>> = qs
                .chunks_exact(d)
                .map(|h| brute_force(&rows, d, h))
                .collect();
            for (h, w) in qs.chunks_exact(d).zip(&want) {
                assert_eq!(idx.search(h, &mut scratch), *w);
                assert_eq!(scratch.last_stats().strategy, Strategy::QuantFilter);
            }
            let mut out = vec![None; want.len()];
            idx.search_many(&qs, d, &[], &mut out, &mut scratch);
            assert_eq!(out, want);
        }
    }

    #[test]
    fn orthonormalise_drops_dependent_columns() {
        let d = 4;
        let mut z = vec![1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let k = orthonormalise(&mut z, d, 3);
        assert_eq!(k, 2);
        let dot: f64 = z[..4].iter().zip(&z[4..8]).map(|(a, b)| a * b).sum();
        assert!(dot.abs() < 1e-12);
    }
}

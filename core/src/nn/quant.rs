//! Integer prefilter for the exact nearest-neighbour search (issue 12).
//!
//! Every source row x is stored twice, each copy with its own per-row scale and error bounds:
//!
//! * **coarse** row codes, |q_x| ≤ [`ROW_QMAX`] = 63 (s_x = max|x_l| / 63, q_x = round(x / s_x)),
//!   kept biased as u8 (q_x + [`BIAS`], in 1 ..= 127) so that the AVX2 kernel can use
//!   `vpmaddubsw` (u8 × i8 pairs);
//! * **fine** row codes, |q_x| ≤ 127 (s_x = max|x_l| / 127), signed.
//!
//! A query h is coded twice as well:
//!
//! * **coarse**, i8 codes with |q| ≤ [`COARSE_QMAX`] = 63 (s_c = max|h_l| / 63): a
//!   `vpmaddubsw` pair sum is at most 2·127·63 = 16 002, so two chunks' pair sums add in i16
//!   without saturating (32 004 < 2¹⁵) before one `vpmaddwd`; the row sum
//!   Σ (q_x + 64)·q_c ≤ 127·63·dp fits in i32 for the format's every d; the bias is removed
//!   exactly, q_x·q_c = Σ (q_x + 64)·q_c − 64·Σ q_c;
//! * **fine**, i16 codes with |q| ≤ Q (Q ≤ 16383, capped so that 127·Q·dp fits in i32), against
//!   the fine row codes.
//!
//! The integer dot products are exact, and with e_x = x − a, e_h = h − b (b = s_h q_h),
//!
//! ```text
//! x·h − a·b = a·e_h + e_x·h,   |x·h − a·b| ≤ ‖a‖‖e_h‖ + ‖e_x‖‖h‖   (Cauchy–Schwarz),
//! ```
//!
//! so `‖x‖² + ‖h‖² − 2 s_x s_h (q_x·q_h) ± 2(‖a‖‖e_h‖ + ‖e_x‖‖h‖)` brackets the squared distance
//! for either coding; a relative margin γ(‖x‖² + ‖h‖²) covers every f64 rounding (norms,
//! scales, the combination, and the rounding of the exact distance itself). The coarse bracket
//! is computed for every row (a quarter of the f32 bytes, 32 codes per `vpmaddubsw`; on wasm32
//! the fine coding takes its place, [`FINE_PASS`]); the rows
//! it cannot exclude get the fine bracket (i16 query), and the rows the fine bracket cannot
//! exclude get the exact f64 distance, ties to the lowest index. The bounds are evaluated in f64
//! from integer dot products, so no input scale overflows them: no fallback is needed.
//!
//! Memory: two copies of n × ⌈d/32⌉·32 bytes of codes plus three f64 per row and copy, about
//! half of the f32 rows.

/// Code padding (the SIMD kernels take 32 codes per step; padding codes are zero).
pub(super) const PAD: usize = 32;
/// Largest fine query code magnitude.
const MAX_QUERY_CODE: usize = 16383;
/// Queries per register block of the coarse kernel (each row chunk is loaded once for them).
pub(super) const BLOCK: usize = 4;
/// Largest coarse query code magnitude (`vpmaddubsw` pairs cannot saturate, see module docs).
pub(super) const COARSE_QMAX: i32 = 63;
/// Largest row code magnitude (7 bits: the sum of two `vpmaddubsw` pair sums fits in i16).
pub(super) const ROW_QMAX: i32 = 63;
/// The bias of the stored row codes (u8 = q_x + 64, in 1 ..= 127).
const BIAS: i32 = 64;

/// One 32-code chunk of a row (biased u8), of a coarse query (i8) or of a fine query (i16).
pub(super) type RowChunk = [u8; PAD];
/// One 32-code chunk of a coarse query.
pub(super) type CoarseChunk = [i8; PAD];
/// One 32-code chunk of a fine (8-bit, signed) row.
pub(super) type FineRowChunk = [i8; PAD];
/// One 32-code chunk of a fine query.
pub(super) type FineChunk = [i16; PAD];

/// The per-row bounds of one coding of the rows.
#[derive(Debug, Clone, Default)]
struct RowBounds {
    /// s_x per row.
    scale: Vec<f64>,
    /// Upper bound on ‖x − s_x q_x‖ per row.
    err: Vec<f64>,
    /// Upper bound on ‖s_x q_x‖ per row.
    anorm: Vec<f64>,
}

/// The integer copies of one step's source rows with per-row error bounds: 7-bit codes for the
/// coarse pass over every row, 8-bit codes for the fine bracket of the rows it keeps.
#[derive(Debug, Clone)]
pub(super) struct Quant {
    /// Chunks per row (padded dimension / [`PAD`]).
    chunks: usize,
    /// n × chunks coarse row codes, |q_x| ≤ [`ROW_QMAX`], biased (q_x + [`BIAS`]).
    codes: Vec<RowChunk>,
    /// Bounds of the coarse row coding.
    coarse: RowBounds,
    /// n × chunks fine row codes, |q_x| ≤ 127 (signed).
    fcodes: Vec<FineRowChunk>,
    /// Bounds of the fine row coding.
    fine: RowBounds,
    /// Fine query code magnitude Q.
    qmax: f64,
    /// Whether the pass over every row uses the fine coding ([`FINE_PASS`]).
    fine_pass: bool,
}

/// Whether the pass over every row uses the fine coding (8-bit rows × i16 query) instead of the
/// coarse one: wasm32, where simd128 has no u8 × i8 pair product (the coarse kernel's
/// `vpmaddubsw`) and `i32x4.dot_i16x8_s` on the sign-extended 8-bit rows is the densest exact
/// integer product; the fine bracket then leaves only the rows to re-rank.
/// With relaxed SIMD (`+relaxed-simd`, the second wasm module of `scripts/build-wasm.sh`) the
/// coarse pass runs as natively: `i32x4.relaxed_dot_i8x16_i7x16_add_s` takes the biased 7-bit
/// row codes (1 ..= 127, the operand that must be 7-bit) against the i8 query codes.
pub(super) const FINE_PASS: bool = cfg!(all(
    target_arch = "wasm32",
    not(target_feature = "relaxed-simd")
));

/// One coding of a query: scale, ‖e_h‖ bound, ‖h‖ (codes are in the caller's buffer).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct QueryCode {
    /// s_h.
    pub scale: f64,
    /// Upper bound on ‖h − s_h q_h‖.
    pub err: f64,
    /// Upper bound on ‖h‖.
    pub norm: f64,
    /// ‖h‖² in f64.
    pub sq_norm: f64,
}

/// Both codings of a query, plus 128·Σ q_c (to remove the row bias from the coarse dots).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Coded {
    pub coarse: QueryCode,
    pub fine: QueryCode,
    pub bias: i64,
}

/// Per-query constants of the coarse bracket of every row: with dot = Σ (q_x + bias)·q_c,
/// approx = (‖x‖² + ‖h‖²) − (2 s_h · s_x)(dot − bias) and
/// err = (2‖e_h‖ · ‖a‖ + 2‖h‖ · ‖e_x‖) + (γ‖x‖² + (γ‖h‖² + tiny)), the bracket is
/// approx ± err (see the module docs; γ covers every rounding of this order of operations).
#[derive(Debug, Clone, Copy)]
pub(super) struct BracketCoefs {
    /// ‖h‖².
    pub h2: f64,
    /// 2 s_h.
    pub ks: f64,
    /// 2 ‖e_h‖ bound.
    pub ka: f64,
    /// 2 ‖h‖ bound.
    pub ke: f64,
    /// The row-bias term [`Coded::bias`].
    pub bias: f64,
    /// γ.
    pub gamma: f64,
    /// γ‖h‖² + tiny.
    pub c0: f64,
}

/// The coarse bracket (lower, upper) of one row.
#[inline(always)]
fn bracket_one(k: &BracketCoefs, dot: i32, rn: f64, s: f64, a: f64, e: f64) -> (f64, f64) {
    let approx = (rn + k.h2) - (k.ks * s) * (f64::from(dot) - k.bias);
    let err = (k.ka * a + k.ke * e) + (k.gamma * rn + k.c0);
    (approx - err, approx + err)
}

/// `x.round()` (half away from zero), the same value on every target. wasm32 has no such
/// instruction (f64.nearest rounds half to even) and `round` was a libm call there, two per
/// coordinate of every query (13 % of the wasm isotropic batch); `trunc` is one instruction and
/// `x − trunc(x)` is exact.
#[inline(always)]
fn round(x: f64) -> f64 {
    #[cfg(target_arch = "wasm32")]
    {
        let t = x.trunc();
        if (x - t).abs() >= 0.5 {
            t + 1f64.copysign(x)
        } else {
            t
        }
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        x.round()
    }
}

/// Chunks of a padded row for dimension d.
pub(super) fn chunks(d: usize) -> usize {
    d.div_ceil(PAD)
}

/// Padded code length for dimension d.
pub(super) fn padded(d: usize) -> usize {
    chunks(d) * PAD
}

impl Quant {
    /// Codes `rows` (n × d); `None` when d is so large that i32 sums could overflow.
    pub(super) fn build(rows: &[f32], n: usize, d: usize) -> Option<Quant> {
        Quant::build_with(rows, n, d, FINE_PASS)
    }

    /// [`Quant::build`] with the choice of the pass over every row (tests run both natively).
    pub(super) fn build_with(rows: &[f32], n: usize, d: usize, fine_pass: bool) -> Option<Quant> {
        let dp = padded(d);
        if d == 0 {
            return None;
        }
        let (rmax, cmax) = (ROW_QMAX as usize, COARSE_QMAX as usize);
        // 127 · Q · dp ≤ 2³¹ − 1 (fine kernel: 8-bit rows × i16 query, pairs summed in i32).
        let qmax = MAX_QUERY_CODE.min((i32::MAX as usize) / (127 * dp));
        // (63 + 64) · 63 · dp ≤ 2³¹ − 1 (coarse kernel: biased u8 codes × i8).
        if qmax < 127 || (i32::MAX as usize) / ((rmax + BIAS as usize) * cmax) < dp {
            return None;
        }
        let c = chunks(d);
        let mut codes = vec![[BIAS as u8; PAD]; n * c];
        let mut fcodes = vec![[0i8; PAD]; n * c];
        let bounds = || RowBounds {
            scale: vec![0.0f64; n],
            err: vec![0.0f64; n],
            anorm: vec![0.0f64; n],
        };
        let (mut coarse, mut fine) = (bounds(), bounds());
        let u = f64::EPSILON;
        // Rounding of s·q, of the differences and of the sums, bounded generously.
        let grow = 1.0 + 4.0 * (d as f64 + 4.0) * u;
        let record = |b: &mut RowBounds, i: usize, s: f64, e2: f64, a2: f64| {
            let a = a2.sqrt() * grow;
            if let (Some(sv), Some(ev), Some(av)) =
                (b.scale.get_mut(i), b.err.get_mut(i), b.anorm.get_mut(i))
            {
                *sv = s;
                *ev = e2.sqrt() * grow + 2.0 * u * a;
                *av = a;
            }
        };
        let rows = rows
            .chunks_exact(d)
            .zip(codes.chunks_exact_mut(c).zip(fcodes.chunks_exact_mut(c)));
        for (i, (x, (row, frow))) in rows.enumerate() {
            let m = x.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
            if !m.is_finite() {
                return None;
            }
            let (rq, fq) = (f64::from(ROW_QMAX), 127.0);
            let (s, sf) = (m / rq, m / fq);
            let (mut e2, mut a2, mut fe2, mut fa2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            if s > 0.0 {
                let codes = row.iter_mut().flatten().zip(frow.iter_mut().flatten());
                for ((o, fo), &v) in codes.zip(x) {
                    let v = f64::from(v);
                    let q = (v / s).round().clamp(-rq, rq);
                    *o = (q as i32 + BIAS) as u8;
                    let (a, e) = (s * q, v - s * q);
                    e2 += e * e;
                    a2 += a * a;
                    let q = (v / sf).round().clamp(-fq, fq);
                    *fo = q as i8;
                    let (a, e) = (sf * q, v - sf * q);
                    fe2 += e * e;
                    fa2 += a * a;
                }
            }
            record(&mut coarse, i, s, e2, a2);
            record(&mut fine, i, sf, fe2, fa2);
        }
        Some(Quant {
            chunks: c,
            codes,
            coarse,
            fcodes,
            fine,
            qmax: qmax as f64,
            fine_pass,
        })
    }

    /// Chunks per row.
    pub(super) fn chunks(&self) -> usize {
        self.chunks
    }

    /// Bytes of the codes and per-row bounds.
    pub(super) fn bytes(&self) -> usize {
        let b = |r: &RowBounds| 8 * (r.scale.len() + r.err.len() + r.anorm.len());
        PAD * (self.codes.len() + self.fcodes.len()) + b(&self.coarse) + b(&self.fine)
    }

    /// Codes the query `h` coarsely into `hc` and finely into `hf` (each ≥ chunks long; the
    /// padding is zeroed). `None` for a non-finite query.
    pub(super) fn code_query(
        &self,
        h: &[f32],
        hc: &mut [CoarseChunk],
        hf: &mut [FineChunk],
    ) -> Option<Coded> {
        // At the dispatched SIMD level: the baseline (SSE2) has no rounding instruction, so
        // every `round` was a libm call (two per coordinate). Same operations, same bits.
        super::simd(
            #[inline(always)]
            || self.code_query_impl(h, &mut *hc, &mut *hf),
        )
    }

    #[inline(always)]
    fn code_query_impl(
        &self,
        h: &[f32],
        hc: &mut [CoarseChunk],
        hf: &mut [FineChunk],
    ) -> Option<Coded> {
        let hc = hc.get_mut(..self.chunks)?;
        let hf = hf.get_mut(..self.chunks)?;
        let m = h.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
        if !m.is_finite() {
            return None;
        }
        let cmax = f64::from(COARSE_QMAX);
        let (sc, sf) = (m / cmax, m / self.qmax);
        // Codes by multiplication with the reciprocal scales (two divisions per coordinate
        // were a tenth of the search): any integer code is valid, the bounds use the error
        // e = v − s·q of the code actually chosen. m comes from f32 values (≥ 1.4e-45, ≤ 3.4e38),
        // so both reciprocals are finite in f64.
        let (ic, ifine) = (cmax / m, self.qmax / m);
        let (mut ec2, mut ef2, mut h2, mut sum) = (0.0f64, 0.0f64, 0.0f64, 0i64);
        hc.iter_mut().flatten().for_each(|o| *o = 0);
        hf.iter_mut().flatten().for_each(|o| *o = 0);
        for ((oc, of), &v) in hc.iter_mut().flatten().zip(hf.iter_mut().flatten()).zip(h) {
            let v = f64::from(v);
            h2 += v * v;
            if m > 0.0 {
                let q = round(v * ic).clamp(-cmax, cmax);
                *oc = q as i8;
                sum += q as i64;
                let e = v - sc * q;
                ec2 += e * e;
                let q = round(v * ifine).clamp(-self.qmax, self.qmax);
                *of = q as i16;
                let e = v - sf * q;
                ef2 += e * e;
            } else {
                ec2 += v * v;
                ef2 += v * v;
            }
        }
        let u = f64::EPSILON;
        let grow = 1.0 + 4.0 * (h.len() as f64 + 4.0) * u;
        let norm = h2.sqrt() * grow;
        let code = |s: f64, e2: f64| QueryCode {
            scale: s,
            err: e2.sqrt() * grow + 2.0 * u * norm,
            norm,
            sq_norm: h2,
        };
        Some(Coded {
            coarse: code(sc, ec2),
            fine: code(sf, ef2),
            bias: i64::from(BIAS) * sum,
        })
    }

    /// Whether [`Quant::pass_dots`] gives fine dots (bracket them with the fine coding, no
    /// bias) rather than biased coarse dots.
    pub(super) fn fine_pass(&self) -> bool {
        self.fine_pass
    }

    /// The dot products of the pass over every row for the `m` queries coded in `hc` / `hf`
    /// (m × chunks each): [`Quant::coarse_dots`], or with [`Quant::fine_pass`] the exact fine
    /// dots `out[j·n + i] = q_x(i)·q_f(j)` (8-bit rows × i16 queries).
    pub(super) fn pass_dots(
        &self,
        hc: &[CoarseChunk],
        hf: &[FineChunk],
        m: usize,
        hb: &mut [[CoarseChunk; BLOCK]],
        out: &mut [i32],
    ) {
        if !self.fine_pass {
            return self.coarse_dots(hc, m, hb, out);
        }
        let c = self.chunks;
        let n = self.fine.scale.len();
        let (Some(hf), Some(out)) = (hf.get(..m * c), out.get_mut(..m * n)) else {
            return;
        };
        #[cfg(target_arch = "wasm32")]
        {
            if let Some(simd) = faer::traits::pulp::wasm::Simd128::try_new() {
                return wasm::fine_dots(simd, &self.fcodes, hf, c, n, m, out);
            }
        }
        for (i, row) in self.fcodes.chunks_exact(c).enumerate() {
            for (j, h) in hf.chunks_exact(c).enumerate() {
                if let Some(o) = out.get_mut(j * n + i) {
                    *o = fine_portable(row, h);
                }
            }
        }
    }

    /// Biased coarse dot products `out[j·n + i] = Σ (q_x(i) + 128)·q_c(j)` for every row i and
    /// each of the `m` coarse queries in `hc` (m × chunks); subtract [`Coded::bias`] for
    /// q_x·q_c. Every row is read once for all m queries.
    /// `hb` is working memory (at least ⌊m / BLOCK⌋ × chunks).
    pub(super) fn coarse_dots(
        &self,
        hc: &[CoarseChunk],
        m: usize,
        hb: &mut [[CoarseChunk; BLOCK]],
        out: &mut [i32],
    ) {
        let c = self.chunks;
        let n = self.coarse.scale.len();
        let (Some(hc), Some(out)) = (hc.get(..m * c), out.get_mut(..m * n)) else {
            return;
        };
        // only the blocked x86-64 kernel uses the working memory
        #[cfg(not(target_arch = "x86_64"))]
        let _ = hb;
        #[cfg(all(target_arch = "wasm32", target_feature = "relaxed-simd"))]
        wasm::coarse_dots(&self.codes, hc, c, n, m, out);
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(simd) = x86::V3::try_new() {
                let Some(hb) = hb.get_mut(..(m / BLOCK) * c) else {
                    return;
                };
                for (g, block) in hb.chunks_exact_mut(c).enumerate() {
                    for (b, h) in hc.chunks_exact(c).skip(g * BLOCK).take(BLOCK).enumerate() {
                        for (dst, src) in block.iter_mut().zip(h) {
                            if let Some(slot) = dst.get_mut(b) {
                                *slot = *src;
                            }
                        }
                    }
                }
                faer::traits::pulp::Simd::vectorize(
                    simd,
                    x86::CoarseDots {
                        simd,
                        codes: &self.codes,
                        hc,
                        hb,
                        chunks: c,
                        n,
                        out,
                    },
                );
                return;
            }
        }
        #[cfg(not(all(target_arch = "wasm32", target_feature = "relaxed-simd")))]
        for (i, row) in self.codes.chunks_exact(c).enumerate() {
            for (j, h) in hc.chunks_exact(c).enumerate() {
                if let Some(o) = out.get_mut(j * n + i) {
                    *o = coarse_portable(row, h);
                }
            }
        }
    }

    /// The coarse bracket of every row from the biased coarse dots `dots` of one query and the
    /// rows' ‖x‖² `rn`: lower bounds into `lower`, returns the smallest upper bound. The same
    /// operations in the same order on every path (AVX 4 lanes of f64 or scalar; no FMA).
    pub(super) fn coarse_bracket(
        &self,
        dots: &[i32],
        rn: &[f64],
        k: &BracketCoefs,
        lower: &mut [f64],
    ) -> f64 {
        let b = if self.fine_pass {
            &self.fine
        } else {
            &self.coarse
        };
        let n = b.scale.len();
        let (Some(dots), Some(rn), Some(lower), Some(s), Some(a), Some(e)) = (
            dots.get(..n),
            rn.get(..n),
            lower.get_mut(..n),
            b.scale.get(..n),
            b.anorm.get(..n),
            b.err.get(..n),
        ) else {
            return f64::NEG_INFINITY;
        };
        let split = n - n % 4;
        #[cfg(target_arch = "x86_64")]
        let upper = match x86::V3::try_new() {
            Some(simd) => faer::traits::pulp::Simd::vectorize(
                simd,
                x86::Bracket {
                    simd,
                    k,
                    dots,
                    rn,
                    s,
                    a,
                    e,
                    lower: &mut *lower,
                },
            ),
            None => bracket_portable(k, dots, rn, s, a, e, lower, 0..split),
        };
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let upper = wasm::bracket(k, dots, rn, s, a, e, lower, split);
        #[cfg(not(any(
            target_arch = "x86_64",
            all(target_arch = "wasm32", target_feature = "simd128")
        )))]
        let upper = bracket_portable(k, dots, rn, s, a, e, lower, 0..split);
        upper.min(bracket_portable(k, dots, rn, s, a, e, lower, split..n))
    }

    /// Asks the cache for row i's fine codes (a hint only).
    #[inline(always)]
    pub(super) fn prefetch_fine(&self, i: usize) {
        let c = self.chunks;
        if let Some(row) = self.fcodes.get(i * c..(i + 1) * c) {
            prefetch(row);
        }
    }

    /// The fine dot product q_x(i)·q_f of row i (exact).
    pub(super) fn fine_dot(&self, i: usize, hf: &[FineChunk]) -> i64 {
        let c = self.chunks;
        let (Some(row), Some(hf)) = (self.fcodes.get(i * c..(i + 1) * c), hf.get(..c)) else {
            return 0;
        };
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(simd) = x86::V3::try_new() {
                return i64::from(faer::traits::pulp::Simd::vectorize(
                    simd,
                    x86::FineDot { simd, row, hf },
                ));
            }
        }
        #[cfg(target_arch = "wasm32")]
        {
            if let Some(simd) = faer::traits::pulp::wasm::Simd128::try_new() {
                return i64::from(wasm::fine_dot(simd, row, hf));
            }
        }
        i64::from(fine_portable(row, hf))
    }

    /// (s_x, ‖e_x‖ bound, ‖a‖ bound) of row i's fine coding.
    #[inline]
    pub(super) fn row(&self, i: usize) -> (f64, f64, f64) {
        (
            self.fine.scale.get(i).copied().unwrap_or(0.0),
            self.fine.err.get(i).copied().unwrap_or(f64::INFINITY),
            self.fine.anorm.get(i).copied().unwrap_or(f64::INFINITY),
        )
    }
}

/// Asks the cache for the bytes of `data` (a hint: `prefetcht0` per 64-byte line; no effect
/// on any result; nothing on other targets).
#[inline(always)]
pub(super) fn prefetch<T>(data: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        if let Some(simd) = x86::V3::try_new() {
            let p = data.as_ptr().cast::<i8>();
            let bytes = core::mem::size_of_val(data);
            for off in (0..bytes).step_by(64) {
                simd.sse
                    ._mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(p.wrapping_add(off));
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = data;
}

/// The coarse bracket of rows `range` (see [`Quant::coarse_bracket`]); returns their smallest
/// upper bound.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn bracket_portable(
    k: &BracketCoefs,
    dots: &[i32],
    rn: &[f64],
    s: &[f64],
    a: &[f64],
    e: &[f64],
    lower: &mut [f64],
    range: core::ops::Range<usize>,
) -> f64 {
    let mut upper = f64::INFINITY;
    for i in range {
        if let (Some(lo), Some(&dot), Some(&r), Some(&sv), Some(&av), Some(&ev)) = (
            lower.get_mut(i),
            dots.get(i),
            rn.get(i),
            s.get(i),
            a.get(i),
            e.get(i),
        ) {
            let (lw, up) = bracket_one(k, dot, r, sv, av, ev);
            *lo = lw;
            upper = if up < upper { up } else { upper };
        }
    }
    upper
}

/// The portable coarse kernel (other targets and CPUs without AVX2): Σ (q_x + 128)·q_c, as
/// pairs of products.
#[cfg(not(all(target_arch = "wasm32", target_feature = "relaxed-simd")))]
#[inline]
fn coarse_portable(row: &[RowChunk], h: &[CoarseChunk]) -> i32 {
    let mut acc = [0i32; 16];
    for (x, y) in row.iter().zip(h) {
        for l in 0..16 {
            acc[l] += i32::from(x[2 * l]) * i32::from(y[2 * l])
                + i32::from(x[2 * l + 1]) * i32::from(y[2 * l + 1]);
        }
    }
    acc.iter().sum()
}

/// The portable fine kernel: q_x·q_f (8-bit signed row codes).
#[inline]
fn fine_portable(row: &[FineRowChunk], h: &[FineChunk]) -> i32 {
    let mut acc = [0i32; 16];
    for (x, y) in row.iter().zip(h) {
        for l in 0..16 {
            acc[l] += i32::from(x[2 * l]) * i32::from(y[2 * l])
                + i32::from(x[2 * l + 1]) * i32::from(y[2 * l + 1]);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__m128i, __m256d, __m256i};
    use faer::traits::pulp::{self, Simd};

    use super::{CoarseChunk, FineChunk, FineRowChunk, RowChunk};

    pub(super) use pulp::x86::V3;

    pub(super) use super::BLOCK;

    /// AVX2 coarse kernel: `vpmaddubsw` (32 biased u8 row codes × 32 i8 query codes → 16 i16
    /// pair sums, which cannot saturate), `vpmaddwd` by ones and `vpaddd` into i32; each row
    /// chunk is loaded once for up to [`BLOCK`] queries (runtime-detected through pulp; no
    /// unsafe code here).
    pub(super) struct CoarseDots<'a> {
        pub simd: V3,
        pub codes: &'a [RowChunk],
        pub hc: &'a [CoarseChunk],
        /// The first ⌊m / BLOCK⌋·BLOCK queries of `hc`, interleaved (see [`row_block`]).
        pub hb: &'a [[CoarseChunk; BLOCK]],
        pub chunks: usize,
        pub n: usize,
        pub out: &'a mut [i32],
    }

    /// One row against one query: two chunks' `vpmaddubsw` pair sums are added in i16 (each
    /// at most 2·127·63 = 16002 in magnitude, so their sum fits) before one `vpmaddwd` by ones
    /// widens them to i32: 1.5 multiplies per 32 codes instead of 2.
    #[inline(always)]
    fn row_one(simd: V3, ones: __m256i, row: &[RowChunk], h: &[CoarseChunk]) -> i32 {
        let mut acc = simd.avx._mm256_setzero_si256();
        let pairs = row.chunks_exact(2).zip(h.chunks_exact(2));
        for (x, y) in pairs {
            let (Some(x0), Some(x1), Some(y0), Some(y1)) =
                (x.first(), x.get(1), y.first(), y.get(1))
            else {
                continue;
            };
            let p0 = simd
                .avx2
                ._mm256_maddubs_epi16(pulp::cast(*x0), pulp::cast(*y0));
            let p1 = simd
                .avx2
                ._mm256_maddubs_epi16(pulp::cast(*x1), pulp::cast(*y1));
            let p = simd.avx2._mm256_add_epi16(p0, p1);
            acc = simd
                .avx2
                ._mm256_add_epi32(acc, simd.avx2._mm256_madd_epi16(p, ones));
        }
        let tail = row.len() / 2 * 2;
        for (x, y) in row.iter().zip(h).skip(tail) {
            let p = simd
                .avx2
                ._mm256_maddubs_epi16(pulp::cast(*x), pulp::cast(*y));
            acc = simd
                .avx2
                ._mm256_add_epi32(acc, simd.avx2._mm256_madd_epi16(p, ones));
        }
        let s: [i32; 8] = pulp::cast(acc);
        s.iter().sum()
    }

    /// One row against [`BLOCK`] queries interleaved chunk by chunk (`hb[c][b]`: chunk c of
    /// query b), so each row chunk is loaded once for all of them; chunks in pairs as in
    /// [`row_one`].
    #[inline(always)]
    fn row_block(
        simd: V3,
        ones: __m256i,
        row: &[RowChunk],
        hb: &[[CoarseChunk; BLOCK]],
    ) -> [i32; BLOCK] {
        let mut acc = [simd.avx._mm256_setzero_si256(); BLOCK];
        for (x, ys) in row.chunks_exact(2).zip(hb.chunks_exact(2)) {
            let (Some(x0), Some(x1), Some(y0), Some(y1)) =
                (x.first(), x.get(1), ys.first(), ys.get(1))
            else {
                continue;
            };
            let (x0, x1): (__m256i, __m256i) = (pulp::cast(*x0), pulp::cast(*x1));
            for ((a, y0), y1) in acc.iter_mut().zip(y0).zip(y1) {
                let p0 = simd.avx2._mm256_maddubs_epi16(x0, pulp::cast(*y0));
                let p1 = simd.avx2._mm256_maddubs_epi16(x1, pulp::cast(*y1));
                let p = simd.avx2._mm256_add_epi16(p0, p1);
                *a = simd
                    .avx2
                    ._mm256_add_epi32(*a, simd.avx2._mm256_madd_epi16(p, ones));
            }
        }
        let tail = row.len() / 2 * 2;
        for (x, ys) in row.iter().zip(hb).skip(tail) {
            let x: __m256i = pulp::cast(*x);
            for (a, y) in acc.iter_mut().zip(ys) {
                let p = simd.avx2._mm256_maddubs_epi16(x, pulp::cast(*y));
                *a = simd
                    .avx2
                    ._mm256_add_epi32(*a, simd.avx2._mm256_madd_epi16(p, ones));
            }
        }
        // The four horizontal sums at once: three `vphaddd` and one 128-bit add (instead of
        // four separate 8-lane reductions). Wrapping adds of partial sums, each a sum of some
        // of the products, so within the same i32 bound as the whole.
        let [a0, a1, a2, a3] = acc;
        let avx2 = simd.avx2;
        let t = avx2._mm256_hadd_epi32(
            avx2._mm256_hadd_epi32(a0, a1),
            avx2._mm256_hadd_epi32(a2, a3),
        );
        let s = simd.sse2._mm_add_epi32(
            simd.avx._mm256_castsi256_si128(t),
            avx2._mm256_extracti128_si256::<1>(t),
        );
        pulp::cast(s)
    }

    impl pulp::WithSimd for CoarseDots<'_> {
        type Output = ();

        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) {
            let (simd, c, n) = (self.simd, self.chunks, self.n);
            let ones = simd.avx._mm256_set1_epi16(1);
            let m = self.hc.len() / c.max(1);
            let blocks = m / BLOCK;
            for (i, row) in self.codes.chunks_exact(c).enumerate() {
                for (g, hb) in self.hb.chunks_exact(c).take(blocks).enumerate() {
                    let r = row_block(simd, ones, row, hb);
                    for (b, v) in r.into_iter().enumerate() {
                        if let Some(o) = self.out.get_mut((g * BLOCK + b) * n + i) {
                            *o = v;
                        }
                    }
                }
                for (j, h) in self.hc.chunks_exact(c).enumerate().skip(blocks * BLOCK) {
                    if let Some(o) = self.out.get_mut(j * n + i) {
                        *o = row_one(simd, ones, row, h);
                    }
                }
            }
        }
    }

    /// The coarse bracket of the rows 0..⌊n/4⌋·4, four rows per step (AVX f64: the same
    /// operations in the same order as [`super::bracket_one`]); returns their smallest upper
    /// bound.
    pub(super) struct Bracket<'a> {
        pub simd: V3,
        pub k: &'a super::BracketCoefs,
        pub dots: &'a [i32],
        pub rn: &'a [f64],
        pub s: &'a [f64],
        pub a: &'a [f64],
        pub e: &'a [f64],
        pub lower: &'a mut [f64],
    }

    impl pulp::WithSimd for Bracket<'_> {
        type Output = f64;

        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> f64 {
            let (simd, k) = (self.simd, self.k);
            let v = |x: f64| simd.avx._mm256_set1_pd(x);
            let (h2, ks, ka, ke, bias, gamma, c0) = (
                v(k.h2),
                v(k.ks),
                v(k.ka),
                v(k.ke),
                v(k.bias),
                v(k.gamma),
                v(k.c0),
            );
            let mut up = v(f64::INFINITY);
            let rows = pulp::as_arrays_mut::<4, f64>(self.lower)
                .0
                .iter_mut()
                .zip(pulp::as_arrays::<4, i32>(self.dots).0)
                .zip(pulp::as_arrays::<4, f64>(self.rn).0)
                .zip(pulp::as_arrays::<4, f64>(self.s).0)
                .zip(pulp::as_arrays::<4, f64>(self.a).0)
                .zip(pulp::as_arrays::<4, f64>(self.e).0);
            let avx = simd.avx;
            for (((((lo, dot), rn), s), a), e) in rows {
                let dot: __m256d = avx._mm256_cvtepi32_pd(pulp::cast(*dot));
                let (rn, s, a, e): (__m256d, __m256d, __m256d, __m256d) = (
                    pulp::cast(*rn),
                    pulp::cast(*s),
                    pulp::cast(*a),
                    pulp::cast(*e),
                );
                let approx = avx._mm256_sub_pd(
                    avx._mm256_add_pd(rn, h2),
                    avx._mm256_mul_pd(avx._mm256_mul_pd(ks, s), avx._mm256_sub_pd(dot, bias)),
                );
                let err = avx._mm256_add_pd(
                    avx._mm256_add_pd(avx._mm256_mul_pd(ka, a), avx._mm256_mul_pd(ke, e)),
                    avx._mm256_add_pd(avx._mm256_mul_pd(gamma, rn), c0),
                );
                *lo = pulp::cast(avx._mm256_sub_pd(approx, err));
                // min_pd(x, up) = x < up ? x : up, as in the scalar path
                up = avx._mm256_min_pd(avx._mm256_add_pd(approx, err), up);
            }
            let up: [f64; 4] = pulp::cast(up);
            up.iter()
                .fold(f64::INFINITY, |m, &u| if u < m { u } else { m })
        }
    }

    /// AVX2 fine kernel for one row: the 8-bit row codes are sign-extended to i16, `vpmaddwd` against the i16 query, i32 accumulators.
    pub(super) struct FineDot<'a> {
        pub simd: V3,
        pub row: &'a [FineRowChunk],
        pub hf: &'a [FineChunk],
    }

    impl pulp::WithSimd for FineDot<'_> {
        type Output = i32;

        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> i32 {
            let simd = self.simd;
            let zero = simd.avx._mm256_setzero_si256();
            let (mut a0, mut a1) = (zero, zero);
            for (x, y) in self.row.iter().zip(self.hf) {
                let [x0, x1]: [__m128i; 2] = pulp::cast(*x);
                let [y0, y1]: [__m256i; 2] = pulp::cast(*y);
                let x0 = simd.avx2._mm256_cvtepi8_epi16(x0);
                let x1 = simd.avx2._mm256_cvtepi8_epi16(x1);
                a0 = simd
                    .avx2
                    ._mm256_add_epi32(a0, simd.avx2._mm256_madd_epi16(x0, y0));
                a1 = simd
                    .avx2
                    ._mm256_add_epi32(a1, simd.avx2._mm256_madd_epi16(x1, y1));
            }
            let s: [i32; 8] = pulp::cast(simd.avx2._mm256_add_epi32(a0, a1));
            s.iter().sum()
        }
    }
}

#[cfg(target_arch = "wasm32")]
mod wasm {
    use core::arch::wasm32::v128;
    use faer::traits::pulp::{self, wasm::Simd128};

    use super::{FineChunk, FineRowChunk};

    /// Exact fine dots of every row against m queries (`out[j·n + i]`): each 32-code row chunk
    /// is sign-extended to i16 once (`i16x8.extend_{low,high}_i8x16_s`) for up to four
    /// queries, `i32x4.dot_i16x8_s` against their i16 codes (a pair is at most 2·127·Q < 2³¹,
    /// a row sum at most 127·Q·dp ≤ 2³¹ − 1 by the cap on Q, and every partial sum is a sum
    /// of some of the products, so the wrapping i32 adds are exact).
    pub(super) fn fine_dots(
        simd: Simd128,
        fcodes: &[FineRowChunk],
        hf: &[FineChunk],
        c: usize,
        n: usize,
        m: usize,
        out: &mut [i32],
    ) {
        let s = simd.simd128;
        // The four sign-extended i16 vectors of a 32-code row chunk.
        let widen = |x: &FineRowChunk| -> [v128; 4] {
            let [x0, x1]: [v128; 2] = pulp::cast(*x);
            [
                s.i16x8_extend_low_i8x16(x0),
                s.i16x8_extend_high_i8x16(x0),
                s.i16x8_extend_low_i8x16(x1),
                s.i16x8_extend_high_i8x16(x1),
            ]
        };
        // acc + the i32 pair sums of one chunk against one query chunk.
        let dot = |acc: v128, r: &[v128; 4], y: &FineChunk| -> v128 {
            let y: [v128; 4] = pulp::cast(*y);
            let p0 = s.i32x4_add(s.i32x4_dot_i16x8(r[0], y[0]), s.i32x4_dot_i16x8(r[1], y[1]));
            let p1 = s.i32x4_add(s.i32x4_dot_i16x8(r[2], y[2]), s.i32x4_dot_i16x8(r[3], y[3]));
            s.i32x4_add(acc, s.i32x4_add(p0, p1))
        };
        let total = |a: v128| -> i32 { hsum(a) };
        let blocks = m / 4;
        for (i, row) in fcodes.chunks_exact(c).enumerate() {
            // Full blocks of four queries: fixed accumulators (registers), no index checks.
            for g in 0..blocks {
                let Some(hg) = hf.get(g * 4 * c..(g + 1) * 4 * c) else {
                    continue;
                };
                let (h0, rest) = hg.split_at(c);
                let (h1, rest) = rest.split_at(c);
                let (h2, h3) = rest.split_at(c);
                let z = s.i32x4_splat(0);
                let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
                for ((((x, y0), y1), y2), y3) in row.iter().zip(h0).zip(h1).zip(h2).zip(h3) {
                    let r = widen(x);
                    a0 = dot(a0, &r, y0);
                    a1 = dot(a1, &r, y1);
                    a2 = dot(a2, &r, y2);
                    a3 = dot(a3, &r, y3);
                }
                for (t, a) in [a0, a1, a2, a3].into_iter().enumerate() {
                    if let Some(o) = out.get_mut((g * 4 + t) * n + i) {
                        *o = total(a);
                    }
                }
            }
            // The remaining queries one at a time.
            for j in blocks * 4..m {
                let Some(h) = hf.get(j * c..(j + 1) * c) else {
                    continue;
                };
                let mut a = s.i32x4_splat(0);
                for (x, y) in row.iter().zip(h) {
                    a = dot(a, &widen(x), y);
                }
                if let Some(o) = out.get_mut(j * n + i) {
                    *o = total(a);
                }
            }
        }
    }

    /// The wrapping sum of the four i32 lanes (exact: a sum of some of the products).
    #[inline(always)]
    fn hsum(a: v128) -> i32 {
        let v: [i32; 4] = pulp::cast(a);
        v.iter().fold(0i32, |x, &y| x.wrapping_add(y))
    }

    /// The coarse bracket of rows 0..split (a multiple of 2), two rows per `f64x2`: the
    /// operations of [`super::bracket_one`] in the same order, lane by lane (IEEE, no fused
    /// multiply-add in wasm), so the same bits as the scalar loop; the smallest upper bound.
    #[cfg(target_feature = "simd128")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn bracket(
        k: &super::BracketCoefs,
        dots: &[i32],
        rn: &[f64],
        s: &[f64],
        a: &[f64],
        e: &[f64],
        lower: &mut [f64],
        split: usize,
    ) -> f64 {
        use core::arch::wasm32::{f64x2, f64x2_add, f64x2_mul, f64x2_pmin, f64x2_splat, f64x2_sub};
        let (h2, ks, bias) = (f64x2_splat(k.h2), f64x2_splat(k.ks), f64x2_splat(k.bias));
        let (ka, ke, gamma, c0) = (
            f64x2_splat(k.ka),
            f64x2_splat(k.ke),
            f64x2_splat(k.gamma),
            f64x2_splat(k.c0),
        );
        let mut upper = f64x2_splat(f64::INFINITY);
        let lanes = |x: &[f64]| {
            f64x2(
                x.first().copied().unwrap_or(0.0),
                x.get(1).copied().unwrap_or(0.0),
            )
        };
        let (Some(dots), Some(lower)) = (dots.get(..split), lower.get_mut(..split)) else {
            return f64::INFINITY;
        };
        let rows = dots
            .chunks_exact(2)
            .zip(rn.chunks_exact(2))
            .zip(s.chunks_exact(2))
            .zip(a.chunks_exact(2))
            .zip(e.chunks_exact(2))
            .zip(lower.chunks_exact_mut(2));
        for (((((dot, rn), sv), av), ev), lo) in rows {
            let dot = f64x2(
                f64::from(dot.first().copied().unwrap_or(0)),
                f64::from(dot.get(1).copied().unwrap_or(0)),
            );
            let rn = lanes(rn);
            let approx = f64x2_sub(
                f64x2_add(rn, h2),
                f64x2_mul(f64x2_mul(ks, lanes(sv)), f64x2_sub(dot, bias)),
            );
            let err = f64x2_add(
                f64x2_add(f64x2_mul(ka, lanes(av)), f64x2_mul(ke, lanes(ev))),
                f64x2_add(f64x2_mul(gamma, rn), c0),
            );
            let lw: [f64; 2] = pulp::cast(f64x2_sub(approx, err));
            lo.copy_from_slice(&lw);
            upper = f64x2_pmin(upper, f64x2_add(approx, err));
        }
        let u: [f64; 2] = pulp::cast(upper);
        let [u0, u1] = u;
        if u1 < u0 { u1 } else { u0 }
    }

    /// The exact fine dot q_x·q_f of one row (the candidates of the coarse pass): the same
    /// widening and `i32x4.dot_i16x8_s` pairs as [`fine_dots`], two accumulators.
    pub(super) fn fine_dot(simd: Simd128, row: &[FineRowChunk], hf: &[FineChunk]) -> i32 {
        let s = simd.simd128;
        let (mut a0, mut a1) = (s.i32x4_splat(0), s.i32x4_splat(0));
        for (x, y) in row.iter().zip(hf) {
            let [x0, x1]: [v128; 2] = pulp::cast(*x);
            let y: [v128; 4] = pulp::cast(*y);
            a0 = s.i32x4_add(a0, s.i32x4_dot_i16x8(s.i16x8_extend_low_i8x16(x0), y[0]));
            a1 = s.i32x4_add(a1, s.i32x4_dot_i16x8(s.i16x8_extend_high_i8x16(x0), y[1]));
            a0 = s.i32x4_add(a0, s.i32x4_dot_i16x8(s.i16x8_extend_low_i8x16(x1), y[2]));
            a1 = s.i32x4_add(a1, s.i32x4_dot_i16x8(s.i16x8_extend_high_i8x16(x1), y[3]));
        }
        hsum(s.i32x4_add(a0, a1))
    }

    /// Biased coarse dots `out[j·n + i] = Σ (q_x(i) + 64)·q_c(j)` with relaxed SIMD: per 32
    /// codes and query two `i16x8.relaxed_dot_i8x16_i7x16_s`, the query codes (i8, |q| ≤ 63) as
    /// the first operand and the biased row codes (1 ..= 127) as the second, the operand whose
    /// high bit would make the result implementation-defined; it is never set, and no pair sum
    /// (≤ 2·127·63 = 16 002) can saturate, so every engine computes the exact pairs. The two
    /// halves' pairs add in i16 (≤ 32 004 < 2¹⁵) before one `i32x4.extadd_pairwise_i16x8_s`
    /// (V8: one `pmaddwd`, the native kernel's scheme at half the width); the row sum
    /// ≤ 127·63·dp < 2³¹ (see [`super::Quant::build_with`]). Not
    /// `i32x4.relaxed_dot_i8x16_i7x16_add_s`: Node 20's baseline compiler (Liftoff, V8 11.3)
    /// returns twice the dot without the addend for it (docs/apply-performance.md, round 5).
    /// Rows are read once for blocks of four queries; the remaining queries take four rows at
    /// a time.
    #[cfg(target_feature = "relaxed-simd")]
    pub(super) fn coarse_dots(
        codes: &[super::RowChunk],
        hc: &[super::CoarseChunk],
        c: usize,
        n: usize,
        m: usize,
        out: &mut [i32],
    ) {
        use core::arch::wasm32::{
            i16x8_add, i16x8_relaxed_dot_i8x16_i7x16 as dot, i32x4_add,
            i32x4_extadd_pairwise_i16x8 as widen, i32x4_splat,
        };
        let z = i32x4_splat(0);
        // acc + one 32-code chunk: query y (i8) against row x (7-bit).
        let step = |acc: v128, x: &[v128; 2], y: &super::CoarseChunk| -> v128 {
            let y: [v128; 2] = pulp::cast(*y);
            i32x4_add(acc, widen(i16x8_add(dot(y[0], x[0]), dot(y[1], x[1]))))
        };
        let total = hsum;
        let blocks = m / 4;
        let quads = n / 4;
        for (r, rows) in codes.chunks_exact(4 * c).take(quads).enumerate() {
            for (t, row) in rows.chunks_exact(c).enumerate() {
                let i = 4 * r + t;
                for g in 0..blocks {
                    let Some(hg) = hc.get(g * 4 * c..(g + 1) * 4 * c) else {
                        continue;
                    };
                    let (h0, rest) = hg.split_at(c);
                    let (h1, rest) = rest.split_at(c);
                    let (h2, h3) = rest.split_at(c);
                    let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
                    for ((((x, y0), y1), y2), y3) in row.iter().zip(h0).zip(h1).zip(h2).zip(h3) {
                        let x: [v128; 2] = pulp::cast(*x);
                        a0 = step(a0, &x, y0);
                        a1 = step(a1, &x, y1);
                        a2 = step(a2, &x, y2);
                        a3 = step(a3, &x, y3);
                    }
                    for (q, a) in [a0, a1, a2, a3].into_iter().enumerate() {
                        if let Some(o) = out.get_mut((g * 4 + q) * n + i) {
                            *o = total(a);
                        }
                    }
                }
            }
            // The remaining queries one at a time, against these four rows.
            let (x0, rest) = rows.split_at(c);
            let (x1, rest) = rest.split_at(c);
            let (x2, x3) = rest.split_at(c);
            for j in blocks * 4..m {
                let Some(h) = hc.get(j * c..(j + 1) * c) else {
                    continue;
                };
                let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
                for ((((y, r0), r1), r2), r3) in h.iter().zip(x0).zip(x1).zip(x2).zip(x3) {
                    a0 = step(a0, &pulp::cast(*r0), y);
                    a1 = step(a1, &pulp::cast(*r1), y);
                    a2 = step(a2, &pulp::cast(*r2), y);
                    a3 = step(a3, &pulp::cast(*r3), y);
                }
                for (t, a) in [a0, a1, a2, a3].into_iter().enumerate() {
                    if let Some(o) = out.get_mut(j * n + 4 * r + t) {
                        *o = total(a);
                    }
                }
            }
        }
        // The last n mod 4 rows, every query alone.
        for (t, row) in codes.chunks_exact(c).enumerate().skip(4 * quads) {
            for j in 0..m {
                let Some(h) = hc.get(j * c..(j + 1) * c) else {
                    continue;
                };
                let mut a = z;
                for (x, y) in row.iter().zip(h) {
                    a = step(a, &pulp::cast(*x), y);
                }
                if let Some(o) = out.get_mut(j * n + t) {
                    *o = total(a);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(state: &mut u64) -> i64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*state >> 33) as i64
    }

    /// Both kernels (dispatched and portable) give the exact integer sums, for 1…9 queries at
    /// once (the register blocks and their remainders), including the extreme codes.
    #[test]
    fn kernels_are_exact() {
        let d = 100;
        let n = 40;
        let mut state = 3u64;
        let rows: Vec<f32> = (0..n * d)
            .map(|_| (lcg(&mut state) % 2001 - 1000) as f32)
            .collect();
        let q = Quant::build(&rows, n, d).unwrap();
        let c = q.chunks();
        let signed = |i: usize| -> Vec<i64> {
            q.codes[i * c..(i + 1) * c]
                .iter()
                .flatten()
                .map(|&v| i64::from(v) - i64::from(BIAS))
                .collect()
        };
        for m in 1..10 {
            let mut hc = vec![[0i8; PAD]; m * c];
            for (t, v) in hc.iter_mut().flatten().enumerate() {
                *v = match t % 4 {
                    0 => 63,
                    1 => -63,
                    _ => (lcg(&mut state) % 127 - 63) as i8,
                };
            }
            let mut got = vec![0i32; m * n];
            let mut hb = vec![[[0i8; PAD]; BLOCK]; m * c];
            q.coarse_dots(&hc, m, &mut hb, &mut got);
            for i in 0..n {
                let x = signed(i);
                for j in 0..m {
                    let h = &hc[j * c..(j + 1) * c];
                    let sum: i64 = h.iter().flatten().map(|&v| i64::from(v)).sum();
                    let want: i64 = x
                        .iter()
                        .zip(h.iter().flatten())
                        .map(|(&a, &b)| a * i64::from(b))
                        .sum();
                    assert_eq!(i64::from(got[j * n + i]) - i64::from(BIAS) * sum, want);
                    let port = coarse_portable(&q.codes[i * c..(i + 1) * c], h);
                    assert_eq!(i64::from(port) - i64::from(BIAS) * sum, want);
                }
            }
        }
        let mut hf = vec![[0i16; PAD]; c];
        for (t, v) in hf.iter_mut().flatten().enumerate().take(d) {
            *v = match t % 3 {
                0 => 16383,
                1 => -16383,
                _ => (lcg(&mut state) % 32767 - 16383) as i16,
            };
        }
        for i in 0..n {
            let frow = &q.fcodes[i * c..(i + 1) * c];
            let want: i64 = frow
                .iter()
                .flatten()
                .zip(hf.iter().flatten())
                .map(|(&a, &b)| i64::from(a) * i64::from(b))
                .sum();
            assert_eq!(q.fine_dot(i, &hf), want);
            assert_eq!(i64::from(fine_portable(frow, &hf)), want);
        }
        // Every coarse code is within its 7 bits and every fine code within its 8 bits.
        assert!(q.codes.iter().flatten().all(|&v| (1..=127).contains(&v)));
        assert!(q.fcodes.iter().flatten().all(|&v| v != i8::MIN));
        // Extreme codes everywhere: the largest possible sums still fit (fine: 127·Q·dp;
        // coarse: 127·63·dp for the largest accepted d), in the dispatched kernels too.
        let hi = (ROW_QMAX + BIAS) as u8;
        let top = vec![[q.qmax as i16; PAD]; c];
        let all = vec![[127i8; PAD]; c];
        let want = 127 * q.qmax as i64 * (c * PAD) as i64;
        assert_eq!(i64::from(fine_portable(&all, &top)), want);
        let dmax = 65_536usize;
        let cmax = i64::from(COARSE_QMAX);
        assert!(i64::from(hi) * cmax * padded(dmax) as i64 <= i64::from(i32::MAX));
        let all = vec![[hi; PAD]; chunks(dmax)];
        let top = vec![[COARSE_QMAX as i8; PAD]; chunks(dmax)];
        let want = i64::from(hi) * cmax * padded(dmax) as i64;
        assert_eq!(i64::from(coarse_portable(&all, &top)), want);
        // The dispatched kernel on the largest codes: one extreme row of 5 chunks (a pair
        // remainder), every block shape, positive and negative queries.
        let one = || RowBounds {
            scale: vec![1.0],
            err: vec![0.0],
            anorm: vec![0.0],
        };
        let ext = Quant {
            chunks: 5,
            codes: vec![[hi; PAD]; 5],
            coarse: one(),
            fcodes: vec![[127; PAD]; 5],
            fine: one(),
            qmax: 127.0,
            fine_pass: false,
        };
        for m in 1..10 {
            for sign in [1i8, -1] {
                let v = sign * COARSE_QMAX as i8;
                let hc = vec![[v; PAD]; m * 5];
                let mut got = vec![0i32; m];
                let mut hb = vec![[[0i8; PAD]; BLOCK]; m * 5];
                ext.coarse_dots(&hc, m, &mut hb, &mut got);
                let want = i64::from(hi) * i64::from(v) * (5 * PAD) as i64;
                assert!(got.iter().all(|&g| i64::from(g) == want), "{m} {sign}");
            }
        }
    }
}

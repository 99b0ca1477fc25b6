//! Integer prefilter for the exact nearest-neighbour search (issue 12).
//!
//! Every source row x is stored as i8 codes q_x with a per-row scale, `a = s_x·q_x`
//! (s_x = max|x_l| / 127, q_x = round(x / s_x)), kept biased as u8 (q_x + 128) so that the
//! AVX2 kernel can use `vpmaddubsw` (u8 × i8 pairs). A query h is coded twice:
//!
//! * **coarse**, i8 codes with |q| ≤ [`COARSE_QMAX`] = 63 (s_c = max|h_l| / 63), so that a
//!   `vpmaddubsw` pair sum is at most 2·255·63 = 32130 < 2¹⁵ (never saturates) and the row sum
//!   Σ (q_x + 128)·q_c ≤ 255·63·dp fits in i32 for every dp ≤ 133 672 (the format allows
//!   d ≤ 65 536); the bias is removed exactly, q_x·q_c = Σ (q_x + 128)·q_c − 128·Σ q_c;
//! * **fine**, i16 codes with |q| ≤ Q (Q ≤ 16383, capped so that 127·Q·dp fits in i32).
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
//! is computed for every row (a quarter of the f32 bytes, 32 codes per `vpmaddubsw`); the rows
//! it cannot exclude get the fine bracket (i16 query), and the rows the fine bracket cannot
//! exclude get the exact f64 distance, ties to the lowest index. The bounds are evaluated in f64
//! from integer dot products, so no input scale overflows them: no fallback is needed.
//!
//! Memory: n × ⌈d/32⌉·32 bytes of codes plus three f64 per row, about a quarter of the f32 rows.

/// Code padding (the SIMD kernels take 32 codes per step; padding codes are zero).
pub(super) const PAD: usize = 32;
/// Largest fine query code magnitude.
const MAX_QUERY_CODE: usize = 16383;
/// Queries per register block of the coarse kernel (each row chunk is loaded once for them).
pub(super) const BLOCK: usize = 4;
/// Largest coarse query code magnitude (`vpmaddubsw` pairs cannot saturate, see module docs).
pub(super) const COARSE_QMAX: i32 = 63;
/// The bias of the stored row codes (u8 = q_x + 128).
const BIAS: i32 = 128;

/// One 32-code chunk of a row (biased u8), of a coarse query (i8) or of a fine query (i16).
pub(super) type RowChunk = [u8; PAD];
/// One 32-code chunk of a coarse query.
pub(super) type CoarseChunk = [i8; PAD];
/// One 32-code chunk of a fine query.
pub(super) type FineChunk = [i16; PAD];

/// The i8 copy of one step's source rows with per-row error bounds.
#[derive(Debug, Clone)]
pub(super) struct Quant {
    /// Chunks per row (padded dimension / [`PAD`]).
    chunks: usize,
    /// n × chunks row codes, biased (q_x + 128).
    codes: Vec<RowChunk>,
    /// s_x per row.
    scale: Vec<f64>,
    /// Upper bound on ‖x − s_x q_x‖ per row.
    err: Vec<f64>,
    /// Upper bound on ‖s_x q_x‖ per row.
    anorm: Vec<f64>,
    /// Fine query code magnitude Q.
    qmax: f64,
}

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
        let dp = padded(d);
        if d == 0 {
            return None;
        }
        // 127 · Q · dp ≤ 2³¹ − 1 (fine kernel: pairs of products summed in i32 lanes).
        let qmax = MAX_QUERY_CODE.min((i32::MAX as usize) / (127 * dp));
        // 255 · 63 · dp ≤ 2³¹ − 1 (coarse kernel: biased u8 codes × i8).
        if qmax < 127 || (i32::MAX as usize) / (255 * COARSE_QMAX as usize) < dp {
            return None;
        }
        let c = chunks(d);
        let mut codes = vec![[BIAS as u8; PAD]; n * c];
        let mut scale = vec![0.0f64; n];
        let mut err = vec![0.0f64; n];
        let mut anorm = vec![0.0f64; n];
        let u = f64::EPSILON;
        for (i, (x, row)) in rows
            .chunks_exact(d)
            .zip(codes.chunks_exact_mut(c))
            .enumerate()
        {
            let m = x.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
            if !m.is_finite() {
                return None;
            }
            let s = m / 127.0;
            let (mut e2, mut a2) = (0.0f64, 0.0f64);
            if s > 0.0 {
                for (o, &v) in row.iter_mut().flatten().zip(x) {
                    let q = (f64::from(v) / s).round().clamp(-127.0, 127.0);
                    *o = (q as i32 + BIAS) as u8;
                    let a = s * q;
                    let e = f64::from(v) - a;
                    e2 += e * e;
                    a2 += a * a;
                }
            }
            // Rounding of s·q, of the differences and of the sums, bounded generously.
            let grow = 1.0 + 4.0 * (d as f64 + 4.0) * u;
            let a = a2.sqrt() * grow;
            if let (Some(sv), Some(ev), Some(av)) =
                (scale.get_mut(i), err.get_mut(i), anorm.get_mut(i))
            {
                *sv = s;
                *ev = e2.sqrt() * grow + 2.0 * u * a;
                *av = a;
            }
        }
        Some(Quant {
            chunks: c,
            codes,
            scale,
            err,
            anorm,
            qmax: qmax as f64,
        })
    }

    /// Chunks per row.
    pub(super) fn chunks(&self) -> usize {
        self.chunks
    }

    /// Bytes of the codes and per-row bounds.
    pub(super) fn bytes(&self) -> usize {
        PAD * self.codes.len() + 8 * (self.scale.len() + self.err.len() + self.anorm.len())
    }

    /// Codes the query `h` coarsely into `hc` and finely into `hf` (each ≥ chunks long; the
    /// padding is zeroed). `None` for a non-finite query.
    pub(super) fn code_query(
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
        let (mut ec2, mut ef2, mut h2, mut sum) = (0.0f64, 0.0f64, 0.0f64, 0i64);
        hc.iter_mut().flatten().for_each(|o| *o = 0);
        hf.iter_mut().flatten().for_each(|o| *o = 0);
        for ((oc, of), &v) in hc.iter_mut().flatten().zip(hf.iter_mut().flatten()).zip(h) {
            let v = f64::from(v);
            h2 += v * v;
            if m > 0.0 {
                let q = (v / sc).round().clamp(-cmax, cmax);
                *oc = q as i8;
                sum += q as i64;
                let e = v - sc * q;
                ec2 += e * e;
                let q = (v / sf).round().clamp(-self.qmax, self.qmax);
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
        let n = self.scale.len();
        let (Some(hc), Some(out)) = (hc.get(..m * c), out.get_mut(..m * n)) else {
            return;
        };
        // only the blocked x86-64 kernel uses the working memory
        #[cfg(not(target_arch = "x86_64"))]
        let _ = hb;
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
        for (i, row) in self.codes.chunks_exact(c).enumerate() {
            for (j, h) in hc.chunks_exact(c).enumerate() {
                if let Some(o) = out.get_mut(j * n + i) {
                    *o = coarse_portable(row, h);
                }
            }
        }
    }

    /// The fine dot product q_x(i)·q_f of row i (exact).
    pub(super) fn fine_dot(&self, i: usize, hf: &[FineChunk]) -> i64 {
        let c = self.chunks;
        let (Some(row), Some(hf)) = (self.codes.get(i * c..(i + 1) * c), hf.get(..c)) else {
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
        i64::from(fine_portable(row, hf))
    }

    /// (s_x, ‖e_x‖ bounds, ‖a‖ bounds) of every row.
    pub(super) fn row_arrays(&self) -> (&[f64], &[f64], &[f64]) {
        (&self.scale, &self.err, &self.anorm)
    }

    /// (s_x, ‖e_x‖ bound, ‖a‖ bound) of row i.
    #[inline]
    pub(super) fn row(&self, i: usize) -> (f64, f64, f64) {
        (
            self.scale.get(i).copied().unwrap_or(0.0),
            self.err.get(i).copied().unwrap_or(f64::INFINITY),
            self.anorm.get(i).copied().unwrap_or(f64::INFINITY),
        )
    }
}

/// The portable coarse kernel (other targets and CPUs without AVX2): Σ (q_x + 128)·q_c, as
/// pairs of products.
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

/// The portable fine kernel: q_x·q_f with q_x = code − 128.
#[inline]
fn fine_portable(row: &[RowChunk], h: &[FineChunk]) -> i32 {
    let mut acc = [0i32; 16];
    for (x, y) in row.iter().zip(h) {
        for l in 0..16 {
            acc[l] += (i32::from(x[2 * l]) - BIAS) * i32::from(y[2 * l])
                + (i32::from(x[2 * l + 1]) - BIAS) * i32::from(y[2 * l + 1]);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__m128i, __m256i};
    use faer::traits::pulp::{self, Simd};

    use super::{CoarseChunk, FineChunk, RowChunk};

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

    /// One row against one query.
    #[inline(always)]
    fn row_one(simd: V3, ones: __m256i, row: &[RowChunk], h: &[CoarseChunk]) -> i32 {
        let mut acc = simd.avx._mm256_setzero_si256();
        for (x, y) in row.iter().zip(h) {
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
    /// query b), so each row chunk is loaded once for all of them.
    #[inline(always)]
    fn row_block(
        simd: V3,
        ones: __m256i,
        row: &[RowChunk],
        hb: &[[CoarseChunk; BLOCK]],
    ) -> [i32; BLOCK] {
        let mut acc = [simd.avx._mm256_setzero_si256(); BLOCK];
        for (x, ys) in row.iter().zip(hb) {
            let x: __m256i = pulp::cast(*x);
            for (a, y) in acc.iter_mut().zip(ys) {
                let p = simd.avx2._mm256_maddubs_epi16(x, pulp::cast(*y));
                *a = simd
                    .avx2
                    ._mm256_add_epi32(*a, simd.avx2._mm256_madd_epi16(p, ones));
            }
        }
        acc.map(|a| {
            let s: [i32; 8] = pulp::cast(a);
            s.iter().sum()
        })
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

    /// AVX2 fine kernel for one row: the biased codes are unbiased (`vpxor` 0x80) and
    /// sign-extended to i16, `vpmaddwd` against the i16 query, i32 accumulators.
    pub(super) struct FineDot<'a> {
        pub simd: V3,
        pub row: &'a [RowChunk],
        pub hf: &'a [FineChunk],
    }

    impl pulp::WithSimd for FineDot<'_> {
        type Output = i32;

        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> i32 {
            let simd = self.simd;
            let flip = simd.sse2._mm_set1_epi8(-128);
            let zero = simd.avx._mm256_setzero_si256();
            let (mut a0, mut a1) = (zero, zero);
            for (x, y) in self.row.iter().zip(self.hf) {
                let [x0, x1]: [__m128i; 2] = pulp::cast(*x);
                let [y0, y1]: [__m256i; 2] = pulp::cast(*y);
                let x0 = simd
                    .avx2
                    ._mm256_cvtepi8_epi16(simd.sse2._mm_xor_si128(x0, flip));
                let x1 = simd
                    .avx2
                    ._mm256_cvtepi8_epi16(simd.sse2._mm_xor_si128(x1, flip));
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
                .map(|&v| i64::from(v) - 128)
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
                    assert_eq!(i64::from(got[j * n + i]) - 128 * sum, want);
                    let port = coarse_portable(&q.codes[i * c..(i + 1) * c], h);
                    assert_eq!(i64::from(port) - 128 * sum, want);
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
            let want: i64 = signed(i)
                .iter()
                .zip(hf.iter().flatten())
                .map(|(&a, &b)| a * i64::from(b))
                .sum();
            assert_eq!(q.fine_dot(i, &hf), want);
            assert_eq!(
                i64::from(fine_portable(&q.codes[i * c..(i + 1) * c], &hf)),
                want
            );
        }
        // Extreme codes everywhere: the largest possible sums still fit (fine: 127·Q·dp;
        // coarse: 255·63·dp for the largest accepted d).
        let top = vec![[q.qmax as i16; PAD]; c];
        let all = vec![[255u8; PAD]; c];
        assert_eq!(
            i64::from(fine_portable(&all, &top)),
            127 * q.qmax as i64 * (c * PAD) as i64
        );
        let dmax = 65_536usize;
        assert!(255 * 63 * padded(dmax) as i64 <= i64::from(i32::MAX));
        let all = vec![[255u8; PAD]; chunks(dmax)];
        let top = vec![[63i8; PAD]; chunks(dmax)];
        assert_eq!(
            i64::from(coarse_portable(&all, &top)),
            255 * 63 * padded(dmax) as i64
        );
    }
}

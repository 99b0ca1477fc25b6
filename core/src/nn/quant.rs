//! Integer prefilter for the exact nearest-neighbour search (issue 12).
//!
//! Every source row x is stored as i8 codes with a per-row scale, `a = s_x·q_x`
//! (s_x = max|x_l| / 127, q_x = round(x / s_x)); a query h is coded the same way with i16 codes
//! and s_h = max|h_l| / Q (Q ≤ 16383, small enough that the i32 sum cannot overflow), `b = s_h·q_h`.
//! The integer dot product q_x·q_h is exact, and with e_x = x − a, e_h = h − b,
//!
//! ```text
//! x·h − a·b = a·e_h + e_x·h,   |x·h − a·b| ≤ ‖a‖‖e_h‖ + ‖e_x‖‖h‖   (Cauchy–Schwarz),
//! ```
//!
//! so `‖x‖² + ‖h‖² − 2 s_x s_h (q_x·q_h) ± 2(‖a‖‖e_h‖ + ‖e_x‖‖h‖)` brackets the squared distance;
//! a relative margin γ(‖x‖² + ‖h‖²) covers every f64 rounding (norms, scales, the combination,
//! and the rounding of the exact distance itself). Rows whose lower bound is above the smallest
//! upper bound cannot win; every other row gets the exact f64 distance, ties to the lowest index.
//! The bounds are evaluated in f64 from integer dot products, so no input scale overflows them
//! (f32 values squared stay far inside the f64 range): no fallback is needed.
//!
//! Memory: n × ⌈d/32⌉·32 bytes of codes plus three f64 per row, about a quarter of the f32 rows.
//! Per query it reads those n·d bytes instead of 4·n·d.

/// Code padding (the SIMD kernel takes 32 codes per step; padding codes are zero).
const PAD: usize = 32;
/// Largest query code magnitude.
const MAX_QUERY_CODE: usize = 16383;

/// The i8 copy of one step's source rows with per-row error bounds.
#[derive(Debug, Clone)]
pub(super) struct Quant {
    /// Padded dimension (multiple of [`PAD`]).
    dp: usize,
    /// n × dp row codes.
    codes: Vec<i8>,
    /// s_x per row.
    scale: Vec<f64>,
    /// Upper bound on ‖x − s_x q_x‖ per row.
    err: Vec<f64>,
    /// Upper bound on ‖s_x q_x‖ per row.
    anorm: Vec<f64>,
    /// Query code magnitude Q.
    qmax: f64,
}

/// The coded query: scale, ‖e_h‖ bound, ‖h‖ (codes are in the caller's buffer).
#[derive(Debug, Clone, Copy)]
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

/// Padded code length for dimension d.
pub(super) fn padded(d: usize) -> usize {
    d.div_ceil(PAD) * PAD
}

impl Quant {
    /// Codes `rows` (n × d); `None` when d is so large that i32 sums could overflow.
    pub(super) fn build(rows: &[f32], n: usize, d: usize) -> Option<Quant> {
        let dp = padded(d);
        if d == 0 {
            return None;
        }
        // 127 · Q · dp ≤ 2³¹ − 1 (pairs of products are summed in i32 lanes).
        let qmax = MAX_QUERY_CODE.min((i32::MAX as usize) / (127 * dp));
        if qmax < 127 {
            return None;
        }
        let mut codes = vec![0i8; n * dp];
        let mut scale = vec![0.0f64; n];
        let mut err = vec![0.0f64; n];
        let mut anorm = vec![0.0f64; n];
        let u = f64::EPSILON;
        for (i, (x, c)) in rows
            .chunks_exact(d)
            .zip(codes.chunks_exact_mut(dp))
            .enumerate()
        {
            let m = x.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
            if !m.is_finite() {
                return None;
            }
            let s = m / 127.0;
            let (mut e2, mut a2) = (0.0f64, 0.0f64);
            if s > 0.0 {
                for (o, &v) in c.iter_mut().zip(x) {
                    let q = (f64::from(v) / s).round().clamp(-127.0, 127.0);
                    *o = q as i8;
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
            dp,
            codes,
            scale,
            err,
            anorm,
            qmax: qmax as f64,
        })
    }

    /// Padded dimension.
    pub(super) fn padded_dim(&self) -> usize {
        self.dp
    }

    /// Bytes of the codes and per-row bounds.
    pub(super) fn bytes(&self) -> usize {
        self.codes.len() + 8 * (self.scale.len() + self.err.len() + self.anorm.len())
    }

    /// Codes the query `h` into `hq` (length ≥ dp; the padding is zeroed). `None` for a
    /// non-finite query.
    pub(super) fn code_query(&self, h: &[f32], hq: &mut [i16]) -> Option<QueryCode> {
        let hq = hq.get_mut(..self.dp)?;
        let m = h.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
        if !m.is_finite() {
            return None;
        }
        let s = m / self.qmax;
        let (mut e2, mut h2) = (0.0f64, 0.0f64);
        hq.iter_mut().for_each(|o| *o = 0);
        for (o, &v) in hq.iter_mut().zip(h) {
            let v = f64::from(v);
            h2 += v * v;
            if s > 0.0 {
                let q = (v / s).round().clamp(-self.qmax, self.qmax);
                *o = q as i16;
                let e = v - s * q;
                e2 += e * e;
            } else {
                e2 += v * v;
            }
        }
        let u = f64::EPSILON;
        let grow = 1.0 + 4.0 * (h.len() as f64 + 4.0) * u;
        let norm = h2.sqrt() * grow;
        Some(QueryCode {
            scale: s,
            err: e2.sqrt() * grow + 2.0 * u * norm,
            norm,
            sq_norm: h2,
        })
    }

    /// Integer dot products `out[i] = q_x(i)·hq` for every row.
    pub(super) fn dots(&self, hq: &[i16], out: &mut [i32]) {
        let Some(hq) = hq.get(..self.dp) else { return };
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(simd) = x86::V3::try_new() {
                faer::traits::pulp::Simd::vectorize(
                    simd,
                    x86::Dots {
                        simd,
                        codes: &self.codes,
                        hq,
                        dp: self.dp,
                        out,
                    },
                );
                return;
            }
        }
        for (o, row) in out.iter_mut().zip(self.codes.chunks_exact(self.dp)) {
            *o = dot_portable(row, hq);
        }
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

/// The portable kernel (other targets and CPUs without AVX2). Written as pairs of i16
/// products, which wasm32 with simd128 compiles to `i16x8.extend_low_i8x16_s` +
/// `i32x4.extmul_low_i16x8_s` (checked with `--emit asm`); the plain one-product form compiles
/// to a 32-bit multiply per lane.
#[inline]
fn dot_portable(row: &[i8], hq: &[i16]) -> i32 {
    let mut acc = [0i32; 16];
    for (x, y) in row.chunks_exact(32).zip(hq.chunks_exact(32)) {
        for l in 0..16 {
            acc[l] += i32::from(x[2 * l]) * i32::from(y[2 * l])
                + i32::from(x[2 * l + 1]) * i32::from(y[2 * l + 1]);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__m128i, __m256i};
    use faer::traits::pulp::{self, Simd};

    pub(super) use pulp::x86::V3;

    /// AVX2 kernel: 16 codes sign-extended to i16, `vpmaddwd` against the i16 query, two i32
    /// accumulators (runtime-detected through pulp; no unsafe code here).
    pub(super) struct Dots<'a> {
        pub simd: V3,
        pub codes: &'a [i8],
        pub hq: &'a [i16],
        pub dp: usize,
        pub out: &'a mut [i32],
    }

    impl pulp::WithSimd for Dots<'_> {
        type Output = ();

        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) {
            let simd = self.simd;
            for (o, row) in self.out.iter_mut().zip(self.codes.chunks_exact(self.dp)) {
                let zero = simd.avx._mm256_setzero_si256();
                let (mut a0, mut a1) = (zero, zero);
                for (x, y) in row.chunks_exact(32).zip(self.hq.chunks_exact(32)) {
                    // Always 32 long (chunks_exact); the fallback is never taken.
                    let x: [i8; 32] = x.try_into().unwrap_or([0; 32]);
                    let y: [i16; 32] = y.try_into().unwrap_or([0; 32]);
                    let [x0, x1]: [__m128i; 2] = pulp::cast(x);
                    let [y0, y1]: [__m256i; 2] = pulp::cast(y);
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
                *o = s.iter().sum();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both kernels (the dispatched one and the portable one) give the exact integer sums,
    /// including at the extreme codes.
    #[test]
    fn kernels_are_exact() {
        let d = 100;
        let mut state = 3u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as i64
        };
        let rows: Vec<f32> = (0..40 * d).map(|_| (next() % 2001 - 1000) as f32).collect();
        let q = Quant::build(&rows, 40, d).unwrap();
        let mut hq = vec![0i16; q.padded_dim()];
        for (t, v) in hq.iter_mut().enumerate().take(d) {
            *v = match t % 3 {
                0 => 16383,
                1 => -16383,
                _ => (next() % 32767 - 16383) as i16,
            };
        }
        let mut got = vec![0i32; 40];
        q.dots(&hq, &mut got);
        for (i, row) in q.codes.chunks_exact(q.dp).enumerate() {
            let want: i64 = row
                .iter()
                .zip(&hq)
                .map(|(&a, &b)| i64::from(a) * i64::from(b))
                .sum();
            assert_eq!(i64::from(got[i]), want);
            assert_eq!(i64::from(dot_portable(row, &hq)), want);
        }
        // Extreme codes everywhere: the largest possible sum still fits.
        let all = vec![127i8; q.dp];
        let top = vec![q.qmax as i16; q.dp];
        assert_eq!(
            i64::from(dot_portable(&all, &top)),
            127 * q.qmax as i64 * q.dp as i64
        );
    }
}

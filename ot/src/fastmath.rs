//! Branch-free `exp` and `ln` for the solvers' elementwise loops: plain arithmetic and bit
//! operations only, so that a loop calling them vectorises when compiled for AVX2 (the callers
//! run them under [`arch`]`().dispatch`, pulp's run-time CPU dispatch).

const LOG2E: f64 = std::f64::consts::LOG2_E;
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // ln 2, high 32 bits (exact k * LN2_HI)
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // ln 2 - LN2_HI
const SHIFT: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52

/// `exp(x)` to ~1 ulp for `x <= 709`, 0 below -700; branch-free so loops vectorise.
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    let xc = x.clamp(-700.0, 709.0);
    let t = xc * LOG2E + SHIFT;
    let k = t - SHIFT;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    // No mul_add: without FMA in the target it is a slow libm call.
    // Taylor to degree 12 on |r| <= ln2 / 2 (truncation < 3e-16).
    let mut p: f64 = 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let kbits = t.to_bits().wrapping_sub(SHIFT.to_bits()) << 52;
    let y = f64::from_bits(p.to_bits().wrapping_add(kbits));
    if x < -700.0 { 0.0 } else { y }
}

pub(crate) fn arch() -> pulp::Arch {
    static ARCH: std::sync::OnceLock<pulp::Arch> = std::sync::OnceLock::new();
    *ARCH.get_or_init(pulp::Arch::new)
}

/// Runs `f` compiled for the best SIMD level of this CPU (pulp's run-time dispatch); mark the
/// closure `#[inline(always)]`.
///
/// Not `arch().dispatch(f)` directly: pulp calls a closure through `FnOnce::call_once`, a shim
/// that LLVM does not inline into the target-feature function once the body is large, so the
/// loop compiled for the baseline (SSE2) and ran 1.7x slower (the real-tail Dykstra solve:
/// 44 s vs 25 s). Called through `FnMut`, the closure's own body is what gets inlined.
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnMut() -> R) -> R {
    struct ByMut<F>(F);
    impl<R, F: FnMut() -> R> pulp::WithSimd for ByMut<F> {
        type Output = R;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(mut self, _simd: S) -> R {
            (self.0)()
        }
    }
    arch().dispatch(ByMut(f))
}

const SQRT_HALF: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// `ln(x)` for positive normal `x` to ~1 ulp (`x = 2^k m`, `m` in `[√½, √2)`,
/// `ln m = 2 atanh(s)`, `s = (m - 1) / (m + 1)`, `|s| <= 0.1716`, odd series to `s^21`:
/// truncation < 2e-18 relative). Zero, negative, subnormal, infinite and NaN inputs are not
/// handled here: callers pass them to [`ln_exact`].
#[inline(always)]
pub(crate) fn ln_normal(x: f64) -> f64 {
    let bits = x.to_bits();
    // Exponent k such that the mantissa lands in [√½, √2), biased by 1023 so that it comes
    // from a logical shift, and k as f64 by the 1.5·2^52 trick: unsigned 64-bit operations
    // only (AVX2 has no 64-bit arithmetic shift nor i64 -> f64 conversion, which kept this
    // loop scalar).
    let biased = bits
        .wrapping_sub(SQRT_HALF.to_bits())
        .wrapping_add(1023 << 52)
        >> 52;
    let k_shifted = biased.wrapping_sub(1023) << 52;
    let m = f64::from_bits(bits.wrapping_sub(k_shifted));
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    let mut p: f64 = 1.0 / 21.0;
    p = p * z + 1.0 / 19.0;
    p = p * z + 1.0 / 17.0;
    p = p * z + 1.0 / 15.0;
    p = p * z + 1.0 / 13.0;
    p = p * z + 1.0 / 11.0;
    p = p * z + 1.0 / 9.0;
    p = p * z + 1.0 / 7.0;
    p = p * z + 1.0 / 5.0;
    p = p * z + 1.0 / 3.0;
    let kf = f64::from_bits(SHIFT.to_bits().wrapping_sub(1023).wrapping_add(biased)) - SHIFT;
    // ln x = k ln2 + 2 s + 2 s z p, the large terms added last.
    let tail = 2.0 * s * z * p;
    kf * LN2_HI + (2.0 * s + (tail + kf * LN2_LO))
}

/// Whether [`ln_normal`] is valid for `x`.
#[inline(always)]
pub(crate) fn ln_ok(x: f64) -> bool {
    (f64::MIN_POSITIVE..f64::INFINITY).contains(&x)
}

/// `ln` of any value (libm), for the inputs [`ln_normal`] does not take.
#[inline(never)]
pub(crate) fn ln_exact(x: f64) -> f64 {
    x.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -700.0;
        while x < 700.0 {
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 4e-16, "worst relative error {worst}");
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn fast_ln_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = 1e-300f64;
        while x < 1e300 {
            for t in [x, x * 1.000_000_1, x * 0.999_999_9, 1.0 + 1e-9 * x.min(1e8)] {
                let want = t.ln();
                if !ln_ok(t) || want == 0.0 {
                    continue;
                }
                worst = worst.max((ln_normal(t) - want).abs() / want.abs());
            }
            x *= 1.37;
        }
        assert!(worst < 1e-15, "worst relative error {worst}");
        assert_eq!(ln_normal(1.0), 0.0);
        assert!(ln_ok(1.0) && !ln_ok(0.0) && !ln_ok(-1.0) && !ln_ok(f64::NAN) && !ln_ok(1e-310));
    }

    /// The exponent by unsigned operations equals the signed shift and `as f64` it replaced.
    #[test]
    fn ln_exponent_equals_the_signed_computation() {
        let mut x = f64::MIN_POSITIVE;
        while x < f64::MAX / 2.0 {
            for t in [x, f64::from_bits(x.to_bits() + 12345), x * 0.7, x * 1.41] {
                if !ln_ok(t) {
                    continue;
                }
                let k = (t.to_bits().wrapping_sub(SQRT_HALF.to_bits()) as i64) >> 52;
                let m = f64::from_bits(t.to_bits().wrapping_sub((k as u64) << 52));
                assert!((SQRT_HALF..std::f64::consts::SQRT_2).contains(&m), "{t}");
                let s = (m - 1.0) / (m + 1.0);
                let z = s * s;
                let mut p: f64 = 1.0 / 21.0;
                for c in [19.0, 17.0, 15.0, 13.0, 11.0, 9.0, 7.0, 5.0, 3.0] {
                    p = p * z + 1.0 / c;
                }
                let kf = k as f64;
                let want = kf * LN2_HI + (2.0 * s + (2.0 * s * z * p + kf * LN2_LO));
                assert_eq!(ln_normal(t).to_bits(), want.to_bits(), "{t}");
            }
            x *= 3.1;
        }
        assert_eq!(ln_normal(f64::MAX), f64::MAX.ln());
    }
}

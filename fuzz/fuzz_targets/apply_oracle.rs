//! Structured apply target: the fuzzer's bytes become the parameters of a small *valid*
//! artifact (built with `steermap::ArtifactBuilder`: dimas / mean-difference / regression;
//! per-token / majority / token-mean; Platt or not; F32/F16/BF16 sample storage; n ≤ 16, d ≤ 8,
//! ≤ 4 selected tokens, M ≤ 2) and of one call (finite block, α ∈ [0, 1]), plus optionally a
//! faulty call. `Prepared::apply` is compared with a brute-force oracle written here.
//!
//! # The oracle
//!
//! * Gate (§6.2/§6.3) and nearest neighbour (§6.4) are decided **exactly**: every quantity is a
//!   sum of products of two f32 values (`w·h + b`; ‖h − x‖² = Σ h² − 2hx + x²), which [`Exact`]
//!   accumulates without rounding in 640-bit fixed point (scale 2⁻²⁹⁸, the smallest exponent of
//!   a product of two f32). Token-mean compares Σ_p w·H_p + |T|·b with 0 (same sign as the
//!   mean's score).
//! * The core evaluates in f64 (spec 1.1 §6.7 requires f64), so a decision may differ from the
//!   exact one only within f64 rounding (§6.7; 1.1 §6.4: "near-ties within rounding may go either
//!   way"). The oracle therefore computes, for each decision, a rigorous bound on the f64
//!   evaluation error (standard recursive-summation bounds, γ_k ≈ k·u, u = 2⁻⁵³, doubled for
//!   safety) and accepts either outcome only inside it. Outside the bound the core must agree
//!   with the exact decision. Exact duplicate source rows always tie (1.1 §6.4): the lowest
//!   index among equal rows must win.
//! * In *grid mode* every artifact and input value is a multiple of 1/8 with magnitude ≤ 32, so
//!   all f64 arithmetic of the core is exact: there every decision must equal the exact one
//!   (exact ties to the lowest index, `s = 0` does not fire), except the Platt boundary
//!   ln(1/t − 1) (a libm value) and token-mean with |T| = 3 (1/3 is rounded).
//! * Maps (§6.4): the value is computed in f64 and compared with the core's f32 with the
//!   tolerance ½ ulp_f32 (the one final rounding the core documents; `ulp32` returns twice the
//!   ulp, so ½·ulp32 is one ulp, a margin for binade edges) + an f64 error bound of the
//!   formula (a few u times the magnitudes involved; bounds are per formula below). A result
//!   beyond the f32 range must be ±Inf (§6.8) exactly when the f64 value is past the rounding
//!   threshold 2¹²⁸ − 2¹⁰³ (within the same bound).
//!
//! # Exact invariants (no tolerance)
//!
//! * §6.1: a faulty call fails with the first failing check's code and leaves the block
//!   bit-for-bit unchanged.
//! * §6.3: tokens outside T and unsteered tokens are bit-for-bit unchanged; the steered list is
//!   strictly increasing and ⊂ T; majority/token-mean steer all of T or nothing.
//! * §6.5: α = 0 leaves the whole block bit-for-bit unchanged (the steered set is still
//!   reported); α = 1 with dimas writes exactly the image row's bits.
//! * dimas with 0 < α < 1: every output lies between h and y (monotone rounding).
//! * A second call with a fresh `Scratch::default()` (grown on demand) gives identical bits.
#![no_main]

use libfuzzer_sys::arbitrary::{Result as AResult, Unstructured};
use libfuzzer_sys::fuzz_target;
use steermap::manifest::{Aggregation, Calibration, FEATURE_HALF_PRECISION, Method};
use steermap::{ArtifactBuilder, Dtype, ErrorCode, Prepared, Scratch, StepMap};

const U: f64 = f64::EPSILON / 2.0; // 2⁻⁵³
/// Finite f64 values at or beyond this magnitude round to ±Inf in f32 (round to nearest even).
const F32_OVERFLOW: f64 = 340_282_356_779_733_661_637_539_395_458_142_568_448.0; // 2¹²⁸ − 2¹⁰³

// ---------------------------------------------------------------------------------------------
// Exact arithmetic: sums of products of two f32 values.

const LIMBS: usize = 10;
const FRAC: i32 = 298;

/// A two's-complement fixed-point number, value = limbs × 2⁻²⁹⁸. Products of two f32 are
/// < 2²⁵⁶ and multiples of 2⁻²⁹⁸, so with a few hundred terms everything stays below 2⁵⁷⁰.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
struct Exact([u64; LIMBS]);

fn decompose(x: f32) -> (bool, u64, i32) {
    let b = x.to_bits();
    let e = ((b >> 23) & 0xff) as i32;
    let f = u64::from(b & 0x7f_ffff);
    if e == 0 {
        (b >> 31 == 1, f, -149)
    } else {
        (b >> 31 == 1, f | 0x80_0000, e - 150)
    }
}

impl Exact {
    const ZERO: Exact = Exact([0; LIMBS]);

    fn add_limbs(&mut self, t: &[u64; LIMBS]) {
        let mut carry = 0u128;
        for (a, &b) in self.0.iter_mut().zip(t) {
            let s = u128::from(*a) + u128::from(b) + carry;
            *a = s as u64;
            carry = s >> 64;
        }
    }

    fn neg(&self) -> Exact {
        let mut out = Exact(self.0.map(|l| !l));
        let mut one = [0u64; LIMBS];
        one[0] = 1;
        out.add_limbs(&one);
        out
    }

    /// self += k·a·b exactly.
    fn add_product(&mut self, a: f32, b: f32, k: i64) {
        let (sa, ma, ea) = decompose(a);
        let (sb, mb, eb) = decompose(b);
        if ma == 0 || mb == 0 || k == 0 {
            return;
        }
        let mag = u128::from(ma) * u128::from(mb) * u128::from(k.unsigned_abs());
        let shift = (ea + eb + FRAC) as u32;
        let (idx, bit) = ((shift / 64) as usize, shift % 64);
        let v = mag << bit;
        let mut t = [0u64; LIMBS];
        t[idx] = v as u64;
        t[idx + 1] = (v >> 64) as u64;
        let mut term = Exact(t);
        if sa ^ sb ^ (k < 0) {
            term = term.neg();
        }
        self.add_limbs(&term.0);
    }

    fn sub(&self, o: &Exact) -> Exact {
        let mut out = *self;
        out.add_limbs(&o.neg().0);
        out
    }

    fn is_neg(&self) -> bool {
        self.0[LIMBS - 1] >> 63 == 1
    }

    fn is_zero(&self) -> bool {
        self.0.iter().all(|&l| l == 0)
    }

    /// −1, 0 or 1.
    fn signum(&self) -> i32 {
        if self.is_neg() {
            -1
        } else if self.is_zero() {
            0
        } else {
            1
        }
    }

    /// An approximation (relative error ≤ 2⁻⁵²).
    fn to_f64(&self) -> f64 {
        let (neg, mag) = if self.is_neg() {
            (true, self.neg())
        } else {
            (false, *self)
        };
        let Some(i) = mag.0.iter().rposition(|&l| l != 0) else {
            return 0.0;
        };
        let lo = if i > 0 { mag.0[i - 1] } else { 0 };
        let base = mag.0[i] as f64 * 18_446_744_073_709_551_616.0 + lo as f64;
        let e = 64 * (i as i32 - 1) - FRAC;
        let v = base * f64::from_bits(((e + 1023) as u64) << 52);
        if neg { -v } else { v }
    }
}

/// Σ a_i b_i + c exactly (c as c × 1 × k).
fn exact_dot(a: &[f32], b: &[f32]) -> Exact {
    let mut acc = Exact::ZERO;
    for (&x, &y) in a.iter().zip(b) {
        acc.add_product(x, y, 1);
    }
    acc
}

fn exact_dist(h: &[f32], x: &[f32]) -> Exact {
    let mut acc = Exact::ZERO;
    for (&a, &b) in h.iter().zip(x) {
        acc.add_product(a, a, 1);
        acc.add_product(a, b, -2);
        acc.add_product(b, b, 1);
    }
    acc
}

// ---------------------------------------------------------------------------------------------
// Input generation.

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Values {
    /// Multiples of 1/4 in [−32, 32): all core arithmetic is exact.
    Grid,
    /// Any finite f32.
    Raw,
    /// Random mantissa, exponent in [−12, 12].
    Moderate,
}

fn value(u: &mut Unstructured<'_>, mode: Values) -> AResult<f32> {
    Ok(match mode {
        Values::Grid => f32::from(u.arbitrary::<i8>()?) / 4.0,
        Values::Raw => {
            let v = f32::from_bits(u.arbitrary::<u32>()?);
            if v.is_finite() { v } else { 0.0 }
        }
        Values::Moderate => {
            let m = f32::from(u.arbitrary::<i16>()?) / 32768.0;
            let e = u.int_in_range(-12i32..=12)?;
            m * 2f32.powi(e)
        }
    })
}

fn values(u: &mut Unstructured<'_>, mode: Values, n: usize) -> AResult<Vec<f32>> {
    (0..n).map(|_| value(u, mode)).collect()
}

/// Clamps to what `dtype` stores finitely (F16 ≤ 65504; BF16 rounding of values near f32::MAX
/// would overflow).
fn storable(v: f32, dtype: Dtype) -> f32 {
    match dtype {
        Dtype::F16 => v.clamp(-65504.0, 65504.0),
        Dtype::BF16 => v.clamp(-3.38e38, 3.38e38),
        _ => v,
    }
}

// ---------------------------------------------------------------------------------------------
// Tolerances.

fn ulp32(x: f64) -> f64 {
    let a = x.abs().min(f64::from(f32::MAX));
    if a < f64::from(f32::MIN_POSITIVE) {
        return f64::from_bits(((-149i64 + 1023) as u64) << 52);
    }
    let e = a.log2().floor() as i64;
    // 2^(e − 22): twice the ulp 2^(e − 23), so that a log2 rounded across a binade edge, or a
    // result that rounded up into the next binade, is still covered.
    f64::from_bits(((e - 23 + 1 + 1023) as u64) << 52)
}

/// The core's f32 `got` equals the real value whose f64 approximation is `r`, with f64 error at
/// most `err`, rounded once to f32.
fn close(got: f32, r: f64, err: f64) -> bool {
    if got.is_infinite() {
        return got.is_sign_positive() == (r > 0.0) && r.abs() + err >= F32_OVERFLOW;
    }
    if got.is_nan() {
        return false;
    }
    let g = f64::from(got);
    (g - r).abs() <= 0.5 * ulp32(r.abs().max(g.abs())) + err
        && (r.abs() - err < F32_OVERFLOW)
}

// ---------------------------------------------------------------------------------------------
// One decision of the gate: Some(true/false) when the core must decide so, None when f64
// rounding may decide either way.

struct GateCfg {
    calibration: Calibration,
    boundary: f64,
    exact_arith: bool,
}

/// `s` exact (as a sign and an approximation), `err` the bound on the core's f64 error of s.
fn decide(cfg: &GateCfg, s: &Exact, s_scale: f64, err: f64, a: f32, b: f32) -> Option<bool> {
    match cfg.calibration {
        Calibration::None => {
            let sign = s.signum();
            if cfg.exact_arith {
                return Some(sign > 0);
            }
            let approx = s.to_f64() * s_scale;
            if approx.abs() <= err + 4.0 * U * approx.abs() {
                None
            } else {
                Some(sign > 0)
            }
        }
        Calibration::Platt => {
            // s (exact, as f64: in grid mode the approximation is exact), then z = A·s + B as
            // the core computes it; the boundary ln(1/t − 1) is a libm value, so allow its
            // rounding (and that of 1/t − 1, relative u/(t·|1/t − 1|)) on every mode.
            let sv = s.to_f64() * s_scale;
            let (a, b) = (f64::from(a), f64::from(b));
            let z = a * sv + b;
            let t_inv_minus_1 = (cfg.boundary).exp();
            let bnd_err = 4.0 * U * (1.0 + cfg.boundary.abs())
                + 4.0 * U * (1.0 + 1.0 / t_inv_minus_1.max(f64::MIN_POSITIVE));
            if cfg.exact_arith && cfg.boundary == 0.0 {
                // t = 0.5: ln(1) = 0 exactly and z is exact in f64 on the grid.
                return Some(z < 0.0);
            }
            let s_err = if cfg.exact_arith { 0.0 } else { err + 4.0 * U * sv.abs() };
            let z_err = a.abs() * s_err + 4.0 * U * ((a * sv).abs() + b.abs()) + bnd_err;
            if (z - cfg.boundary).abs() <= z_err {
                None
            } else {
                Some(z < cfg.boundary)
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------

struct Case {
    #[allow(dead_code)]
    method: Method,
    d: usize,
    steps: usize,
    tokens: Vec<usize>,
    n_tokens: usize,
    aggregation: Aggregation,
    calibration: Calibration,
    threshold: f64,
    dtype: Dtype,
    mode: Values,
}

fn build(u: &mut Unstructured<'_>) -> AResult<Option<(Case, steermap::Artifact)>> {
    let method = *u.choose(&[Method::Dimas, Method::MeanDifference, Method::Regression])?;
    let d = u.int_in_range(1usize..=8)?;
    let steps = u.int_in_range(1usize..=2)?;
    let count = u.int_in_range(1usize..=4)?;
    let mut tokens = Vec::with_capacity(count);
    let mut next = u.int_in_range(0usize..=2)?;
    for _ in 0..count {
        tokens.push(next);
        next += 1 + u.int_in_range(0usize..=1)?;
    }
    let n_tokens = tokens[count - 1] + 1 + u.int_in_range(0usize..=1)?;
    let aggregation = *u.choose(Aggregation::ALL)?;
    let calibration = *u.choose(Calibration::ALL)?;
    let threshold = match u.int_in_range(0u8..=3)? {
        0 | 1 => 0.5,
        2 => *u.choose(&[0.1, 0.25, 0.75, 0.9, 1e-6, 1.0 - 1e-9])?,
        _ => (f64::from(u.arbitrary::<u32>()?) + 1.0) / 4_294_967_297.0,
    };
    let dtype = if method == Method::Dimas {
        *u.choose(&[Dtype::F32, Dtype::F16, Dtype::BF16])?
    } else {
        Dtype::F32
    };
    let mode = *u.choose(&[Values::Grid, Values::Grid, Values::Raw, Values::Moderate])?;

    let mut b = ArtifactBuilder::new(method, d, steps, &tokens);
    {
        let m = b.manifest_mut();
        m.gate.aggregation = aggregation;
        m.gate.calibration = calibration;
        m.gate.threshold = threshold;
        if dtype != Dtype::F32 {
            m.requires.push(FEATURE_HALF_PRECISION.to_owned());
        }
    }
    for s in 0..steps {
        let w = values(u, mode, d)?;
        let bias = value(u, mode)?;
        b.gate(s, w, bias);
        if calibration == Calibration::Platt {
            let (pa, pb) = (value(u, mode)?, value(u, mode)?);
            b.platt(s, pa, pb);
        }
        match method {
            Method::Dimas => {
                let n = u.int_in_range(1usize..=16)?;
                let mut source = Vec::with_capacity(n * d);
                for i in 0..n {
                    // Sometimes an exact duplicate of an earlier row (an exact tie).
                    if i > 0 && u.ratio(1u8, 6)? {
                        let j = u.int_in_range(0..=i - 1)?;
                        let row: Vec<f32> = source[j * d..(j + 1) * d].to_vec();
                        source.extend(row);
                    } else {
                        for _ in 0..d {
                            source.push(storable(value(u, mode)?, dtype));
                        }
                    }
                }
                let image: Vec<f32> = (0..n * d)
                    .map(|_| value(u, mode).map(|v| storable(v, dtype)))
                    .collect::<AResult<_>>()?;
                b.dimas_dtype(s, dtype, source, image);
            }
            Method::MeanDifference => {
                let shift = values(u, mode, d)?;
                b.shift(s, shift);
            }
            Method::Regression => {
                let mut w = values(u, mode, d)?;
                if w.iter().all(|&v| v == 0.0) {
                    w[0] = 1.0;
                }
                let (rb, s_star) = (value(u, mode)?, value(u, mode)?);
                b.regression(s, w, rb, s_star);
            }
        }
    }
    let artifact = b.build().unwrap_or_else(|e| panic!("a valid artifact was rejected: {e}"));
    Ok(Some((
        Case {
            method,
            d,
            steps,
            tokens,
            n_tokens,
            aggregation,
            calibration,
            threshold,
            dtype,
            mode,
        },
        artifact,
    )))
}

fn block(
    u: &mut Unstructured<'_>,
    case: &Case,
    artifact: &steermap::Artifact,
    step: usize,
) -> AResult<Vec<f32>> {
    let d = case.d;
    let source = match &artifact.steps()[step].map {
        StepMap::Dimas { source, .. } => Some(source),
        _ => None,
    };
    let mut h = Vec::with_capacity(case.n_tokens * d);
    for _ in 0..case.n_tokens {
        let choice = u.int_in_range(0u8..=3)?;
        match (source, choice) {
            (Some(src), 1) => {
                // An exact copy of a source row.
                let i = u.int_in_range(0..=src.rows() - 1)?;
                h.extend_from_slice(src.row(i));
            }
            (Some(src), 2) => {
                // The midpoint of two source rows: an exact tie whenever it is exact.
                let i = u.int_in_range(0..=src.rows() - 1)?;
                let j = u.int_in_range(0..=src.rows() - 1)?;
                h.extend(src.row(i).iter().zip(src.row(j)).map(|(&a, &b)| {
                    let m = (f64::from(a) + f64::from(b)) / 2.0;
                    m as f32
                }));
            }
            (Some(src), 3) => {
                // A source row, one coordinate nudged.
                let i = u.int_in_range(0..=src.rows() - 1)?;
                let k = u.int_in_range(0..=d - 1)?;
                let delta = value(u, case.mode)?;
                h.extend(src.row(i).iter().enumerate().map(|(l, &v)| {
                    if l == k {
                        let n = v + delta;
                        if n.is_finite() { n } else { v }
                    } else {
                        v
                    }
                }));
            }
            _ => {
                for _ in 0..d {
                    h.push(value(u, case.mode)?);
                }
            }
        }
    }
    Ok(h)
}

fn alpha(u: &mut Unstructured<'_>) -> AResult<f32> {
    Ok(match u.int_in_range(0u8..=5)? {
        0 => 0.0,
        1 => 1.0,
        2 => *u.choose(&[0.5, 0.25, f32::from_bits(1), 1.0 - f32::EPSILON / 2.0, -0.0])?,
        _ => {
            let v = f32::from_bits(u.arbitrary::<u32>()? & 0x3fff_ffff);
            if v <= 1.0 { v } else { v.fract() }
        }
    })
}

fn run(u: &mut Unstructured<'_>) -> AResult<()> {
    let Some((case, artifact)) = build(u)? else {
        return Ok(());
    };
    let prepared = Prepared::new(&artifact);
    let mut scratch = prepared.scratch();
    let step = u.int_in_range(0..=case.steps - 1)?;
    let input = block(u, &case, &artifact, step)?;
    let a = alpha(u)?;
    let d = case.d;
    let grid = case.mode == Values::Grid;

    // A faulty call first: the first failing §6.1 check decides; the block stays unchanged.
    let faults = u.arbitrary::<u8>()?;
    if faults & 0x1f != 0 && faults & 0x80 != 0 {
        let bad_alpha = faults & 1 != 0;
        let bad_step = faults & 2 != 0;
        let bad_len = faults & 4 != 0;
        let bad_token = faults & 8 != 0;
        let bad_value = faults & 16 != 0;
        let fa = if bad_alpha {
            *u.choose(&[f32::NAN, -1e-45, 1.0 + f32::EPSILON, f32::INFINITY, -1.0])?
        } else {
            a
        };
        let fstep = if bad_step { case.steps + u.int_in_range(0usize..=3)? } else { step };
        // A block for `ft` tokens: fewer than max(T) + 1 when bad_token.
        let ft = if bad_token { u.int_in_range(0..=case.tokens[case.tokens.len() - 1])? } else { case.n_tokens };
        let mut fb: Vec<f32> = (0..ft * d).map(|i| input.get(i).copied().unwrap_or(0.5)).collect();
        if bad_len {
            if u.arbitrary::<bool>()? || fb.is_empty() {
                fb.push(0.0);
            } else {
                fb.pop();
            }
        }
        if bad_value && !fb.is_empty() {
            let i = u.int_in_range(0..=fb.len() - 1)?;
            fb[i] = *u.choose(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY])?;
        }
        let expected = if bad_alpha {
            Some(ErrorCode::InvalidAlpha)
        } else if bad_step {
            Some(ErrorCode::StepOutOfRange)
        } else if bad_len {
            Some(ErrorCode::HiddenSizeMismatch)
        } else if bad_token {
            Some(ErrorCode::TokenOutOfRange)
        } else if bad_value && !fb.is_empty() {
            Some(ErrorCode::NonFiniteInput)
        } else {
            None
        };
        if let Some(code) = expected {
            let before: Vec<u32> = fb.iter().map(|v| v.to_bits()).collect();
            let got = prepared.apply(&mut scratch, fstep, &mut fb, ft, fa);
            assert_eq!(got.err().map(|e| e.code()), Some(code), "faults {faults:#x}");
            let after: Vec<u32> = fb.iter().map(|v| v.to_bits()).collect();
            assert_eq!(before, after, "an error changed the block");
        }
    }

    // The valid call.
    let mut out = input.clone();
    let steered = prepared
        .apply(&mut scratch, step, &mut out, case.n_tokens, a)
        .unwrap_or_else(|e| panic!("a valid call failed: {e}"))
        .to_vec();
    // Same bits with a fresh, empty scratch.
    let mut out2 = input.clone();
    let mut fresh = Scratch::default();
    let steered2 = prepared
        .apply(&mut fresh, step, &mut out2, case.n_tokens, a)
        .expect("the same call")
        .to_vec();
    assert_eq!(steered, steered2);
    assert!(out.iter().zip(&out2).all(|(x, y)| x.to_bits() == y.to_bits()));

    // §6.6: strictly increasing, within T.
    assert!(steered.windows(2).all(|w| w[0] < w[1]), "steered not sorted: {steered:?}");
    assert!(steered.iter().all(|p| case.tokens.contains(p)), "steered outside T");

    // §6.2/§6.3: the gate.
    let st = &artifact.steps()[step];
    let (gw, gb) = (&st.gate.weight, st.gate.bias);
    let (pa, pb) = st.gate.platt.map_or((0.0, 0.0), |p| (p.a, p.b));
    let t_len = case.tokens.len();
    let cfg = GateCfg {
        calibration: case.calibration,
        boundary: (1.0 / case.threshold - 1.0).ln(),
        exact_arith: grid && (case.aggregation != Aggregation::TokenMean || t_len != 3),
    };
    let row = |p: usize| &input[p * d..(p + 1) * d];
    let abs_dot = |w: &[f32], h: &[f32]| -> f64 {
        w.iter().zip(h).map(|(&a, &b)| (f64::from(a) * f64::from(b)).abs()).sum()
    };
    // Mean of the selected tokens and its magnitudes, for token-mean (f64, sequential).
    let mut mean = vec![0.0f64; d];
    let mut mean_abs = vec![0.0f64; d];
    for &p in &case.tokens {
        for l in 0..d {
            mean[l] += f64::from(row(p)[l]);
            mean_abs[l] += f64::from(row(p)[l]).abs();
        }
    }
    mean.iter_mut().for_each(|m| *m /= t_len as f64);
    mean_abs.iter_mut().for_each(|m| *m /= t_len as f64);
    // Bound on the core's f64 error of w·h̄ + b (mean: |T| additions and a rounded 1/|T|;
    // then d rounded products and d additions).
    let mean_score_err = |w: &[f32], b: f32| -> f64 {
        let k = (d + t_len + 6) as f64;
        2.0 * k * U * (w.iter().zip(&mean_abs).map(|(&a, &m)| f64::from(a).abs() * m).sum::<f64>()
            + f64::from(b).abs())
    };
    match case.aggregation {
        Aggregation::TokenMean => {
            let mut acc = Exact::ZERO;
            for &p in &case.tokens {
                acc.add_product(gb, 1.0, 1);
                for (&w, &h) in gw.iter().zip(row(p)) {
                    acc.add_product(w, h, 1);
                }
            }
            let err = mean_score_err(gw, gb);
            let want = decide(&cfg, &acc, 1.0 / t_len as f64, err, pa, pb);
            let all = steered == case.tokens;
            assert!(all || steered.is_empty(), "token-mean steers all or nothing");
            if let Some(w) = want {
                assert_eq!(all, w, "token-mean gate decision");
            }
        }
        _ => {
            let mut definite = Vec::new();
            for &p in &case.tokens {
                let mut acc = exact_dot(gw, row(p));
                acc.add_product(gb, 1.0, 1);
                let err = 2.0 * (d + 2) as f64 * U * (abs_dot(gw, row(p)) + f64::from(gb).abs());
                definite.push(decide(&cfg, &acc, 1.0, err, pa, pb));
            }
            if case.aggregation == Aggregation::PerToken {
                for (&p, want) in case.tokens.iter().zip(&definite) {
                    if let Some(w) = want {
                        assert_eq!(steered.contains(&p), *w, "per-token gate at token {p}");
                    }
                }
            } else {
                let all = steered == case.tokens;
                assert!(all || steered.is_empty(), "majority steers all or nothing");
                let c_min = definite.iter().filter(|x| **x == Some(true)).count();
                let c_max = definite.iter().filter(|x| **x != Some(false)).count();
                if all {
                    assert!(2 * c_max > t_len, "majority fired with at most {c_max} of {t_len}");
                } else {
                    assert!(2 * c_min <= t_len, "majority did not fire with {c_min} of {t_len}");
                }
            }
        }
    }

    // Unsteered tokens (and every token when α = 0) are bit-for-bit unchanged.
    for p in 0..case.n_tokens {
        if a == 0.0 || !steered.contains(&p) {
            let same = out[p * d..(p + 1) * d]
                .iter()
                .zip(row(p))
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "token {p} changed (α = {a}, steered {steered:?})");
        }
    }
    if a == 0.0 {
        return Ok(());
    }
    let alpha = f64::from(a);

    // §6.4: the maps.
    for &p in &steered {
        let h = row(p);
        let got = &out[p * d..(p + 1) * d];
        match &st.map {
            StepMap::Dimas { source, image, .. } => {
                let n = source.rows();
                let dists: Vec<Exact> = (0..n).map(|i| exact_dist(h, source.row(i))).collect();
                let mut best = 0;
                for i in 1..n {
                    if dists[i].sub(&dists[best]).is_neg() {
                        best = i;
                    }
                }
                let dbest = dists[best].to_f64();
                // Candidates the core may pick: the exact argmin, or (outside grid mode) a row
                // within f64 rounding of it; never a row with an equal lower-index duplicate.
                let tol = 4.0 * (d + 4) as f64 * U;
                let candidates: Vec<usize> = (0..n)
                    .filter(|&i| {
                        let first_of_dups = (0..i).all(|k| source.row(k) != source.row(i));
                        let ok = if grid {
                            i == best
                        } else {
                            i == best || dists[i].to_f64() - dbest <= tol * dists[i].to_f64()
                        };
                        ok && (first_of_dups || i == best)
                    })
                    .collect();
                let matches = |i: usize| -> bool {
                    let y = image.row(i);
                    if a == 1.0 {
                        return got.iter().zip(y).all(|(g, y)| g.to_bits() == y.to_bits());
                    }
                    got.iter().zip(h).zip(y).all(|((&g, &hv), &yv)| {
                        let (hv, yv) = (f64::from(hv), f64::from(yv));
                        let r = (1.0 - alpha) * hv + alpha * yv;
                        let err = 8.0 * U * (hv.abs() + yv.abs() + r.abs());
                        let (lo, hi) = (hv.min(yv), hv.max(yv));
                        close(g, r, err) && (lo..=hi).contains(&f64::from(g))
                    })
                };
                assert!(
                    candidates.iter().any(|&i| matches(i)),
                    "dimas token {p}: output {got:?} matches no candidate {candidates:?} (exact argmin {best}, α = {a}, dtype {:?})",
                    case.dtype
                );
            }
            StepMap::MeanDifference { shift } => {
                for l in 0..d {
                    let (hv, dv) = (f64::from(h[l]), f64::from(shift[l]));
                    let r = hv + alpha * dv;
                    let err = 4.0 * U * (hv.abs() + (alpha * dv).abs());
                    assert!(close(got[l], r, err), "mean-difference token {p} dim {l}: {} vs {r}", got[l]);
                }
            }
            StepMap::Regression { weight, bias, target } => {
                let w = weight;
                let norm2: f64 = w.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
                let (s_hat, s_err, s_abs) = if case.aggregation == Aggregation::TokenMean {
                    let s: f64 = w.iter().zip(&mean).map(|(&a, &m)| f64::from(a) * m).sum::<f64>()
                        + f64::from(*bias);
                    let abs: f64 = w.iter().zip(&mean_abs).map(|(&a, &m)| f64::from(a).abs() * m).sum::<f64>()
                        + f64::from(*bias).abs();
                    (s, mean_score_err(w, *bias), abs)
                } else {
                    let s: f64 = w.iter().zip(h).map(|(&a, &b)| f64::from(a) * f64::from(b)).sum::<f64>()
                        + f64::from(*bias);
                    let abs = abs_dot(w, h) + f64::from(*bias).abs();
                    (s, 2.0 * (d + 2) as f64 * U * abs, abs)
                };
                let num = f64::from(*target) - s_hat;
                // Error of the numerator: the score's bound (core and oracle each), the
                // subtraction; then the relative error of 1/‖w‖², the products and the sum.
                let num_err = 2.0 * s_err + 4.0 * U * (s_abs + f64::from(*target).abs());
                let rel = (2 * d + 12) as f64 * U;
                for l in 0..d {
                    let hv = f64::from(h[l]);
                    let step_l = alpha * num * f64::from(w[l]) / norm2;
                    let r = hv + step_l;
                    let coef = alpha * f64::from(w[l]).abs() / norm2;
                    let err = coef * (num_err + rel * num.abs()) + 4.0 * U * (hv.abs() + r.abs());
                    assert!(
                        close(got[l], r, err),
                        "regression token {p} dim {l}: {} vs {r} (err {err})",
                        got[l]
                    );
                }
            }
        }
    }
    Ok(())
}

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    let _ = run(&mut u);
});

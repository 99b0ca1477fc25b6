//! Conformance runner for `spec/vectors` (spec §10).
//!
//! [`run`] takes the bytes of `manifest.json` and a closure that loads a file by its path
//! relative to the vectors directory, so it works natively, in tests and in WebAssembly.

use serde::Deserialize;

use crate::artifact::Artifact;
use crate::error::{Error, ErrorCode};
use crate::runtime::Steerer;
use crate::tensor::f32s_from_le;

/// The `manifest.json` of a conformance directory (§10.1).
#[derive(Debug, Clone, Deserialize)]
pub struct VectorManifest {
    /// `steermap-conformance`.
    pub format: String,
    /// Spec version the vectors test.
    pub spec_version: String,
    /// Default tolerances.
    #[serde(default)]
    pub defaults: Tolerances,
    /// The cases.
    pub cases: Vec<Case>,
}

/// `atol`/`rtol` (§10.3).
#[derive(Debug, Clone, Copy, Deserialize)]
pub struct Tolerances {
    /// Absolute tolerance.
    #[serde(default = "default_atol")]
    pub atol: f64,
    /// Relative tolerance.
    #[serde(default = "default_rtol")]
    pub rtol: f64,
}

fn default_atol() -> f64 {
    1e-5
}
fn default_rtol() -> f64 {
    1e-4
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            atol: default_atol(),
            rtol: default_rtol(),
        }
    }
}

/// Expected outcome of loading a case's artifact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Expect {
    /// The artifact loads (and passes deep validation when `deep`).
    Valid,
    /// Loading (with deep validation when `deep`) fails with `error`.
    Invalid,
}

/// One case of `manifest.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Case {
    /// Case id.
    pub id: String,
    /// Spec clause tested.
    #[serde(default)]
    pub clause: Option<String>,
    /// Description.
    #[serde(default)]
    pub description: Option<String>,
    /// Artifact path, relative to the vectors directory.
    pub artifact: String,
    /// `valid` or `invalid`.
    pub expect: Expect,
    /// Error code for invalid cases.
    #[serde(default)]
    pub error: Option<String>,
    /// Whether deep validation (§4.4) applies.
    #[serde(default)]
    pub deep: bool,
    /// Calls file (msgpack), relative path.
    #[serde(default)]
    pub calls: Option<String>,
    /// Per-case absolute tolerance.
    #[serde(default)]
    pub atol: Option<f64>,
    /// Per-case relative tolerance.
    #[serde(default)]
    pub rtol: Option<f64>,
}

/// One call of a calls file (§10.2).
#[derive(Debug, Clone, Deserialize)]
pub struct Call {
    /// Step m (any msgpack integer).
    #[serde(deserialize_with = "de_int")]
    pub step: i128,
    /// n_tokens (any msgpack integer).
    #[serde(deserialize_with = "de_int")]
    pub n_tokens: i128,
    /// α (float 64).
    pub alpha: f64,
    /// f32 little-endian block.
    #[serde(with = "serde_bytes")]
    pub hidden: Vec<u8>,
    /// Expected error code.
    #[serde(default)]
    pub error: Option<String>,
    /// Expected block after the call (f32 little-endian).
    #[serde(default, with = "serde_bytes")]
    pub expected: Option<Vec<u8>>,
    /// Expected steered tokens.
    #[serde(default)]
    pub steered: Option<Vec<i64>>,
}

fn de_int<'de, D: serde::Deserializer<'de>>(de: D) -> Result<i128, D::Error> {
    struct V;
    impl serde::de::Visitor<'_> for V {
        type Value = i128;
        fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.write_str("an integer")
        }
        fn visit_i64<E>(self, v: i64) -> Result<i128, E> {
            Ok(i128::from(v))
        }
        fn visit_u64<E>(self, v: u64) -> Result<i128, E> {
            Ok(i128::from(v))
        }
    }
    de.deserialize_any(V)
}

/// Result of one case.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaseResult {
    /// Case id.
    pub id: String,
    /// Whether it passed.
    pub passed: bool,
    /// Failure explanation (empty when passed).
    pub message: String,
}

/// Result of a whole run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Report {
    /// Per-case results, in manifest order.
    pub cases: Vec<CaseResult>,
}

impl Report {
    /// Number of passing cases.
    pub fn passed(&self) -> usize {
        self.cases.iter().filter(|c| c.passed).count()
    }

    /// Number of failing cases.
    pub fn failed(&self) -> usize {
        self.cases.len() - self.passed()
    }

    /// The failing cases.
    pub fn failures(&self) -> impl Iterator<Item = &CaseResult> {
        self.cases.iter().filter(|c| !c.passed)
    }

    /// `N passed, N failed`.
    pub fn summary(&self) -> String {
        format!("{} passed, {} failed", self.passed(), self.failed())
    }
}

/// Parses `manifest.json`.
pub fn parse_manifest(bytes: &[u8]) -> Result<VectorManifest, Error> {
    let m: VectorManifest = serde_json::from_slice(bytes)
        .map_err(|e| Error::invalid_manifest(format!("conformance manifest.json: {e}")))?;
    if m.format != "steermap-conformance" {
        return Err(Error::unsupported_format(format!(
            "conformance manifest.json has format {:?}, expected \"steermap-conformance\"",
            m.format
        )));
    }
    Ok(m)
}

/// Runs every case. `load` returns a file's bytes given its path relative to the vectors
/// directory. Fails only when `manifest.json` itself is unusable.
pub fn run<F>(manifest_json: &[u8], mut load: F) -> Result<Report, Error>
where
    F: FnMut(&str) -> Result<Vec<u8>, String>,
{
    let manifest = parse_manifest(manifest_json)?;
    let mut report = Report::default();
    for case in &manifest.cases {
        let outcome = run_case(case, manifest.defaults, &mut load);
        report.cases.push(CaseResult {
            id: case.id.clone(),
            passed: outcome.is_ok(),
            message: outcome.err().unwrap_or_default(),
        });
    }
    Ok(report)
}

/// Runs one case; `Err` holds the failure explanation.
pub fn run_case<F>(case: &Case, defaults: Tolerances, load: &mut F) -> Result<(), String>
where
    F: FnMut(&str) -> Result<Vec<u8>, String>,
{
    let bytes = load(&case.artifact).map_err(|e| format!("cannot load {}: {e}", case.artifact))?;
    let loaded = Artifact::from_bytes(&bytes).and_then(|a| {
        if case.deep {
            a.validate_deep()?;
        }
        Ok(a)
    });
    match case.expect {
        Expect::Invalid => {
            let want = case
                .error
                .as_deref()
                .ok_or_else(|| "invalid case without `error`".to_owned())?;
            match loaded {
                Ok(_) => Err(format!("expected error {want}, but the artifact loaded")),
                Err(e) if e.code().as_str() == want => Ok(()),
                Err(e) => Err(format!("expected error {want}, got {}: {e}", e.code())),
            }
        }
        Expect::Valid => {
            let artifact =
                loaded.map_err(|e| format!("expected valid, got error {}: {e}", e.code()))?;
            let Some(calls_path) = &case.calls else {
                return Ok(());
            };
            let calls_bytes =
                load(calls_path).map_err(|e| format!("cannot load {calls_path}: {e}"))?;
            let calls: Vec<Call> = rmp_serde::from_slice(&calls_bytes)
                .map_err(|e| format!("cannot decode {calls_path}: {e}"))?;
            let tol = Tolerances {
                atol: case.atol.unwrap_or(defaults.atol),
                rtol: case.rtol.unwrap_or(defaults.rtol),
            };
            let mut steerer = Steerer::new(&artifact);
            for (i, call) in calls.iter().enumerate() {
                check_call(&mut steerer, call, tol).map_err(|e| format!("call {i}: {e}"))?;
            }
            Ok(())
        }
    }
}

/// Runs one call and compares it with the record (§10.2, §10.3).
// The negated comparison is deliberate: a NaN output must not match.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn check_call(steerer: &mut Steerer, call: &Call, tol: Tolerances) -> Result<(), String> {
    let mut hidden = f32s_from_le(&call.hidden);
    if call.hidden.len() % 4 != 0 {
        // A block that is not a whole number of f32 values can never have n_tokens × d values;
        // make sure the length check sees a mismatch.
        let n_tokens = usize::try_from(call.n_tokens).unwrap_or(usize::MAX);
        if n_tokens.checked_mul(steerer.hidden_size()) == Some(hidden.len()) {
            hidden.push(0.0);
        }
    }
    let before = hidden.clone();
    // Values that do not fit the API's types are out of range by construction; map them to
    // values that fail the same §6.1 check.
    let step = usize::try_from(call.step).unwrap_or(usize::MAX);
    let n_tokens = usize::try_from(call.n_tokens).unwrap_or(usize::MAX);
    let alpha = if call.alpha.is_finite() && (0.0..=1.0).contains(&call.alpha) {
        call.alpha as f32
    } else {
        f32::NAN
    };
    let result = steerer
        .apply(step, &mut hidden, n_tokens, alpha)
        .map(<[usize]>::to_vec);
    match (&call.error, result) {
        (Some(want), Err(e)) => {
            if e.code().as_str() != want {
                return Err(format!("expected error {want}, got {}: {e}", e.code()));
            }
            let unchanged = hidden.len() == before.len()
                && hidden
                    .iter()
                    .zip(&before)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
            if !unchanged {
                return Err(format!("error {want} raised but the block was modified"));
            }
            Ok(())
        }
        (Some(want), Ok(_)) => Err(format!("expected error {want}, but the call succeeded")),
        (None, Err(e)) => Err(format!("unexpected error {}: {e}", e.code())),
        (None, Ok(steered)) => {
            let expected = call
                .expected
                .as_deref()
                .map(f32s_from_le)
                .ok_or_else(|| "call has neither `error` nor `expected`".to_owned())?;
            let want_steered: Vec<usize> = call
                .steered
                .as_deref()
                .unwrap_or(&[])
                .iter()
                .map(|&t| usize::try_from(t).unwrap_or(usize::MAX))
                .collect();
            if steered != want_steered {
                return Err(format!("steered {steered:?}, expected {want_steered:?}"));
            }
            if expected.len() != hidden.len() {
                return Err(format!(
                    "expected block has {} values, got {}",
                    expected.len(),
                    hidden.len()
                ));
            }
            let d = steerer.hidden_size().max(1);
            for (i, (&got, &want)) in hidden.iter().zip(&expected).enumerate() {
                let (g, w) = (f64::from(got), f64::from(want));
                // §10.3: an infinite expected value (§6.8) matches the same infinity.
                if !(g == w || (g - w).abs() <= tol.atol + tol.rtol * w.abs()) {
                    return Err(format!(
                        "token {}, dim {}: got {got}, expected {want} (atol {}, rtol {})",
                        i / d,
                        i % d,
                        tol.atol,
                        tol.rtol
                    ));
                }
            }
            Ok(())
        }
    }
}

/// Whether a code string is one of §8 (for tools validating vector manifests).
pub fn is_known_code(code: &str) -> bool {
    code.parse::<ErrorCode>().is_ok()
}

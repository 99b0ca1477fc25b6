//! WebAssembly bindings for the steermap runtime.
//!
//! Two surfaces are exported from the same `.wasm` module:
//!
//! * a [wasm-bindgen] JS API (this file): `loadArtifact(bytes) -> Artifact`,
//!   `Artifact.prepare() -> Steerer`, `Steerer.apply(...)`; errors are JS `Error` objects whose
//!   `code` property is the stable spec §8 code;
//! * a minimal C ABI ([`abi`]) for hosts that are not JavaScript (wasmtime, wasmer, …).
//!
//! Neither holds steering logic of its own: every check and every computation is the core
//! crate's (`steermap`). The only decisions made here are how JS values are converted to the
//! core's argument types ([`index_arg`], [`alpha_arg`]); they are chosen so that a value that is
//! out of range in JS is still rejected by the core with the spec's code instead of being
//! silently rounded into range.
//!
//! [wasm-bindgen]: https://rustwasm.github.io/wasm-bindgen/

use js_sys::{Float32Array, Object, Reflect, Uint32Array};
use wasm_bindgen::prelude::*;

pub mod abi;

#[wasm_bindgen(typescript_custom_section)]
const TS_TYPES: &'static str = r#"
/** Stable error codes of the steermap spec (§8). */
export type SteermapErrorCode =
  | "io" | "truncated" | "limit_exceeded" | "invalid_header" | "invalid_offsets"
  | "missing_manifest" | "invalid_manifest" | "unsupported_format" | "unsupported_version"
  | "unsupported_feature" | "invalid_value" | "missing_tensor" | "dtype_mismatch"
  | "shape_mismatch" | "non_finite" | "image_mismatch" | "invalid_alpha"
  | "step_out_of_range" | "hidden_size_mismatch" | "token_out_of_range" | "non_finite_input";

/** Every error thrown by this module is an `Error` with `name === "SteermapError"` and a spec code. */
export interface SteermapError extends Error {
  name: "SteermapError";
  code: SteermapErrorCode;
}

/** Options of `Artifact.validate`. */
export interface ValidateOptions {
  /** Also run the §4.4 deep validation (images vs. barycentric projection of the plan). */
  deep?: boolean;
}

/** Result of `Steerer.apply`. */
export interface ApplyResult {
  /** The steered block (a new array; the caller's input is not modified). */
  hidden: Float32Array;
  /** Steered token positions, increasing; empty when the gate did not fire. */
  steered: Uint32Array;
}

/** One gated input of `Steerer.gateScores`. */
export interface GateScore {
  /** The token position, or null for the token mean (`token-mean` aggregation). */
  token: number | null;
  /** s = w·h + b (§6.2), computed in f64. */
  score: number;
  /** The Platt probability 1 / (1 + exp(A·s + B)) under `platt` calibration, else null. */
  probability: number | null;
  /** Whether this input fires (before the §6.3 aggregation across tokens). */
  fires: boolean;
}

/** `buildInfo()`: how this module was built. */
export interface BuildInfo {
  /** steermap-wasm crate version. */
  version: string;
  /** Compiled with the wasm `simd128` target feature (auto-vectorised and SIMD code paths). */
  simd128: boolean;
  /** gemm (faer's matrix-multiply backend) dispatches to its simd128 kernels. */
  gemmSimd128: boolean;
  /** Compiled with `relaxed-simd` too (the second module of scripts/build-wasm.sh: the
   *  integer prefilter of the exact nearest-neighbour search uses
   *  `i32x4.relaxed_dot_i8x16_i7x16_add_s`). */
  relaxedSimd: boolean;
}

/** One row of `errorCatalogue()`: a spec §8 code, the clauses that raise it, its meaning. */
export interface ErrorCatalogueEntry {
  code: SteermapErrorCode;
  clause: string;
  meaning: string;
}

/** The artifact manifest (spec §3), as parsed JSON. Unknown fields are kept. */
export interface Manifest {
  format: "steermap";
  format_version: string;
  requires: string[];
  target: {
    policy_id: string; policy_type: string; hook: string; layer?: number | null;
    hidden_size: number; num_steps: number; tokens: number[];
    activation_dtype: "f32" | "f16" | "bf16"; [key: string]: unknown;
  };
  feature: {
    name: string; definition?: string; tau: number; q_low: number; q_high: number;
    direction: "decrease" | "increase"; [key: string]: unknown;
  };
  method: "dimas" | "mean-difference" | "regression";
  alpha: number;
  gate: {
    kind: "linear"; calibration: "none" | "platt"; threshold: number;
    aggregation: "per-token" | "majority" | "token-mean"; [key: string]: unknown;
  };
  map?: { plan: "none" | "dense" | "low-rank" | "sparse"; target_samples: boolean; [key: string]: unknown };
  provenance: Record<string, unknown>;
  [key: string]: unknown;
}
"#;

/// Converts a core error into a JS `Error` with `name = "SteermapError"` and `code` = spec code.
fn js_error(err: &steermap::Error) -> JsValue {
    let e = js_sys::Error::new(&err.to_string());
    e.set_name("SteermapError");
    // Reflect.set on a fresh ordinary object cannot fail.
    let _ = Reflect::set(
        &e,
        &JsValue::from_str("code"),
        &JsValue::from_str(err.code().as_str()),
    );
    e.into()
}

/// A JS number used as an index/count (`step`, `nTokens`). A value that is not a non-negative
/// integer representable as `usize` becomes `usize::MAX`, which the core then rejects with the
/// code of the check it fails (`step_out_of_range`; `hidden_size_mismatch` for `nTokens`, whose
/// product with d overflows or differs from the block length), instead of being truncated or
/// wrapped into a valid value.
pub fn index_arg(x: f64) -> usize {
    // `usize::MAX as f64` rounds up on 64-bit targets, hence the strict `<`.
    if x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x < usize::MAX as f64 {
        x as usize
    } else {
        usize::MAX
    }
}

/// A JS number (f64) used as α. The core takes f32; casting first would round e.g.
/// `1 + 1e-9` to `1.0` or `-1e-50` to `-0.0` and accept them. Values outside [0, 1] (and NaN)
/// are therefore mapped to an f32 that is also outside (NaN stays NaN), so the core reports
/// `invalid_alpha` exactly when the f64 value is invalid.
pub fn alpha_arg(alpha: f64) -> f32 {
    if alpha.is_nan() {
        f32::NAN
    } else if alpha < 0.0 {
        -1.0
    } else if alpha > 1.0 {
        2.0
    } else {
        alpha as f32
    }
}

/// How this module was built: `{version, simd128, gemmSimd128, relaxedSimd}` (see `BuildInfo`).
#[wasm_bindgen(js_name = buildInfo, unchecked_return_type = "BuildInfo")]
pub fn build_info() -> Result<JsValue, JsValue> {
    let o = Object::new();
    Reflect::set(&o, &"version".into(), &env!("CARGO_PKG_VERSION").into())?;
    Reflect::set(
        &o,
        &"simd128".into(),
        &cfg!(target_feature = "simd128").into(),
    )?;
    Reflect::set(&o, &"gemmSimd128".into(), &gemm_simd128().into())?;
    Reflect::set(
        &o,
        &"relaxedSimd".into(),
        &cfg!(target_feature = "relaxed-simd").into(),
    )?;
    Ok(o.into())
}

#[cfg(target_arch = "wasm32")]
fn gemm_simd128() -> bool {
    gemm::get_wasm_simd128()
}

#[cfg(not(target_arch = "wasm32"))]
fn gemm_simd128() -> bool {
    false
}

// The wasm build must turn on gemm's simd128 kernels (see Cargo.toml).
#[cfg(target_arch = "wasm32")]
const _: () = assert!(
    gemm::DEFAULT_WASM_SIMD128,
    "gemm's wasm-simd128-enable feature is off"
);

/// The values of a stored float tensor of step `step` (see `Artifact.stepTensor`).
pub fn step_tensor_values(
    artifact: &steermap::Artifact,
    step: usize,
    role: &str,
) -> Option<Vec<f32>> {
    artifact
        .steps()
        .get(step)?
        .tensors()
        .into_iter()
        .find(|(suffix, _)| *suffix == role)
        .and_then(|(_, t)| t.as_f32().map(<[f32]>::to_vec))
}

/// The spec §8 error catalogue: `[{code, clause, meaning}]`, in table order (for showing the
/// clause and meaning of an error's `code`).
#[wasm_bindgen(js_name = errorCatalogue, unchecked_return_type = "ErrorCatalogueEntry[]")]
pub fn error_catalogue() -> Result<JsValue, JsValue> {
    let out = js_sys::Array::new();
    for c in steermap::ErrorCode::ALL {
        let o = Object::new();
        Reflect::set(&o, &"code".into(), &c.as_str().into())?;
        Reflect::set(&o, &"clause".into(), &c.clause().into())?;
        Reflect::set(&o, &"meaning".into(), &c.description().into())?;
        out.push(&o);
    }
    Ok(out.into())
}

/// Loads and validates (spec §2–§4.3) a steering artifact from the bytes of a
/// `.steer.safetensors` file. Throws a `SteermapError` on any failure.
/// `bytes` must be a `Uint8Array`; anything else (a string, an `ArrayBuffer`, a plain array)
/// throws a `TypeError` (binding behaviour, docs/wasm.md "Argument types").
#[wasm_bindgen(js_name = loadArtifact)]
pub fn load_artifact(
    #[wasm_bindgen(unchecked_param_type = "Uint8Array")] bytes: JsValue,
) -> Result<Artifact, JsValue> {
    let bytes = bytes
        .dyn_into::<js_sys::Uint8Array>()
        .map_err(|v| type_error(&format!("bytes must be a Uint8Array, got {}", js_type(&v))))?
        .to_vec();
    steermap::Artifact::from_bytes(&bytes)
        .map(|inner| Artifact { inner })
        .map_err(|e| js_error(&e))
}

/// A loaded, validated steering artifact.
#[wasm_bindgen]
#[derive(Debug)]
pub struct Artifact {
    inner: steermap::Artifact,
}

#[wasm_bindgen]
impl Artifact {
    /// The manifest as a plain JS object (`JSON.parse` of the stored manifest).
    #[wasm_bindgen(unchecked_return_type = "Manifest")]
    pub fn manifest(&self) -> Result<JsValue, JsValue> {
        js_sys::JSON::parse(&self.inner.manifest_json())
    }

    /// The manifest JSON text.
    #[wasm_bindgen(js_name = manifestJson)]
    pub fn manifest_json(&self) -> String {
        self.inner.manifest_json()
    }

    /// Validation beyond what `loadArtifact` already did. Loading performs all of §2–§4.3, so
    /// without `{deep: true}` this is a no-op that always succeeds; with it, runs the §4.4 deep
    /// validation and throws a `SteermapError` (`image_mismatch`) on failure.
    pub fn validate(
        &self,
        #[wasm_bindgen(unchecked_optional_param_type = "ValidateOptions")] options: Option<Object>,
    ) -> Result<(), JsValue> {
        let deep = match options {
            Some(o) => Reflect::get(&o, &JsValue::from_str("deep"))?.is_truthy(),
            None => false,
        };
        if deep {
            self.inner.validate_deep().map_err(|e| js_error(&e))?;
        }
        Ok(())
    }

    /// Builds the runtime state used to apply the artifact. The runtime shares the artifact's
    /// sample matrices (no copy), so the artifact stays usable (`toBytes`, `manifest`).
    pub fn prepare(&self) -> Steerer {
        Steerer {
            inner: steermap::Steerer::new(&self.inner),
        }
    }

    /// A read-only copy of a stored floating-point tensor of step `step`, by its §4.1 name
    /// suffix (`"source"`, `"image"`, `"target"`, `"gate.weight"`, `"gate.bias"`,
    /// `"gate.platt"`, `"shift"`, `"regression.weight"`, …), as f32 values, row-major (a sample
    /// matrix has `length / hiddenSize` rows). `undefined` when the step does not exist or has no
    /// such float tensor (integer tensors such as `plan.rows` are not returned). For viewers and
    /// tools: it copies the values and holds no steering logic.
    #[wasm_bindgen(js_name = stepTensor)]
    pub fn step_tensor(&self, step: f64, role: &str) -> Option<Vec<f32>> {
        step_tensor_values(&self.inner, index_arg(step), role)
    }

    /// The artifact serialised again (canonical bytes, spec §9).
    #[wasm_bindgen(js_name = toBytes)]
    pub fn to_bytes(&self) -> Result<Vec<u8>, JsValue> {
        self.inner.to_bytes().map_err(|e| js_error(&e))
    }
}

/// Runtime state for one artifact: applies the steering map to blocks of activations.
#[wasm_bindgen]
#[derive(Debug)]
pub struct Steerer {
    inner: steermap::Steerer,
}

fn type_error(message: &str) -> JsValue {
    js_sys::TypeError::new(message).into()
}

/// What a JS value is, for a `TypeError` message: `string`, `Float64Array`, `Array`, ….
fn js_type(v: &JsValue) -> String {
    if v.is_object() {
        if let Ok(ctor) = Reflect::get(v, &JsValue::from_str("constructor")) {
            if let Ok(name) = Reflect::get(&ctor, &JsValue::from_str("name")) {
                if let Some(name) = name.as_string() {
                    return name;
                }
            }
        }
        return "object".to_owned();
    }
    v.js_typeof().as_string().unwrap_or_default()
}

/// `apply`'s block: a Float32Array (copied), or an Array of numbers (each rounded to f32, as
/// `Float32Array.from` does). Anything else is a `TypeError`, never a silent conversion: other
/// typed arrays (Float64Array, Int32Array, …), strings, and arrays holding a non-number.
fn hidden_arg(v: &JsValue) -> Result<Vec<f32>, JsValue> {
    if let Some(a) = v.dyn_ref::<Float32Array>() {
        return Ok(a.to_vec());
    }
    let expected = "hidden must be a Float32Array or an Array of numbers";
    let Some(array) = v.dyn_ref::<js_sys::Array>() else {
        return Err(type_error(&format!("{expected}, got {}", js_type(v))));
    };
    let mut out = Vec::with_capacity(array.length() as usize);
    for (i, x) in array.iter().enumerate() {
        match x.as_f64() {
            #[allow(clippy::cast_possible_truncation)]
            Some(x) => out.push(x as f32),
            None => {
                return Err(type_error(&format!(
                    "{expected}, got an Array whose element {i} is a {}",
                    js_type(&x)
                )));
            }
        }
    }
    Ok(out)
}

/// The block of an in-place call: only a Float32Array can be steered in place (a converted copy
/// would be dropped unsteered).
fn in_place_arg(hidden: JsValue) -> Result<Float32Array, JsValue> {
    hidden.dyn_into::<Float32Array>().map_err(|v| {
        type_error(&format!(
            "hidden must be a Float32Array (it is steered in place), got {}",
            js_type(&v)
        ))
    })
}

/// Steers the Float32Array `hidden` through `apply` on a copy of its values, written back only
/// when `apply` succeeds: on error `hidden` is unchanged.
fn steer_in_place(
    hidden: JsValue,
    apply: impl FnOnce(&mut [f32]) -> Result<Vec<u32>, steermap::Error>,
) -> Result<Vec<u32>, JsValue> {
    let array = in_place_arg(hidden)?;
    let mut values = array.to_vec();
    let steered = apply(&mut values).map_err(|e| js_error(&e))?;
    array.copy_from(&values);
    Ok(steered)
}

fn to_u32(v: &[usize]) -> Vec<u32> {
    // Token indices are < max_token_index (§7, ≤ 2^32 for any sane configuration).
    v.iter()
        .map(|&t| u32::try_from(t).unwrap_or(u32::MAX))
        .collect()
}

#[wasm_bindgen]
impl Steerer {
    /// d, the hidden size.
    #[wasm_bindgen(getter, js_name = hiddenSize)]
    pub fn hidden_size(&self) -> usize {
        self.inner.hidden_size()
    }

    /// M, the number of flow-matching steps.
    #[wasm_bindgen(getter, js_name = numSteps)]
    pub fn num_steps(&self) -> usize {
        self.inner.num_steps()
    }

    /// The selected token positions T (increasing).
    #[wasm_bindgen(getter)]
    pub fn tokens(&self) -> Vec<u32> {
        to_u32(self.inner.tokens())
    }

    /// The manifest's default α.
    #[wasm_bindgen(getter, js_name = defaultAlpha)]
    pub fn default_alpha(&self) -> f32 {
        self.inner.default_alpha()
    }

    /// Applies step `step` to a block of `nTokens × hiddenSize` f32 values (row-major).
    /// `alpha` defaults to `defaultAlpha`. Returns `{hidden, steered}`: `hidden` is a **new**
    /// Float32Array with the result; the caller's array is never modified. Throws a
    /// `SteermapError` (§6.1 codes) on invalid input.
    #[wasm_bindgen(unchecked_return_type = "ApplyResult")]
    pub fn apply(
        &mut self,
        step: f64,
        #[wasm_bindgen(unchecked_param_type = "Float32Array | number[]")] hidden: JsValue,
        #[wasm_bindgen(js_name = nTokens)] n_tokens: f64,
        alpha: Option<f64>,
    ) -> Result<JsValue, JsValue> {
        let mut hidden = hidden_arg(&hidden)?;
        let alpha = alpha.map_or_else(|| self.inner.default_alpha(), alpha_arg);
        let steered = self
            .inner
            .apply(index_arg(step), &mut hidden, index_arg(n_tokens), alpha)
            .map_err(|e| js_error(&e))?;
        let steered = Uint32Array::from(&to_u32(steered)[..]);
        let out = Object::new();
        Reflect::set(
            &out,
            &JsValue::from_str("hidden"),
            &Float32Array::from(&hidden[..]),
        )?;
        Reflect::set(&out, &JsValue::from_str("steered"), &steered)?;
        Ok(out.into())
    }

    /// Like `apply`, but writes the result into `hidden` itself (which must be a
    /// Float32Array) and returns only the steered positions. On error `hidden` is unchanged.
    #[wasm_bindgen(js_name = applyInPlace)]
    pub fn apply_in_place(
        &mut self,
        step: f64,
        #[wasm_bindgen(unchecked_param_type = "Float32Array")] hidden: JsValue,
        #[wasm_bindgen(js_name = nTokens)] n_tokens: f64,
        alpha: Option<f64>,
    ) -> Result<Vec<u32>, JsValue> {
        let alpha = alpha.map_or_else(|| self.inner.default_alpha(), alpha_arg);
        let inner = &mut self.inner;
        steer_in_place(hidden, |values| {
            inner
                .apply(index_arg(step), values, index_arg(n_tokens), alpha)
                .map(to_u32)
        })
    }

    /// `nCalls` blocks of `nTokens × hiddenSize` values (the blocks of `nCalls` calls, one after
    /// another in `hidden`, a Float32Array), steered in place with one blocked search over every
    /// steered token of the batch: the same result, bit for bit, as one `applyInPlace` per block.
    /// Returns the steered rows (`call · nTokens + token`). Every block is checked before any is
    /// changed; on error `hidden` is unchanged.
    #[wasm_bindgen(js_name = applyBatchInPlace)]
    pub fn apply_batch_in_place(
        &mut self,
        step: f64,
        #[wasm_bindgen(unchecked_param_type = "Float32Array")] hidden: JsValue,
        #[wasm_bindgen(js_name = nCalls)] n_calls: f64,
        #[wasm_bindgen(js_name = nTokens)] n_tokens: f64,
        alpha: Option<f64>,
    ) -> Result<Vec<u32>, JsValue> {
        let alpha = alpha.map_or_else(|| self.inner.default_alpha(), alpha_arg);
        let inner = &mut self.inner;
        steer_in_place(hidden, |values| {
            inner
                .apply_batch(
                    index_arg(step),
                    values,
                    index_arg(n_calls),
                    index_arg(n_tokens),
                    alpha,
                )
                .map(to_u32)
        })
    }

    /// The §6.2 gate of step `step` on a block, without steering: one `GateScore` per selected
    /// token (or one for the token mean), computed by the core exactly as `apply` gates. The
    /// same argument checks and errors as `apply`.
    #[wasm_bindgen(js_name = gateScores, unchecked_return_type = "GateScore[]")]
    pub fn gate_scores(
        &self,
        step: f64,
        #[wasm_bindgen(unchecked_param_type = "Float32Array | number[]")] hidden: JsValue,
        #[wasm_bindgen(js_name = nTokens)] n_tokens: f64,
    ) -> Result<JsValue, JsValue> {
        let hidden = hidden_arg(&hidden)?;
        let scores = self
            .inner
            .gate_scores(index_arg(step), &hidden, index_arg(n_tokens))
            .map_err(|e| js_error(&e))?;
        let out = js_sys::Array::new();
        for g in scores {
            let o = Object::new();
            let token = g
                .token
                .map_or(JsValue::NULL, |t| JsValue::from_f64(t as f64));
            Reflect::set(&o, &JsValue::from_str("token"), &token)?;
            Reflect::set(&o, &JsValue::from_str("score"), &JsValue::from_f64(g.score))?;
            let p = g.probability.map_or(JsValue::NULL, JsValue::from_f64);
            Reflect::set(&o, &JsValue::from_str("probability"), &p)?;
            Reflect::set(
                &o,
                &JsValue::from_str("fires"),
                &JsValue::from_bool(g.fires),
            )?;
            out.push(&o);
        }
        Ok(out.into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The TypeScript `SteermapErrorCode` union lists exactly the §8 codes of the core, in order.
    #[test]
    fn ts_error_code_union_is_the_catalogue() {
        // `TS_TYPES` itself is consumed by `#[wasm_bindgen]`, so read it from this file.
        let source = include_str!("lib.rs");
        let start = source
            .find(concat!("export type ", "SteermapErrorCode ="))
            .expect("union declared");
        let union = &source[start..];
        let union = &union[..union.find(';').expect("union ends")];
        let codes: Vec<&str> = union.split('"').skip(1).step_by(2).collect();
        let expected: Vec<&str> = steermap::ErrorCode::ALL
            .iter()
            .map(|c| c.as_str())
            .collect();
        assert_eq!(codes, expected);
    }

    #[test]
    fn step_tensor_values_reads_stored_floats() {
        let mut b = steermap::ArtifactBuilder::new(steermap::manifest::Method::Dimas, 2, 1, &[0]);
        b.gate(0, vec![1.0, -1.0], 0.5);
        b.dimas(0, vec![1.0, 2.0, 3.0, 4.0], vec![1.5, 2.0, 3.5, 4.0]);
        let a = b.build().expect("valid artifact");
        assert_eq!(
            step_tensor_values(&a, 0, "source"),
            Some(vec![1.0, 2.0, 3.0, 4.0])
        );
        assert_eq!(
            step_tensor_values(&a, 0, "image"),
            Some(vec![1.5, 2.0, 3.5, 4.0])
        );
        assert_eq!(
            step_tensor_values(&a, 0, "gate.weight"),
            Some(vec![1.0, -1.0])
        );
        assert_eq!(step_tensor_values(&a, 0, "gate.bias"), Some(vec![0.5]));
        assert_eq!(step_tensor_values(&a, 0, "target"), None);
        assert_eq!(step_tensor_values(&a, 1, "source"), None);
        assert_eq!(step_tensor_values(&a, usize::MAX, "source"), None);
    }

    #[test]
    fn index_arg_rejects_non_indices() {
        assert_eq!(index_arg(3.0), 3);
        assert_eq!(index_arg(0.0), 0);
        for bad in [-1.0, 2.5, f64::NAN, f64::INFINITY, -0.5, 1e300] {
            assert_eq!(index_arg(bad), usize::MAX, "{bad}");
        }
    }

    #[test]
    fn alpha_arg_keeps_out_of_range_out_of_range() {
        assert_eq!(alpha_arg(0.5), 0.5);
        assert_eq!(alpha_arg(1.0), 1.0);
        assert_eq!(alpha_arg(0.0), 0.0);
        assert!(alpha_arg(f64::NAN).is_nan());
        assert!(alpha_arg(1.0 + 1e-12) > 1.0);
        assert!(alpha_arg(-1e-50) < 0.0);
        assert!(alpha_arg(f64::INFINITY) > 1.0);
        assert!(alpha_arg(f64::NEG_INFINITY) < 0.0);
    }
}

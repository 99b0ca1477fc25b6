//! The manifest (spec §3): serde model, ordered validation, canonical serialisation (§9).
//!
//! [`Manifest::parse`] is the validating reader: it performs the §3.1–§3.4 checks in spec
//! order (header fields, then every type/presence rule, then every limit, then every value
//! rule, each in table order) so that the first failure decides the error code. The serde
//! `Deserialize` impl is a plain structural decoder for tools; it does not apply the spec's
//! check order or value rules.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::Error;
use crate::json::describe;
use crate::limits::Limits;

/// The `format` value every manifest carries.
pub const FORMAT: &str = "steermap";
/// The format version this crate writes.
pub const FORMAT_VERSION: &str = "1.1";
/// Features of `requires` known to this reader (§3.2).
pub const KNOWN_FEATURES: &[&str] = &[FEATURE_HALF_PRECISION];
/// The `half-precision` feature: F16/BF16 `source`, `image`, `target` tensors (§4.2).
pub const FEATURE_HALF_PRECISION: &str = "half-precision";

/// A steering-artifact manifest (spec §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `"steermap"`.
    pub format: String,
    /// `MAJOR.MINOR`; this crate reads major 1.
    pub format_version: String,
    /// Features a reader must know (§3.2).
    pub requires: Vec<String>,
    /// What is steered.
    pub target: Target,
    /// The behavioural feature.
    pub feature: Feature,
    /// The steering method.
    pub method: Method,
    /// Default interpolation, 0 ≤ α ≤ 1.
    pub alpha: f64,
    /// The gate.
    pub gate: Gate,
    /// Transport-map options; present iff `method` is `dimas` (ignored for linear methods).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapConfig>,
    /// Informative provenance (§3.6); any JSON object.
    pub provenance: Map<String, Value>,
}

/// `target.*` (§3.4).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Target {
    /// e.g. `lerobot/smolvla_libero`.
    pub policy_id: String,
    /// e.g. `smolvla`, `pi05`.
    pub policy_type: String,
    /// Module path of the residual stream.
    pub hook: String,
    /// Layer index as given by the user; negative counts from the end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<i64>,
    /// d.
    pub hidden_size: u64,
    /// M.
    pub num_steps: u64,
    /// Selected token positions T, strictly increasing.
    pub tokens: Vec<u64>,
    /// dtype of the policy's activations (informative).
    pub activation_dtype: ActivationDtype,
}

/// `feature.*` (§3.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `speed`, `z-displacement`, or a custom name.
    pub name: String,
    /// How φ is computed from an action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub definition: Option<String>,
    /// Tail mass, 0 < τ ≤ 0.5.
    pub tau: f64,
    /// Low-tail threshold.
    pub q_low: f64,
    /// High-tail threshold.
    pub q_high: f64,
    /// Steering direction.
    pub direction: Direction,
}

/// `gate.*` (§3.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    /// Always `linear` in 1.0.
    pub kind: GateKind,
    /// `none` or `platt`.
    pub calibration: Calibration,
    /// 0 < t < 1.
    pub threshold: f64,
    /// How per-token gate decisions are combined (§6.3).
    pub aggregation: Aggregation,
}

/// `map.*` (§3.4), DiMaS only.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MapConfig {
    /// Which optional plan tensors are stored.
    pub plan: Plan,
    /// Whether `steps.{m}.target` is stored.
    pub target_samples: bool,
}

macro_rules! string_enum {
    ($(#[$meta:meta])* $name:ident { $($(#[$vmeta:meta])* $variant:ident => $s:literal),* $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        pub enum $name {
            $($(#[$vmeta])* #[serde(rename = $s)] $variant,)*
        }
        impl $name {
            /// Every value, in the spec's order.
            pub const ALL: &'static [$name] = &[$($name::$variant),*];
            /// The JSON string of this value.
            pub const fn as_str(self) -> &'static str {
                match self { $($name::$variant => $s,)* }
            }
            /// Parses the JSON string; `None` when outside the enumeration.
            pub fn from_name(s: &str) -> Option<Self> {
                match s { $($s => Some($name::$variant),)* _ => None }
            }
        }
        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

string_enum!(
    /// `target.activation_dtype`.
    ActivationDtype { /// f32
        F32 => "f32", /// f16
        F16 => "f16", /// bf16
        Bf16 => "bf16" }
);
string_enum!(
    /// `feature.direction`.
    Direction { /// high tail is the source
        Decrease => "decrease", /// low tail is the source
        Increase => "increase" }
);
string_enum!(
    /// `method`.
    Method { /// Distribution-matching steering (transport map + nearest neighbour).
        Dimas => "dimas", /// Mean-difference shift baseline.
        MeanDifference => "mean-difference", /// Regression baseline.
        Regression => "regression" }
);
string_enum!(
    /// `gate.kind`.
    GateKind { /// linear score w·h + b
        Linear => "linear" }
);
string_enum!(
    /// `gate.calibration`.
    Calibration { /// fires iff s > 0
        None => "none", /// Platt scaling with threshold
        Platt => "platt" }
);
string_enum!(
    /// `gate.aggregation` (§6.3).
    Aggregation { /// each selected token decided on its own
        PerToken => "per-token", /// all or none, by strict majority
        Majority => "majority", /// gate evaluated once on the mean of the selected tokens
        TokenMean => "token-mean" }
);
string_enum!(
    /// `map.plan`.
    Plan { /// no plan stored
        None => "none", /// `plan.dense` [n, k]
        Dense => "dense", /// `plan.q`, `plan.r`, `plan.g`
        LowRank => "low-rank", /// `plan.rows`, `plan.cols`, `plan.values`
        Sparse => "sparse" }
);

impl Manifest {
    /// Parses and validates a manifest string per §3.1–§3.4, in spec order.
    pub fn parse(text: &str, limits: &Limits) -> Result<Manifest, Error> {
        if text.len() as u64 > limits.max_manifest_bytes {
            return Err(Error::limit_exceeded(format!(
                "manifest is {} bytes, limit max_manifest_bytes is {}",
                text.len(),
                limits.max_manifest_bytes
            )));
        }
        let value: Value = crate::json::parse(text).map_err(|e| {
            Error::invalid_manifest(format!("manifest is not strict JSON (§2.4): {e}"))
        })?;
        Manifest::from_value(&value, limits)
    }

    /// Validates an already-parsed manifest value per §3.1 (object) to §3.4, in spec order.
    pub fn from_value(value: &Value, limits: &Limits) -> Result<Manifest, Error> {
        let root = value
            .as_object()
            .ok_or_else(|| Error::invalid_manifest("manifest is not a JSON object"))?;

        // §3.2.1 format
        match root.get("format") {
            Some(Value::String(s)) if s == FORMAT => {}
            Some(other) => {
                return Err(Error::unsupported_format(format!(
                    "format is {other}, expected \"{FORMAT}\""
                )));
            }
            None => return Err(Error::unsupported_format("format is missing")),
        }
        // §3.2.2 format_version
        let format_version = match root.get("format_version") {
            Some(Value::String(s)) => s.clone(),
            Some(other) => {
                return Err(Error::invalid_manifest(format!(
                    "format_version must be a string MAJOR.MINOR, got {}",
                    describe(other)
                )));
            }
            None => return Err(Error::invalid_manifest("format_version is missing")),
        };
        let (major, _minor) = parse_version(&format_version).ok_or_else(|| {
            Error::invalid_manifest(format!(
                "format_version {format_version:?} is not MAJOR.MINOR (decimal, no sign or leading zeros)"
            ))
        })?;
        if major != "1" {
            return Err(Error::unsupported_version(format!(
                "format_version {format_version:?}: major version {major} is not supported (this reader reads 1.x)"
            )));
        }
        // §3.2.3 requires
        let requires = match root.get("requires") {
            Some(Value::Array(items)) => {
                let mut out = Vec::with_capacity(items.len());
                for (i, item) in items.iter().enumerate() {
                    match item {
                        Value::String(s) => out.push(s.clone()),
                        other => {
                            return Err(Error::invalid_manifest(format!(
                                "requires[{i}] must be a string, got {}",
                                describe(other)
                            )));
                        }
                    }
                }
                out
            }
            Some(other) => {
                return Err(Error::invalid_manifest(format!(
                    "requires must be an array of strings, got {}",
                    describe(other)
                )));
            }
            None => return Err(Error::invalid_manifest("requires is missing")),
        };
        for f in &requires {
            if !KNOWN_FEATURES.contains(&f.as_str()) {
                return Err(Error::unsupported_feature(format!(
                    "requires lists {f:?}, which this reader does not know (known: {KNOWN_FEATURES:?})"
                )));
            }
        }

        // §3.4: type/presence rules in table order.
        let target_obj = object(root, "target")?;
        let policy_id = string(target_obj, "target", "policy_id")?;
        let policy_type = string(target_obj, "target", "policy_type")?;
        let hook = string(target_obj, "target", "hook")?;
        let layer = match target_obj.get("layer") {
            None | Some(Value::Null) => None,
            Some(Value::Number(n)) => match n.as_i64() {
                Some(v) => Some(v),
                None => {
                    return Err(Error::invalid_manifest(format!(
                        "target.layer must be an integer (in the signed 64-bit range) or null, got {}",
                        describe(&Value::Number(n.clone()))
                    )));
                }
            },
            Some(other) => {
                return Err(Error::invalid_manifest(format!(
                    "target.layer must be an integer or null, got {}",
                    describe(other)
                )));
            }
        };
        let hidden_size = uint(target_obj, "target", "hidden_size")?;
        let num_steps = uint(target_obj, "target", "num_steps")?;
        let tokens = match target_obj.get("tokens") {
            Some(Value::Array(items)) => {
                let mut out = Vec::with_capacity(items.len().min(1 << 16));
                for (i, item) in items.iter().enumerate() {
                    match item.as_u64() {
                        Some(v) => out.push(v),
                        None => {
                            return Err(Error::invalid_manifest(format!(
                                "target.tokens[{i}] must be an unsigned integer, got {}",
                                describe(item)
                            )));
                        }
                    }
                }
                out
            }
            Some(other) => {
                return Err(Error::invalid_manifest(format!(
                    "target.tokens must be an array of unsigned integers, got {}",
                    describe(other)
                )));
            }
            None => return Err(Error::invalid_manifest("target.tokens is missing")),
        };
        let activation_dtype = enumeration(
            target_obj,
            "target",
            "activation_dtype",
            ActivationDtype::from_name,
            ActivationDtype::ALL.iter().map(|v| v.as_str()),
        )?;

        let feature_obj = object(root, "feature")?;
        let name = string(feature_obj, "feature", "name")?;
        let definition = match feature_obj.get("definition") {
            None => None,
            Some(_) => Some(string(feature_obj, "feature", "definition")?),
        };
        let tau = number(feature_obj, "feature", "tau")?;
        let q_low = number(feature_obj, "feature", "q_low")?;
        let q_high = number(feature_obj, "feature", "q_high")?;
        let direction = enumeration(
            feature_obj,
            "feature",
            "direction",
            Direction::from_name,
            Direction::ALL.iter().map(|v| v.as_str()),
        )?;

        let method = enumeration(
            root,
            "",
            "method",
            Method::from_name,
            Method::ALL.iter().map(|v| v.as_str()),
        )?;
        let alpha = number(root, "", "alpha")?;

        let gate_obj = object(root, "gate")?;
        let kind = enumeration(
            gate_obj,
            "gate",
            "kind",
            GateKind::from_name,
            GateKind::ALL.iter().map(|v| v.as_str()),
        )?;
        let calibration = enumeration(
            gate_obj,
            "gate",
            "calibration",
            Calibration::from_name,
            Calibration::ALL.iter().map(|v| v.as_str()),
        )?;
        let threshold = number(gate_obj, "gate", "threshold")?;
        let aggregation = enumeration(
            gate_obj,
            "gate",
            "aggregation",
            Aggregation::from_name,
            Aggregation::ALL.iter().map(|v| v.as_str()),
        )?;

        let map = if method == Method::Dimas {
            let map_obj = object(root, "map")?;
            let plan = enumeration(
                map_obj,
                "map",
                "plan",
                Plan::from_name,
                Plan::ALL.iter().map(|v| v.as_str()),
            )?;
            let target_samples = match map_obj.get("target_samples") {
                Some(Value::Bool(b)) => *b,
                Some(other) => {
                    return Err(Error::invalid_manifest(format!(
                        "map.target_samples must be a bool, got {}",
                        describe(other)
                    )));
                }
                None => return Err(Error::invalid_manifest("map.target_samples is missing")),
            };
            Some(MapConfig {
                plan,
                target_samples,
            })
        } else {
            None
        };

        let provenance = match root.get("provenance") {
            Some(Value::Object(o)) => o.clone(),
            Some(other) => {
                return Err(Error::invalid_manifest(format!(
                    "provenance must be an object, got {}",
                    describe(other)
                )));
            }
            None => return Err(Error::invalid_manifest("provenance is missing")),
        };

        let manifest = Manifest {
            format: FORMAT.to_owned(),
            format_version,
            requires,
            target: Target {
                policy_id,
                policy_type,
                hook,
                layer,
                hidden_size,
                num_steps,
                tokens,
                activation_dtype,
            },
            feature: Feature {
                name,
                definition,
                tau,
                q_low,
                q_high,
                direction,
            },
            method,
            alpha,
            gate: Gate {
                kind,
                calibration,
                threshold,
                aggregation,
            },
            map,
            provenance,
        };
        manifest.check_limits(limits)?;
        manifest.check_values()?;
        Ok(manifest)
    }

    /// The §3.4 limit rules, in table order.
    pub fn check_limits(&self, limits: &Limits) -> Result<(), Error> {
        let t = &self.target;
        if t.hidden_size > limits.max_hidden_size {
            return Err(Error::limit_exceeded(format!(
                "target.hidden_size {} exceeds max_hidden_size {}",
                t.hidden_size, limits.max_hidden_size
            )));
        }
        if t.num_steps > limits.max_num_steps {
            return Err(Error::limit_exceeded(format!(
                "target.num_steps {} exceeds max_num_steps {}",
                t.num_steps, limits.max_num_steps
            )));
        }
        if t.tokens.len() as u64 > limits.max_tokens {
            return Err(Error::limit_exceeded(format!(
                "target.tokens has {} entries, max_tokens is {}",
                t.tokens.len(),
                limits.max_tokens
            )));
        }
        if let Some((i, v)) = t
            .tokens
            .iter()
            .enumerate()
            .find(|&(_, &v)| v >= limits.max_token_index)
        {
            return Err(Error::limit_exceeded(format!(
                "target.tokens[{i}] = {v} is not below max_token_index {}",
                limits.max_token_index
            )));
        }
        Ok(())
    }

    /// The §3.4 value rules (and the §4.1 plan/target-samples rule), in table order.
    // Negated comparisons are deliberate: NaN (possible in a hand-built manifest) must fail.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn check_values(&self) -> Result<(), Error> {
        let t = &self.target;
        if t.hidden_size < 1 {
            return Err(Error::invalid_value(
                "target.hidden_size must be ≥ 1, got 0",
            ));
        }
        if t.num_steps < 1 {
            return Err(Error::invalid_value("target.num_steps must be ≥ 1, got 0"));
        }
        if t.tokens.is_empty() {
            return Err(Error::invalid_value("target.tokens must not be empty"));
        }
        if let Some(i) = t.tokens.windows(2).position(|w| w[0] >= w[1]) {
            return Err(Error::invalid_value(format!(
                "target.tokens must be strictly increasing: tokens[{i}] = {} ≥ tokens[{}] = {}",
                t.tokens[i],
                i + 1,
                t.tokens[i + 1]
            )));
        }
        let f = &self.feature;
        if !(f.tau > 0.0 && f.tau <= 0.5) {
            return Err(Error::invalid_value(format!(
                "feature.tau must satisfy 0 < tau ≤ 0.5, got {}",
                f.tau
            )));
        }
        if !(f.q_low <= f.q_high) {
            return Err(Error::invalid_value(format!(
                "feature.q_low ({}) must be ≤ feature.q_high ({})",
                f.q_low, f.q_high
            )));
        }
        if !(self.alpha >= 0.0 && self.alpha <= 1.0) {
            return Err(Error::invalid_value(format!(
                "alpha must satisfy 0 ≤ alpha ≤ 1, got {}",
                self.alpha
            )));
        }
        if !(self.gate.threshold > 0.0 && self.gate.threshold < 1.0) {
            return Err(Error::invalid_value(format!(
                "gate.threshold must satisfy 0 < t < 1, got {}",
                self.gate.threshold
            )));
        }
        if self.method == Method::Dimas {
            if let Some(map) = &self.map {
                if map.plan != Plan::None && !map.target_samples {
                    return Err(Error::invalid_value(format!(
                        "map.plan is {:?} but map.target_samples is false (a plan requires target samples)",
                        map.plan.as_str()
                    )));
                }
            }
        }
        Ok(())
    }

    /// Whether `requires` lists `half-precision`.
    pub fn allows_half_precision(&self) -> bool {
        self.requires.iter().any(|r| r == FEATURE_HALF_PRECISION)
    }

    /// The manifest as a JSON value (the canonical model: known fields only).
    pub fn to_value(&self) -> Value {
        // Serialising plain structs, strings, finite numbers and a JSON map cannot fail; fall back
        // to Null defensively (a non-finite f64 is rejected by `to_canonical_json`'s caller).
        serde_json::to_value(self).unwrap_or(Value::Null)
    }

    /// Canonical JSON (§9): compact, object keys sorted by code point, no NaN/Infinity.
    ///
    /// Fails with `invalid_value` when a number is not finite (which [`Manifest::parse`] can
    /// never produce, but a hand-built manifest can).
    pub fn to_canonical_json(&self) -> Result<String, Error> {
        for (name, v) in [
            ("feature.tau", self.feature.tau),
            ("feature.q_low", self.feature.q_low),
            ("feature.q_high", self.feature.q_high),
            ("alpha", self.alpha),
            ("gate.threshold", self.gate.threshold),
        ] {
            if !v.is_finite() {
                return Err(Error::invalid_value(format!(
                    "{name} is {v}, which JSON cannot represent"
                )));
            }
        }
        let mut out = String::new();
        write_canonical(&self.to_value(), &mut out);
        Ok(out)
    }
}

/// Writes a JSON value compactly with object keys sorted by code point (§9).
pub fn write_canonical(value: &Value, out: &mut String) {
    match value {
        Value::Null => out.push_str("null"),
        Value::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
        Value::Number(n) => write_number(n, out),
        Value::String(s) => write_json_string(s, out),
        Value::Array(items) => {
            out.push('[');
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_canonical(item, out);
            }
            out.push(']');
        }
        Value::Object(map) => {
            // Rust's `str` ordering is byte-wise UTF-8 order, which equals code-point order.
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            out.push('{');
            for (i, key) in keys.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_json_string(key, out);
                out.push(':');
                if let Some(v) = map.get(key.as_str()) {
                    write_canonical(v, out);
                }
            }
            out.push('}');
        }
    }
}

/// §9.1 numbers: integers in [−2⁶³, 2⁶⁴) as decimal integers, every other number as its binary64
/// value in the shortest round-trip form, formatted like a Python float's `repr`.
fn write_number(n: &serde_json::Number, out: &mut String) {
    if let Some(u) = n.as_u64() {
        out.push_str(&u.to_string());
    } else if let Some(i) = n.as_i64() {
        out.push_str(&i.to_string());
    } else if let Some(x) = n.as_f64() {
        write_binary64(x, out);
    }
}

/// A finite binary64 as Python's `repr` writes it: the shortest round-trip digits, positional
/// for decimal exponents −4 ≤ E < 16 (with at least one digit after the point), else
/// `d[.ddd]e±XX` with at least two exponent digits (§9.1).
pub(crate) fn write_binary64(x: f64, out: &mut String) {
    if x.is_sign_negative() {
        out.push('-');
    }
    if x == 0.0 {
        out.push_str("0.0");
        return;
    }
    // Rust's `{:e}` prints the shortest digits that read back to the same value.
    let sci = format!("{:e}", x.abs());
    let (mantissa, exp) = sci.split_once('e').unwrap_or((sci.as_str(), "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    if (-4..16).contains(&exp) {
        if exp >= 0 {
            let int_len = exp as usize + 1;
            if digits.len() <= int_len {
                out.push_str(&digits);
                out.extend(core::iter::repeat_n('0', int_len - digits.len()));
                out.push_str(".0");
            } else {
                out.push_str(&digits[..int_len]);
                out.push('.');
                out.push_str(&digits[int_len..]);
            }
        } else {
            out.push_str("0.");
            out.extend(core::iter::repeat_n('0', (-exp - 1) as usize));
            out.push_str(&digits);
        }
    } else {
        out.push_str(&digits[..1]);
        if digits.len() > 1 {
            out.push('.');
            out.push_str(&digits[1..]);
        }
        out.push('e');
        out.push(if exp < 0 { '-' } else { '+' });
        out.push_str(&format!("{:02}", exp.unsigned_abs()));
    }
}

fn write_json_string(s: &str, out: &mut String) {
    // serde_json's string escaping: `"`, `\`, control characters; non-ASCII is kept as UTF-8.
    match serde_json::to_string(s) {
        Ok(escaped) => out.push_str(&escaped),
        Err(_) => out.push_str("\"\""),
    }
}

/// Splits `MAJOR.MINOR`, each a decimal integer without sign or leading zeros (`0` allowed).
fn parse_version(s: &str) -> Option<(&str, &str)> {
    let (major, minor) = s.split_once('.')?;
    fn ok(part: &str) -> bool {
        !part.is_empty()
            && part.bytes().all(|b| b.is_ascii_digit())
            && (part == "0" || !part.starts_with('0'))
    }
    (ok(major) && ok(minor)).then_some((major, minor))
}

fn path(parent: &str, key: &str) -> String {
    if parent.is_empty() {
        key.to_owned()
    } else {
        format!("{parent}.{key}")
    }
}

fn object<'a>(root: &'a Map<String, Value>, key: &str) -> Result<&'a Map<String, Value>, Error> {
    match root.get(key) {
        Some(Value::Object(o)) => Ok(o),
        Some(other) => Err(Error::invalid_manifest(format!(
            "{key} must be an object, got {}",
            describe(other)
        ))),
        None => Err(Error::invalid_manifest(format!("{key} is missing"))),
    }
}

fn string(obj: &Map<String, Value>, parent: &str, key: &str) -> Result<String, Error> {
    match obj.get(key) {
        Some(Value::String(s)) if !s.is_empty() => Ok(s.clone()),
        Some(Value::String(_)) => Err(Error::invalid_manifest(format!(
            "{} must be a non-empty string, got \"\"",
            path(parent, key)
        ))),
        Some(other) => Err(Error::invalid_manifest(format!(
            "{} must be a string, got {}",
            path(parent, key),
            describe(other)
        ))),
        None => Err(Error::invalid_manifest(format!(
            "{} is missing",
            path(parent, key)
        ))),
    }
}

fn uint(obj: &Map<String, Value>, parent: &str, key: &str) -> Result<u64, Error> {
    match obj.get(key) {
        Some(v) => v.as_u64().ok_or_else(|| {
            Error::invalid_manifest(format!(
                "{} must be an unsigned integer (no fraction or exponent), got {}",
                path(parent, key),
                describe(v)
            ))
        }),
        None => Err(Error::invalid_manifest(format!(
            "{} is missing",
            path(parent, key)
        ))),
    }
}

fn number(obj: &Map<String, Value>, parent: &str, key: &str) -> Result<f64, Error> {
    match obj.get(key) {
        Some(Value::Number(n)) => n.as_f64().ok_or_else(|| {
            Error::invalid_manifest(format!("{} is not representable: {n}", path(parent, key)))
        }),
        Some(other) => Err(Error::invalid_manifest(format!(
            "{} must be a number, got {}",
            path(parent, key),
            describe(other)
        ))),
        None => Err(Error::invalid_manifest(format!(
            "{} is missing",
            path(parent, key)
        ))),
    }
}

fn enumeration<'s, T>(
    obj: &Map<String, Value>,
    parent: &str,
    key: &str,
    from_name: impl Fn(&str) -> Option<T>,
    allowed: impl Iterator<Item = &'s str>,
) -> Result<T, Error> {
    let what = path(parent, key);
    match obj.get(key) {
        Some(Value::String(s)) => from_name(s).ok_or_else(|| {
            let allowed: Vec<&str> = allowed.collect();
            Error::invalid_manifest(format!("{what} is {s:?}, expected one of {allowed:?}"))
        }),
        Some(other) => Err(Error::invalid_manifest(format!(
            "{what} must be a string, got {}",
            describe(other)
        ))),
        None => Err(Error::invalid_manifest(format!("{what} is missing"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorCode;
    use serde_json::json;

    fn base() -> Value {
        json!({
            "format": "steermap",
            "format_version": "1.0",
            "requires": [],
            "target": {
                "policy_id": "lerobot/smolvla_libero",
                "policy_type": "smolvla",
                "hook": "model.layers.14",
                "layer": 14,
                "hidden_size": 4,
                "num_steps": 2,
                "tokens": [0, 3],
                "activation_dtype": "f32"
            },
            "feature": {"name": "speed", "tau": 0.2, "q_low": 0.1, "q_high": 0.9, "direction": "decrease"},
            "method": "dimas",
            "alpha": 0.5,
            "gate": {"kind": "linear", "calibration": "none", "threshold": 0.5, "aggregation": "per-token"},
            "map": {"plan": "none", "target_samples": false},
            "provenance": {"exporter": "test"}
        })
    }

    fn code(v: &Value) -> ErrorCode {
        match Manifest::from_value(v, &Limits::default()) {
            Ok(_) => panic!("expected an error for {v}"),
            Err(e) => e.code(),
        }
    }

    #[test]
    fn parses_valid_manifest() {
        let m = Manifest::from_value(&base(), &Limits::default()).unwrap();
        assert_eq!(m.target.hidden_size, 4);
        assert_eq!(m.target.layer, Some(14));
        assert_eq!(m.method, Method::Dimas);
        assert_eq!(m.map.as_ref().unwrap().plan, Plan::None);
    }

    #[test]
    fn header_check_order() {
        let mut v = base();
        v["format"] = json!("other");
        v["format_version"] = json!(2);
        assert_eq!(code(&v), ErrorCode::UnsupportedFormat);
        v.as_object_mut().unwrap().remove("format");
        assert_eq!(code(&v), ErrorCode::UnsupportedFormat);
        v["format"] = json!("steermap");
        assert_eq!(code(&v), ErrorCode::InvalidManifest);
        for bad in ["1", "01.0", "1.01", "+1.0", "1.0.0", "1.", ".1", "1.x", ""] {
            v["format_version"] = json!(bad);
            assert_eq!(code(&v), ErrorCode::InvalidManifest, "{bad}");
        }
        v["format_version"] = json!("2.0");
        v["requires"] = json!("x");
        assert_eq!(code(&v), ErrorCode::UnsupportedVersion);
        v["format_version"] = json!("0.0");
        assert_eq!(code(&v), ErrorCode::UnsupportedVersion);
        v["format_version"] = json!("1.999");
        assert_eq!(code(&v), ErrorCode::InvalidManifest);
        v["requires"] = json!(["half-precision", 3]);
        assert_eq!(code(&v), ErrorCode::InvalidManifest);
        v["requires"] = json!(["half-precision", "quantum"]);
        assert_eq!(code(&v), ErrorCode::UnsupportedFeature);
        v["requires"] = json!(["half-precision"]);
        assert!(Manifest::from_value(&v, &Limits::default()).is_ok());
    }

    #[test]
    fn body_types_before_limits_before_values() {
        let mut v = base();
        v["target"]["hidden_size"] = json!(1_000_000); // limit
        v["alpha"] = json!(2.0); // value
        v["gate"]["aggregation"] = json!("mean"); // enum -> invalid_manifest
        assert_eq!(code(&v), ErrorCode::InvalidManifest);
        v["gate"]["aggregation"] = json!("majority");
        assert_eq!(code(&v), ErrorCode::LimitExceeded);
        v["target"]["hidden_size"] = json!(0);
        assert_eq!(code(&v), ErrorCode::InvalidValue);
    }

    #[test]
    fn type_rules() {
        let cases: Vec<(&str, Value)> = vec![
            ("/target/hidden_size", json!(4.0)),
            ("/target/hidden_size", json!(-1)),
            ("/target/hidden_size", json!("4")),
            ("/target/tokens", json!([0, -1])),
            ("/target/tokens", json!({})),
            ("/target/layer", json!(1.5)),
            ("/target/policy_id", json!("")),
            ("/target/activation_dtype", json!("f64")),
            ("/feature/tau", json!("0.1")),
            ("/feature/direction", json!("up")),
            ("/method", json!("linear")),
            ("/alpha", json!(null)),
            ("/gate/kind", json!("mlp")),
            ("/map/plan", json!("full")),
            ("/map/target_samples", json!(1)),
            ("/provenance", json!([])),
            ("/target", json!([])),
        ];
        for (ptr, bad) in cases {
            let mut v = base();
            *v.pointer_mut(ptr).unwrap() = bad.clone();
            assert_eq!(code(&v), ErrorCode::InvalidManifest, "{ptr} = {bad}");
        }
        let mut v = base();
        v["map"] = json!("x");
        assert_eq!(code(&v), ErrorCode::InvalidManifest);
        // map is ignored for linear methods
        v["method"] = json!("mean-difference");
        assert!(
            Manifest::from_value(&v, &Limits::default())
                .unwrap()
                .map
                .is_none()
        );
        // layer may be null or absent; negative allowed
        let mut v = base();
        v["target"]["layer"] = json!(null);
        assert!(Manifest::from_value(&v, &Limits::default()).is_ok());
        v["target"]["layer"] = json!(-3);
        assert_eq!(
            Manifest::from_value(&v, &Limits::default())
                .unwrap()
                .target
                .layer,
            Some(-3)
        );
    }

    #[test]
    fn limits_and_values() {
        let lim = |ptr: &str, val: Value| {
            let mut v = base();
            *v.pointer_mut(ptr).unwrap() = val;
            code(&v)
        };
        assert_eq!(
            lim("/target/hidden_size", json!(65537)),
            ErrorCode::LimitExceeded
        );
        assert_eq!(
            lim("/target/num_steps", json!(1025)),
            ErrorCode::LimitExceeded
        );
        assert_eq!(
            lim("/target/tokens", json!([0, 65536])),
            ErrorCode::LimitExceeded
        );
        assert_eq!(
            lim("/target/tokens", json!((0..4097).collect::<Vec<_>>())),
            ErrorCode::LimitExceeded
        );
        assert_eq!(lim("/target/num_steps", json!(0)), ErrorCode::InvalidValue);
        assert_eq!(lim("/target/tokens", json!([])), ErrorCode::InvalidValue);
        assert_eq!(
            lim("/target/tokens", json!([1, 1])),
            ErrorCode::InvalidValue
        );
        assert_eq!(
            lim("/target/tokens", json!([2, 1])),
            ErrorCode::InvalidValue
        );
        assert_eq!(lim("/feature/tau", json!(0)), ErrorCode::InvalidValue);
        assert_eq!(lim("/feature/tau", json!(0.51)), ErrorCode::InvalidValue);
        assert_eq!(lim("/feature/q_low", json!(1.0)), ErrorCode::InvalidValue);
        assert_eq!(lim("/alpha", json!(-0.01)), ErrorCode::InvalidValue);
        assert_eq!(lim("/gate/threshold", json!(1)), ErrorCode::InvalidValue);
        assert_eq!(lim("/gate/threshold", json!(0)), ErrorCode::InvalidValue);
        assert_eq!(lim("/map/plan", json!("dense")), ErrorCode::InvalidValue);
        let mut v = base();
        v["feature"]["tau"] = json!(0.5);
        v["alpha"] = json!(1);
        v["feature"]["q_low"] = json!(0.9);
        assert!(Manifest::from_value(&v, &Limits::default()).is_ok());
    }

    #[test]
    fn binary64_like_python_repr() {
        for (x, want) in [
            (0.0, "0.0"),
            (-0.0, "-0.0"),
            (1.0, "1.0"),
            (0.25, "0.25"),
            (1e-4, "0.0001"),
            (1e-5, "1e-05"),
            (2.5e-7, "2.5e-07"),
            (1e16, "1e+16"),
            (9999999999999998.0, "9999999999999998.0"),
            (123456789012345.6, "123456789012345.6"),
            (1.7976931348623157e308, "1.7976931348623157e+308"),
            (5e-324, "5e-324"),
            (-1.5e300, "-1.5e+300"),
            (1e22, "1e+22"),
            (0.1, "0.1"),
            (100.0, "100.0"),
        ] {
            let mut s = String::new();
            write_binary64(x, &mut s);
            assert_eq!(s, want, "{x:e}");
        }
    }

    #[test]
    fn strict_json_and_size_limit() {
        let text = base().to_string().replace("\"alpha\":0.5", "\"alpha\":NaN");
        assert!(text.contains("NaN"));
        assert_eq!(
            Manifest::parse(&text, &Limits::default())
                .unwrap_err()
                .code(),
            ErrorCode::InvalidManifest
        );
        assert_eq!(
            Manifest::parse("[1]", &Limits::default())
                .unwrap_err()
                .code(),
            ErrorCode::InvalidManifest
        );
        let limits = Limits {
            max_manifest_bytes: 10,
            ..Limits::default()
        };
        assert_eq!(
            Manifest::parse(&base().to_string(), &limits)
                .unwrap_err()
                .code(),
            ErrorCode::LimitExceeded
        );
    }

    #[test]
    fn unknown_fields_ignored_and_canonical_json_sorted_compact() {
        let mut v = base();
        v["zzz"] = json!({"nested": true});
        v["target"]["extra"] = json!(1);
        v["provenance"] = json!({"b": 1, "a": {"y": 2, "x": [1, 2]}, "é": "ü"});
        let m = Manifest::from_value(&v, &Limits::default()).unwrap();
        let s = m.to_canonical_json().unwrap();
        // Compact: no whitespace outside strings (the only strings here hold no spaces).
        assert!(!s.contains([' ', '\n', '\t']), "{s}");
        assert!(!s.contains("zzz") && !s.contains("extra"));
        assert!(
            s.starts_with("{\"alpha\":0.5,\"feature\":{\"direction\":\"decrease\""),
            "{s}"
        );
        assert!(
            s.contains("\"provenance\":{\"a\":{\"x\":[1,2],\"y\":2},\"b\":1,\"é\":\"ü\"}"),
            "{s}"
        );
        let again = Manifest::parse(&s, &Limits::default()).unwrap();
        assert_eq!(again, m);
        assert_eq!(again.to_canonical_json().unwrap(), s);
    }
}

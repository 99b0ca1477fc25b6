//! Differential reader: `steermap::Artifact::from_bytes` against an independent parse of the
//! same bytes with the `safetensors` crate (`SafeTensors::deserialize`, `read_metadata`) and
//! `serde_json` (header JSON and the `__metadata__["steermap"]` manifest string). The core has
//! its own strict JSON parser (spec §2.4) and its own §2.2 checks, so the two sides share no
//! parsing code.
//!
//! # Which inputs both sides must agree on
//!
//! The safetensors crate and serde_json are not a steermap reader, and the spec lets steermap
//! reject more. So the invariants below hold on precisely defined domains:
//!
//! * **D** (the agreement domain): inputs whose header region (bytes 8..8+N) is not valid JSON
//!   to serde_json, or is valid JSON with **no duplicate object key at any level** and **no
//!   negative-zero number literal** (`-0`, `-0.0`, `-0e0`, …) anywhere. Excluded because the
//!   readers legitimately differ there: format 1.0 said duplicate keys "keep the last
//!   occurrence" (serde's derived structs inside the safetensors crate reject duplicate fields;
//!   format 1.1 rejects every duplicate), and 1.0 was silent on `-0` in `shape` /
//!   `data_offsets` (1.1 rejects it as the crate's `usize` fields do; kept out of D so the
//!   invariants do not rest on that decision). On D,
//!   1.0 and 1.1 say the same thing. Where serde_json rejects the header, D holds and steermap
//!   must reject too (every such input breaks a §2.4 rule: serde_json is RFC 8259 strict,
//!   rejects lone surrogates and numbers beyond binary64, and its recursion limit 128 is above
//!   §2.4's 64).
//! * **S** (structural domain, ⊂ D): additionally the file has a header region
//!   (len ≥ 8, N ≤ `max_header_bytes`, 8 + N ≤ len), the header starts with `{`, parses to a
//!   serde_json object nested at most 64 levels (the header object is level 1), `__metadata__`
//!   is absent or an object, and every tensor entry that has a string `dtype` names one of the
//!   13 dtypes of §2.2.5. Outside S steermap rejects things the crate accepts (16 MiB vs 100 MB
//!   header limit, leading whitespace, depth 65..128, `"__metadata__": null`, F8/F4 dtypes).
//!
//! # Invariants
//!
//! 1. (§2.2.1–3, every input) the length checks decide exactly: len < 8 → `truncated`;
//!    N > `max_header_bytes` → `limit_exceeded`; 8 + N > len → `truncated`.
//! 2. (D) steermap accepts ⇒ the safetensors crate accepts (64-bit targets).
//! 3. (D) the crate rejects ⇒ steermap rejects with a §2.2 code (`truncated`, `invalid_header`,
//!    `invalid_offsets`, or `limit_exceeded` for N): nothing structurally broken gets past §2.2.
//! 4. (S) steermap rejects with `invalid_header` / `invalid_offsets` / `truncated` ⇒ the crate
//!    rejects. With 3: on S the two structural verdicts are the same.
//! 5. (accepted, D) every tensor steermap reports (`Artifact::named_tensors`) is in the crate's
//!    view with the same dtype, the same shape, and the crate's bytes at the crate's
//!    `data_offsets` equal steermap's tensor re-encoded (`Tensor::to_le_bytes`, bit for bit; for
//!    F16/BF16 the exact f32 conversion round-trips). The crate's offsets equal the raw
//!    `data_offsets` of the serde_json header. The reported names are exactly the §4.1 names the
//!    manifest's configuration uses for m = 0..M−1 (unknown / unused tensors dropped, §3.5).
//!    (steermap's API does not expose raw offsets; equal bytes at the crate's offsets is the
//!    observable form of "same offsets".)
//! 6. (accepted, D) the crate's `__metadata__` has a `steermap` string; serde_json parses it to
//!    an object (no duplicates, no −0: manifests outside that are not compared) whose known
//!    fields (§3.2, §3.4) equal the typed manifest: strings and enumerations equal, uint and
//!    integer fields equal exactly, number fields equal as binary64, `provenance` equal as JSON.
//! 7. (accepted) the manifest re-encodes canonically (§9): `manifest_json()` is compact (no
//!    whitespace outside strings), object keys strictly increasing by code point at every level,
//!    parses back (steermap) to the same manifest; `to_bytes()` reads back to an equal artifact
//!    whose `to_bytes()` is byte-identical (a fixed point), is accepted by the crate, and has
//!    `steermap` as its only `__metadata__` key.
#![no_main]

use std::collections::BTreeSet;
use std::fmt;

use libfuzzer_sys::fuzz_target;
use safetensors::SafeTensors;
use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use serde_json::Value;
use steermap::manifest::{Calibration, Method, Plan};
use steermap::{Artifact, Dtype, ErrorCode, Limits, Manifest};

/// A serde_json parse that also records what the agreement domain needs.
struct Scan {
    value: Value,
    /// A duplicate key in some object.
    dup: bool,
    /// A number literal that serde_json reads as −0.0 (`-0`, `-0.0`, …).
    neg_zero: bool,
    /// Nesting depth: 0 for scalars, 1 + max over children for arrays and objects.
    depth: usize,
    /// Object keys strictly increasing (code point order) at every level.
    sorted: bool,
}

impl Scan {
    fn leaf(value: Value) -> Scan {
        Scan {
            value,
            dup: false,
            neg_zero: false,
            depth: 0,
            sorted: true,
        }
    }
}

impl<'de> Deserialize<'de> for Scan {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Scan, D::Error> {
        deserializer.deserialize_any(ScanVisitor)
    }
}

struct ScanVisitor;

impl<'de> Visitor<'de> for ScanVisitor {
    type Value = Scan;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::Bool(v)))
    }
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::from(v)))
    }
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::from(v)))
    }
    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Scan, E> {
        let mut s = Scan::leaf(serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number));
        s.neg_zero = v == 0.0 && v.is_sign_negative();
        Ok(s)
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::String(v.to_owned())))
    }
    fn visit_string<E: de::Error>(self, v: String) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::String(v)))
    }
    fn visit_unit<E: de::Error>(self) -> Result<Scan, E> {
        Ok(Scan::leaf(Value::Null))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Scan, A::Error> {
        let mut out = Scan::leaf(Value::Null);
        let mut items = Vec::new();
        let mut depth = 0;
        while let Some(child) = seq.next_element::<Scan>()? {
            out.dup |= child.dup;
            out.neg_zero |= child.neg_zero;
            out.sorted &= child.sorted;
            depth = depth.max(child.depth);
            items.push(child.value);
        }
        out.depth = depth + 1;
        out.value = Value::Array(items);
        Ok(out)
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Scan, A::Error> {
        let mut out = Scan::leaf(Value::Null);
        let mut obj = serde_json::Map::new();
        let mut seen = BTreeSet::new();
        let mut last: Option<String> = None;
        let mut depth = 0;
        while let Some(key) = map.next_key::<String>()? {
            let child: Scan = map.next_value()?;
            out.dup |= !seen.insert(key.clone());
            // Rust's `str` order is byte-wise UTF-8 order, which equals code-point order.
            out.sorted &= last.as_deref().is_none_or(|l| l < key.as_str());
            out.neg_zero |= child.neg_zero;
            out.dup |= child.dup;
            out.sorted &= child.sorted;
            depth = depth.max(child.depth);
            obj.insert(key.clone(), child.value);
            last = Some(key);
        }
        out.depth = depth + 1;
        out.value = Value::Object(obj);
        Ok(out)
    }
}

fn scan(text: &str) -> Option<Scan> {
    serde_json::from_str::<Scan>(text).ok()
}

/// The §4.1 tensor-name suffixes the manifest's configuration uses at every step.
fn used_suffixes(m: &Manifest) -> Vec<&'static str> {
    let mut out = vec!["gate.weight", "gate.bias"];
    if m.gate.calibration == Calibration::Platt {
        out.push("gate.platt");
    }
    match m.method {
        Method::Dimas => {
            out.extend(["source", "image"]);
            let map = m.map.as_ref().expect("a dimas manifest has map");
            if map.target_samples {
                out.push("target");
            }
            match map.plan {
                Plan::None => {}
                Plan::Dense => out.push("plan.dense"),
                Plan::LowRank => out.extend(["plan.q", "plan.r", "plan.g"]),
                Plan::Sparse => out.extend(["plan.rows", "plan.cols", "plan.values"]),
            }
        }
        Method::MeanDifference => out.push("shift"),
        Method::Regression => {
            out.extend(["regression.weight", "regression.bias", "regression.target"])
        }
    }
    out
}

fn st_dtype(d: Dtype) -> safetensors::Dtype {
    use safetensors::Dtype as S;
    match d {
        Dtype::BOOL => S::BOOL,
        Dtype::U8 => S::U8,
        Dtype::I8 => S::I8,
        Dtype::U16 => S::U16,
        Dtype::I16 => S::I16,
        Dtype::F16 => S::F16,
        Dtype::BF16 => S::BF16,
        Dtype::U32 => S::U32,
        Dtype::I32 => S::I32,
        Dtype::F32 => S::F32,
        Dtype::U64 => S::U64,
        Dtype::I64 => S::I64,
        Dtype::F64 => S::F64,
    }
}

const DTYPES: [&str; 13] = [
    "BOOL", "U8", "I8", "U16", "I16", "F16", "BF16", "U32", "I32", "F32", "U64", "I64", "F64",
];

/// `raw` (serde_json's view of the manifest) agrees with the typed manifest on every known field.
fn check_manifest_fields(raw: &Value, m: &Manifest) {
    let get = |path: &str| -> Option<&Value> {
        path.split('.').try_fold(raw, |v, k| v.as_object()?.get(k))
    };
    let string = |path: &str| get(path).and_then(Value::as_str);
    let uint = |path: &str| get(path).and_then(Value::as_u64);
    let number = |path: &str| get(path).and_then(Value::as_f64);
    assert_eq!(string("format"), Some(m.format.as_str()));
    assert_eq!(string("format_version"), Some(m.format_version.as_str()));
    let requires: Option<Vec<&str>> = get("requires")
        .and_then(Value::as_array)
        .and_then(|a| a.iter().map(Value::as_str).collect());
    assert_eq!(
        requires,
        Some(m.requires.iter().map(String::as_str).collect())
    );
    let t = &m.target;
    assert_eq!(string("target.policy_id"), Some(t.policy_id.as_str()));
    assert_eq!(string("target.policy_type"), Some(t.policy_type.as_str()));
    assert_eq!(string("target.hook"), Some(t.hook.as_str()));
    match get("target.layer") {
        None | Some(Value::Null) => assert_eq!(t.layer, None),
        Some(v) => assert_eq!(v.as_i64(), t.layer),
    }
    assert_eq!(uint("target.hidden_size"), Some(t.hidden_size));
    assert_eq!(uint("target.num_steps"), Some(t.num_steps));
    let tokens: Option<Vec<u64>> = get("target.tokens")
        .and_then(Value::as_array)
        .and_then(|a| a.iter().map(Value::as_u64).collect());
    assert_eq!(tokens.as_deref(), Some(&t.tokens[..]));
    assert_eq!(
        string("target.activation_dtype"),
        Some(t.activation_dtype.as_str())
    );
    let f = &m.feature;
    assert_eq!(string("feature.name"), Some(f.name.as_str()));
    assert_eq!(string("feature.definition"), f.definition.as_deref());
    assert_eq!(number("feature.tau"), Some(f.tau));
    assert_eq!(number("feature.q_low"), Some(f.q_low));
    assert_eq!(number("feature.q_high"), Some(f.q_high));
    assert_eq!(string("feature.direction"), Some(f.direction.as_str()));
    assert_eq!(string("method"), Some(m.method.as_str()));
    assert_eq!(number("alpha"), Some(m.alpha));
    assert_eq!(string("gate.kind"), Some(m.gate.kind.as_str()));
    assert_eq!(string("gate.calibration"), Some(m.gate.calibration.as_str()));
    assert_eq!(number("gate.threshold"), Some(m.gate.threshold));
    assert_eq!(string("gate.aggregation"), Some(m.gate.aggregation.as_str()));
    if m.method == Method::Dimas {
        let map = m.map.as_ref().expect("dimas has map");
        assert_eq!(string("map.plan"), Some(map.plan.as_str()));
        assert_eq!(
            get("map.target_samples").and_then(Value::as_bool),
            Some(map.target_samples)
        );
    }
    assert_eq!(
        get("provenance").and_then(Value::as_object),
        Some(&m.provenance)
    );
}

/// No JSON whitespace outside strings.
fn compact(json: &str) -> bool {
    let mut in_string = false;
    let mut escaped = false;
    for b in json.bytes() {
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
        } else if b == b'"' {
            in_string = true;
        } else if matches!(b, b' ' | b'\t' | b'\n' | b'\r') {
            return false;
        }
    }
    true
}

fn structural(code: ErrorCode, n: Option<u64>, limits: &Limits) -> bool {
    match code {
        ErrorCode::Truncated | ErrorCode::InvalidHeader | ErrorCode::InvalidOffsets => true,
        ErrorCode::LimitExceeded => n.is_some_and(|n| n > limits.max_header_bytes),
        _ => false,
    }
}

fuzz_target!(|data: &[u8]| {
    let limits = Limits::default();
    let ours = Artifact::from_bytes(data);
    let theirs = SafeTensors::deserialize(data);

    // Invariant 1: the length checks of §2.2.1–3 decide exactly.
    let n = data
        .first_chunk::<8>()
        .map(|p| u64::from_le_bytes(*p));
    let code = ours.as_ref().err().map(steermap::Error::code);
    match n {
        None => assert_eq!(code, Some(ErrorCode::Truncated)),
        Some(n) if n > limits.max_header_bytes => {
            assert_eq!(code, Some(ErrorCode::LimitExceeded))
        }
        Some(n) if n + 8 > data.len() as u64 => assert_eq!(code, Some(ErrorCode::Truncated)),
        Some(_) => {}
    }
    let header = n
        .filter(|&n| n <= limits.max_header_bytes && n + 8 <= data.len() as u64)
        .and_then(|n| data.get(8..8 + n as usize));
    let header_text = header.and_then(|h| core::str::from_utf8(h).ok());
    let header_scan = header_text.and_then(scan);
    let in_d = header_scan.as_ref().is_none_or(|s| !s.dup && !s.neg_zero);
    if !in_d {
        return;
    }
    let in_s = header_text.is_some_and(|t| t.starts_with('{'))
        && header_scan.as_ref().is_some_and(|s| {
            let Value::Object(obj) = &s.value else {
                return false;
            };
            s.depth <= 64
                && obj
                    .get("__metadata__")
                    .is_none_or(|m| m.is_object())
                && obj.iter().filter(|(k, _)| *k != "__metadata__").all(|(_, e)| {
                    e.get("dtype")
                        .and_then(Value::as_str)
                        .is_none_or(|d| DTYPES.contains(&d))
                })
        });

    // Invariants 2–4: the structural verdicts.
    #[cfg(target_pointer_width = "64")]
    {
        if ours.is_ok() {
            assert!(
                theirs.is_ok(),
                "steermap accepted a file the safetensors crate rejects: {:?}",
                theirs.err()
            );
        }
        if let Err(e) = &theirs {
            let code = code.expect("both reject");
            assert!(
                structural(code, n, &limits),
                "the crate rejects ({e:?}) but steermap got past §2.2 and failed with {code:?}"
            );
        }
        if in_s && code.is_some_and(|c| structural(c, n, &limits)) {
            assert!(
                theirs.is_err(),
                "steermap rejects a structurally valid file with {:?}: {}",
                code,
                ours.as_ref().err().map(|e| e.message().to_owned()).unwrap_or_default()
            );
        }
    }
    let (Ok(artifact), Ok(st)) = (ours, theirs) else {
        return;
    };
    let header_obj = header_scan
        .as_ref()
        .and_then(|s| s.value.as_object())
        .expect("an accepted header is a JSON object to serde_json");
    let (_, st_meta) = SafeTensors::read_metadata(data).expect("deserialize accepted it");

    // Invariant 5: tensors.
    let manifest = artifact.manifest();
    let suffixes = used_suffixes(manifest);
    let mut expected_names: Vec<String> = (0..artifact.num_steps())
        .flat_map(|m| suffixes.iter().map(move |s| format!("steps.{m}.{s}")))
        .collect();
    let mut reported = Vec::new();
    for (name, tensor) in artifact.named_tensors() {
        let view = st
            .tensor(&name)
            .unwrap_or_else(|e| panic!("steermap reports {name}, the crate has no such tensor: {e}"));
        assert_eq!(view.dtype(), st_dtype(tensor.dtype()), "{name}: dtype");
        assert_eq!(view.shape(), tensor.shape(), "{name}: shape");
        assert_eq!(view.data(), &tensor.to_le_bytes()[..], "{name}: data");
        let info = st_meta.info(&name).expect("the crate lists it");
        let raw_offsets: Option<Vec<u64>> = header_obj
            .get(&name)
            .and_then(|e| e.get("data_offsets"))
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(Value::as_u64).collect());
        assert_eq!(
            raw_offsets,
            Some(vec![info.data_offsets.0 as u64, info.data_offsets.1 as u64]),
            "{name}: offsets"
        );
        reported.push(name);
    }
    expected_names.sort();
    reported.sort();
    assert_eq!(reported, expected_names, "reported tensor names");

    // Invariant 6: the manifest as serde_json reads it.
    let manifest_str = st_meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("steermap"))
        .expect("an accepted file has __metadata__.steermap");
    let raw = scan(manifest_str).expect("an accepted manifest is JSON to serde_json");
    assert!(raw.value.is_object());
    if !raw.dup && !raw.neg_zero {
        check_manifest_fields(&raw.value, manifest);
    }

    // Invariant 7: canonical re-encoding (§9).
    let json = artifact.manifest_json();
    assert!(compact(&json), "manifest_json is not compact: {json}");
    let canon = scan(&json).expect("manifest_json is JSON");
    assert!(
        canon.sorted && !canon.dup,
        "manifest_json keys not sorted: {json}"
    );
    let reparsed = Manifest::parse(&json, &limits).expect("manifest_json parses");
    assert_eq!(&reparsed, manifest);
    let bytes = artifact.to_bytes().expect("an accepted artifact can be written");
    let again = Artifact::from_bytes(&bytes).expect("written artifacts read back");
    assert_eq!(again, artifact);
    assert_eq!(again.manifest_json(), json);
    assert_eq!(again.to_bytes().expect("writes"), bytes, "to_bytes is a fixed point");
    let (_, meta2) = SafeTensors::read_metadata(&bytes).expect("the crate reads our output");
    let keys: Vec<&String> = meta2.metadata().as_ref().map(|m| m.keys().collect()).unwrap_or_default();
    assert_eq!(keys, vec!["steermap"]);
});

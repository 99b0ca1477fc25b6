//! Self-test of the conformance runner on vectors built in Rust (msgpack calls included).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::collections::HashMap;

use serde::Serialize;
use steermap::ArtifactBuilder;
use steermap::conformance;
use steermap::manifest::Method;

#[derive(Serialize)]
struct Call {
    step: i64,
    n_tokens: u64,
    alpha: f64,
    #[serde(with = "serde_bytes")]
    hidden: Vec<u8>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", with = "serde_bytes")]
    expected: Option<Vec<u8>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    steered: Option<Vec<u64>>,
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn files() -> HashMap<String, Vec<u8>> {
    let mut files = HashMap::new();
    let mut b = ArtifactBuilder::new(Method::Dimas, 2, 1, &[0]);
    b.gate(0, vec![1.0, 0.0], 0.0)
        .dimas(0, vec![1.0, 0.0, 3.0, 0.0], vec![0.0, 1.0, 0.0, 3.0]);
    files.insert(
        "cases/a1.steer.safetensors".to_owned(),
        b.to_bytes_unchecked().unwrap(),
    );
    let calls = vec![
        Call {
            step: 0,
            n_tokens: 1,
            alpha: 0.5,
            hidden: f32s(&[2.9, 0.2]),
            error: None,
            expected: Some(f32s(&[1.45, 1.6])),
            steered: Some(vec![0]),
        },
        Call {
            step: 0,
            n_tokens: 1,
            alpha: 0.5,
            hidden: f32s(&[-1.0, 0.0]),
            error: None,
            expected: Some(f32s(&[-1.0, 0.0])),
            steered: Some(vec![]),
        },
        Call {
            step: 1,
            n_tokens: 1,
            alpha: 0.5,
            hidden: f32s(&[2.9, 0.2]),
            error: Some("step_out_of_range".into()),
            expected: None,
            steered: None,
        },
        Call {
            step: 0,
            n_tokens: 1,
            alpha: 1.5,
            hidden: f32s(&[2.9, 0.2]),
            error: Some("invalid_alpha".into()),
            expected: None,
            steered: None,
        },
        Call {
            step: 0,
            n_tokens: u64::MAX,
            alpha: 0.5,
            hidden: f32s(&[2.9, 0.2]),
            error: Some("hidden_size_mismatch".into()),
            expected: None,
            steered: None,
        },
        Call {
            step: 0,
            n_tokens: 1,
            alpha: 0.5,
            hidden: vec![0, 0, 0, 0, 0, 0, 0, 0, 0],
            error: Some("hidden_size_mismatch".into()),
            expected: None,
            steered: None,
        },
        Call {
            step: 0,
            n_tokens: 1,
            alpha: 0.5,
            hidden: f32s(&[f32::NAN, 0.2]),
            error: Some("non_finite_input".into()),
            expected: None,
            steered: None,
        },
    ];
    files.insert(
        "cases/a1.calls.msgpack".to_owned(),
        rmp_serde::to_vec_named(&calls).unwrap(),
    );
    let wrong = vec![Call {
        step: 0,
        n_tokens: 1,
        alpha: 0.5,
        hidden: f32s(&[2.9, 0.2]),
        error: None,
        expected: Some(f32s(&[1.45, 1.7])),
        steered: Some(vec![0]),
    }];
    files.insert(
        "cases/wrong.calls.msgpack".to_owned(),
        rmp_serde::to_vec_named(&wrong).unwrap(),
    );
    let mut bytes = files["cases/a1.steer.safetensors"].clone();
    bytes.truncate(5);
    files.insert("cases/trunc.steer.safetensors".to_owned(), bytes);
    files
}

#[test]
fn runner_passes_good_cases_and_reports_bad_ones() {
    let files = files();
    let manifest = serde_json::json!({
        "format": "steermap-conformance",
        "spec_version": "1.0",
        "defaults": {"atol": 1e-5, "rtol": 1e-4},
        "cases": [
            {"id": "a1", "clause": "A.1", "description": "", "artifact": "cases/a1.steer.safetensors", "expect": "valid", "deep": true, "calls": "cases/a1.calls.msgpack"},
            {"id": "trunc", "clause": "2.2", "artifact": "cases/trunc.steer.safetensors", "expect": "invalid", "error": "truncated"},
            {"id": "trunc-wrong-code", "clause": "2.2", "artifact": "cases/trunc.steer.safetensors", "expect": "invalid", "error": "invalid_header"},
            {"id": "wrong-output", "artifact": "cases/a1.steer.safetensors", "expect": "valid", "calls": "cases/wrong.calls.msgpack", "atol": 1e-6},
            {"id": "missing-file", "artifact": "cases/nope.steer.safetensors", "expect": "valid"},
            {"id": "valid-but-expected-invalid", "artifact": "cases/a1.steer.safetensors", "expect": "invalid", "error": "truncated"}
        ]
    });
    let report = conformance::run(manifest.to_string().as_bytes(), |p| {
        files
            .get(p)
            .cloned()
            .ok_or_else(|| "no such file".to_owned())
    })
    .unwrap();
    let failed: Vec<&str> = report.failures().map(|c| c.id.as_str()).collect();
    assert_eq!(
        failed,
        vec![
            "trunc-wrong-code",
            "wrong-output",
            "missing-file",
            "valid-but-expected-invalid"
        ],
        "{report:?}"
    );
    assert_eq!(report.summary(), "2 passed, 4 failed");
}

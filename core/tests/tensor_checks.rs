//! §4.2–§4.4: structure, dtype, shape, limits, finiteness, values, deep validation; order.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::manifest::{Calibration, Method, Plan};
use steermap::{Artifact, ArtifactBuilder, Dtype, ErrorCode, Limits, Tensor};

const D: usize = 3;

fn dimas(plan: Plan, target: bool) -> ArtifactBuilder {
    let mut b = ArtifactBuilder::new(Method::Dimas, D, 2, &[0]);
    if let Some(map) = b.manifest_mut().map.as_mut() {
        map.plan = plan;
        map.target_samples = target;
    }
    for m in 0..2 {
        b.gate(m, vec![1.0, 0.0, 0.0], 0.0);
        // n = 2 source rows, k = 3 target rows
        let t = vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 4.0, 6.0];
        // plan rows: row 0 → t0 and t1 equally; row 1 → t2
        let image = vec![0.5, 0.5, 0.5, 2.0, 4.0, 6.0];
        b.dimas(m, vec![1.0, 0.0, 0.0, 3.0, 0.0, 0.0], image);
        if target {
            b.target_samples(m, Dtype::F32, t);
        }
        match plan {
            Plan::None => {}
            Plan::Dense => {
                b.plan_dense(m, 2, 3, vec![0.25, 0.25, 0.0, 0.0, 0.0, 0.5]);
            }
            Plan::LowRank => {
                // Q = [[1,0],[0,1]], g = [2, 4], R = [[1,0],[1,0],[0,2]] → P = [[.5,.5,0],[0,0,.5]]
                b.plan_low_rank(
                    m,
                    2,
                    3,
                    vec![1.0, 0.0, 0.0, 1.0],
                    vec![1.0, 0.0, 1.0, 0.0, 0.0, 2.0],
                    vec![2.0, 4.0],
                );
            }
            Plan::Sparse => {
                // duplicates summed: (0,0) twice
                b.plan_sparse(
                    m,
                    vec![0, 0, 0, 1],
                    vec![0, 0, 1, 2],
                    vec![0.1, 0.15, 0.25, 0.5],
                );
            }
        }
    }
    b
}

fn code_of(b: &ArtifactBuilder) -> ErrorCode {
    let bytes = b.to_bytes_unchecked().unwrap();
    Artifact::from_bytes(&bytes).unwrap_err().code()
}

#[test]
fn valid_variants_load_and_pass_deep() {
    for plan in [Plan::None, Plan::Dense, Plan::LowRank, Plan::Sparse] {
        let a = dimas(plan, plan != Plan::None).build().unwrap();
        a.validate_deep().unwrap();
    }
    dimas(Plan::None, true)
        .build()
        .unwrap()
        .validate_deep()
        .unwrap();
}

#[test]
fn deep_validation_detects_wrong_images() {
    for plan in [Plan::Dense, Plan::LowRank, Plan::Sparse] {
        let mut b = dimas(plan, true);
        b.dimas(
            1,
            vec![1.0, 0.0, 0.0, 3.0, 0.0, 0.0],
            vec![0.5, 0.5, 0.5, 2.0, 4.001, 6.0],
        );
        let a = b.build().unwrap(); // shallow validation passes
        let e = a.validate_deep().unwrap_err();
        assert_eq!(e.code(), ErrorCode::ImageMismatch, "{plan:?}");
        assert!(e.message().contains("steps.1.image"), "{e}");
        // within tolerance ε(1 + |B|) = 1e-4·5 passes
        let mut b = dimas(plan, true);
        b.dimas(
            1,
            vec![1.0, 0.0, 0.0, 3.0, 0.0, 0.0],
            vec![0.5, 0.5, 0.5, 2.0, 4.0004, 6.0],
        );
        b.build().unwrap().validate_deep().unwrap();
    }
    // half-precision images use ε = 1e-3
    let mut b = dimas(Plan::Dense, true);
    b.manifest_mut().requires.push("half-precision".into());
    b.dimas_dtype(
        0,
        Dtype::F16,
        vec![1.0, 0.0, 0.0, 3.0, 0.0, 0.0],
        vec![0.5, 0.5, 0.5, 2.0, 4.0, 6.0],
    );
    b.build().unwrap().validate_deep().unwrap();
}

#[test]
fn structure_order_missing_dtype_shape_limit() {
    // missing at step 0 beats a dtype problem at step 1
    let mut b = dimas(Plan::Dense, true);
    b.remove("steps.0.plan.dense");
    b.tensor(
        "steps.1.gate.weight",
        Tensor::float(Dtype::F16, vec![3], vec![1.0, 0.0, 0.0]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::MissingTensor);
    // structural errors beat non-finite values anywhere
    let mut b = dimas(Plan::None, false);
    b.tensor(
        "steps.0.gate.weight",
        Tensor::f32(vec![3], vec![f32::NAN, 0.0, 0.0]).unwrap(),
    );
    b.tensor(
        "steps.1.image",
        Tensor::f32(vec![3, 3], vec![0.0; 9]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::ShapeMismatch);
    // dtype before shape within a tensor
    let mut b = dimas(Plan::None, false);
    b.tensor(
        "steps.0.gate.bias",
        Tensor::i64(vec![2], vec![0, 0]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::DtypeMismatch);
    // F16 without half-precision
    let mut b = dimas(Plan::None, false);
    b.dimas_dtype(
        0,
        Dtype::F16,
        vec![1.0, 0.0, 0.0, 3.0, 0.0, 0.0],
        vec![0.0; 6],
    );
    assert_eq!(code_of(&b), ErrorCode::DtypeMismatch);
    b.manifest_mut().requires.push("half-precision".into());
    assert!(b.build().is_ok());
    // F16 never allowed for gate tensors
    b.tensor(
        "steps.0.gate.weight",
        Tensor::float(Dtype::F16, vec![3], vec![1.0, 0.0, 0.0]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::DtypeMismatch);
}

#[test]
fn shape_rules() {
    let cases: Vec<(&str, Tensor)> = vec![
        (
            "steps.0.gate.weight",
            Tensor::f32(vec![4], vec![0.0; 4]).unwrap(),
        ),
        (
            "steps.0.gate.weight",
            Tensor::f32(vec![1, 3], vec![0.0; 3]).unwrap(),
        ),
        ("steps.0.gate.bias", Tensor::f32(vec![], vec![0.0]).unwrap()),
        ("steps.0.source", Tensor::f32(vec![0, 3], vec![]).unwrap()),
        (
            "steps.0.source",
            Tensor::f32(vec![2, 4], vec![0.0; 8]).unwrap(),
        ),
        (
            "steps.0.image",
            Tensor::f32(vec![1, 3], vec![0.0; 3]).unwrap(),
        ),
        ("steps.0.target", Tensor::f32(vec![0, 3], vec![]).unwrap()),
        (
            "steps.0.plan.dense",
            Tensor::f32(vec![2, 2], vec![1.0; 4]).unwrap(),
        ),
        (
            "steps.0.plan.dense",
            Tensor::f32(vec![6], vec![1.0; 6]).unwrap(),
        ),
    ];
    for (name, t) in cases {
        let mut b = dimas(Plan::Dense, true);
        b.tensor(name, t);
        assert_eq!(code_of(&b), ErrorCode::ShapeMismatch, "{name}");
    }
    let mut b = dimas(Plan::LowRank, true);
    b.tensor(
        "steps.0.plan.g",
        Tensor::f32(vec![3], vec![1.0; 3]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::ShapeMismatch);
    let mut b = dimas(Plan::LowRank, true);
    b.plan_low_rank(0, 2, 3, vec![], vec![], vec![]);
    assert_eq!(code_of(&b), ErrorCode::ShapeMismatch); // r = 0
    let mut b = dimas(Plan::Sparse, true);
    b.plan_sparse(0, vec![0, 1], vec![0, 1, 2], vec![1.0, 1.0]);
    assert_eq!(code_of(&b), ErrorCode::ShapeMismatch);
    // platt required iff calibration = platt
    let mut b = dimas(Plan::None, false);
    b.manifest_mut().gate.calibration = Calibration::Platt;
    assert_eq!(code_of(&b), ErrorCode::MissingTensor);
    b.platt(0, 1.0, 0.0).platt(1, 1.0, 0.0);
    assert!(b.build().is_ok());
}

#[test]
fn limits_on_samples_and_rank() {
    let b = dimas(Plan::LowRank, true);
    let bytes = b.to_bytes_unchecked().unwrap();
    let lim = Limits {
        max_samples: 1,
        ..Limits::default()
    };
    assert_eq!(
        Artifact::from_bytes_with_limits(&bytes, &lim)
            .unwrap_err()
            .code(),
        ErrorCode::LimitExceeded
    );
    let lim = Limits {
        max_rank: 1,
        ..Limits::default()
    };
    assert_eq!(
        Artifact::from_bytes_with_limits(&bytes, &lim)
            .unwrap_err()
            .code(),
        ErrorCode::LimitExceeded
    );
    let lim = Limits {
        max_samples: 2,
        ..Limits::default()
    }; // n = 2 ok, k = 3 not
    let e = Artifact::from_bytes_with_limits(&bytes, &lim).unwrap_err();
    assert_eq!(e.code(), ErrorCode::LimitExceeded);
    assert!(e.message().contains("steps.0.target"), "{e}");
}

#[test]
fn finiteness_then_values() {
    // non-finite at step 1 beats a value error at step 0
    let mut b = dimas(Plan::Dense, true);
    b.plan_dense(0, 2, 3, vec![-1.0, 0.25, 0.0, 0.0, 0.0, 0.5]);
    b.tensor(
        "steps.1.target",
        Tensor::f32(vec![3, 3], vec![f32::INFINITY; 9]).unwrap(),
    );
    assert_eq!(code_of(&b), ErrorCode::NonFinite);
    // half-precision overflow to inf is non-finite after conversion
    let mut b = dimas(Plan::None, false);
    b.manifest_mut().requires.push("half-precision".into());
    b.dimas_dtype(
        0,
        Dtype::F16,
        vec![1e6, 0.0, 0.0, 3.0, 0.0, 0.0],
        vec![0.0; 6],
    );
    assert_eq!(code_of(&b), ErrorCode::NonFinite);
}

#[test]
fn value_rules() {
    let mut b = dimas(Plan::Dense, true);
    b.plan_dense(1, 2, 3, vec![-0.1, 0.25, 0.0, 0.0, 0.0, 0.5]);
    assert_eq!(code_of(&b), ErrorCode::InvalidValue);
    let mut b = dimas(Plan::Dense, true);
    b.plan_dense(0, 2, 3, vec![0.25, 0.25, 0.0, 0.0, 0.0, 0.0]);
    let e = Artifact::from_bytes(&b.to_bytes_unchecked().unwrap()).unwrap_err();
    assert_eq!(e.code(), ErrorCode::InvalidValue);
    assert!(e.message().contains("row 1"), "{e}");
    // -0.0 is not negative
    let mut b = dimas(Plan::Dense, true);
    b.plan_dense(0, 2, 3, vec![0.25, 0.25, -0.0, 0.0, 0.0, 0.5]);
    assert!(b.build().is_ok());
    let mut b = dimas(Plan::LowRank, true);
    b.plan_low_rank(
        0,
        2,
        3,
        vec![1.0, 0.0, 0.0, 1.0],
        vec![1.0, 0.0, 1.0, 0.0, 0.0, 2.0],
        vec![2.0, 0.0],
    );
    assert_eq!(code_of(&b), ErrorCode::InvalidValue);
    let mut b = dimas(Plan::LowRank, true);
    b.plan_low_rank(
        0,
        2,
        3,
        vec![1.0, 0.0, 0.0, -1.0],
        vec![1.0, 0.0, 1.0, 0.0, 0.0, 2.0],
        vec![2.0, 4.0],
    );
    assert_eq!(code_of(&b), ErrorCode::InvalidValue);
    let mut b = dimas(Plan::LowRank, true);
    b.plan_low_rank(
        0,
        2,
        3,
        vec![1.0, 0.0, 0.0, 1.0],
        vec![1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        vec![2.0, 4.0],
    );
    assert_eq!(code_of(&b), ErrorCode::InvalidValue); // row 1 has zero mass
    for (rows, cols) in [
        (vec![0, 0, 0, 2], vec![0, 0, 1, 2]),
        (vec![0, 0, 0, 1], vec![0, 0, 1, 3]),
        (vec![-1, 0, 0, 1], vec![0, 0, 1, 2]),
    ] {
        let mut b = dimas(Plan::Sparse, true);
        b.plan_sparse(0, rows, cols, vec![0.1, 0.15, 0.25, 0.5]);
        assert_eq!(code_of(&b), ErrorCode::InvalidValue);
    }
    let mut b = dimas(Plan::Sparse, true);
    b.plan_sparse(0, vec![0, 0, 0], vec![0, 0, 1], vec![0.1, 0.15, 0.25]);
    assert_eq!(code_of(&b), ErrorCode::InvalidValue); // row 1 has no mass
    // regression ‖w‖² = 0
    let mut b = ArtifactBuilder::new(Method::Regression, 2, 1, &[0]);
    b.gate(0, vec![1.0, 0.0], 0.0)
        .regression(0, vec![0.0, -0.0], 0.0, 1.0);
    assert_eq!(code_of(&b), ErrorCode::InvalidValue);
    b.regression(0, vec![0.0, 1e-30], 0.0, 1.0);
    assert!(b.build().is_ok());
}

#[test]
fn unknown_tensors_and_fields_ignored() {
    let mut b = dimas(Plan::None, false);
    b.tensor(
        "steps.0.extra",
        Tensor::f32(vec![1], vec![f32::NAN]).unwrap(),
    );
    b.tensor(
        "steps.2.gate.weight",
        Tensor::f32(vec![1], vec![1.0]).unwrap(),
    );
    b.tensor("steps.0.shift", Tensor::i64(vec![1], vec![1]).unwrap());
    b.manifest_mut()
        .provenance
        .insert("anything".into(), serde_json::json!([1, {"x": null}]));
    let a = b.build().unwrap();
    assert!(!a.named_tensors().any(|(name, _)| name == "steps.0.extra"));
    assert_eq!(a.named_tensors().count(), 8);
}

#[test]
fn linear_methods_ignore_map_and_require_their_tensors() {
    let mut b = ArtifactBuilder::new(Method::MeanDifference, 2, 2, &[0]);
    b.gate(0, vec![1.0, 0.0], 0.0)
        .gate(1, vec![1.0, 0.0], 0.0)
        .shift(0, vec![1.0, 1.0]);
    assert_eq!(code_of(&b), ErrorCode::MissingTensor);
    b.shift(1, vec![1.0, 1.0]);
    assert!(b.build().is_ok());
}

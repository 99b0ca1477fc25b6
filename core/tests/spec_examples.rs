//! The worked examples of spec Appendix A.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::manifest::{Aggregation, Calibration, Method};
use steermap::{ArtifactBuilder, Steerer};

#[test]
fn a1_dimas_nearest_neighbour_and_interpolation() {
    let mut b = ArtifactBuilder::new(Method::Dimas, 2, 1, &[0]);
    b.gate(0, vec![1.0, 0.0], 0.0)
        .dimas(0, vec![1.0, 0.0, 3.0, 0.0], vec![0.0, 1.0, 0.0, 3.0]);
    let artifact = b.build().unwrap();
    let mut s = Steerer::new(&artifact);

    let mut h = vec![2.9f32, 0.2];
    let steered = s.apply(0, &mut h, 1, 0.5).unwrap().to_vec();
    assert_eq!(steered, vec![0]);
    assert!(
        (h[0] - 1.45).abs() < 1e-6 && (h[1] - 1.6).abs() < 1e-6,
        "{h:?}"
    );

    let mut h = vec![-1.0f32, 0.0];
    let steered = s.apply(0, &mut h, 1, 0.5).unwrap().to_vec();
    assert!(steered.is_empty());
    assert_eq!(h, vec![-1.0, 0.0]);
}

fn majority_artifact() -> Steerer {
    // d = 1, w = 1, b = 0: the gate fires iff h > 0.
    let mut b = ArtifactBuilder::new(Method::MeanDifference, 1, 1, &[0, 1, 2]);
    b.manifest_mut().gate.aggregation = Aggregation::Majority;
    b.gate(0, vec![1.0], 0.0).shift(0, vec![10.0]);
    Steerer::new(&b.build().unwrap())
}

#[test]
fn a2_majority() {
    let mut s = majority_artifact();
    let mut h = vec![1.0f32, -1.0, 1.0];
    assert_eq!(s.apply(0, &mut h, 3, 1.0).unwrap(), &[0, 1, 2]);
    assert_eq!(h, vec![11.0, 9.0, 11.0]);

    let mut h = vec![-1.0f32, 1.0, -1.0];
    assert!(s.apply(0, &mut h, 3, 1.0).unwrap().is_empty());
    assert_eq!(h, vec![-1.0, 1.0, -1.0]);
}

#[test]
fn a3_regression() {
    let mut b = ArtifactBuilder::new(Method::Regression, 2, 1, &[0]);
    // gate always fires: w = 0, b = 1
    b.gate(0, vec![0.0, 0.0], 1.0)
        .regression(0, vec![0.0, 2.0], 1.0, 0.0);
    let mut s = Steerer::new(&b.build().unwrap());
    let mut h = vec![5.0f32, 1.0];
    assert_eq!(s.apply(0, &mut h, 1, 1.0).unwrap(), &[0]);
    assert_eq!(h, vec![5.0, -0.5]);
    // ŝ(H) = 0·5 + 2·(−0.5) + 1 = 0 = s*
    assert_eq!(0.0 * h[0] + 2.0 * h[1] + 1.0, 0.0);
}

#[test]
fn a4_platt() {
    // d = 1, w = 1, b = 0 so s = h; A = -2, B = 0.5, t = 0.5.
    let mut b = ArtifactBuilder::new(Method::MeanDifference, 1, 1, &[0]);
    b.manifest_mut().gate.calibration = Calibration::Platt;
    b.manifest_mut().gate.threshold = 0.5;
    b.gate(0, vec![1.0], 0.0)
        .platt(0, -2.0, 0.5)
        .shift(0, vec![1.0]);
    let mut s = Steerer::new(&b.build().unwrap());
    let mut h = vec![0.3f32];
    assert_eq!(s.apply(0, &mut h, 1, 1.0).unwrap(), &[0]);
    let mut h = vec![0.2f32];
    assert!(s.apply(0, &mut h, 1, 1.0).unwrap().is_empty());
    assert_eq!(h, vec![0.2]);
}

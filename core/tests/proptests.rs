//! Property tests: write → read round trips; random mutations never panic.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use proptest::prelude::*;
use steermap::manifest::{Aggregation, Calibration, Method, Plan};
use steermap::{Artifact, ArtifactBuilder, Dtype, Steerer};

#[derive(Debug, Clone)]
struct Spec {
    method: Method,
    d: usize,
    m: usize,
    tokens: Vec<usize>,
    n: Vec<usize>,
    dtype: Dtype,
    platt: bool,
    agg: Aggregation,
    plan: Plan,
    seed: u64,
    alpha: f64,
}

fn spec() -> impl Strategy<Value = Spec> {
    (
        prop_oneof![
            Just(Method::Dimas),
            Just(Method::MeanDifference),
            Just(Method::Regression)
        ],
        1usize..6,
        1usize..4,
        proptest::collection::btree_set(0usize..6, 1..4),
        proptest::collection::vec(1usize..5, 3),
        prop_oneof![Just(Dtype::F32), Just(Dtype::F16), Just(Dtype::BF16)],
        any::<bool>(),
        prop_oneof![
            Just(Aggregation::PerToken),
            Just(Aggregation::Majority),
            Just(Aggregation::TokenMean)
        ],
        prop_oneof![
            Just(Plan::None),
            Just(Plan::Dense),
            Just(Plan::LowRank),
            Just(Plan::Sparse)
        ],
        any::<u64>(),
        0.0f64..=1.0,
    )
        .prop_map(
            |(method, d, m, tokens, n, dtype, platt, agg, plan, seed, alpha)| Spec {
                method,
                d,
                m,
                tokens: tokens.into_iter().collect(),
                n,
                dtype,
                platt,
                agg,
                plan,
                seed,
                alpha,
            },
        )
}

/// Test values from the shared generator: uniform in [-2, 2), strictly positive, vectors.
struct Rng(steermap::synth::Rng);
impl Rng {
    fn f(&mut self) -> f32 {
        2.0 * self.0.uniform()
    }
    fn pos(&mut self) -> f32 {
        self.f().abs() + 0.01
    }
    fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.f()).collect()
    }
}

fn build(s: &Spec) -> ArtifactBuilder {
    let mut r = Rng(steermap::synth::Rng::new(s.seed));
    let mut b = ArtifactBuilder::new(s.method, s.d, s.m, &s.tokens);
    {
        let man = b.manifest_mut();
        man.alpha = s.alpha;
        man.gate.aggregation = s.agg;
        if s.platt {
            man.gate.calibration = Calibration::Platt;
            man.gate.threshold = 0.3;
        }
        if s.dtype != Dtype::F32 {
            man.requires.push("half-precision".into());
        }
        if let Some(map) = man.map.as_mut() {
            map.plan = s.plan;
            map.target_samples = s.plan != Plan::None || s.seed % 2 == 0;
        }
        man.provenance
            .insert("seed".into(), serde_json::json!(s.seed));
    }
    let target_samples = b.manifest().map.as_ref().is_some_and(|m| m.target_samples);
    for m in 0..s.m {
        let w = r.vec(s.d);
        b.gate(m, w, r.f());
        if s.platt {
            b.platt(m, r.f(), r.f());
        }
        let n = s.n[m % 3];
        let k = s.n[(m + 1) % 3];
        match s.method {
            Method::Dimas => {
                let src = r.vec(n * s.d);
                let img = r.vec(n * s.d);
                b.dimas_dtype(m, s.dtype, src, img);
                if target_samples {
                    let t = r.vec(k * s.d);
                    b.target_samples(m, s.dtype, t);
                }
                match s.plan {
                    Plan::None => {}
                    Plan::Dense => {
                        let p = (0..n * k).map(|_| r.pos()).collect();
                        b.plan_dense(m, n, k, p);
                    }
                    Plan::LowRank => {
                        let rank = 2;
                        let q = (0..n * rank).map(|_| r.pos()).collect();
                        let rr = (0..k * rank).map(|_| r.pos()).collect();
                        let g = (0..rank).map(|_| r.pos()).collect();
                        b.plan_low_rank(m, n, k, q, rr, g);
                    }
                    Plan::Sparse => {
                        let rows: Vec<i64> = (0..n as i64).chain([0]).collect();
                        let cols: Vec<i64> = rows.iter().map(|&i| i % k as i64).collect();
                        let vals = (0..rows.len()).map(|_| r.pos()).collect();
                        b.plan_sparse(m, rows, cols, vals);
                    }
                }
            }
            Method::MeanDifference => {
                let v = r.vec(s.d);
                b.shift(m, v);
            }
            Method::Regression => {
                let mut w = r.vec(s.d);
                w[0] = 1.0;
                b.regression(m, w, r.f(), r.f());
            }
        }
    }
    b
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1024, ..ProptestConfig::default() })]

    #[test]
    fn round_trip(s in spec()) {
        let artifact = build(&s).build().unwrap();
        let bytes = artifact.to_bytes().unwrap();
        let back = Artifact::from_bytes(&bytes).unwrap();
        prop_assert!(safetensors::SafeTensors::deserialize(&bytes).is_ok());
        prop_assert_eq!(back.manifest(), artifact.manifest());
        prop_assert_eq!(back.steps(), artifact.steps());
        prop_assert_eq!(
            back.named_tensors().collect::<Vec<_>>(),
            artifact.named_tensors().collect::<Vec<_>>()
        );
        prop_assert_eq!(back.manifest_json(), artifact.manifest_json());
        let again = back.to_bytes().unwrap();
        prop_assert_eq!(&again, &bytes);
        // the runtime prepares on any valid artifact
        let mut st = Steerer::new(&back);
        let n_tokens = s.tokens.iter().max().unwrap() + 1;
        let mut h = vec![0.25f32; n_tokens * s.d];
        st.apply(0, &mut h, n_tokens, s.alpha as f32).unwrap();
    }

    #[test]
    fn mutations_never_panic(s in spec(), edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), cut in any::<prop::sample::Index>(), truncate in any::<bool>()) {
        let bytes = build(&s).to_bytes_unchecked().unwrap();
        let mut mutated = bytes.clone();
        for (i, v) in &edits {
            let i = i.index(mutated.len());
            mutated[i] = *v;
        }
        if truncate {
            mutated.truncate(cut.index(mutated.len()));
        }
        match Artifact::from_bytes(&mutated) {
            Ok(a) => {
                // Differential check: whatever we accept, the safetensors crate accepts too.
                prop_assert!(safetensors::SafeTensors::deserialize(&mutated).is_ok());
                // still a valid artifact: the whole pipeline must work
                let _ = a.validate_deep();
                let mut st = Steerer::new(&a);
                let d = st.hidden_size();
                let n_tokens = st.tokens().iter().max().unwrap() + 1;
                let mut h = vec![0.5f32; n_tokens * d];
                for m in 0..st.num_steps() {
                    st.apply(m, &mut h, n_tokens, 0.7).unwrap();
                }
                prop_assert_eq!(a.to_bytes().map(|b| Artifact::from_bytes(&b).is_ok()).ok(), Some(true));
            }
            Err(e) => {
                prop_assert!(!e.message().is_empty());
            }
        }
    }

    #[test]
    fn truncation_is_an_error(s in spec(), cut in any::<prop::sample::Index>()) {
        let bytes = build(&s).to_bytes_unchecked().unwrap();
        let len = cut.index(bytes.len());
        let e = Artifact::from_bytes(&bytes[..len]).unwrap_err();
        // cutting inside the prefix or header is `truncated`; cutting the buffer is `invalid_offsets`
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let want = if len < 8 + n { steermap::ErrorCode::Truncated } else { steermap::ErrorCode::InvalidOffsets };
        prop_assert_eq!(e.code(), want);
    }
}

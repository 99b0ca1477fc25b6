//! What the apply benchmark matrix (`benches/matrix.rs`) and its wasm twin's data writer
//! (`examples/matrix_data.rs`) share: sizes, the distributions' data, the artifact, the timer.
//! Both must build the same rows and queries from the same seed, so they are made here once.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::time::Instant;

use steermap::manifest::{Aggregation, Method};
use steermap::synth::{LowRank, Rng};
use steermap::{Artifact, ArtifactBuilder, Dtype};

pub const N: usize = 3500;
pub const D: usize = 720;
pub const CALLS: usize = 8;
pub const TOKENS: usize = 10;
pub const VARIANTS: usize = 8;
pub const ALPHA: f32 = 0.5;

/// Median µs of `f` over about `budget_s` seconds (at least 5 calls, after 3 warm-ups); the
/// minimum with `STEERMAP_MATRIX_STAT=min` (on a loaded machine long calls are preempted more
/// often than short ones, which inflates the median of the batch cells more than that of the
/// 1-token ones).
pub fn time_us(budget_s: f64, mut f: impl FnMut(usize)) -> f64 {
    for i in 0..3 {
        f(i);
    }
    let mut t = Vec::new();
    let start = Instant::now();
    let mut i = 0;
    while t.len() < 5 || (start.elapsed().as_secs_f64() < budget_s && t.len() < 20_000) {
        let s = Instant::now();
        f(i);
        t.push(s.elapsed().as_secs_f64() * 1e6);
        i += 1;
    }
    t.sort_by(f64::total_cmp);
    if std::env::var("STEERMAP_MATRIX_STAT").is_ok_and(|v| v == "min") {
        t[0]
    } else {
        t[t.len() / 2]
    }
}

/// The 1-minute load average (the machine is shared: printed beside every number).
pub fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

/// Source rows and CALLS × TOKENS × VARIANTS queries of a synthetic distribution (seed 11):
/// `near` (a source row + 1 % noise), `structured` (fresh samples of the rank-24 model the
/// source rows come from), `isotropic` (N(0, 1) rows and queries).
pub fn synthetic(dist: &str) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(11);
    let q = CALLS * TOKENS * VARIANTS;
    if dist == "isotropic" {
        return (rng.normal_vec(N * D), rng.normal_vec(q * D));
    }
    let model = LowRank::new(&mut rng, D, 24, 8.0, 0.05);
    let source = model.sample(&mut rng, N);
    let queries = if dist == "near" {
        let mut out = Vec::with_capacity(q * D);
        for t in 0..q {
            let i = (t * 7919) % N;
            let row = &source[i * D..(i + 1) * D];
            let scale = (row.iter().map(|v| v * v).sum::<f32>() / D as f32).sqrt();
            out.extend(row.iter().map(|&v| v + 0.01 * scale * rng.normal()));
        }
        out
    } else {
        model.sample(&mut rng, q)
    };
    (source, queries)
}

/// Where the recorded demo-policy activations are (python-export/benchmarks/record_demo_activations.py).
pub fn default_fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/fixtures/demo-activations.safetensors")
}

/// The fixture's tensors `source` [n, d] and held-out `queries` [q, d] (F32): (source, queries,
/// d), or why not ("fixture missing" when the file is absent).
pub fn fixture(path: &Path) -> Result<(Vec<f32>, Vec<f32>, usize), String> {
    let bytes = std::fs::read(path).map_err(|_| "fixture missing".to_string())?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let get = |name: &str| -> Result<(Vec<f32>, usize, usize), String> {
        let t = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
        if t.dtype() != safetensors::Dtype::F32 || t.shape().len() != 2 {
            return Err(format!("{name}: expected a 2-d F32 tensor"));
        }
        Ok((steermap::f32s_from_le(t.data()), t.shape()[0], t.shape()[1]))
    };
    let (source, n, d) = get("source")?;
    let (queries, q, dq) = get("queries")?;
    if d != dq || n == 0 || q == 0 {
        return Err("source and queries disagree on d (or are empty)".into());
    }
    Ok((source, queries, d))
}

/// The storages of `source`/`image` measured: F32 only with `quick`, else F32, F16, BF16.
pub fn storages(quick: bool) -> &'static [(Dtype, &'static str)] {
    if quick {
        &[(Dtype::F32, "F32")]
    } else {
        &[
            (Dtype::F32, "F32"),
            (Dtype::F16, "F16"),
            (Dtype::BF16, "BF16"),
        ]
    }
}

/// One step, gate always firing (w = 0, b = 1), image = 0.9 · source + 0.1, tokens `tokens`
/// with majority aggregation, `source`/`image` stored as `dtype`.
pub fn artifact(source: &[f32], d: usize, dtype: Dtype, tokens: &[usize]) -> Artifact {
    let mut b = ArtifactBuilder::new(Method::Dimas, d, 1, tokens);
    b.manifest_mut().gate.aggregation = Aggregation::Majority;
    if dtype != Dtype::F32 {
        b.manifest_mut().requires.push("half-precision".into());
    }
    b.gate(0, vec![0.0; d], 1.0);
    let image: Vec<f32> = source.iter().map(|v| v * 0.9 + 0.1).collect();
    b.dimas_dtype(0, dtype, source.to_vec(), image);
    b.build().expect("valid artifact")
}

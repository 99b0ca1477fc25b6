//! Artifacts and queries of the apply benchmark matrix (issue 12), for the wasm rows
//! (`tests/wasm/bench-matrix.mjs`), and the native timing of the same files in the same run.
//!
//! ```text
//! matrix_data write DIR [--quick] [--fixture PATH]
//!     DIR/cases.json and, per case (distribution × storage), DIR/<case>-t1.steer.safetensors
//!     (T = [0]), DIR/<case>-t10.steer.safetensors (T = 0..9, majority) and DIR/<dist>.queries.f32
//!     (q × d f32 LE). Distributions as in core/benches/matrix.rs: near, structured, isotropic
//!     (n = 3500, d = 720, seed 11, 640 queries); plus `real` (F32 only) when the fixture
//!     (default core/benches/fixtures/demo-activations.safetensors: tensors `source` [n, d] and
//!     `queries` [q, d] F32, python-export/benchmarks/record_demo_activations.py) exists.
//!     One step, gate always firing (w = 0, b = 1), image = 0.9 · source + 0.1. --quick: F32 only.
//! matrix_data time DIR CASE [--budget SECONDS]
//!     Native medians for case CASE (index into cases.json) as one JSON line: us per call of
//!     `Prepared::apply` with 1 token and with 10 tokens, and of `Prepared::apply_batch` over
//!     8 calls × 10 tokens (each timed call copies its input block in first, as the matrix does).
//! ```
//! Query block b of a shape takes query rows b·k, b·k + 1, … (mod q) for k rows per block.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use steermap::manifest::{Aggregation, Method};
use steermap::synth::{LowRank, Rng};
use steermap::{Artifact, ArtifactBuilder, Dtype, Prepared};

const N: usize = 3500;
const D: usize = 720;
const CALLS: usize = 8;
const TOKENS: usize = 10;
const VARIANTS: usize = 8;
const ALPHA: f32 = 0.5;

/// Source rows and queries of a synthetic distribution, exactly as core/benches/matrix.rs makes
/// them (same seed, same order of draws).
fn synthetic(dist: &str) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(11);
    let q = CALLS * TOKENS * VARIANTS;
    match dist {
        "isotropic" => (rng.normal_vec(N * D), rng.normal_vec(q * D)),
        _ => {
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
    }
}

/// `source` and `queries` of the recorded fixture: (source, queries, d).
fn fixture(path: &Path) -> Option<(Vec<f32>, Vec<f32>, usize)> {
    let bytes = std::fs::read(path).ok()?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let get = |name: &str| {
        let t = st
            .tensor(name)
            .unwrap_or_else(|e| panic!("{}: {name}: {e}", path.display()));
        assert!(
            t.dtype() == safetensors::Dtype::F32 && t.shape().len() == 2,
            "{}: {name} must be F32 [rows, d]",
            path.display()
        );
        (steermap::f32s_from_le(t.data()), t.shape()[1])
    };
    let (source, d) = get("source");
    let (queries, dq) = get("queries");
    assert_eq!(d, dq, "source and queries differ in d");
    Some((source, queries, d))
}

fn artifact(source: &[f32], d: usize, dtype: Dtype, tokens: &[usize]) -> Vec<u8> {
    let mut b = ArtifactBuilder::new(Method::Dimas, d, 1, tokens);
    b.manifest_mut().gate.aggregation = Aggregation::Majority;
    if dtype != Dtype::F32 {
        b.manifest_mut().requires.push("half-precision".into());
    }
    b.gate(0, vec![0.0; d], 1.0);
    let image: Vec<f32> = source.iter().map(|v| v * 0.9 + 0.1).collect();
    b.dimas_dtype(0, dtype, source.to_vec(), image);
    b.build()
        .and_then(|a| a.to_bytes())
        .expect("valid artifact")
}

/// One distribution's data and the storages it is written in.
struct Dist {
    name: &'static str,
    source: Vec<f32>,
    queries: Vec<f32>,
    d: usize,
    storages: &'static [(Dtype, &'static str)],
}

fn write(dir: &Path, quick: bool, fixture_path: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let storages: &'static [(Dtype, &'static str)] = if quick {
        &[(Dtype::F32, "F32")]
    } else {
        &[
            (Dtype::F32, "F32"),
            (Dtype::F16, "F16"),
            (Dtype::BF16, "BF16"),
        ]
    };
    let tokens10: Vec<usize> = (0..TOKENS).collect();
    let mut cases = Vec::new();
    let mut data: Vec<Dist> = ["near", "structured", "isotropic"]
        .into_iter()
        .map(|name| {
            let (source, queries) = synthetic(name);
            Dist {
                name,
                source,
                queries,
                d: D,
                storages,
            }
        })
        .collect();
    if let Some((source, queries, d)) = fixture(fixture_path) {
        let storages = &[(Dtype::F32, "F32")];
        data.push(Dist {
            name: "real",
            source,
            queries,
            d,
            storages,
        });
    } else {
        eprintln!("no fixture at {}: no real rows", fixture_path.display());
    }
    for Dist {
        name: dist,
        source,
        queries,
        d,
        storages,
    } in &data
    {
        let qfile = format!("{dist}.queries.f32");
        let q: Vec<u8> = queries.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(dir.join(&qfile), q).unwrap();
        for &(dtype, dname) in *storages {
            let t1 = format!("{dist}-{dname}-t1.steer.safetensors");
            let t10 = format!("{dist}-{dname}-t10.steer.safetensors");
            std::fs::write(dir.join(&t1), artifact(source, *d, dtype, &[0])).unwrap();
            std::fs::write(dir.join(&t10), artifact(source, *d, dtype, &tokens10)).unwrap();
            cases.push(serde_json::json!({
                "dist": dist, "storage": dname, "n": source.len() / d, "d": d,
                "q": queries.len() / d, "t1": t1, "t10": t10, "queries": qfile,
                "calls": CALLS, "tokens": TOKENS, "alpha": ALPHA,
            }));
        }
    }
    let json = serde_json::to_string_pretty(&cases).unwrap();
    std::fs::write(dir.join("cases.json"), json).unwrap();
    eprintln!("wrote {} cases to {}", cases.len(), dir.display());
}

/// Median µs of `f` over about `budget_s` seconds (at least 5 calls, after 3 warm-ups), or the
/// minimum with `STEERMAP_MATRIX_STAT=min`, as in core/benches/matrix.rs.
fn time_us(budget_s: f64, mut f: impl FnMut(usize)) -> f64 {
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

/// Block `b` of `k` query rows: rows b·k, b·k + 1, … (mod q), into `out`.
fn fill(out: &mut [f32], queries: &[f32], d: usize, b: usize, k: usize) {
    let q = queries.len() / d;
    for (j, dst) in out.chunks_exact_mut(d).enumerate() {
        let r = (b * k + j) % q;
        dst.copy_from_slice(&queries[r * d..(r + 1) * d]);
    }
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

fn time(dir: &Path, case: usize, budget: f64) {
    let cases: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(dir.join("cases.json")).unwrap()).unwrap();
    let c = &cases[case];
    let s = |k: &str| c[k].as_str().unwrap().to_owned();
    let prepare = |file: String| {
        let bytes = std::fs::read(dir.join(file)).unwrap();
        Prepared::new(&Artifact::from_bytes(&bytes).expect("artifact"))
    };
    let (p1, p10) = (prepare(s("t1")), prepare(s("t10")));
    let queries = steermap::f32s_from_le(&std::fs::read(dir.join(s("queries"))).unwrap());
    let d = p1.hidden_size();
    let load_start = load();
    let mut s1 = p1.scratch();
    let mut buf1 = vec![0.0f32; d];
    let t1 = time_us(budget, |i| {
        fill(&mut buf1, &queries, d, i, 1);
        black_box(p1.apply(&mut s1, 0, &mut buf1, 1, ALPHA).unwrap().len());
    });
    let mut s10 = p10.scratch();
    let mut buf10 = vec![0.0f32; TOKENS * d];
    let t10 = time_us(budget, |i| {
        fill(&mut buf10, &queries, d, i, TOKENS);
        black_box(
            p10.apply(&mut s10, 0, &mut buf10, TOKENS, ALPHA)
                .unwrap()
                .len(),
        );
    });
    let mut sb = p10.scratch_for_batch(CALLS);
    let mut bufb = vec![0.0f32; CALLS * TOKENS * d];
    let tb = time_us(budget, |i| {
        fill(&mut bufb, &queries, d, i, CALLS * TOKENS);
        black_box(
            p10.apply_batch(&mut sb, 0, &mut bufb, CALLS, TOKENS, ALPHA)
                .unwrap()
                .len(),
        );
    });
    println!(
        "{}",
        serde_json::json!({
            "case": case, "t1_us": t1, "t10_us": t10, "batch_us": tb,
            "load_start": load_start, "load_end": load(),
        })
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage =
        "usage: matrix_data write DIR [--quick] [--fixture PATH] | time DIR CASE [--budget S]";
    let flag = |name: &str| args.iter().position(|a| a == name);
    let value = |name: &str| flag(name).and_then(|i| args.get(i + 1)).cloned();
    match (args.first().map(String::as_str), args.get(1)) {
        (Some("write"), Some(dir)) => {
            let fixture = value("--fixture").map(PathBuf::from).unwrap_or_else(|| {
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("benches/fixtures/demo-activations.safetensors")
            });
            write(Path::new(dir), flag("--quick").is_some(), &fixture);
        }
        (Some("time"), Some(dir)) => {
            let case = args.get(2).and_then(|c| c.parse().ok()).expect(usage);
            let budget = value("--budget")
                .and_then(|b| b.parse().ok())
                .unwrap_or(1.0);
            time(Path::new(dir), case, budget);
        }
        _ => panic!("{usage}"),
    }
}

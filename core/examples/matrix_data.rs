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

use steermap::{Artifact, Dtype, Prepared};

#[path = "../benches/matrix_common/mod.rs"]
mod matrix_common;
use matrix_common::{
    ALPHA, CALLS, D, TOKENS, artifact, default_fixture, fixture, load, storages, synthetic, time_us,
};

fn bytes(source: &[f32], d: usize, dtype: Dtype, tokens: &[usize]) -> Vec<u8> {
    artifact(source, d, dtype, tokens)
        .to_bytes()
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
    let storages = storages(quick);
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
    match fixture(fixture_path) {
        Ok((source, queries, d)) => data.push(Dist {
            name: "real",
            source,
            queries,
            d,
            storages: &[(Dtype::F32, "F32")],
        }),
        Err(why) => eprintln!("{}: {why}: no real rows", fixture_path.display()),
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
            std::fs::write(dir.join(&t1), bytes(source, *d, dtype, &[0])).unwrap();
            std::fs::write(dir.join(&t10), bytes(source, *d, dtype, &tokens10)).unwrap();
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

/// Block `b` of `k` query rows: rows b·k, b·k + 1, … (mod q), into `out`.
fn fill(out: &mut [f32], queries: &[f32], d: usize, b: usize, k: usize) {
    let q = queries.len() / d;
    for (j, dst) in out.chunks_exact_mut(d).enumerate() {
        let r = (b * k + j) % q;
        dst.copy_from_slice(&queries[r * d..(r + 1) * d]);
    }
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
            let fixture = value("--fixture")
                .map(PathBuf::from)
                .unwrap_or_else(default_fixture);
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

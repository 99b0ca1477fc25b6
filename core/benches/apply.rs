//! `Steerer::apply` per flow-matching step: pruned (PCA bound, then GEMV filter) vs GEMV filter
//! alone vs brute-force nearest neighbour.
//!
//! Paper-sized DiMaS artifact: n = 3500 source samples, d = 720, 1 token, 10 steps, the gate
//! always firing. Two synthetic data sets:
//!
//! * `structured`: low-rank signal (rank 24, decaying spectrum) plus small isotropic noise and
//!   an offset mean — residual-stream activations are low-rank-ish; queries are fresh samples
//!   from the same distribution (not copies of source rows).
//! * `isotropic`: i.i.d. N(0, 1) rows and queries — the worst case for pruning.
//!
//! With `STEERMAP_BENCH_ARTIFACT=path` (absolute, or relative to the workspace root) the given artifact is benchmarked instead; queries are
//! source rows of each step plus 1 % noise (so the data is the artifact's own), and the gate is
//! the artifact's (the fraction of firing calls is printed).
//!
//! Run: `cargo bench -p steermap --bench apply`.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use steermap::manifest::Method;
use steermap::nn::Strategy;
use steermap::synth::{LowRank, Rng};
use steermap::{Artifact, ArtifactBuilder, Steerer, StepMap};

const N: usize = 3500;
const D: usize = 720;
const STEPS: usize = 10;
const QUERIES: usize = 64;

/// (artifact, per-step queries)
fn synthetic(structured: bool) -> (Artifact, Vec<Vec<Vec<f32>>>) {
    let mut rng = Rng::new(if structured { 17 } else { 23 });
    let mut b = ArtifactBuilder::new(Method::Dimas, D, STEPS, &[0]);
    let mut queries = Vec::new();
    for m in 0..STEPS {
        b.gate(m, vec![0.0; D], 1.0); // always fires
        let (source, q) = if structured {
            let model = LowRank::new(&mut rng, D, 24, 8.0, 0.05);
            (model.sample(&mut rng, N), model.sample(&mut rng, QUERIES))
        } else {
            (
                (0..N * D).map(|_| rng.normal()).collect::<Vec<f32>>(),
                (0..QUERIES * D).map(|_| rng.normal()).collect::<Vec<f32>>(),
            )
        };
        let image: Vec<f32> = source.iter().map(|v| v * 0.9 + 0.1).collect();
        b.dimas(m, source, image);
        queries.push(q.chunks_exact(D).map(<[f32]>::to_vec).collect());
    }
    (b.build().expect("synthetic artifact is valid"), queries)
}

fn from_file(path: &str) -> (Artifact, Vec<Vec<Vec<f32>>>) {
    // `cargo bench` runs in core/: resolve relative paths against the workspace root too.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(path);
    let bytes = std::fs::read(path)
        .or_else(|_| std::fs::read(&root))
        .expect("read STEERMAP_BENCH_ARTIFACT");
    let artifact = Artifact::from_bytes(&bytes).expect("valid artifact");
    let d = artifact.hidden_size();
    let n_tokens = artifact.tokens().iter().max().map_or(1, |t| t + 1);
    let mut rng = Rng::new(5);
    let mut queries = Vec::new();
    for m in 0..artifact.num_steps() {
        let src = match &artifact.steps()[m].map {
            StepMap::Dimas { source, .. } => source.values(),
            _ => &[],
        };
        let rows = src.len() / d.max(1);
        let mut per_step = Vec::new();
        for qi in 0..QUERIES {
            let mut block = vec![0.0f32; n_tokens * d];
            for (p, chunk) in block.chunks_exact_mut(d).enumerate() {
                if rows > 0 {
                    let i = (qi * 7919 + p * 104729) % rows;
                    chunk.copy_from_slice(&src[i * d..(i + 1) * d]);
                    let scale = chunk.iter().map(|v| v * v).sum::<f32>().sqrt() / (d as f32).sqrt();
                    chunk
                        .iter_mut()
                        .for_each(|v| *v += 0.01 * scale * rng.normal());
                } else {
                    chunk.iter_mut().for_each(|v| *v = rng.normal());
                }
            }
            per_step.push(block);
        }
        queries.push(per_step);
    }
    (artifact, queries)
}

fn bench_set(c: &mut Criterion, label: &str, artifact: &Artifact, queries: &[Vec<Vec<f32>>]) {
    let mut group = c.benchmark_group(format!("apply/{label}"));
    let steps = artifact.num_steps();
    let d = artifact.hidden_size();
    for (name, strategy) in [
        ("pruned", Strategy::Auto),
        ("gemv-filter", Strategy::GemvFilter),
        ("brute", Strategy::BruteForce),
    ] {
        let mut steerer = Steerer::new(artifact);
        steerer.set_nn_strategy(strategy);
        let alpha = steerer.default_alpha();
        // Report how often the gate fires and how many exact distances the search evaluates.
        let (mut fired, mut evals, mut calls) = (0usize, 0usize, 0usize);
        for (m, qs) in queries.iter().enumerate() {
            for q in qs {
                let mut h = q.clone();
                let n_tokens = h.len() / d;
                let steered = steerer
                    .apply(m, &mut h, n_tokens, alpha)
                    .expect("apply")
                    .len();
                fired += usize::from(steered > 0);
                evals += steerer
                    .last_search_stats(m)
                    .map_or(0, |s| s.exact_evaluations);
                calls += 1;
            }
        }
        eprintln!(
            "apply/{label}/{}: gate fired on {fired}/{calls} calls, mean exact distance evaluations {:.1}",
            name,
            evals as f64 / calls.max(1) as f64
        );
        let mut buf = vec![0.0f32; queries.first().and_then(|q| q.first()).map_or(0, Vec::len)];
        let mut i = 0usize;
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| {
                let m = i % steps;
                let qs = &queries[m];
                let q = &qs[(i / steps) % qs.len()];
                i += 1;
                buf.copy_from_slice(q);
                let n_tokens = buf.len() / d;
                let r = steerer
                    .apply(m, black_box(&mut buf), n_tokens, alpha)
                    .map(<[usize]>::len);
                black_box(r.ok());
            })
        });
    }
    group.finish();
}

fn benches(c: &mut Criterion) {
    if let Ok(path) = std::env::var("STEERMAP_BENCH_ARTIFACT") {
        let (artifact, queries) = from_file(&path);
        let n = artifact
            .steps()
            .first()
            .and_then(|s| s.source_rows())
            .unwrap_or(0);
        eprintln!(
            "artifact {path}: method {}, d = {}, M = {}, |T| = {}, n(step 0) = {n}",
            artifact.manifest().method,
            artifact.hidden_size(),
            artifact.num_steps(),
            artifact.tokens().len()
        );
        bench_set(c, "artifact", &artifact, &queries);
        return;
    }
    for structured in [true, false] {
        let t0 = std::time::Instant::now();
        let (artifact, queries) = synthetic(structured);
        let t1 = std::time::Instant::now();
        let _ = Steerer::new(&artifact);
        eprintln!(
            "{}: build {:.2}s, Steerer::new (prepare, {STEPS} steps) {:.3}s",
            if structured {
                "structured"
            } else {
                "isotropic"
            },
            (t1 - t0).as_secs_f64(),
            t1.elapsed().as_secs_f64()
        );
        bench_set(
            c,
            if structured {
                "structured"
            } else {
                "isotropic"
            },
            &artifact,
            &queries,
        );
    }
}

criterion_group! {
    name = apply;
    config = Criterion::default().sample_size(30);
    targets = benches
}
criterion_main!(apply);

//! Apply benchmark matrix (issue 12): query distribution × shape × storage, plus the machine's
//! limits (memory bandwidth, f32 SGEMM peak) measured in the same run.
//!
//! * distribution: `near` (a source row + 1 % noise), `structured` (fresh samples of the
//!   low-rank model the source rows come from), `isotropic` (N(0, 1) rows and queries);
//! * shape: `1tok` (|T| = 1, one `apply`), `10tok` (|T| = 10, majority, one `apply`: the
//!   steered tokens share one blocked search), `8x10` (`apply_batch` of 8 such calls);
//!   for 10tok/8x10 the old per-token path (one `NnIndex::search` per token) is timed too;
//! * storage: F32, F16, BF16 `source`/`image` (decoded to f32 at load, so the runtime and its
//!   bounds are the same; half precision only adds ties).
//!
//! n = 3500, d = 720, one step, gate always firing. Times are medians of repeated calls (the
//! machine is shared: the load average is printed). Run:
//! `cargo bench -p steermap --bench matrix` (`STEERMAP_MATRIX_QUICK=1`: F32 only).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::hint::black_box;
use std::time::Instant;

use faer::{Accum, MatMut, MatRef, Par};
use steermap::manifest::{Aggregation, Method};
use steermap::nn::NnIndex;
use steermap::synth::{LowRank, Rng};
use steermap::{ArtifactBuilder, Dtype, Prepared, StepMap};

const N: usize = 3500;
const D: usize = 720;
const CALLS: usize = 8;
const TOKENS: usize = 10;
const VARIANTS: usize = 8;

/// Median µs of `f` over about `budget_s` seconds (at least 5 calls).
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
    t[t.len() / 2]
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

/// Source rows and a query generator for a distribution.
fn data(dist: &str) -> (Vec<f32>, Vec<f32>) {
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

fn prepared(source: &[f32], dtype: Dtype, tokens: &[usize]) -> Prepared {
    let mut b = ArtifactBuilder::new(Method::Dimas, D, 1, tokens);
    b.manifest_mut().gate.aggregation = Aggregation::Majority;
    if dtype != Dtype::F32 {
        b.manifest_mut().requires.push("half-precision".into());
    }
    b.gate(0, vec![0.0; D], 1.0);
    let image: Vec<f32> = source.iter().map(|v| v * 0.9 + 0.1).collect();
    b.dimas_dtype(0, dtype, source.to_vec(), image);
    Prepared::new(&b.build().expect("valid artifact"))
}

/// Measured copy bandwidth (GB/s, bytes read + written) over a buffer larger than the caches.
fn bandwidth() -> f64 {
    let src = vec![1.0f32; 16 << 20];
    let mut dst = vec![0.0f32; 16 << 20];
    let us = time_us(1.0, |_| {
        dst.copy_from_slice(black_box(&src));
        black_box(&mut dst);
    });
    2.0 * 4.0 * src.len() as f64 / (us * 1e3)
}

/// Measured read bandwidth (GB/s): a summing pass over a buffer larger than the caches.
fn read_bandwidth() -> f64 {
    let src = vec![1.0f32; 16 << 20];
    let us = time_us(1.0, |_| {
        let mut acc = [0.0f32; 16];
        for c in black_box(&src).chunks_exact(16) {
            for (a, &v) in acc.iter_mut().zip(c) {
                *a += v;
            }
        }
        black_box(acc);
    });
    4.0 * src.len() as f64 / (us * 1e3)
}

/// Measured single-thread f32 GEMM rate (GFLOP/s) with faer, 512³.
fn sgemm_peak() -> f64 {
    let k = 512;
    let a = vec![1.0f32; k * k];
    let b = vec![0.5f32; k * k];
    let mut c = vec![0.0f32; k * k];
    let us = time_us(1.0, |_| {
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(&mut c, k, k),
            Accum::Replace,
            MatRef::from_column_major_slice(&a, k, k),
            MatRef::from_column_major_slice(&b, k, k),
            1.0f32,
            Par::Seq,
        );
        black_box(&mut c);
    });
    2.0 * (k * k * k) as f64 / (us * 1e3)
}

fn main() {
    // Ignore libtest/criterion-style arguments (`cargo bench` passes `--bench`).
    let quick = std::env::var_os("STEERMAP_MATRIX_QUICK").is_some();
    let budget = if quick { 0.5 } else { 1.0 };
    println!("load average at start: {}", load());
    let copy_bw = bandwidth();
    let bw = read_bandwidth();
    let peak = sgemm_peak();
    println!(
        "measured read bandwidth {bw:.1} GB/s (copy {copy_bw:.1} GB/s read+write), faer f32 SGEMM (1 thread, 512^3) {peak:.1} GFLOP/s"
    );
    println!(
        "source set: {:.1} MB f32; one full scan at {bw:.1} GB/s = {:.0} us; n x d x 2 = {:.1} MFLOP per query = {:.0} us at the SGEMM rate",
        (N * D * 4) as f64 / 1e6,
        (N * D * 4) as f64 / (bw * 1e3),
        2.0 * (N * D) as f64 / 1e6,
        2.0 * (N * D) as f64 / (peak * 1e3)
    );
    println!();
    println!(
        "| distribution | storage | 1 token us | 10 tok us/call (per-token path) | 10 tok us/token | 8x10 us/token (per-token path) | load |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|");
    let storages: &[(Dtype, &str)] = if quick {
        &[(Dtype::F32, "F32")]
    } else {
        &[
            (Dtype::F32, "F32"),
            (Dtype::F16, "F16"),
            (Dtype::BF16, "BF16"),
        ]
    };
    let tokens10: Vec<usize> = (0..TOKENS).collect();
    for dist in ["near", "structured", "isotropic"] {
        let (source, queries) = data(dist);
        for &(dtype, dname) in storages {
            let p1 = prepared(&source, dtype, &[0]);
            let p10 = prepared(&source, dtype, &tokens10);
            // The (rounded) source rows, for the per-token reference path.
            let rows = match dtype {
                Dtype::F32 => source.clone(),
                _ => {
                    let mut b = ArtifactBuilder::new(Method::Dimas, D, 1, &[0]);
                    b.manifest_mut().requires.push("half-precision".into());
                    b.gate(0, vec![0.0; D], 1.0);
                    b.dimas_dtype(0, dtype, source.clone(), source.clone());
                    let a = b.build().unwrap();
                    match &a.steps()[0].map {
                        StepMap::Dimas { source, .. } => source.values().to_vec(),
                        _ => unreachable!(),
                    }
                }
            };
            let index = NnIndex::new(rows, D);
            let mut nn = index.scratch();
            let alpha = 0.5;
            let mut s1 = p1.scratch();
            let mut buf1 = vec![0.0f32; D];
            let t1 = time_us(budget, |i| {
                let q = i % (queries.len() / D);
                buf1.copy_from_slice(&queries[q * D..(q + 1) * D]);
                black_box(p1.apply(&mut s1, 0, &mut buf1, 1, alpha).unwrap().len());
            });
            let mut s10 = p10.scratch();
            let mut buf10 = vec![0.0f32; TOKENS * D];
            let blocks10 = queries.len() / (TOKENS * D);
            let t10 = time_us(budget, |i| {
                let b = i % blocks10;
                buf10.copy_from_slice(&queries[b * TOKENS * D..(b + 1) * TOKENS * D]);
                black_box(
                    p10.apply(&mut s10, 0, &mut buf10, TOKENS, alpha)
                        .unwrap()
                        .len(),
                );
            });
            let t10_old = time_us(budget, |i| {
                let b = i % blocks10;
                for t in 0..TOKENS {
                    let q = &queries[(b * TOKENS + t) * D..(b * TOKENS + t + 1) * D];
                    black_box(index.search(q, &mut nn));
                }
            });
            let mut sb = p10.scratch_for_batch(CALLS);
            let mut bufb = vec![0.0f32; CALLS * TOKENS * D];
            let batches = queries.len() / (CALLS * TOKENS * D);
            let tb = time_us(budget, |i| {
                let b = i % batches;
                let len = CALLS * TOKENS * D;
                bufb.copy_from_slice(&queries[b * len..(b + 1) * len]);
                black_box(
                    p10.apply_batch(&mut sb, 0, &mut bufb, CALLS, TOKENS, alpha)
                        .unwrap()
                        .len(),
                );
            });
            let tb_old = time_us(budget, |i| {
                let b = i % batches;
                for t in 0..CALLS * TOKENS {
                    let r = b * CALLS * TOKENS + t;
                    black_box(index.search(&queries[r * D..(r + 1) * D], &mut nn));
                }
            });
            println!(
                "| {dist} | {dname} | {t1:.1} | {t10:.1} ({t10_old:.1}) | {:.1} | {:.1} ({:.1}) | {} |",
                t10 / TOKENS as f64,
                tb / (CALLS * TOKENS) as f64,
                tb_old / (CALLS * TOKENS) as f64,
                load()
            );
        }
    }
    println!("\nload average at end: {}", load());
}

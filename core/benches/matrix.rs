//! Apply benchmark matrix (issue 12): query distribution × shape × storage, plus the machine's
//! limits (memory bandwidth, f32 SGEMM peak) measured in the same run.
//!
//! * distribution: `near` (a source row + 1 % noise), `structured` (fresh samples of the
//!   low-rank model the source rows come from), `isotropic` (N(0, 1) rows and queries),
//!   `real` (recorded activations of the demo policy: `fixtures/demo-activations.safetensors`,
//!   tensors `source` [n, d] and held-out `queries` [q, d], F32; skipped when absent);
//! * shape: `1tok` (|T| = 1, one `apply`), `10tok` (|T| = 10, majority, one `apply`: the
//!   steered tokens share one search), `8x10` (`apply_batch` of 8 such calls); every cell is
//!   timed with the default strategy (`Auto`: PCA bound, then the integer prefilter) and, in
//!   parentheses, the previous default (`AutoF32`: PCA bound, then the f32 GEMV / blocked GEMM
//!   filter) in the same run;
//! * storage: F32, F16, BF16 `source`/`image` (decoded to f32 at load, so the runtime and its
//!   bounds are the same; half precision only adds ties).
//!
//! n = 3500, d = 720 (the fixture's own n, d for `real`), one step, gate always firing. Times
//! are medians of repeated calls (the machine is shared: the load average is printed). Run:
//! `cargo bench -p steermap --bench matrix` (`STEERMAP_MATRIX_QUICK=1`: F32 only;
//! `STEERMAP_MATRIX_ONLY=isotropic,real`: only those distributions; `STEERMAP_MATRIX_SHAPE=8x10`:
//! only those shapes, the other cells print NaN).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::hint::black_box;

use faer::{Accum, MatMut, MatRef, Par};
use steermap::nn::Strategy;
use steermap::{Dtype, Prepared};

mod matrix_common;
use matrix_common::{
    CALLS, D, N, TOKENS, VARIANTS, artifact, default_fixture, fixture, load, storages, synthetic,
    time_us,
};

/// Source rows, queries (at least CALLS × TOKENS × VARIANTS, cycled) and d of a distribution.
fn data(dist: &str) -> Result<(Vec<f32>, Vec<f32>, usize), String> {
    if dist != "real" {
        let (source, queries) = synthetic(dist);
        return Ok((source, queries, D));
    }
    let (source, queries, d) = fixture(&default_fixture())?;
    let q = CALLS * TOKENS * VARIANTS;
    let rows = queries.len() / d;
    let mut cycled = Vec::with_capacity(q.max(rows) * d);
    for t in 0..q.max(rows) {
        let r = t % rows;
        cycled.extend_from_slice(&queries[r * d..(r + 1) * d]);
    }
    Ok((source, cycled, d))
}

fn prepared(source: &[f32], d: usize, dtype: Dtype, tokens: &[usize]) -> Prepared {
    Prepared::new(&artifact(source, d, dtype, tokens))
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

/// Measured read bandwidth (GB/s): a faer f32 GEMV (SIMD, runtime-dispatched) over a 64 MB
/// matrix, larger than the caches. (A plain summing loop measures the baseline-SSE2 add rate,
/// not the memory.)
fn read_bandwidth() -> f64 {
    let (r, c) = (4096, 4096);
    let a = vec![1.0f32; r * c];
    let x = vec![0.5f32; c];
    let mut y = vec![0.0f32; r];
    let us = time_us(1.0, |_| {
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(&mut y, r, 1),
            Accum::Replace,
            MatRef::from_row_major_slice(black_box(&a), r, c),
            MatRef::from_column_major_slice(&x, c, 1),
            1.0f32,
            Par::Seq,
        );
        black_box(&mut y);
    });
    4.0 * a.len() as f64 / (us * 1e3)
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
    let stat = std::env::var("STEERMAP_MATRIX_STAT").unwrap_or_else(|_| "median".into());
    println!("statistic: {stat} of repeated calls");
    let copy_bw = bandwidth();
    let bw = read_bandwidth();
    let peak = sgemm_peak();
    println!(
        "measured read bandwidth {bw:.1} GB/s (copy {copy_bw:.1} GB/s read+write), faer f32 SGEMM (1 thread, 512^3) {peak:.1} GFLOP/s"
    );
    println!(
        "source set: {:.1} MB f32 = {:.0} us per full scan at {bw:.1} GB/s; int8 codes {:.1} MB = {:.0} us; n x d x 2 = {:.1} MFLOP per query = {:.0} us at the SGEMM rate",
        (N * D * 4) as f64 / 1e6,
        (N * D * 4) as f64 / (bw * 1e3),
        (N * D.div_ceil(32) * 32) as f64 / 1e6,
        (N * D.div_ceil(32) * 32) as f64 / (bw * 1e3),
        2.0 * (N * D) as f64 / 1e6,
        2.0 * (N * D) as f64 / (peak * 1e3)
    );
    println!();
    println!(
        "new = Auto (PCA bound, then the integer prefilter); (old) = AutoF32 (PCA bound, then the f32 GEMV / blocked GEMM filter), same run"
    );
    println!(
        "| distribution | storage | n x d | 1 token us new (old) | 10 tok us/call new (old) | 10 tok us/token new | 8x10 us/token new (old) | load |"
    );
    println!("|---|---|---|---:|---:|---:|---:|---:|");
    let storages = storages(quick);
    let tokens10: Vec<usize> = (0..TOKENS).collect();
    // STEERMAP_MATRIX_ONLY=isotropic (comma-separated): only those distributions (profiling).
    let only = std::env::var("STEERMAP_MATRIX_ONLY").unwrap_or_default();
    // STEERMAP_MATRIX_SHAPE=8x10 (comma-separated among 1tok, 10tok, 8x10): only those cells.
    let shape_only = std::env::var("STEERMAP_MATRIX_SHAPE").unwrap_or_default();
    for dist in ["near", "structured", "isotropic", "real"] {
        if !only.is_empty() && !only.split(',').any(|o| o == dist) {
            continue;
        }
        let (source, queries, d) = match data(dist) {
            Ok(v) => v,
            Err(why) => {
                println!("| {dist} | - | - | skipped ({why}) | | | | {} |", load());
                continue;
            }
        };
        let n = source.len() / d;
        for &(dtype, dname) in storages {
            let alpha = 0.5;
            let mut cells = Vec::new();
            let shapes = [(1usize, &[0usize][..]), (1, &tokens10), (CALLS, &tokens10)];
            for (shape, (calls, tokens)) in ["1tok", "10tok", "8x10"].into_iter().zip(shapes) {
                if !shape_only.is_empty() && !shape_only.split(',').any(|o| o == shape) {
                    cells.push([f64::NAN; 2]);
                    continue;
                }
                let new = prepared(&source, d, dtype, tokens);
                let mut old = new.clone();
                old.set_nn_strategy(Strategy::AutoF32);
                let nt = tokens.len();
                let len = calls * nt * d;
                let units = queries.len() / len;
                let mut pair = [0.0f64; 2];
                for (slot, p) in [&new, &old].into_iter().enumerate() {
                    let mut sc = p.scratch_for_batch(calls);
                    let mut buf = vec![0.0f32; len];
                    pair[slot] = time_us(budget, |i| {
                        let u = i % units;
                        buf.copy_from_slice(&queries[u * len..(u + 1) * len]);
                        let steered = if calls == 1 {
                            p.apply(&mut sc, 0, &mut buf, nt, alpha).unwrap().len()
                        } else {
                            p.apply_batch(&mut sc, 0, &mut buf, calls, nt, alpha)
                                .unwrap()
                                .len()
                        };
                        black_box(steered);
                    });
                }
                cells.push(pair);
            }
            let per = (CALLS * TOKENS) as f64;
            println!(
                "| {dist} | {dname} | {n} x {d} | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.1} | {:.1} ({:.1}) | {} |",
                cells[0][0],
                cells[0][1],
                cells[1][0],
                cells[1][1],
                cells[1][0] / TOKENS as f64,
                cells[2][0] / per,
                cells[2][1] / per,
                load()
            );
        }
    }
    println!("\nload average at end: {}", load());
}

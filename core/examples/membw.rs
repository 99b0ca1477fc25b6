//! Read-bandwidth probe for the apply benchmark matrix (issue 12): how fast one core streams an
//! f32 matrix through a dot-product kernel, at the size of a paper-sized source set (n = 3500,
//! d = 720, 10.1 MB: resident in a 32 MB L3) and far beyond the caches (256 MB: DRAM).
//!
//! The kernel is faer's f32 GEMV `y = X·h` (X row-major n × d, one thread, runtime-dispatched
//! SIMD), i.e. the search's own access pattern, so "bytes read per query / this bandwidth" is
//! the floor of a full scan. The old probe (core/benches/matrix.rs: a summing loop over
//! 16 accumulators, over 64 MB) is timed beside it at both sizes: its loop is fast enough, but
//! 64 MB is beyond a 32 MB L3, so it measured DRAM while a repeated scan of the 10 MB source set
//! runs from L3 (on the 2-core EPYC here: about 67 GB/s from L3, 7–11 GB/s from DRAM). A copy
//! (read + write) is timed too.
//!
//! ```text
//! cargo run --release -p steermap --example membw [-- --budget SECONDS] [--json]
//! ```
//! Times are the fastest call over about `--budget` seconds per probe (default 1).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Instant;

use faer::{Accum, MatMut, MatRef, Par};

const D: usize = 720;

/// Minimum seconds of `f` over about `budget_s` seconds (at least 5 calls, after 2 warm-ups):
/// the probe measures what the hardware can do, and on a shared machine every slower call is a
/// call that was preempted or shared the cache, so the fastest call is the estimate.
fn min_s(budget_s: f64, mut f: impl FnMut()) -> f64 {
    f();
    f();
    let mut t = Vec::new();
    let start = Instant::now();
    while t.len() < 5 || (start.elapsed().as_secs_f64() < budget_s && t.len() < 100_000) {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.into_iter().fold(f64::INFINITY, f64::min)
}

/// GB/s of faer's f32 GEMV over an `n × D` row-major matrix (bytes of the matrix per call).
fn gemv_gbs(n: usize, budget_s: f64) -> f64 {
    let x: Vec<f32> = (0..n * D).map(|i| (i % 97) as f32 * 0.01).collect();
    let h: Vec<f32> = (0..D).map(|i| (i % 13) as f32 * 0.1).collect();
    let mut y = vec![0.0f32; n];
    let s = min_s(budget_s, || {
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(&mut y, n, 1),
            Accum::Replace,
            MatRef::from_row_major_slice(black_box(&x), n, D),
            MatRef::from_column_major_slice(&h, D, 1),
            1.0f32,
            Par::Seq,
        );
        black_box(&mut y);
    });
    (4 * n * D) as f64 / s / 1e9
}

/// GB/s of the old summing loop (16 f32 accumulators) over `len` f32.
fn sum_loop_gbs(len: usize, budget_s: f64) -> f64 {
    let src: Vec<f32> = (0..len).map(|i| (i % 7) as f32).collect();
    let s = min_s(budget_s, || {
        let mut acc = [0.0f32; 16];
        for c in black_box(&src).chunks_exact(16) {
            for (a, &v) in acc.iter_mut().zip(c) {
                *a += v;
            }
        }
        black_box(acc);
    });
    (4 * len) as f64 / s / 1e9
}

/// GB/s (read + write) of `copy_from_slice` over `len` f32.
fn copy_gbs(len: usize, budget_s: f64) -> f64 {
    let src = vec![1.0f32; len];
    let mut dst = vec![0.0f32; len];
    let s = min_s(budget_s, || {
        dst.copy_from_slice(black_box(&src));
        black_box(&mut dst);
    });
    (8 * len) as f64 / s / 1e9
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

fn main() {
    let mut budget = 1.0f64;
    let mut json = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--budget" => {
                budget = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--budget SECONDS");
            }
            "--json" => json = true,
            // `cargo bench`/`cargo run` style extras are ignored.
            _ => {}
        }
    }
    let load_start = load();
    let source_rows = 3500;
    let dram_rows = (256 << 20) / (4 * D);
    let gemv_src = gemv_gbs(source_rows, budget);
    let gemv_dram = gemv_gbs(dram_rows, budget);
    let sum_src = sum_loop_gbs(source_rows * D, budget);
    let sum_dram = sum_loop_gbs(dram_rows * D, budget);
    let copy_src = copy_gbs(source_rows * D, budget);
    let copy_dram = copy_gbs(dram_rows * D, budget);
    let load_end = load();
    let mb = |rows: usize| (4 * rows * D) as f64 / 1e6;
    if json {
        println!(
            "{{\"gemv_source_gbs\":{gemv_src:.2},\"gemv_dram_gbs\":{gemv_dram:.2},\"sum_source_gbs\":{sum_src:.2},\"sum_dram_gbs\":{sum_dram:.2},\"copy_source_gbs\":{copy_src:.2},\"copy_dram_gbs\":{copy_dram:.2},\"source_mb\":{:.2},\"dram_mb\":{:.2},\"load_start\":\"{load_start}\",\"load_end\":\"{load_end}\"}}",
            mb(source_rows),
            mb(dram_rows)
        );
        return;
    }
    println!("read bandwidth, one thread (load average {load_start} at start, {load_end} at end):");
    println!(
        "  faer f32 GEMV, {:.1} MB (n = {source_rows}, d = {D}, the source set): {gemv_src:.1} GB/s -> one full scan {:.0} us",
        mb(source_rows),
        mb(source_rows) / gemv_src * 1e3
    );
    println!(
        "  faer f32 GEMV, {:.1} MB (beyond the caches):                  {gemv_dram:.1} GB/s",
        mb(dram_rows)
    );
    println!(
        "  summing loop (old probe), {:.1} MB / {:.1} MB:                 {sum_src:.1} / {sum_dram:.1} GB/s",
        mb(source_rows),
        mb(dram_rows)
    );
    println!(
        "  copy (read + write), {:.1} MB / {:.1} MB:                      {copy_src:.1} / {copy_dram:.1} GB/s",
        mb(source_rows),
        mb(dram_rows)
    );
}

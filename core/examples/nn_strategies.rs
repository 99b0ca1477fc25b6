//! Nearest-neighbour search alone (no gate, no steering), every strategy side by side in one
//! process on the apply matrix's shapes (issue 12): n = 3500, d = 720, isotropic and
//! near-source queries, one query per call and blocks of 16 (`search_many`: one block of the
//! integer prefilter), plus the exact evaluations per query. Times are the fastest call over about `--budget` seconds (default
//! 0.5) per cell: on a shared machine every slower call was preempted.
//!
//! ```text
//! cargo run --release -p steermap --example nn_strategies [-- --budget SECONDS]
//! ```
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Instant;

use steermap::nn::{NnIndex, Strategy};
use steermap::synth::Rng;

const N: usize = 3500;
const D: usize = 720;
const BATCH: usize = 16;

fn min_us(budget_s: f64, mut f: impl FnMut(usize)) -> f64 {
    f(0);
    let start = Instant::now();
    let mut best = f64::INFINITY;
    let mut i = 1;
    while i < 5 || start.elapsed().as_secs_f64() < budget_s {
        let t = Instant::now();
        f(i);
        best = best.min(t.elapsed().as_secs_f64() * 1e6);
        i += 1;
    }
    best
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let budget = args
        .iter()
        .position(|a| a == "--budget")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.5);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("load average: {}", load.trim());
    let mut rng = Rng::new(12);
    let rows = rng.normal_vec(N * D);
    let iso = rng.normal_vec(4 * BATCH * D);
    let near: Vec<f32> = (0..4 * BATCH)
        .flat_map(|t| {
            let i = (t * 37) % N;
            rows[i * D..(i + 1) * D].to_vec()
        })
        .map(|v| v + 0.01 * rng.normal())
        .collect();
    let mut idx = NnIndex::new(rows, D);
    println!("n = {N}, d = {D}; us per query (exact evaluations per query)");
    println!("| queries | strategy | 1 query | {BATCH} queries (search_many), per query |");
    println!("|---|---|---:|---:|");
    for (name, qs) in [("isotropic", &iso), ("near", &near)] {
        for strategy in [
            Strategy::Auto,
            Strategy::QuantFilter,
            Strategy::AutoF32,
            Strategy::GemvFilter,
        ] {
            idx.set_strategy(strategy);
            let mut sc = idx.scratch();
            let m = qs.len() / D;
            let mut evals = 0usize;
            let mut calls = 0usize;
            let one = min_us(budget, |i| {
                let q = &qs[(i % m) * D..(i % m + 1) * D];
                black_box(idx.search(q, &mut sc));
                evals += sc.last_stats().exact_evaluations;
                calls += 1;
            });
            let one_evals = evals as f64 / calls as f64;
            let mut out = vec![None; BATCH];
            let many = min_us(budget, |i| {
                let b = i % (m / BATCH);
                let q = &qs[b * BATCH * D..(b + 1) * BATCH * D];
                idx.search_many(q, D, &[], &mut out, &mut sc);
                black_box(&out);
            }) / BATCH as f64;
            println!("| {name} | {strategy:?} | {one:.1} ({one_evals:.1}) | {many:.1} |");
        }
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("load average: {}", load.trim());
}

//! Times the solvers on raw little-endian f64 sample files (n x d each), phase by phase when
//! built with `--features profile`:
//!
//! cargo run --release -p steermap-ot --features profile --example profile -- XS XT N D [emd|sinkhorn|lowrank|lowrank32|cost]...

use std::time::Instant;

use steermap_ot::{
    ExactOptions, Mat, SinkhornOptions, emd, lowrank, prof, sinkhorn, sqeuclidean_cost,
};

fn load(path: &str) -> Vec<f64> {
    let bytes = std::fs::read(path).unwrap_or_default();
    bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 6 {
        return Err("usage: profile XS XT N D SOLVER... [threads=T]".into());
    }
    let (xs, xt) = (load(&args[1]), load(&args[2]));
    let n: usize = args[3].parse()?;
    let d: usize = args[4].parse()?;
    let mut threads = 0usize;
    for a in &args[5..] {
        if let Some(t) = a.strip_prefix("threads=") {
            threads = t.parse()?;
        }
    }
    for what in &args[5..] {
        let t0 = Instant::now();
        let cost = sqeuclidean_cost(Mat::new(&xs, n, d)?, Mat::new(&xt, n, d)?, threads)?;
        let tc = t0.elapsed().as_secs_f64();
        match what.as_str() {
            "cost" => println!("cost {tc:.3} s"),
            "median" => {
                // The selection median against numpy's method (partition a full copy), 10 runs
                // each, process CPU seconds (the machine is shared: wall times are not).
                let reps = 10;
                let c0 = prof::cpu_seconds();
                let mut fast = 0.0;
                for _ in 0..reps {
                    fast = steermap_ot::median(&cost, threads)?;
                }
                let c1 = prof::cpu_seconds();
                let mut slow = 0.0;
                for _ in 0..reps {
                    let mut copy = cost.clone();
                    let k = copy.len() / 2;
                    let (left, upper, _) = copy.select_nth_unstable_by(k, f64::total_cmp);
                    let lower = left.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    slow = (lower + *upper) / 2.0;
                }
                let c2 = prof::cpu_seconds();
                println!(
                    "median: selection {:.4} CPU s, copy + select {:.4} CPU s per call, equal {}",
                    (c1 - c0) / reps as f64,
                    (c2 - c1) / reps as f64,
                    fast == slow
                );
            }
            "emd" => {
                let t1 = Instant::now();
                let s = emd(&cost, n, n, None, None, &ExactOptions::default())?;
                println!(
                    "emd: cost matrix {tc:.3} s, solve {:.3} s, cost {:.12e}, viol {:.2e}",
                    t1.elapsed().as_secs_f64(),
                    s.cost,
                    s.max_dual_violation
                );
            }
            "sinkhorn" => {
                let t1 = Instant::now();
                let reg = 0.01 * steermap_ot::median(&cost, threads)?;
                println!("median {:.3} s", t1.elapsed().as_secs_f64());
                let t1 = Instant::now();
                let o = SinkhornOptions {
                    threads,
                    ..SinkhornOptions::default()
                };
                let s = sinkhorn(&cost, n, n, None, None, reg, &o)?;
                let dt = t1.elapsed().as_secs_f64();
                println!(
                    "sinkhorn: cost matrix {tc:.3} s, solve {dt:.3} s, {} it ({:.2} ns/entry/pass), err {:.2e}",
                    s.iterations,
                    dt * 1e9 / (2.0 * s.iterations as f64 * (n * n) as f64),
                    s.marginal_error
                );
            }
            "lowrank" | "lowrank32" => {
                let p = lowrank::LowRankParams {
                    reg: 1e-4,
                    num_iter_max: 5000,
                    threads,
                    products: if what == "lowrank32" {
                        lowrank::Products::F32
                    } else {
                        lowrank::Products::F64
                    },
                    ..lowrank::LowRankParams::default()
                };
                let t1 = Instant::now();
                let s = lowrank::lowrank_sinkhorn(&xs, n, &xt, n, d, None, None, &p)?;
                println!(
                    "{what}: {:.3} s, dykstra {} it, err {:.2e}",
                    t1.elapsed().as_secs_f64(),
                    s.inner_iterations.iter().sum::<usize>(),
                    s.marginal_error
                );
            }
            _ => {}
        }
        print!("{}", prof::report());
    }
    Ok(())
}

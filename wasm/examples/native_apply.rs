//! Native counterpart of the wasm module, for the native-vs-wasm test and the benchmark.
//!
//! ```text
//! native_apply apply ARTIFACT INPUTS.f32 N_TOKENS ALPHA OUT.f32
//!     INPUTS holds B blocks of N_TOKENS × d f32 (LE); block i is applied at step i mod M.
//!     Writes the B result blocks to OUT and one JSON line per block (steered tokens) to stdout.
//! native_apply bench ARTIFACT INPUTS.f32 N_TOKENS ALPHA ITERS
//!     Times ITERS applies (block i mod B at step i mod M, each on a fresh copy of its input)
//!     and prints {"per_step_us": …, "iters": …} as JSON.
//! ```
#![allow(clippy::unwrap_used, clippy::panic)]

use std::time::Instant;

fn read_f32(path: &str) -> Vec<f32> {
    steermap::f32s_from_le(&std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}")))
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 7 {
        panic!("usage: native_apply apply|bench ARTIFACT INPUTS N_TOKENS ALPHA OUT|ITERS");
    }
    let bytes = std::fs::read(&a[2]).unwrap();
    let artifact = steermap::Artifact::from_bytes(&bytes)
        .unwrap_or_else(|e| panic!("{}: {e}", e.code().as_str()));
    let mut st = steermap::Steerer::new(&artifact);
    let inputs = read_f32(&a[3]);
    let n_tokens: usize = a[4].parse().unwrap();
    let alpha: f32 = a[5].parse().unwrap();
    let len = n_tokens * st.hidden_size();
    let blocks: Vec<&[f32]> = inputs.chunks_exact(len).collect();
    let m = st.num_steps();
    match a[1].as_str() {
        "apply" => {
            let mut out: Vec<u8> = Vec::with_capacity(inputs.len() * 4);
            for (i, blk) in blocks.iter().enumerate() {
                let mut h = blk.to_vec();
                let steered = st
                    .apply(i % m, &mut h, n_tokens, alpha)
                    .unwrap_or_else(|e| panic!("{}: {e}", e.code().as_str()));
                println!("{}", serde_json::to_string(steered).unwrap());
                out.extend(h.iter().flat_map(|x| x.to_le_bytes()));
            }
            std::fs::write(&a[6], out).unwrap();
        }
        "bench" => {
            let iters: usize = a[6].parse().unwrap();
            // Input block i is applied at step (i + offset) mod M (bench.mjs --fresh uses 1).
            let offset: usize = std::env::var("STEERMAP_BENCH_STEP_OFFSET")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0);
            let mut h = vec![0f32; len];
            // Warm-up: one pass over all steps.
            for i in 0..m {
                h.copy_from_slice(blocks[i % blocks.len()]);
                st.apply((i + offset) % m, &mut h, n_tokens, alpha).unwrap();
            }
            let mut fired = 0usize;
            let t0 = Instant::now();
            for i in 0..iters {
                h.copy_from_slice(blocks[i % blocks.len()]);
                fired += st
                    .apply((i + offset) % m, &mut h, n_tokens, alpha)
                    .unwrap()
                    .len();
            }
            let dt = t0.elapsed().as_secs_f64();
            println!(
                "{}",
                serde_json::json!({"per_step_us": dt * 1e6 / iters as f64, "iters": iters, "steered_total": fired})
            );
        }
        other => panic!("unknown mode {other}"),
    }
}

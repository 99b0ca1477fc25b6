//! Writes a synthetic DiMaS steering artifact (for benchmarks and the native-vs-wasm test);
//! the artifact is `steermap::synth::dimas` (see there for `--gate always|mixed`).
//!
//! ```text
//! cargo run --release -p steermap-wasm --example gen_artifact -- OUT.steer.safetensors \
//!     [--n 3500] [--d 720] [--steps 10] [--tokens 0] [--seed 1] [--gate always|mixed]
//! ```
//! Deterministic: the same arguments give the same bytes.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::synth::{self, GateMode};

fn main() {
    let usage =
        "usage: gen_artifact OUT [--n N --d D --steps M --tokens 0,1 --seed S --gate always|mixed]";
    let (mut n, mut d, mut steps, mut seed) = (3500usize, 720usize, 10usize, 1u64);
    let (mut tokens, mut gate, mut out) = (vec![0usize], GateMode::Always, None);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            "--n" => n = val().parse().expect("--n"),
            "--d" => d = val().parse().expect("--d"),
            "--steps" => steps = val().parse().expect("--steps"),
            "--seed" => seed = val().parse().expect("--seed"),
            "--tokens" => {
                tokens = val()
                    .split(',')
                    .map(|t| t.parse().expect("--tokens"))
                    .collect()
            }
            "--gate" => gate = GateMode::from_name(&val()).expect("--gate always|mixed"),
            s if !s.starts_with("--") => out = Some(s.to_owned()),
            s => panic!("unknown option {s}; {usage}"),
        }
    }
    let out = out.expect(usage);
    let bytes = synth::dimas(n, d, steps, &tokens, seed, gate)
        .build()
        .and_then(|a| a.to_bytes())
        .unwrap_or_else(|e| panic!("{}: {e}", e.code()));
    std::fs::write(&out, bytes).unwrap_or_else(|e| panic!("{out}: {e}"));
    eprintln!(
        "wrote {out}: dimas n={n} d={d} steps={steps} tokens={tokens:?} gate={}",
        gate.as_str()
    );
}

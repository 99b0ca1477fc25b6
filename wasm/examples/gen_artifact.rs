//! Writes a synthetic DiMaS steering artifact (for benchmarks and the native-vs-wasm test).
//!
//! ```text
//! cargo run --release -p steermap-wasm --example gen_artifact -- OUT.steer.safetensors \
//!     [--n 3500] [--d 720] [--steps 10] [--tokens 0] [--seed 1] [--gate always|mixed]
//! ```
//! `--gate always`: the gate fires on every input (score ≈ 10). `--gate mixed`: w = e₀, b = 0 and
//! source rows have |x₀| ∈ [1, 2] with random sign, so inputs near a source row fire iff x₀ > 0.
//! Deterministic: the same arguments give the same bytes.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};

/// splitmix64 → uniform f32 in [-1, 1).
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut out = None;
    let (mut n, mut d, mut m, mut seed) = (3500usize, 720usize, 10usize, 1u64);
    let mut tokens = vec![0usize];
    let mut gate = "always".to_string();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut val = || {
            it.next()
                .unwrap_or_else(|| panic!("{a} needs a value"))
                .clone()
        };
        match a.as_str() {
            "--n" => n = val().parse().unwrap(),
            "--d" => d = val().parse().unwrap(),
            "--steps" => m = val().parse().unwrap(),
            "--seed" => seed = val().parse().unwrap(),
            "--tokens" => tokens = val().split(',').map(|t| t.parse().unwrap()).collect(),
            "--gate" => gate = val(),
            s if !s.starts_with("--") => out = Some(s.to_string()),
            s => panic!("unknown option {s}"),
        }
    }
    let out = out.unwrap_or_else(|| panic!("usage: gen_artifact OUT [--n N --d D --steps M --tokens 0,1 --seed S --gate always|mixed]"));
    let mut rng = Rng(seed);
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for s in 0..m {
        let (w, b): (Vec<f32>, f32) = match gate.as_str() {
            "always" => ((0..d).map(|_| rng.uniform() * 1e-3).collect(), 10.0),
            "mixed" => (
                (0..d).map(|j| if j == 0 { 1.0 } else { 0.0 }).collect(),
                0.0,
            ),
            g => panic!("unknown --gate {g}"),
        };
        let mut source: Vec<f32> = (0..n * d).map(|_| rng.uniform()).collect();
        if gate == "mixed" {
            for i in 0..n {
                let mag = 1.5 + 0.5 * rng.uniform();
                source[i * d] = if rng.next_u64() & 1 == 0 { mag } else { -mag };
            }
        }
        let image: Vec<f32> = source
            .iter()
            .map(|x| 0.5 * x + 0.25 * rng.uniform())
            .collect();
        data.push((format!("steps.{s}.gate.weight"), vec![d], bytes(&w)));
        data.push((format!("steps.{s}.gate.bias"), vec![1], bytes(&[b])));
        data.push((format!("steps.{s}.source"), vec![n, d], bytes(&source)));
        data.push((format!("steps.{s}.image"), vec![n, d], bytes(&image)));
    }
    let manifest = serde_json::json!({
        "format": "steermap",
        "format_version": "1.0",
        "requires": [],
        "target": {
            "policy_id": "synthetic/bench", "policy_type": "synthetic", "hook": "synthetic.layer",
            "layer": null, "hidden_size": d, "num_steps": m, "tokens": tokens,
            "activation_dtype": "f32"
        },
        "feature": {"name": "speed", "tau": 0.1, "q_low": 0.1, "q_high": 0.9, "direction": "decrease"},
        "method": "dimas",
        "alpha": 1.0,
        "gate": {"kind": "linear", "calibration": "none", "threshold": 0.5, "aggregation": "per-token"},
        "map": {"plan": "none", "target_samples": false},
        "provenance": {"exporter": "steermap-wasm/examples/gen_artifact", "created_at": "1970-01-01T00:00:00Z",
                        "data": format!("synthetic n={n} d={d} steps={m} seed={seed} gate={gate}")}
    });
    let views: HashMap<String, TensorView<'_>> = data
        .iter()
        .map(|(name, shape, b)| {
            (
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), b).unwrap(),
            )
        })
        .collect();
    let meta = HashMap::from([(
        "steermap".to_string(),
        serde_json::to_string(&manifest).unwrap(),
    )]);
    let file = safetensors::serialize(views, Some(meta)).unwrap();
    std::fs::write(&out, file).unwrap();
    eprintln!(
        "wrote {out}: dimas n={n} d={d} steps={m} tokens={:?} gate={gate}",
        manifest["target"]["tokens"]
    );
}

//! Seeded synthetic DiMaS artifacts for benchmarks and tests (feature `synth`).
//!
//! One small generator, [`Rng`], and one artifact recipe, [`dimas`], shared by the criterion
//! benchmark, the core tests, `steermap bench` and the wasm examples, so that "the synthetic
//! artifact with seed 1" means the same bytes everywhere.

use serde_json::Value;

use crate::builder::ArtifactBuilder;
use crate::manifest::Method;

/// splitmix64: tiny, seedable and identical on every platform (not for cryptography).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator with the given seed.
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1), on a grid of 2⁻²³.
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let (a, b) = (self.unit().max(1e-300), self.unit());
        ((-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()) as f32
    }

    /// `len` uniform values in [-1, 1).
    pub fn uniform_vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.uniform()).collect()
    }

    /// `len` standard normal values.
    pub fn normal_vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.normal()).collect()
    }
}

/// How the gate of a [`dimas`] artifact behaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateMode {
    /// Fires on every realistic input: w tiny (|w_j| ≤ 1e-3), b = 10.
    Always,
    /// w = e₀, b = 0, and every source row has |x₀| ∈ [1, 2] with a random sign, so an input
    /// near a source row fires iff its x₀ > 0.
    Mixed,
}

impl GateMode {
    /// `always` or `mixed`.
    pub fn from_name(s: &str) -> Option<GateMode> {
        match s {
            "always" => Some(GateMode::Always),
            "mixed" => Some(GateMode::Mixed),
            _ => None,
        }
    }

    /// The name accepted by [`GateMode::from_name`].
    pub fn as_str(self) -> &'static str {
        match self {
            GateMode::Always => "always",
            GateMode::Mixed => "mixed",
        }
    }
}

/// A DiMaS artifact with M = `steps` steps of n uniform source rows in [-1, 1)^d, images
/// 0.5·x + 0.25·u, the given gate, α = 1 and no plan. Deterministic in its arguments.
pub fn dimas(
    n: usize,
    d: usize,
    steps: usize,
    tokens: &[usize],
    seed: u64,
    gate: GateMode,
) -> ArtifactBuilder {
    let mut rng = Rng::new(seed);
    let mut b = ArtifactBuilder::new(Method::Dimas, d, steps, tokens);
    let m = b.manifest_mut();
    m.target.policy_id = "synthetic/bench".into();
    m.target.policy_type = "synthetic".into();
    m.target.hook = "synthetic.layer".into();
    m.target.layer = None;
    m.feature.tau = 0.1;
    m.alpha = 1.0;
    m.provenance
        .insert("exporter".into(), "steermap::synth".into());
    m.provenance
        .insert("created_at".into(), "1970-01-01T00:00:00Z".into());
    m.provenance.insert(
        "data".into(),
        Value::String(format!(
            "synthetic n={n} d={d} steps={steps} seed={seed} gate={}",
            gate.as_str()
        )),
    );
    for s in 0..steps {
        let (w, bias) = match gate {
            GateMode::Always => ((0..d).map(|_| rng.uniform() * 1e-3).collect(), 10.0),
            GateMode::Mixed => (
                (0..d).map(|j| if j == 0 { 1.0 } else { 0.0 }).collect(),
                0.0,
            ),
        };
        let mut source = rng.uniform_vec(n * d);
        if gate == GateMode::Mixed {
            for row in source.chunks_exact_mut(d.max(1)) {
                let mag = 1.5 + 0.5 * rng.uniform();
                row[0] = if rng.next_u64() & 1 == 0 { mag } else { -mag };
            }
        }
        let image: Vec<f32> = source
            .iter()
            .map(|x| 0.5 * x + 0.25 * rng.uniform())
            .collect();
        b.gate(s, w, bias).dimas(s, source, image);
    }
    b
}

/// Low-rank data with a decaying spectrum plus isotropic noise around an offset mean, like
/// residual-stream activations: row = Σ_j c_j·b_j + μ + noise·ε, c_j ~ N(0, scale²/(1 + j)).
#[derive(Debug, Clone)]
pub struct LowRank {
    d: usize,
    basis: Vec<f32>,
    offset: Vec<f32>,
    scale: f32,
    noise: f32,
}

impl LowRank {
    /// A random model: `rank` directions of norm ≈ 1 in R^d, offset ~ N(0, 1)^d.
    pub fn new(rng: &mut Rng, d: usize, rank: usize, scale: f32, noise: f32) -> LowRank {
        let norm = (d.max(1) as f32).sqrt();
        LowRank {
            d,
            basis: (0..rank * d).map(|_| rng.normal() / norm).collect(),
            offset: rng.normal_vec(d),
            scale,
            noise,
        }
    }

    /// `rows` samples, row-major.
    pub fn sample(&self, rng: &mut Rng, rows: usize) -> Vec<f32> {
        let d = self.d.max(1);
        let mut out = vec![0.0f32; rows * self.d];
        for row in out.chunks_exact_mut(d) {
            for (j, b) in self.basis.chunks_exact(d).enumerate() {
                let c = rng.normal() * self.scale / (1.0 + j as f32).sqrt();
                row.iter_mut().zip(b).for_each(|(o, &bv)| *o += c * bv);
            }
            for (o, &m) in row.iter_mut().zip(&self.offset) {
                *o += m + self.noise * rng.normal();
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_valid() {
        for gate in [GateMode::Always, GateMode::Mixed] {
            let a = dimas(40, 16, 2, &[0, 2], 5, gate).build().unwrap();
            let b = dimas(40, 16, 2, &[0, 2], 5, gate).build().unwrap();
            assert_eq!(a.to_bytes().unwrap(), b.to_bytes().unwrap());
            assert_eq!(GateMode::from_name(gate.as_str()), Some(gate));
        }
        let mut r = Rng::new(1);
        assert!(
            (0..1000)
                .map(|_| r.uniform())
                .all(|u| (-1.0..1.0).contains(&u))
        );
    }
}

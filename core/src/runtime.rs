//! The apply runtime (spec §6): [`Steerer`].

use crate::artifact::Artifact;
use crate::error::Error;
use crate::manifest::{Aggregation, Calibration, Method};
use crate::nn::{NnIndex, SearchStats, Strategy};

/// A prepared steering runtime for one artifact.
///
/// [`Steerer::new`] copies what the runtime needs out of the artifact and precomputes
/// everything (gate constants, ‖w_r‖², the nearest-neighbour pruning index) and all scratch
/// buffers; [`Steerer::apply`] then allocates nothing.
#[derive(Debug, Clone)]
pub struct Steerer {
    cfg: Config,
    max_token: usize,
    default_alpha: f32,
    steps: Vec<StepState>,
    scratch: Scratch,
}

#[derive(Debug, Clone)]
struct Config {
    d: usize,
    tokens: Vec<usize>,
    calibration: Calibration,
    /// ln(1/t − 1), the Platt decision boundary (§6.2).
    platt_boundary: f64,
    aggregation: Aggregation,
}

#[derive(Debug, Clone)]
struct Scratch {
    fired: Vec<bool>,
    steered: Vec<usize>,
    mean: Vec<f64>,
}

#[derive(Debug, Clone)]
struct StepState {
    gate_w: Vec<f32>,
    gate_b: f64,
    platt: (f64, f64),
    map: StepMap,
}

#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one per step, never moved on the hot path
enum StepMap {
    Dimas {
        index: NnIndex,
        image: Vec<f32>,
    },
    Shift(Vec<f32>),
    Regression {
        w: Vec<f32>,
        b: f64,
        s_star: f64,
        inv_norm2: f64,
    },
}

fn dot(w: &[f32], h: &[f32]) -> f64 {
    let mut acc = [0.0f64; 4];
    let cw = w.chunks_exact(4);
    let ch = h.chunks_exact(4);
    let (rw, rh) = (cw.remainder(), ch.remainder());
    for (a, b) in cw.zip(ch) {
        for q in 0..4 {
            acc[q] += f64::from(a[q]) * f64::from(b[q]);
        }
    }
    let tail: f64 = rw
        .iter()
        .zip(rh)
        .map(|(&a, &b)| f64::from(a) * f64::from(b))
        .sum();
    (acc[0] + acc[2]) + (acc[1] + acc[3]) + tail
}

fn dot64(w: &[f32], h: &[f64]) -> f64 {
    w.iter().zip(h).map(|(&a, &b)| f64::from(a) * b).sum()
}

impl Steerer {
    /// Prepares a runtime for `artifact` ("prepare": precomputes norms, the NN index, scratch).
    pub fn new(artifact: &Artifact) -> Result<Steerer, Error> {
        let m = artifact.manifest();
        let d = artifact.hidden_size();
        let tokens = artifact.tokens().to_vec();
        let max_token = tokens.iter().copied().max().unwrap_or(0);
        let t = m.gate.threshold;
        let platt_boundary = (1.0 / t - 1.0).ln();
        let mut steps = Vec::with_capacity(artifact.num_steps());
        for s in 0..artifact.num_steps() {
            let missing = || Error::missing_tensor(format!("step {s}: tensors missing"));
            let step = artifact.step(s).ok_or_else(missing)?;
            let map = match m.method {
                Method::Dimas => {
                    let source = step.source.and_then(|t| t.as_f32()).ok_or_else(missing)?;
                    let image = step.image.and_then(|t| t.as_f32()).ok_or_else(missing)?;
                    StepMap::Dimas {
                        index: NnIndex::new(source.to_vec(), d),
                        image: image.to_vec(),
                    }
                }
                Method::MeanDifference => StepMap::Shift(step.shift.ok_or_else(missing)?.to_vec()),
                Method::Regression => {
                    let (w, b, s_star) = step.regression.ok_or_else(missing)?;
                    let norm2: f64 = w.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
                    StepMap::Regression {
                        w: w.to_vec(),
                        b: f64::from(b),
                        s_star: f64::from(s_star),
                        inv_norm2: 1.0 / norm2,
                    }
                }
            };
            let platt = step
                .gate_platt
                .map_or((0.0, 0.0), |(a, b)| (f64::from(a), f64::from(b)));
            steps.push(StepState {
                gate_w: step.gate_weight.to_vec(),
                gate_b: f64::from(step.gate_bias),
                platt,
                map,
            });
        }
        Ok(Steerer {
            max_token,
            default_alpha: m.alpha as f32,
            steps,
            scratch: Scratch {
                fired: vec![false; tokens.len()],
                steered: Vec::with_capacity(tokens.len()),
                mean: vec![0.0; d],
            },
            cfg: Config {
                d,
                tokens,
                calibration: m.gate.calibration,
                platt_boundary,
                aggregation: m.gate.aggregation,
            },
        })
    }

    /// d.
    pub fn hidden_size(&self) -> usize {
        self.cfg.d
    }

    /// M.
    pub fn num_steps(&self) -> usize {
        self.steps.len()
    }

    /// The selected tokens T (strictly increasing).
    pub fn tokens(&self) -> &[usize] {
        &self.cfg.tokens
    }

    /// The manifest's default α.
    pub fn default_alpha(&self) -> f32 {
        self.default_alpha
    }

    /// Nearest-neighbour statistics of the last DiMaS search at `step` (benchmarks, tests).
    pub fn last_search_stats(&self, step: usize) -> Option<SearchStats> {
        match &self.steps.get(step)?.map {
            StepMap::Dimas { index, .. } => Some(index.last_stats()),
            _ => None,
        }
    }

    /// Chooses the nearest-neighbour search strategy of every step (benchmarks, tests); the
    /// results never change, only the speed.
    pub fn set_nn_strategy(&mut self, strategy: Strategy) {
        for s in &mut self.steps {
            if let StepMap::Dimas { index, .. } = &mut s.map {
                index.set_strategy(strategy);
            }
        }
    }

    /// Applies step `step` to the block `hidden` (`n_tokens × d` f32, token-major) in place
    /// (spec §6). Returns the steered token positions in increasing order. On error the block is
    /// left unchanged. Allocates nothing on success.
    pub fn apply(
        &mut self,
        step: usize,
        hidden: &mut [f32],
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&[usize], Error> {
        // §6.1 checks, in order.
        if !(alpha.is_finite() && (0.0..=1.0).contains(&alpha)) {
            return Err(Error::invalid_alpha(format!(
                "alpha = {alpha} is not a finite number in [0, 1]"
            )));
        }
        if step >= self.steps.len() {
            return Err(Error::step_out_of_range(format!(
                "step {step} is out of range: the artifact has {} steps",
                self.steps.len()
            )));
        }
        let d = self.cfg.d;
        match n_tokens.checked_mul(d) {
            Some(len) if len == hidden.len() => {}
            Some(len) => {
                return Err(Error::hidden_size_mismatch(format!(
                    "block has {} values, expected n_tokens × d = {n_tokens} × {d} = {len}",
                    hidden.len()
                )));
            }
            None => {
                return Err(Error::hidden_size_mismatch(format!(
                    "n_tokens × d = {n_tokens} × {d} overflows"
                )));
            }
        }
        if self.max_token >= n_tokens {
            return Err(Error::token_out_of_range(format!(
                "selected token {} is out of range for a block of {n_tokens} tokens",
                self.max_token
            )));
        }
        if let Some(i) = hidden.iter().position(|v| !v.is_finite()) {
            return Err(Error::non_finite_input(format!(
                "block value at token {}, dim {} is {}",
                i / d.max(1),
                i % d.max(1),
                hidden.get(i).copied().unwrap_or(f32::NAN)
            )));
        }

        let Some(st) = self.steps.get_mut(step) else {
            return Err(Error::step_out_of_range(format!(
                "step {step} is out of range"
            )));
        };
        run(&self.cfg, st, &mut self.scratch, hidden, f64::from(alpha));
        Ok(&self.scratch.steered)
    }
}

impl Config {
    fn fires(&self, step: &StepState, score_input: Either<'_>) -> bool {
        let s = match score_input {
            Either::F32(h) => dot(&step.gate_w, h),
            Either::F64(h) => dot64(&step.gate_w, h),
        } + step.gate_b;
        match self.calibration {
            Calibration::None => s > 0.0,
            Calibration::Platt => step.platt.0 * s + step.platt.1 < self.platt_boundary,
        }
    }
}

fn row(hidden: &[f32], d: usize, p: usize) -> &[f32] {
    hidden.get(p * d..(p + 1) * d).unwrap_or(&[])
}

fn run(cfg: &Config, st: &mut StepState, scratch: &mut Scratch, hidden: &mut [f32], alpha: f64) {
    let d = cfg.d;
    scratch.steered.clear();
    let token_mean = cfg.aggregation == Aggregation::TokenMean;

    // §6.3 gate aggregation.
    if token_mean {
        scratch.mean.iter_mut().for_each(|v| *v = 0.0);
        for &p in &cfg.tokens {
            let row = row(hidden, d, p);
            scratch
                .mean
                .iter_mut()
                .zip(row)
                .for_each(|(m, &v)| *m += f64::from(v));
        }
        let inv = 1.0 / cfg.tokens.len() as f64;
        scratch.mean.iter_mut().for_each(|m| *m *= inv);
        if cfg.fires(st, Either::F64(&scratch.mean)) {
            scratch.steered.extend_from_slice(&cfg.tokens);
        }
    } else {
        let mut count = 0usize;
        for (i, &p) in cfg.tokens.iter().enumerate() {
            let f = cfg.fires(st, Either::F32(row(hidden, d, p)));
            if let Some(slot) = scratch.fired.get_mut(i) {
                *slot = f;
            }
            count += usize::from(f);
        }
        match cfg.aggregation {
            Aggregation::Majority => {
                if 2 * count > cfg.tokens.len() {
                    scratch.steered.extend_from_slice(&cfg.tokens);
                }
            }
            _ => {
                for (&p, &f) in cfg.tokens.iter().zip(&scratch.fired) {
                    if f {
                        scratch.steered.push(p);
                    }
                }
            }
        }
    }
    // §6.5: α = 0 leaves the block bit-for-bit unchanged.
    if scratch.steered.is_empty() || alpha == 0.0 {
        return;
    }

    // §6.4 maps.
    match &mut st.map {
        StepMap::Dimas { index, image } => {
            for &p in &scratch.steered {
                let Some(h) = hidden.get_mut(p * d..(p + 1) * d) else {
                    continue;
                };
                let Some(i) = index.search(h) else { continue };
                let Some(y) = image.get(i * d..(i + 1) * d) else {
                    continue;
                };
                if alpha == 1.0 {
                    h.copy_from_slice(y);
                } else {
                    let beta = 1.0 - alpha;
                    h.iter_mut().zip(y).for_each(|(v, &yv)| {
                        *v = (beta * f64::from(*v) + alpha * f64::from(yv)) as f32
                    });
                }
            }
        }
        StepMap::Shift(delta) => {
            for &p in &scratch.steered {
                let Some(h) = hidden.get_mut(p * d..(p + 1) * d) else {
                    continue;
                };
                h.iter_mut()
                    .zip(delta.iter())
                    .for_each(|(v, &dv)| *v = (f64::from(*v) + alpha * f64::from(dv)) as f32);
            }
        }
        StepMap::Regression {
            w,
            b,
            s_star,
            inv_norm2,
        } => {
            let shared = if token_mean {
                // ŝ on h̄, one δ for every token (§6.4).
                Some((*s_star - (dot64(w, &scratch.mean) + *b)) * *inv_norm2)
            } else {
                None
            };
            for &p in &scratch.steered {
                let Some(h) = hidden.get_mut(p * d..(p + 1) * d) else {
                    continue;
                };
                let coef = shared.unwrap_or_else(|| (*s_star - (dot(w, h) + *b)) * *inv_norm2);
                let scale = alpha * coef;
                h.iter_mut()
                    .zip(w.iter())
                    .for_each(|(v, &wv)| *v = (f64::from(*v) + scale * f64::from(wv)) as f32);
            }
        }
    }
}

#[derive(Clone, Copy)]
enum Either<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

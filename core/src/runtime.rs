//! The apply runtime (spec §6).
//!
//! [`Prepared`] is everything precomputed for one artifact (gate constants, ‖w‖², the
//! nearest-neighbour indexes); it is immutable, `Send` and `Sync`, and shares the artifact's
//! sample matrices instead of copying them. [`Scratch`] is one caller's working memory. So one
//! `Prepared` can serve many threads, each with its own `Scratch`; [`Steerer`] bundles one of
//! each for the single-caller case.

use crate::artifact::Artifact;
use crate::error::Error;
use crate::manifest::{Aggregation, Calibration};
use crate::nn::{NnIndex, NnScratch, SearchStats, Strategy};
use crate::step::StepMap;
use std::sync::Arc;

/// The prepared, immutable runtime for one artifact. See [`Prepared::apply`].
#[derive(Debug, Clone)]
pub struct Prepared {
    cfg: Config,
    max_token: usize,
    default_alpha: f32,
    steps: Vec<StepState>,
    sizes: ScratchSizes,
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

/// What a [`Scratch`] must hold for a [`Prepared`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct ScratchSizes {
    tokens: usize,
    d: usize,
    steps: usize,
    max_rows: usize,
    max_subspace: usize,
}

/// One caller's working memory for [`Prepared::apply`]. Made by [`Prepared::scratch`]; a
/// scratch made for another artifact still works (it grows once to fit).
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    fired: Vec<bool>,
    steered: Vec<usize>,
    mean: Vec<f64>,
    nn: NnScratch,
    /// Nearest source row of each steered token (DiMaS), one per entry of `steered`.
    found: Vec<Option<usize>>,
    /// Steered rows `c · n_tokens + p` of the last [`Prepared::apply_batch`].
    batch_rows: Vec<usize>,
    /// Statistics of the last nearest-neighbour search, per step.
    stats: Vec<SearchStats>,
    sizes: ScratchSizes,
}

impl Scratch {
    /// Grows the buffers to `sizes`; free (no allocation) when they already fit.
    fn fit(&mut self, sizes: ScratchSizes) {
        if self.sizes == sizes {
            return;
        }
        if self.fired.len() < sizes.tokens {
            self.fired.resize(sizes.tokens, false);
        }
        self.steered.reserve(sizes.tokens);
        if self.found.len() < sizes.tokens {
            self.found.resize(sizes.tokens, None);
        }
        if self.mean.len() < sizes.d {
            self.mean.resize(sizes.d, 0.0);
        }
        if self.stats.len() < sizes.steps {
            self.stats.resize(sizes.steps, SearchStats::default());
        }
        self.nn.fit(sizes.max_rows, sizes.d, sizes.max_subspace);
        self.sizes = sizes;
    }

    /// Grows the buffers of [`Prepared::apply_batch`] to `rows` steered tokens in one batch.
    fn fit_batch(&mut self, rows: usize) {
        if self.batch_rows.capacity() < rows {
            self.batch_rows.reserve(rows - self.batch_rows.len());
        }
        if self.found.len() < rows {
            self.found.resize(rows, None);
        }
    }
}

/// One gated input of [`Prepared::gate_scores`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateScore {
    /// The token position, or `None` for the token mean (`token-mean` aggregation).
    pub token: Option<usize>,
    /// s = w·h + b (§6.2), in f64.
    pub score: f64,
    /// The Platt probability 1 / (1 + exp(A·s + B)) under `platt` calibration, else `None`.
    pub probability: Option<f64>,
    /// Whether this input fires (before §6.3 aggregation across tokens).
    pub fires: bool,
}

#[derive(Debug, Clone)]
struct StepState {
    gate_w: Vec<f32>,
    gate_b: f64,
    platt: (f64, f64),
    map: MapState,
}

#[derive(Debug, Clone)]
enum MapState {
    /// The index shares the `source` rows; `image` is shared too.
    Dimas {
        index: NnIndex,
        image: Arc<[f32]>,
    },
    Shift(Vec<f32>),
    Regression {
        w: Vec<f32>,
        b: f64,
        s_star: f64,
        inv_norm2: f64,
    },
}

// One prepared runtime is meant to be shared between threads.
const _: () = {
    const fn shareable<T: Send + Sync>() {}
    shareable::<Prepared>();
};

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

impl Prepared {
    /// Prepares the runtime for `artifact`: precomputes gate constants, norms and the
    /// nearest-neighbour indexes. Shares (does not copy) the sample matrices.
    pub fn new(artifact: &Artifact) -> Prepared {
        let m = artifact.manifest();
        let d = artifact.hidden_size();
        let tokens = artifact.tokens().to_vec();
        let max_token = tokens.iter().copied().max().unwrap_or(0);
        let platt_boundary = (1.0 / m.gate.threshold - 1.0).ln();
        let steps: Vec<StepState> = artifact
            .steps()
            .iter()
            .map(|step| {
                let map = match &step.map {
                    StepMap::Dimas { source, image, .. } => MapState::Dimas {
                        index: NnIndex::new(source.shared(), d),
                        image: image.shared(),
                    },
                    StepMap::MeanDifference { shift } => MapState::Shift(shift.clone()),
                    StepMap::Regression {
                        weight,
                        bias,
                        target,
                    } => {
                        let norm2: f64 = weight.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
                        MapState::Regression {
                            w: weight.clone(),
                            b: f64::from(*bias),
                            s_star: f64::from(*target),
                            inv_norm2: 1.0 / norm2,
                        }
                    }
                };
                let platt = step
                    .gate
                    .platt
                    .map_or((0.0, 0.0), |p| (f64::from(p.a), f64::from(p.b)));
                StepState {
                    gate_w: step.gate.weight.clone(),
                    gate_b: f64::from(step.gate.bias),
                    platt,
                    map,
                }
            })
            .collect();
        let indexes = steps.iter().filter_map(|s| match &s.map {
            MapState::Dimas { index, .. } => Some(index),
            _ => None,
        });
        let (max_rows, max_subspace) = indexes.fold((0, 0), |(n, k), i| {
            (n.max(i.len()), k.max(i.subspace_dim()))
        });
        let sizes = ScratchSizes {
            tokens: tokens.len(),
            d,
            steps: steps.len(),
            max_rows,
            max_subspace,
        };
        Prepared {
            max_token,
            default_alpha: m.alpha as f32,
            steps,
            sizes,
            cfg: Config {
                d,
                tokens,
                calibration: m.gate.calibration,
                platt_boundary,
                aggregation: m.gate.aggregation,
            },
        }
    }

    /// A scratch sized for this runtime (the only allocation an apply caller needs).
    pub fn scratch(&self) -> Scratch {
        let mut s = Scratch::default();
        s.fit(self.sizes);
        s
    }

    /// A scratch sized for [`Prepared::apply_batch`] with up to `max_calls` calls per batch.
    pub fn scratch_for_batch(&self, max_calls: usize) -> Scratch {
        let mut s = self.scratch();
        s.fit_batch(max_calls.saturating_mul(self.sizes.tokens));
        s
    }

    /// Bytes of the prepared runtime's own buffers beyond the artifact's sample matrices (which
    /// it shares): gate weights, maps copied from the artifact and the nearest-neighbour indexes
    /// (row norms, PCA pruning structure).
    pub fn extra_bytes(&self) -> usize {
        let steps: usize = self
            .steps
            .iter()
            .map(|s| {
                4 * s.gate_w.len()
                    + match &s.map {
                        MapState::Dimas { index, .. } => index.extra_bytes(),
                        MapState::Shift(v) => 4 * v.len(),
                        MapState::Regression { w, .. } => 4 * w.len(),
                    }
            })
            .sum();
        steps + 8 * self.cfg.tokens.len()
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

    /// Nearest-neighbour statistics of the last DiMaS search at `step` made with `scratch`
    /// (benchmarks, tests); `None` for a step that is not DiMaS.
    pub fn last_search_stats(&self, scratch: &Scratch, step: usize) -> Option<SearchStats> {
        match &self.steps.get(step)?.map {
            MapState::Dimas { .. } => Some(scratch.stats.get(step).copied().unwrap_or_default()),
            _ => None,
        }
    }

    /// Chooses the nearest-neighbour search strategy of every step (benchmarks, tests); the
    /// results never change, only the speed.
    pub fn set_nn_strategy(&mut self, strategy: Strategy) {
        for s in &mut self.steps {
            if let MapState::Dimas { index, .. } = &mut s.map {
                index.set_strategy(strategy);
            }
        }
    }

    /// Applies step `step` to the block `hidden` (`n_tokens × d` f32, token-major) in place
    /// (spec §6). Returns the steered token positions in increasing order. On error the block is
    /// left unchanged. Allocates nothing on success once `scratch` fits (see [`Scratch`]).
    pub fn apply<'s>(
        &self,
        scratch: &'s mut Scratch,
        step: usize,
        hidden: &mut [f32],
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&'s [usize], Error> {
        let st = self.check(step, hidden, n_tokens, alpha)?;
        scratch.fit(self.sizes);
        run(&self.cfg, st, step, scratch, hidden, f64::from(alpha));
        Ok(&scratch.steered)
    }

    /// The §6.1 checks of one call, in order; the step on success.
    fn check(
        &self,
        step: usize,
        hidden: &[f32],
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&StepState, Error> {
        // §6.1 checks, in order.
        if !(alpha.is_finite() && (0.0..=1.0).contains(&alpha)) {
            return Err(Error::invalid_alpha(format!(
                "alpha = {alpha} is not a finite number in [0, 1]"
            )));
        }
        let Some(st) = self.steps.get(step) else {
            return Err(Error::step_out_of_range(format!(
                "step {step} is out of range: the artifact has {} steps",
                self.steps.len()
            )));
        };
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
        Ok(st)
    }

    /// The §6.2 gate at step `step` for a block, without steering: one [`GateScore`] per gated
    /// input — each selected token in order, or one for the token mean under `token-mean`
    /// aggregation (`token` = `None`). The same checks as [`Prepared::apply`] (at α = 0) and the
    /// same arithmetic as its gate, so `fires` is exactly what `apply` decides per input.
    /// For inspection (viewers, debugging); it allocates the result.
    pub fn gate_scores(
        &self,
        step: usize,
        hidden: &[f32],
        n_tokens: usize,
    ) -> Result<Vec<GateScore>, Error> {
        let st = self.check(step, hidden, n_tokens, 0.0)?;
        let d = self.cfg.d;
        let score = |input: Either<'_>| {
            let s = match input {
                Either::F32(h) => dot(&st.gate_w, h),
                Either::F64(h) => dot64(&st.gate_w, h),
            } + st.gate_b;
            let probability = match self.cfg.calibration {
                Calibration::None => None,
                Calibration::Platt => Some(1.0 / (1.0 + (st.platt.0 * s + st.platt.1).exp())),
            };
            (s, probability, self.cfg.fires(st, input))
        };
        if self.cfg.aggregation == Aggregation::TokenMean {
            let mut mean = vec![0.0f64; d];
            for &p in &self.cfg.tokens {
                mean.iter_mut()
                    .zip(row(hidden, d, p))
                    .for_each(|(m, &v)| *m += f64::from(v));
            }
            let inv = 1.0 / self.cfg.tokens.len() as f64;
            mean.iter_mut().for_each(|m| *m *= inv);
            let (score, probability, fires) = score(Either::F64(&mean));
            return Ok(vec![GateScore {
                token: None,
                score,
                probability,
                fires,
            }]);
        }
        Ok(self
            .cfg
            .tokens
            .iter()
            .map(|&p| {
                let (score, probability, fires) = score(Either::F32(row(hidden, d, p)));
                GateScore {
                    token: Some(p),
                    score,
                    probability,
                    fires,
                }
            })
            .collect())
    }

    /// Applies step `step` to `n_calls` blocks at once (`blocks`: `n_calls × n_tokens × d` f32,
    /// call-major, each block as in [`Prepared::apply`]). The result equals calling
    /// [`Prepared::apply`] on each block in turn; for DiMaS the nearest-neighbour searches of
    /// every steered token of every call share blocked GEMMs over the source rows
    /// ([`NnIndex::search_many`]). Returns the steered rows `c · n_tokens + p` in increasing
    /// order. Every block is checked before any is changed; on error nothing is changed.
    /// Allocates nothing on success once `scratch` fits (see [`Prepared::scratch_for_batch`]).
    pub fn apply_batch<'s>(
        &self,
        scratch: &'s mut Scratch,
        step: usize,
        blocks: &mut [f32],
        n_calls: usize,
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&'s [usize], Error> {
        let d = self.cfg.d;
        let per = n_tokens.checked_mul(d);
        match per.and_then(|p| p.checked_mul(n_calls)) {
            Some(len) if len == blocks.len() => {}
            _ => {
                return Err(Error::hidden_size_mismatch(format!(
                    "batch has {} values, expected n_calls × n_tokens × d = {n_calls} × {n_tokens} × {d}",
                    blocks.len()
                )));
            }
        }
        let per = per.unwrap_or(0);
        scratch.batch_rows.clear();
        if per == 0 {
            self.check(step, &[], n_tokens, alpha)?;
        }
        if n_calls == 0 || per == 0 {
            // An empty batch changes nothing.
            return Ok(&scratch.batch_rows);
        }
        // Every block is validated before any is changed.
        let mut st = None;
        for block in blocks.chunks_exact(per) {
            st = Some(self.check(step, block, n_tokens, alpha)?);
        }
        let Some(st) = st else {
            return Ok(&scratch.batch_rows);
        };
        scratch.fit(self.sizes);
        scratch.fit_batch(n_calls * self.cfg.tokens.len());
        let alpha = f64::from(alpha);
        let MapState::Dimas { index, image } = &st.map else {
            // No search to share: one call at a time.
            for (c, block) in blocks.chunks_exact_mut(per).enumerate() {
                run(&self.cfg, st, step, scratch, block, alpha);
                let steered = scratch.steered.iter().map(|&p| c * n_tokens + p);
                scratch.batch_rows.extend(steered);
            }
            return Ok(&scratch.batch_rows);
        };
        // Gates of every call; the steered rows of the whole batch go to `steered`.
        for (c, block) in blocks.chunks_exact(per).enumerate() {
            gate(&self.cfg, st, scratch, block);
            let steered = scratch.steered.iter().map(|&p| c * n_tokens + p);
            scratch.batch_rows.extend(steered);
        }
        // §6.5: α = 0 leaves the blocks bit-for-bit unchanged.
        if alpha == 0.0 {
            return Ok(&scratch.batch_rows);
        }
        let k = scratch.batch_rows.len();
        if let Some(found) = scratch.found.get_mut(..k) {
            index.search_many(blocks, d, &scratch.batch_rows, found, &mut scratch.nn);
        }
        if let Some(s) = scratch.stats.get_mut(step) {
            *s = scratch.nn.last_stats();
        }
        for (&r, &f) in scratch.batch_rows.iter().zip(&scratch.found) {
            if let (Some(h), Some(i)) = (blocks.get_mut(r * d..(r + 1) * d), f) {
                blend(h, image.get(i * d..(i + 1) * d), alpha);
            }
        }
        Ok(&scratch.batch_rows)
    }
}

/// A [`Prepared`] runtime with its own [`Scratch`]: the single-caller API.
#[derive(Debug, Clone)]
pub struct Steerer {
    prepared: Prepared,
    scratch: Scratch,
}

impl Steerer {
    /// Prepares a runtime for `artifact` (see [`Prepared::new`]).
    pub fn new(artifact: &Artifact) -> Steerer {
        Steerer::from_prepared(Prepared::new(artifact))
    }

    /// Wraps a prepared runtime with a fresh scratch.
    pub fn from_prepared(prepared: Prepared) -> Steerer {
        let scratch = prepared.scratch();
        Steerer { prepared, scratch }
    }

    /// The prepared runtime.
    pub fn prepared(&self) -> &Prepared {
        &self.prepared
    }

    /// d.
    pub fn hidden_size(&self) -> usize {
        self.prepared.hidden_size()
    }

    /// M.
    pub fn num_steps(&self) -> usize {
        self.prepared.num_steps()
    }

    /// The selected tokens T (strictly increasing).
    pub fn tokens(&self) -> &[usize] {
        self.prepared.tokens()
    }

    /// The manifest's default α.
    pub fn default_alpha(&self) -> f32 {
        self.prepared.default_alpha()
    }

    /// Nearest-neighbour statistics of the last DiMaS search at `step` (benchmarks, tests).
    pub fn last_search_stats(&self, step: usize) -> Option<SearchStats> {
        self.prepared.last_search_stats(&self.scratch, step)
    }

    /// See [`Prepared::set_nn_strategy`].
    pub fn set_nn_strategy(&mut self, strategy: Strategy) {
        self.prepared.set_nn_strategy(strategy);
    }

    /// See [`Prepared::gate_scores`].
    pub fn gate_scores(
        &self,
        step: usize,
        hidden: &[f32],
        n_tokens: usize,
    ) -> Result<Vec<GateScore>, Error> {
        self.prepared.gate_scores(step, hidden, n_tokens)
    }

    /// See [`Prepared::apply`].
    pub fn apply(
        &mut self,
        step: usize,
        hidden: &mut [f32],
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&[usize], Error> {
        self.prepared
            .apply(&mut self.scratch, step, hidden, n_tokens, alpha)
    }

    /// See [`Prepared::apply_batch`]: `n_calls` blocks of `n_tokens × d` values, one blocked
    /// search; returns the steered rows (`call · n_tokens + token`). The scratch grows on the
    /// first batch of a larger size, then stays allocation-free.
    pub fn apply_batch(
        &mut self,
        step: usize,
        blocks: &mut [f32],
        n_calls: usize,
        n_tokens: usize,
        alpha: f32,
    ) -> Result<&[usize], Error> {
        self.prepared
            .apply_batch(&mut self.scratch, step, blocks, n_calls, n_tokens, alpha)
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

/// §6.3: fills `scratch.steered` with the tokens of `hidden` to steer (and `scratch.mean`
/// with h̄ under token-mean aggregation).
fn gate(cfg: &Config, st: &StepState, scratch: &mut Scratch, hidden: &[f32]) {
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
}

fn run(
    cfg: &Config,
    st: &StepState,
    step: usize,
    scratch: &mut Scratch,
    hidden: &mut [f32],
    alpha: f64,
) {
    let d = cfg.d;
    let token_mean = cfg.aggregation == Aggregation::TokenMean;
    gate(cfg, st, scratch, hidden);
    // §6.5: α = 0 leaves the block bit-for-bit unchanged.
    if scratch.steered.is_empty() || alpha == 0.0 {
        return;
    }

    // §6.4 maps.
    match &st.map {
        MapState::Dimas { index, image } => {
            // All steered tokens of the call in one blocked search (one GEMM where the PCA
            // bound cannot decide); every token is searched on its unsteered value.
            let k = scratch.steered.len();
            if let Some(found) = scratch.found.get_mut(..k) {
                index.search_many(hidden, d, &scratch.steered, found, &mut scratch.nn);
            }
            if let Some(s) = scratch.stats.get_mut(step) {
                *s = scratch.nn.last_stats();
            }
            for (&p, &f) in scratch.steered.iter().zip(&scratch.found) {
                if let (Some(h), Some(i)) = (hidden.get_mut(p * d..(p + 1) * d), f) {
                    blend(h, image.get(i * d..(i + 1) * d), alpha);
                }
            }
        }
        MapState::Shift(delta) => {
            for &p in &scratch.steered {
                let Some(h) = hidden.get_mut(p * d..(p + 1) * d) else {
                    continue;
                };
                h.iter_mut()
                    .zip(delta.iter())
                    .for_each(|(v, &dv)| *v = (f64::from(*v) + alpha * f64::from(dv)) as f32);
            }
        }
        MapState::Regression {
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

/// §6.4 DiMaS blend h ← (1 − α)h + αy (y itself for α = 1).
fn blend(h: &mut [f32], y: Option<&[f32]>, alpha: f64) {
    let Some(y) = y else { return };
    if alpha == 1.0 {
        h.copy_from_slice(y);
    } else {
        let beta = 1.0 - alpha;
        h.iter_mut()
            .zip(y)
            .for_each(|(v, &yv)| *v = (beta * f64::from(*v) + alpha * f64::from(yv)) as f32);
    }
}

#[derive(Clone, Copy)]
enum Either<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

//! `steermap bench`: times `apply` on an artifact, and with `--calls N` also
//! `Prepared::apply_batch` over batches of N calls.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use steermap::synth::Rng;
use steermap::{Error, Steerer, StepMap};

use crate::io::load_artifact;

/// Most f32 values of one batch (`--calls × n_tokens × d`): 1 GiB.
const MAX_BATCH_VALUES: usize = 1 << 28;

/// (mean, median, p99, min) of `times` (sorted in place).
fn summary(times: &mut [f64]) -> (f64, f64, f64, f64) {
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let pct = |p: f64| {
        times
            .get(((times.len() as f64 - 1.0) * p).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    (mean, pct(0.5), pct(0.99), pct(0.0))
}

/// `bench FILE [--step M] [--tokens N] [--iters K] [--alpha A] [--calls C]`.
pub fn run(
    file: &Path,
    step: Option<usize>,
    tokens: usize,
    iters: usize,
    alpha: Option<f32>,
    calls: Option<usize>,
) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let t = Instant::now();
    let mut steerer = Steerer::new(&artifact);
    let prep_s = t.elapsed().as_secs_f64();
    let d = steerer.hidden_size();
    let n_tokens = tokens.max(steerer.tokens().iter().max().map_or(1, |t| t + 1));
    let alpha = alpha.unwrap_or_else(|| steerer.default_alpha());
    let steps: Vec<usize> = match step {
        Some(m) if m < steerer.num_steps() => vec![m],
        Some(m) => {
            return Err(Error::step_out_of_range(format!(
                "step {m} is out of range: the artifact has {} steps",
                steerer.num_steps()
            )));
        }
        None => (0..steerer.num_steps()).collect(),
    };
    // Blocks: selected tokens start from a (perturbed) source row of the step for DiMaS, so the
    // gate sees in-distribution activations; other tokens are N(0, 1).
    let mut rng = Rng::new(42);
    const BLOCKS: usize = 16;
    let mut blocks: Vec<Vec<Vec<f32>>> = Vec::new();
    for &m in &steps {
        let mut per = Vec::new();
        for b in 0..BLOCKS {
            let mut block: Vec<f32> = (0..n_tokens * d).map(|_| rng.normal()).collect();
            if let Some(StepMap::Dimas { source, .. }) = artifact.steps().get(m).map(|s| &s.map) {
                for (ti, &p) in steerer.tokens().iter().enumerate() {
                    let row = source.row((b * 7919 + ti * 104_729) % source.rows().max(1));
                    if let Some(dst) = block.get_mut(p * d..(p + 1) * d) {
                        let scale = (row.iter().map(|v| v * v).sum::<f32>() / d as f32).sqrt();
                        for (o, &v) in dst.iter_mut().zip(row) {
                            *o = v + 0.01 * scale * rng.normal();
                        }
                    }
                }
            }
            per.push(block);
        }
        blocks.push(per);
    }
    let mut buf = vec![0.0f32; n_tokens * d];
    let mut times = Vec::with_capacity(iters);
    let mut fired = 0usize;
    // warm-up
    for (si, &m) in steps.iter().enumerate() {
        if let Some(b) = blocks.get(si).and_then(|p| p.first()) {
            buf.copy_from_slice(b);
            steerer.apply(m, &mut buf, n_tokens, alpha)?;
        }
    }
    for it in 0..iters {
        let si = it % steps.len();
        let m = steps.get(si).copied().unwrap_or(0);
        if let Some(b) = blocks
            .get(si)
            .and_then(|p| p.get((it / steps.len()) % BLOCKS))
        {
            buf.copy_from_slice(b);
        }
        let t = Instant::now();
        let steered = steerer.apply(m, &mut buf, n_tokens, alpha)?.len();
        times.push(t.elapsed().as_secs_f64() * 1e6);
        fired += usize::from(steered > 0);
    }
    let (mean, median, p99, min) = summary(&mut times);
    println!(
        "{}: method {}, d = {d}, M = {}, |T| = {}, n_tokens = {n_tokens}, alpha = {alpha}",
        file.display(),
        artifact.manifest().method,
        steerer.num_steps(),
        steerer.tokens().len()
    );
    println!("prepare (Steerer::new): {:.1} ms", prep_s * 1e3);
    println!(
        "apply per step over {iters} calls: mean {mean:.2} us, median {median:.2} us, p99 {p99:.2} us, min {min:.2} us (gate fired on {fired}/{iters})"
    );
    if let Some(calls) = calls {
        batch(
            &steerer, &steps, &blocks, BLOCKS, n_tokens, calls, iters, alpha,
        )?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Times `iters` batches of `calls` blocks with `Prepared::apply_batch` (batch `it` at step
/// `steps[it % len]`, its blocks taken in turn from that step's pool) and prints the result.
#[allow(clippy::too_many_arguments)]
fn batch(
    steerer: &Steerer,
    steps: &[usize],
    blocks: &[Vec<Vec<f32>>],
    pool: usize,
    n_tokens: usize,
    calls: usize,
    iters: usize,
    alpha: f32,
) -> Result<(), Error> {
    let per = n_tokens.saturating_mul(steerer.hidden_size());
    let len = per
        .checked_mul(calls)
        .filter(|&l| l <= MAX_BATCH_VALUES)
        .ok_or_else(|| {
            Error::limit_exceeded(format!(
                "--calls {calls} × n_tokens {n_tokens} × d {} is more than {MAX_BATCH_VALUES} values per batch",
                steerer.hidden_size()
            ))
        })?;
    let prepared = steerer.prepared();
    let mut scratch = prepared.scratch_for_batch(calls);
    let mut buf = vec![0.0f32; len];
    let fill = |buf: &mut [f32], si: usize, first: usize| {
        if let Some(per_step) = blocks.get(si) {
            for (c, dst) in buf.chunks_exact_mut(per.max(1)).enumerate() {
                if let Some(b) = per_step.get((first + c) % pool.max(1)) {
                    dst.copy_from_slice(b);
                }
            }
        }
    };
    // warm-up: one batch per step
    for (si, &m) in steps.iter().enumerate() {
        fill(&mut buf, si, 0);
        prepared.apply_batch(&mut scratch, m, &mut buf, calls, n_tokens, alpha)?;
    }
    let mut times = Vec::with_capacity(iters);
    let mut rows = 0usize;
    for it in 0..iters {
        let si = it % steps.len().max(1);
        let m = steps.get(si).copied().unwrap_or(0);
        fill(&mut buf, si, (it / steps.len().max(1)) * calls);
        let t = Instant::now();
        let steered = prepared
            .apply_batch(&mut scratch, m, &mut buf, calls, n_tokens, alpha)?
            .len();
        times.push(t.elapsed().as_secs_f64() * 1e6);
        rows += steered;
    }
    let total: f64 = times.iter().sum();
    let (mean, median, p99, min) = summary(&mut times);
    let per_call = |us: f64| us / calls as f64;
    let per_row = if rows > 0 {
        format!("{:.2} us", total / rows as f64)
    } else {
        "-".into()
    };
    println!(
        "apply_batch of {calls} calls per step over {iters} batches: mean {mean:.2} us ({:.2} us per call), median {median:.2} us ({:.2} us per call), p99 {p99:.2} us, min {min:.2} us; {per_row} per steered token ({rows}/{} token rows steered)",
        per_call(mean),
        per_call(median),
        iters * calls * steerer.tokens().len()
    );
    Ok(())
}

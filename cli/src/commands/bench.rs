//! `steermap bench`: times `apply` on an artifact.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use steermap::synth::Rng;
use steermap::{Error, Steerer, StepMap};

use crate::io::load_artifact;

/// `bench FILE [--step M] [--tokens N] [--iters K]`.
pub fn run(
    file: &Path,
    step: Option<usize>,
    tokens: usize,
    iters: usize,
    alpha: Option<f32>,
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
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let pct = |p: f64| {
        times
            .get(((times.len() as f64 - 1.0) * p).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    println!(
        "{}: method {}, d = {d}, M = {}, |T| = {}, n_tokens = {n_tokens}, alpha = {alpha}",
        file.display(),
        artifact.manifest().method,
        steerer.num_steps(),
        steerer.tokens().len()
    );
    println!("prepare (Steerer::new): {:.1} ms", prep_s * 1e3);
    println!(
        "apply per step over {iters} calls: mean {mean:.2} us, median {:.2} us, p99 {:.2} us, min {:.2} us (gate fired on {fired}/{iters})",
        pct(0.5),
        pct(0.99),
        pct(0.0)
    );
    Ok(ExitCode::SUCCESS)
}

//! `steermap inspect`: a human (or JSON) summary of an artifact.

use std::path::Path;
use std::process::ExitCode;

use serde_json::{Map, Value, json};
use steermap::{Artifact, Error, Prepared, Step, StepMap};

use crate::io::load_artifact;

/// `inspect FILE [--json]`.
pub fn run(file: &Path, as_json: bool) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let (extra, samples) = memory(&artifact);
    if as_json {
        let out = json!({
            "manifest": artifact.manifest().to_value(),
            "steps": artifact.steps().iter().enumerate().map(|(m, s)| step_json(m, s)).collect::<Vec<_>>(),
            "prepared": {"extra_bytes": extra, "sample_bytes_f32": samples},
        });
        println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
        return Ok(ExitCode::SUCCESS);
    }
    let m = artifact.manifest();
    let t = &m.target;
    let f = &m.feature;
    let g = &m.gate;
    let mut out = String::new();
    let mut line = |k: &str, v: String| out.push_str(&format!("  {k:<16}{v}\n"));
    println!("steermap artifact {}", file.display());
    line(
        "format",
        format!(
            "{} {} (requires: {})",
            m.format,
            m.format_version,
            if m.requires.is_empty() {
                "none".to_owned()
            } else {
                m.requires.join(", ")
            }
        ),
    );
    line("method", m.method.to_string());
    line("policy", format!("{} ({})", t.policy_id, t.policy_type));
    line(
        "hook",
        match t.layer {
            Some(l) => format!("{} (layer {l})", t.hook),
            None => t.hook.clone(),
        },
    );
    line("hidden size d", t.hidden_size.to_string());
    line("steps M", t.num_steps.to_string());
    line(
        "tokens T",
        format!("{:?} (|T| = {})", t.tokens, t.tokens.len()),
    );
    line("activations", t.activation_dtype.to_string());
    line(
        "feature",
        format!(
            "{} ({}), tau {}, q_low {}, q_high {}{}",
            f.name,
            f.direction,
            f.tau,
            f.q_low,
            f.q_high,
            f.definition
                .as_deref()
                .map(|d| format!(", phi = {d}"))
                .unwrap_or_default()
        ),
    );
    line("alpha", m.alpha.to_string());
    line(
        "gate",
        format!(
            "{}, calibration {}, threshold {}, aggregation {}",
            g.kind, g.calibration, g.threshold, g.aggregation
        ),
    );
    if let Some(map) = &m.map {
        line(
            "map",
            format!(
                "plan {}, target samples {}",
                map.plan,
                if map.target_samples {
                    "stored"
                } else {
                    "not stored"
                }
            ),
        );
    }
    line(
        "prepared index",
        format!(
            "{:.2} MB beyond the sample matrices ({:.2} MB as f32 in memory, shared){}",
            extra as f64 / 1e6,
            samples as f64 / 1e6,
            if samples > 0 {
                format!(": {:.1} %", 100.0 * extra as f64 / samples as f64)
            } else {
                String::new()
            }
        ),
    );
    print!("{out}");
    println!("  steps:");
    for (s, step) in artifact.steps().iter().enumerate() {
        let parts: Vec<String> = step
            .tensors()
            .iter()
            .map(|(suffix, t)| format!("{suffix} {} {:?}", t.dtype(), t.shape()))
            .collect();
        let n = step
            .source_rows()
            .map_or_else(String::new, |n| format!(" n = {n}:"));
        println!("    {s:>4}{n} {}", parts.join(", "));
    }
    println!(
        "  provenance      {}",
        serde_json::to_string(&m.provenance).unwrap_or_default()
    );
    Ok(ExitCode::SUCCESS)
}

/// (bytes of the prepared runtime's own buffers, bytes of the DiMaS sample matrices as f32).
fn memory(artifact: &Artifact) -> (usize, usize) {
    let extra = Prepared::new(artifact).extra_bytes();
    let samples = artifact
        .steps()
        .iter()
        .map(|s| match &s.map {
            StepMap::Dimas { source, image, .. } => {
                4 * (source.values().len() + image.values().len())
            }
            _ => 0,
        })
        .sum();
    (extra, samples)
}

fn step_json(m: usize, step: &Step) -> Value {
    let tensors: Map<String, Value> = step
        .tensors()
        .into_iter()
        .map(|(suffix, t)| {
            (
                suffix.to_owned(),
                json!({"dtype": t.dtype().as_str(), "shape": t.shape()}),
            )
        })
        .collect();
    json!({"step": m, "n": step.source_rows(), "tensors": tensors})
}

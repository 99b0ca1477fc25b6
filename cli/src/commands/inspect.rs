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
    print_steps(&artifact);
    print_provenance(&Value::Object(m.provenance.clone()));
    Ok(ExitCode::SUCCESS)
}

/// One row per step (samples, gate norm and Platt parameters, the exporter's gate accuracy when
/// its provenance records one), then the tensor layout, once when every step shares it.
fn print_steps(artifact: &Artifact) {
    let accuracy = artifact
        .manifest()
        .provenance
        .get("gate_accuracy")
        .and_then(Value::as_array);
    println!(
        "  steps           step  source n  target k  gate |w|   Platt (A, B)       gate accuracy"
    );
    for (m, step) in artifact.steps().iter().enumerate() {
        let count = |o: Option<usize>| o.map_or_else(|| "-".to_owned(), |n| n.to_string());
        let targets = match &step.map {
            StepMap::Dimas {
                target: Some(t), ..
            } => Some(t.samples.rows()),
            _ => None,
        };
        let norm = step
            .gate
            .weight
            .iter()
            .map(|&w| f64::from(w) * f64::from(w))
            .sum::<f64>()
            .sqrt();
        let platt = step
            .gate
            .platt
            .map_or_else(|| "-".to_owned(), |p| format!("({:.4}, {:.4})", p.a, p.b));
        let acc = accuracy
            .and_then(|a| a.get(m))
            .and_then(Value::as_f64)
            .map_or_else(|| "-".to_owned(), |a| format!("{a:.3}"));
        println!(
            "                  {m:>4}  {:>8}  {:>8}  {norm:>8.4}   {platt:<18} {acc}",
            count(step.source_rows()),
            count(targets)
        );
    }
    let layouts: Vec<String> = artifact
        .steps()
        .iter()
        .map(|step| {
            step.tensors()
                .iter()
                .map(|(suffix, t)| format!("{suffix} {} {:?}", t.dtype(), t.shape()))
                .collect::<Vec<_>>()
                .join(", ")
        })
        .collect();
    if layouts.windows(2).all(|w| w[0] == w[1]) {
        if let Some(first) = layouts.first() {
            println!("  tensors         per step: {first}");
        }
    } else {
        for (m, l) in layouts.iter().enumerate() {
            println!("  tensors {m:>4}    {l}");
        }
    }
}

/// A short reading of the provenance (free-form, spec §3.4): who wrote the file from what data
/// with which solver; `--json` prints the full record.
fn print_provenance(p: &Value) {
    let text = |v: Option<&Value>| match v {
        Some(Value::String(s)) => Some(s.clone()),
        Some(Value::Null) | None => None,
        Some(other) => Some(other.to_string()),
    };
    let line = |k: &str, v: String| println!("  {k:<16}{v}");
    let Some(obj) = p.as_object().filter(|o| !o.is_empty()) else {
        line("provenance", "none".to_owned());
        return;
    };
    let mut written =
        vec![text(obj.get("exporter")).unwrap_or_else(|| "unknown writer".to_owned())];
    written.extend(text(obj.get("exporter_version")));
    if let Some(c) = text(obj.get("created_at")) {
        written.push(format!("created {c}"));
    }
    if let Some(seed) = text(obj.get("seed")) {
        written.push(format!("seed {seed}"));
    }
    line("written by", written.join(", "));
    match obj.get("data") {
        Some(Value::Object(d)) => {
            let mut parts: Vec<String> = text(d.get("description")).into_iter().collect();
            if let Some(Value::Object(split)) = d.get("split") {
                let field = |k: &str| text(split.get(k)).unwrap_or_else(|| "?".to_owned());
                parts.push(format!(
                    "split {} (train {} episodes / {} rows, held out {} / {})",
                    field("setting"),
                    field("train_episodes"),
                    field("train_rows"),
                    field("test_episodes"),
                    field("test_rows")
                ));
            }
            line("data", parts.join("; "));
        }
        other => {
            if let Some(d) = text(other) {
                line("data", d);
            }
        }
    }
    if let Some(Value::Object(solver)) = obj.get("solver") {
        let mut parts = vec![text(solver.get("name")).unwrap_or_else(|| "?".to_owned())];
        if let Some(Value::Object(params)) = solver.get("params") {
            let ps: Vec<String> = params.iter().map(|(k, v)| format!("{k}={v}")).collect();
            parts.push(format!("({})", ps.join(", ")));
        }
        if let Some(c) = solver.get("converged").and_then(Value::as_bool) {
            parts.push(if c {
                "converged".to_owned()
            } else {
                "NOT converged".to_owned()
            });
        }
        if let Some(e) = solver.get("marginal_error").and_then(Value::as_f64) {
            parts.push(format!("marginal error {e:.2e}"));
        }
        line("solver", parts.join(" "));
    }
    if let Some(Value::Object(gate)) = obj.get("gate") {
        let parts: Vec<String> = ["model", "calibration"]
            .iter()
            .filter_map(|k| text(gate.get(*k)))
            .collect();
        if !parts.is_empty() {
            line("gate fit", parts.join(" + "));
        }
    }
    if let Some(kind) = text(obj.get("gate_accuracy_kind")) {
        line("gate accuracy", kind);
    }
    line("", "(full provenance: --json)".to_owned());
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

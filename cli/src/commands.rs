//! The subcommands.

use std::borrow::Cow;
use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use serde_json::{Map, Value, json};
use steermap::manifest::Method;
use steermap::{Artifact, Error, Limits, Tensor, conformance};

use crate::{load_artifact, prepare, read_file};

/// `inspect FILE [--json]`.
pub fn inspect(file: &Path, as_json: bool) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    if as_json {
        let out = json!({
            "manifest": artifact.manifest().to_value(),
            "steps": (0..artifact.num_steps()).map(|m| step_json(&artifact, m)).collect::<Vec<_>>(),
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
    print!("{out}");
    println!("  steps:");
    for s in 0..artifact.num_steps() {
        let mut parts = Vec::new();
        let mut n = None;
        for role in steermap::validate::roles(m) {
            let name = steermap::validate::tensor_name(s, role);
            if let Some(tensor) = artifact.tensor(&name) {
                if role == steermap::validate::Role::Source {
                    n = tensor.shape().first().copied();
                }
                parts.push(format!(
                    "{} {} {:?}",
                    role.suffix(),
                    tensor.dtype(),
                    tensor.shape()
                ));
            }
        }
        let n = n.map_or_else(String::new, |n| format!(" n = {n}:"));
        println!("    {s:>4}{n} {}", parts.join(", "));
    }
    println!(
        "  provenance      {}",
        serde_json::to_string(&m.provenance).unwrap_or_default()
    );
    Ok(ExitCode::SUCCESS)
}

fn step_json(artifact: &Artifact, m: usize) -> Value {
    let prefix = format!("steps.{m}.");
    let mut tensors = Map::new();
    for (name, t) in artifact.tensors() {
        if let Some(short) = name.strip_prefix(&prefix) {
            tensors.insert(
                short.to_owned(),
                json!({"dtype": t.dtype().as_str(), "shape": t.shape()}),
            );
        }
    }
    let n = artifact
        .tensor(&format!("{prefix}source"))
        .and_then(|t| t.shape().first().copied());
    json!({"step": m, "n": n, "tensors": tensors})
}

/// `validate FILE [--deep]`.
pub fn validate(file: &Path, deep: bool) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    if deep {
        artifact
            .validate_deep()
            .map_err(|e| Error::new(e.code(), format!("{}: {}", file.display(), e.message())))?;
    }
    println!("valid");
    Ok(ExitCode::SUCCESS)
}

/// A tensor to write with the safetensors crate.
struct OutTensor {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &OutTensor {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn read_block(
    st: &safetensors::SafeTensors<'_>,
    name: &str,
    d: usize,
    input: &Path,
) -> Result<(Vec<f32>, Block), Error> {
    let view = st
        .tensor(name)
        .map_err(|_| Error::missing_tensor(format!("{}: no tensor {name:?}", input.display())))?;
    let shape = view.shape();
    let (calls, n_tokens) = match shape {
        [b, n, dd] if *dd == d => (*b, *n),
        [n, dd] if *dd == d => (1, *n),
        [dd] if *dd == d => (1, 1),
        _ => {
            return Err(Error::hidden_size_mismatch(format!(
                "{}: tensor {name:?} has shape {shape:?}, expected [calls, n_tokens, {d}], [n_tokens, {d}] or [{d}]",
                input.display()
            )));
        }
    };
    let block = Block {
        shape: shape.to_vec(),
        calls,
        n_tokens,
    };
    let data = view.data();
    let values: Vec<f32> = match view.dtype() {
        safetensors::Dtype::F32 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        safetensors::Dtype::F16 => data
            .chunks_exact(2)
            .map(|c| half::f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
            .collect(),
        safetensors::Dtype::BF16 => data
            .chunks_exact(2)
            .map(|c| half::bf16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
            .collect(),
        other => {
            return Err(Error::dtype_mismatch(format!(
                "{}: tensor {name:?} is {other:?}; activations must be F32, F16 or BF16",
                input.display()
            )));
        }
    };
    Ok((values, block))
}

/// How an input tensor splits into independent apply calls.
struct Block {
    /// The input's shape, kept for the output.
    shape: Vec<usize>,
    /// `[calls, n_tokens, d]` inputs hold one call per leading index (like a policy batch).
    calls: usize,
    n_tokens: usize,
}

/// `apply FILE --input IN --output OUT [--step M] [--alpha A] [--tensor NAME]`.
pub fn apply(
    file: &Path,
    input: &Path,
    output: &Path,
    step: Option<usize>,
    alpha: Option<f32>,
    tensor: &str,
) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let (mut steerer, _) = prepare(&artifact)?;
    let alpha = alpha.unwrap_or_else(|| steerer.default_alpha());
    let d = steerer.hidden_size();
    let in_bytes = read_file(input, &Limits::default())?;
    let st = safetensors::SafeTensors::deserialize(&in_bytes)
        .map_err(|e| Error::invalid_header(format!("{}: {e}", input.display())))?;
    let jobs: Vec<(usize, String, String)> = match step {
        Some(m) => vec![(m, tensor.to_owned(), "steered".to_owned())],
        None => {
            if st.tensor(&format!("steps.0.{tensor}")).is_err() && st.tensor(tensor).is_ok() {
                return Err(Error::missing_tensor(format!(
                    "{}: no tensor \"steps.0.{tensor}\" for an all-steps apply; pass --step M to steer {tensor:?} at one step",
                    input.display()
                )));
            }
            (0..steerer.num_steps())
                .map(|m| {
                    (
                        m,
                        format!("steps.{m}.{tensor}"),
                        format!("steps.{m}.steered"),
                    )
                })
                .collect()
        }
    };
    let mut out: Vec<(String, OutTensor)> = Vec::new();
    for (m, name, mask_name) in jobs {
        let (mut values, block) = read_block(&st, &name, d, input)?;
        let call_len = block.n_tokens.saturating_mul(d);
        let mut mask = vec![0u8; block.calls.saturating_mul(block.n_tokens)];
        let mut steered_calls = 0usize;
        for c in 0..block.calls {
            let start = c * call_len;
            let call = values.get_mut(start..start + call_len).ok_or_else(|| {
                Error::hidden_size_mismatch(format!("{}: tensor {name:?} is too short", input.display()))
            })?;
            let steered = steerer.apply(m, call, block.n_tokens, alpha).map_err(|e| {
                Error::new(
                    e.code(),
                    format!("step {m}, tensor {name:?}, call {c}: {}", e.message()),
                )
            })?;
            if block.calls == 1 {
                eprintln!("step {m}: steered tokens {steered:?}");
            }
            steered_calls += usize::from(!steered.is_empty());
            for &p in steered {
                if let Some(v) = mask.get_mut(c * block.n_tokens + p) {
                    *v = 1;
                }
            }
        }
        if block.calls > 1 {
            eprintln!("step {m}: {steered_calls} of {} calls steered", block.calls);
        }
        // One mask entry per token: the input's shape without its last (d) axis.
        let mask_shape = match block.shape.split_last() {
            Some((_, rest)) if !rest.is_empty() => rest.to_vec(),
            _ => vec![1],
        };
        out.push((
            name,
            OutTensor {
                dtype: safetensors::Dtype::F32,
                shape: block.shape,
                bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            },
        ));
        out.push((
            mask_name,
            OutTensor {
                dtype: safetensors::Dtype::U8,
                shape: mask_shape,
                bytes: mask,
            },
        ));
    }
    let bytes = safetensors::serialize(out.iter().map(|(n, t)| (n.as_str(), t)), None)
        .map_err(|e| Error::io(format!("cannot serialise output: {e}")))?;
    write_atomically(output, &bytes)?;
    Ok(ExitCode::SUCCESS)
}

/// Writes `bytes` to a temporary file next to `path`, syncs it and renames it over `path`.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| Error::io(format!("{}: not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let io = |e: std::io::Error| Error::io(format!("{}: {e}", path.display()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// `conformance DIR`.
pub fn conformance(dir: &Path) -> Result<ExitCode, Error> {
    let manifest_path = dir.join("manifest.json");
    let bytes = std::fs::read(&manifest_path)
        .map_err(|e| Error::io(format!("{}: {e}", manifest_path.display())))?;
    let report = conformance::run(&bytes, |rel| {
        std::fs::read(dir.join(rel)).map_err(|e| e.to_string())
    })?;
    for f in report.failures() {
        println!("FAIL {}: {}", f.id, f.message);
    }
    println!("{}", report.summary());
    Ok(if report.failed() == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

struct Rng(u64);
impl Rng {
    fn u(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f32 {
        let (a, b) = (self.u().max(1e-300), self.u());
        ((-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()) as f32
    }
}

/// Source rows of a step (DiMaS), for realistic benchmark blocks.
fn source_rows(artifact: &Artifact, m: usize) -> Option<&Tensor> {
    artifact.step(m).and_then(|s| s.source)
}

/// `bench FILE [--step M] [--tokens N] [--iters K]`.
pub fn bench(
    file: &Path,
    step: Option<usize>,
    tokens: usize,
    iters: usize,
    alpha: Option<f32>,
) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let (mut steerer, prep_s) = prepare(&artifact)?;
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
    let mut rng = Rng(42);
    const BLOCKS: usize = 16;
    let mut blocks: Vec<Vec<Vec<f32>>> = Vec::new();
    for &m in &steps {
        let mut per = Vec::new();
        for b in 0..BLOCKS {
            let mut block: Vec<f32> = (0..n_tokens * d).map(|_| rng.normal()).collect();
            if artifact.manifest().method == Method::Dimas {
                if let Some(src) = source_rows(&artifact, m).and_then(Tensor::as_f32) {
                    let rows = src.len() / d.max(1);
                    for (ti, &p) in steerer.tokens().iter().enumerate() {
                        let i = (b * 7919 + ti * 104_729) % rows.max(1);
                        if let (Some(dst), Some(row)) = (
                            block.get_mut(p * d..(p + 1) * d),
                            src.get(i * d..(i + 1) * d),
                        ) {
                            let scale = (row.iter().map(|v| v * v).sum::<f32>() / d as f32).sqrt();
                            for (o, &v) in dst.iter_mut().zip(row) {
                                *o = v + 0.01 * scale * rng.normal();
                            }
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

//! `steermap apply`: steers activations stored in a safetensors file.

use std::path::Path;
use std::process::ExitCode;

use steermap::{Dtype, Error, Limits, Steerer, Tensor, write_safetensors};

use crate::io::{in_file, load_artifact, read_file, write_atomically};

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
    let not_float = || {
        Error::dtype_mismatch(format!(
            "{}: tensor {name:?} is {:?}; activations must be F32, F16 or BF16",
            input.display(),
            view.dtype()
        ))
    };
    let dtype = Dtype::from_name(&view.dtype().to_string())
        .filter(|d| matches!(d, Dtype::F32 | Dtype::F16 | Dtype::BF16))
        .ok_or_else(not_float)?;
    let tensor =
        Tensor::from_le_bytes(dtype, shape.to_vec(), view.data()).map_err(|e| in_file(input, e))?;
    let values = tensor.as_f32().ok_or_else(not_float)?.to_vec();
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
pub fn run(
    file: &Path,
    input: &Path,
    output: &Path,
    step: Option<usize>,
    alpha: Option<f64>,
    tensor: &str,
) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let mut steerer = Steerer::new(&artifact);
    // §6.1, in order and before the input is looked at: α (binary64, never rounded to f32
    // first), then the step; the block checks follow per call.
    let alpha = alpha.unwrap_or(artifact.manifest().alpha);
    if !(alpha.is_finite() && (0.0..=1.0).contains(&alpha)) {
        return Err(Error::invalid_alpha(format!(
            "alpha {alpha:?} is not in [0, 1]"
        )));
    }
    // In [0, 1], the rounding to f32 stays in [0, 1] and keeps 0 and 1 exact (§6.1).
    let alpha = alpha as f32;
    if let Some(m) = step {
        if m >= steerer.num_steps() {
            return Err(Error::step_out_of_range(format!(
                "step {m} >= num_steps {}",
                steerer.num_steps()
            )));
        }
    }
    let d = steerer.hidden_size();
    let limits = Limits::default();
    let in_bytes = read_file(input, &limits)?;
    // The input's header is bounded by the spec's max_header_bytes (§7), not by the
    // safetensors crate's own (larger) limit.
    if let Some(prefix) = in_bytes.first_chunk::<8>() {
        let n = u64::from_le_bytes(*prefix);
        if n > limits.max_header_bytes {
            return Err(Error::limit_exceeded(format!(
                "{}: header length {n} exceeds max_header_bytes {}",
                input.display(),
                limits.max_header_bytes
            )));
        }
    }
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
    let mut out: Vec<(String, Tensor)> = Vec::new();
    for (m, name, mask_name) in jobs {
        let (mut values, block) = read_block(&st, &name, d, input)?;
        let call_len = block.n_tokens.saturating_mul(d);
        let mut mask = vec![0u8; block.calls.saturating_mul(block.n_tokens)];
        let mut steered_calls = 0usize;
        for c in 0..block.calls {
            let start = c * call_len;
            let call = values.get_mut(start..start + call_len).ok_or_else(|| {
                Error::hidden_size_mismatch(format!(
                    "{}: tensor {name:?} is too short",
                    input.display()
                ))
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
        out.push((name, Tensor::f32(block.shape, values)?));
        out.push((mask_name, Tensor::u8(mask_shape, mask)?));
    }
    let bytes = write_safetensors(None, out)
        .map_err(|e| Error::io(format!("cannot serialise output: {}", e.message())))?;
    write_atomically(output, &bytes)?;
    Ok(ExitCode::SUCCESS)
}

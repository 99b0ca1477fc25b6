//! `steermap`: inspect, validate, apply and benchmark steermap steering artifacts, and run the
//! conformance vectors.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use steermap::{Artifact, Error, Limits, Steerer};

mod commands;

const EXIT_HELP: &str = "\
Exit status:
  0  success (`validate`: the artifact is valid; `conformance`: every case passed)
  1  failure: the artifact or input is invalid, or an operation failed; the error is printed to
     stderr as `error[<code>]: <message>`; `conformance`: at least one case failed
  2  usage error (bad command line)

Error codes (spec §8):
  io                    the file could not be read or written
  truncated             file shorter than its own header says
  limit_exceeded        a size beyond the configured limits (spec §7)
  invalid_header        the safetensors header is malformed
  invalid_offsets       tensor offsets or sizes are inconsistent
  missing_manifest      no `steermap` metadata key
  invalid_manifest      manifest JSON, type or enumeration error
  unsupported_format    `format` is not `steermap`
  unsupported_version   unknown major version
  unsupported_feature   unknown entry in `requires`
  invalid_value         a value outside its allowed range
  missing_tensor        a required tensor is absent
  dtype_mismatch        a tensor has a dtype the spec does not allow there
  shape_mismatch        a tensor's shape disagrees with d, n, k, r
  non_finite            NaN or Inf in a tensor
  image_mismatch        images disagree with the stored plan (validate --deep)
  invalid_alpha         alpha outside [0, 1] or not finite
  step_out_of_range     step m >= M
  hidden_size_mismatch  block length != n_tokens x d
  token_out_of_range    a selected token >= n_tokens
  non_finite_input      NaN or Inf in the activations";

#[derive(Debug, Parser)]
#[command(name = "steermap", version, about = "Inspect, validate and apply steermap steering artifacts (format 1.0)", after_help = EXIT_HELP)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print a human summary of an artifact (validates it first).
    #[command(after_help = EXIT_HELP)]
    Inspect {
        /// The artifact (`*.steer.safetensors`).
        file: PathBuf,
        /// Print the manifest and the per-step tensor shapes as JSON instead.
        #[arg(long)]
        json: bool,
    },
    /// Validate an artifact (spec §2–§4.3; with --deep also §4.4). Prints `valid`.
    #[command(after_help = EXIT_HELP)]
    Validate {
        /// The artifact.
        file: PathBuf,
        /// Also check that the images equal the plan's barycentric projection (§4.4).
        #[arg(long)]
        deep: bool,
    },
    /// Steer activations stored in a safetensors file.
    ///
    /// With --step M the input tensor NAME (default `hidden`) of shape [n_tokens, d] (or [d])
    /// is steered at step M; a [calls, n_tokens, d] tensor is a batch of independent calls (one
    /// per leading index, like a policy batch). The output holds NAME (steered, F32, the input's
    /// shape) and `steered` (U8, the input's shape without d: 1 where the token was steered). Without --step every step m in 0..M is applied to its own
    /// input tensor `steps.{m}.NAME`; the output holds `steps.{m}.NAME` and `steps.{m}.steered`.
    /// Input tensors may be F32, F16 or BF16. The output is written atomically.
    #[command(after_help = EXIT_HELP)]
    Apply {
        /// The artifact.
        file: PathBuf,
        /// Input activations (safetensors).
        #[arg(long)]
        input: PathBuf,
        /// Output file (safetensors), replaced atomically.
        #[arg(long)]
        output: PathBuf,
        /// Flow-matching step; without it, all steps (tensors `steps.{m}.NAME`).
        #[arg(long)]
        step: Option<usize>,
        /// Interpolation α in [0, 1]; default: the manifest's `alpha`.
        #[arg(long, allow_negative_numbers = true)]
        alpha: Option<f32>,
        /// Input tensor name.
        #[arg(long, default_value = "hidden")]
        tensor: String,
    },
    /// Run a conformance-vector directory (spec §10): one line per failing case, then
    /// `N passed, N failed`.
    #[command(after_help = EXIT_HELP)]
    Conformance {
        /// Directory holding `manifest.json` (e.g. spec/vectors).
        dir: PathBuf,
    },
    /// Time `apply` on an artifact: mean/median µs per step.
    #[command(after_help = EXIT_HELP)]
    Bench {
        /// The artifact.
        file: PathBuf,
        /// Only this step (default: cycle through all steps).
        #[arg(long)]
        step: Option<usize>,
        /// Tokens per block (at least max(T) + 1).
        #[arg(long, default_value_t = 1)]
        tokens: usize,
        /// Timed calls.
        #[arg(long, default_value_t = 1000)]
        iters: usize,
        /// α (default: the manifest's `alpha`).
        #[arg(long)]
        alpha: Option<f32>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { file, json } => commands::inspect(&file, json),
        Command::Validate { file, deep } => commands::validate(&file, deep),
        Command::Apply {
            file,
            input,
            output,
            step,
            alpha,
            tensor,
        } => commands::apply(&file, &input, &output, step, alpha, &tensor),
        Command::Conformance { dir } => commands::conformance(&dir),
        Command::Bench {
            file,
            step,
            tokens,
            iters,
            alpha,
        } => commands::bench(&file, step, tokens, iters, alpha),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error[{}]: {}", e.code(), e.message());
            ExitCode::FAILURE
        }
    }
}

/// Reads a file, enforcing `max_file_bytes` before reading (§7).
pub(crate) fn read_file(path: &Path, limits: &Limits) -> Result<Vec<u8>, Error> {
    let meta =
        std::fs::metadata(path).map_err(|e| Error::io(format!("{}: {e}", path.display())))?;
    if meta.len() > limits.max_file_bytes {
        return Err(Error::limit_exceeded(format!(
            "{}: file is {} bytes, max_file_bytes is {}",
            path.display(),
            meta.len(),
            limits.max_file_bytes
        )));
    }
    std::fs::read(path).map_err(|e| Error::io(format!("{}: {e}", path.display())))
}

/// Reads and validates an artifact with the default limits.
pub(crate) fn load_artifact(path: &Path) -> Result<Artifact, Error> {
    let limits = Limits::default();
    let bytes = read_file(path, &limits)?;
    Artifact::from_bytes_with_limits(&bytes, &limits)
        .map_err(|e| Error::new(e.code(), format!("{}: {}", path.display(), e.message())))
}

/// Prepares a runtime and reports how long it took.
pub(crate) fn prepare(artifact: &Artifact) -> Result<(Steerer, f64), Error> {
    let t = Instant::now();
    let s = Steerer::new(artifact)?;
    Ok((s, t.elapsed().as_secs_f64()))
}

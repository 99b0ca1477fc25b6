//! The command line (clap).

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use steermap::ErrorCode;

/// The exit-status help shown after every command's `--help`; the code table is §8's, from
/// [`ErrorCode::ALL`].
fn exit_help() -> String {
    let mut out = String::from(
        "Exit status:
  0  success (`validate`: the artifact is valid; `conformance`: every case passed)
  1  failure: the artifact or input is invalid, or an operation failed; the error is printed to
     stderr as `error[<code>]: <message>`; `conformance`: at least one case failed
  2  usage error (bad command line)

Error codes (spec §8):",
    );
    for code in ErrorCode::ALL {
        out.push_str(&format!("\n  {:<22}{}", code.as_str(), code.description()));
    }
    out
}

#[derive(Debug, Parser)]
#[command(name = "steermap", version, about = "Inspect, validate and apply steermap steering artifacts (format 1.1)", after_help = exit_help())]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print a human summary of an artifact (validates it first).
    #[command(after_help = exit_help())]
    Inspect {
        /// The artifact (`*.steer.safetensors`).
        file: PathBuf,
        /// Print the manifest and the per-step tensor shapes as JSON instead.
        #[arg(long)]
        json: bool,
    },
    /// Validate an artifact (spec §2–§4.3; with --deep also §4.4). Prints `valid`.
    #[command(after_help = exit_help())]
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
    #[command(after_help = exit_help())]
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
        /// Interpolation α in [0, 1], parsed as binary64 (§6.1); default: the manifest's `alpha`.
        // allow_hyphen_values: clap's negative-number test rejects exponents (`-1e-50`).
        #[arg(long, allow_hyphen_values = true)]
        alpha: Option<f64>,
        /// Input tensor name.
        #[arg(long, default_value = "hidden")]
        tensor: String,
    },
    /// Run a conformance-vector directory (spec §10): one line per failing case, then
    /// `N passed, N failed`.
    #[command(after_help = exit_help())]
    Conformance {
        /// Directory holding `manifest.json` (e.g. spec/vectors).
        dir: PathBuf,
    },
    /// Re-encode an artifact (spec §9.2): validate it, then write the canonical artifact it holds
    /// (known manifest fields, provenance and the §4.1 tensors; unknown fields and tensors are
    /// dropped). The output is written atomically.
    #[command(after_help = exit_help())]
    Reencode {
        /// The artifact.
        file: PathBuf,
        /// Output file, replaced atomically.
        output: PathBuf,
    },
    /// Time `apply` on an artifact: mean/median µs per step.
    #[command(after_help = exit_help())]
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
        /// Also time `Prepared::apply_batch` with this many calls (blocks) per batch, `iters`
        /// batches (1..=4096).
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
        calls: Option<u32>,
    },
    /// Serve the browser viewer on 127.0.0.1 with these artifacts preloaded (build it first:
    /// `bash scripts/build-viewer.sh`). Prints the URL; runs until interrupted.
    #[command(after_help = exit_help())]
    View {
        /// Artifacts to preload (more can be opened or dropped in the page).
        files: Vec<PathBuf>,
        /// Port on 127.0.0.1 (0: any free port).
        #[arg(long, default_value_t = 0)]
        port: u16,
        /// The built viewer directory (default: $STEERMAP_VIEWER_DIR, else target/viewer).
        #[arg(long)]
        viewer: Option<PathBuf>,
    },
}

//! `steermap reencode`: the canonical re-encode of spec §9.2.

use std::path::Path;
use std::process::ExitCode;

use steermap::Error;

use crate::io::{in_file, load_artifact, write_atomically};

/// `reencode FILE OUTPUT`.
pub fn run(file: &Path, output: &Path) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    let bytes = artifact.to_bytes().map_err(|e| in_file(file, e))?;
    write_atomically(output, &bytes)?;
    Ok(ExitCode::SUCCESS)
}

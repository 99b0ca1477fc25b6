//! `steermap validate`: §2–§4.3, and §4.4 with `--deep`.

use std::path::Path;
use std::process::ExitCode;

use steermap::Error;

use crate::io::{in_file, load_artifact};

/// `validate FILE [--deep]`.
pub fn run(file: &Path, deep: bool) -> Result<ExitCode, Error> {
    let artifact = load_artifact(file)?;
    if deep {
        artifact.validate_deep().map_err(|e| in_file(file, e))?;
    }
    println!("valid");
    Ok(ExitCode::SUCCESS)
}

//! `steermap conformance`: runs a conformance-vector directory (spec §10).

use std::path::Path;
use std::process::ExitCode;

use steermap::{Error, conformance};

/// `conformance DIR`.
pub fn run(dir: &Path) -> Result<ExitCode, Error> {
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

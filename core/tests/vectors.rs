//! Runs every case of `spec/vectors/manifest.json` (spec §10).
//!
//! The vectors are produced by the Python reference implementation
//! (`python -m steermap_export.reference.vectors spec/vectors`). When the directory is absent this
//! test FAILS (it must not pass vacuously); set `STEERMAP_SKIP_VECTORS=1` to skip it explicitly.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::path::PathBuf;

#[test]
fn spec_vectors() {
    let dir = std::env::var_os("STEERMAP_VECTORS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../spec/vectors"));
    let manifest = dir.join("manifest.json");
    let Ok(bytes) = std::fs::read(&manifest) else {
        if std::env::var_os("STEERMAP_SKIP_VECTORS").is_some() {
            eprintln!(
                "skipping: {} not found and STEERMAP_SKIP_VECTORS is set",
                manifest.display()
            );
            return;
        }
        panic!(
            "conformance vectors not found at {} — generate them with \
             `python -m steermap_export.reference.vectors spec/vectors` \
             (or set STEERMAP_SKIP_VECTORS=1 to skip explicitly)",
            manifest.display()
        );
    };
    let report = steermap::conformance::run(&bytes, |rel| {
        std::fs::read(dir.join(rel)).map_err(|e| e.to_string())
    })
    .unwrap();
    for f in report.failures() {
        eprintln!("FAIL {}: {}", f.id, f.message);
    }
    eprintln!("{}", report.summary());
    assert!(!report.cases.is_empty(), "manifest.json has no cases");
    assert_eq!(report.failed(), 0, "{}", report.summary());
}

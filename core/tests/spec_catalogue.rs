//! The error catalogue of `core/src/error.rs` is the §8 table of `spec/SPEC.md`: same codes in
//! the same order, same "raised by" clauses, same meanings.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::ErrorCode;

/// (code, raised by, meaning) of every row of the §8 table.
fn spec_rows() -> Vec<(String, String, String)> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../spec/SPEC.md");
    let spec = std::fs::read_to_string(path).expect("spec/SPEC.md");
    let section = spec
        .split("\n## ")
        .find(|s| s.starts_with("§8 "))
        .expect("a §8 section");
    section
        .lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            assert_eq!(cells.len(), 3, "row {l:?}");
            (
                cells[0].trim_matches('`').to_owned(),
                cells[1].to_owned(),
                cells[2].to_owned(),
            )
        })
        .collect()
}

#[test]
fn catalogue_equals_spec_table() {
    let rows = spec_rows();
    let ours: Vec<(String, String, String)> = ErrorCode::ALL
        .iter()
        .map(|c| {
            (
                c.as_str().to_owned(),
                c.clause().to_owned(),
                c.description().to_owned(),
            )
        })
        .collect();
    assert_eq!(ours, rows);
}

#[test]
fn codes_parse_back() {
    for &c in ErrorCode::ALL {
        assert_eq!(c.as_str().parse::<ErrorCode>(), Ok(c));
        assert_eq!(c.to_string(), c.as_str());
    }
}

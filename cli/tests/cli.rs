//! Integration tests of the `steermap` binary.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

use steermap::ArtifactBuilder;
use steermap::manifest::Method;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_steermap"))
}

fn tmpdir() -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "steermap-cli-test-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The A.1 artifact with M = 2.
fn write_a1(dir: &Path) -> PathBuf {
    let mut b = ArtifactBuilder::new(Method::Dimas, 2, 2, &[0]);
    for m in 0..2 {
        b.gate(m, vec![1.0, 0.0], 0.0)
            .dimas(m, vec![1.0, 0.0, 3.0, 0.0], vec![0.0, 1.0, 0.0, 3.0]);
    }
    let path = dir.join("a1.steer.safetensors");
    std::fs::write(&path, b.build().unwrap().to_bytes().unwrap()).unwrap();
    path
}

fn write_input(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)]) {
    struct V(Vec<usize>, Vec<u8>);
    impl safetensors::View for &V {
        fn dtype(&self) -> safetensors::Dtype {
            safetensors::Dtype::F32
        }
        fn shape(&self) -> &[usize] {
            &self.0
        }
        fn data(&self) -> std::borrow::Cow<'_, [u8]> {
            std::borrow::Cow::Borrowed(&self.1)
        }
        fn data_len(&self) -> usize {
            self.1.len()
        }
    }
    let views: Vec<(&str, V)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                *n,
                V(s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views.iter().map(|(n, v)| (*n, v)), None).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn read_f32(st: &safetensors::SafeTensors<'_>, name: &str) -> Vec<f32> {
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn validate_valid_and_invalid() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let o = run(&["validate", a1.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).trim(), "valid");
    let o = run(&["validate", "--deep", a1.to_str().unwrap()]);
    assert!(o.status.success());

    let bad = dir.join("bad.steer.safetensors");
    let mut bytes = std::fs::read(&a1).unwrap();
    bytes.truncate(20);
    std::fs::write(&bad, &bytes).unwrap();
    let o = run(&["validate", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).starts_with("error[truncated]: "),
        "{}",
        stderr(&o)
    );

    let o = run(&["validate", dir.join("nope").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).starts_with("error[io]: "));

    // usage error
    let o = run(&["validate"]);
    assert_eq!(o.status.code(), Some(2));
    let o = run(&["--help"]);
    assert!(stdout(&o).contains("non_finite_input") && stdout(&o).contains("Exit status"));
}

#[test]
fn inspect_human_and_json() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let o = run(&["inspect", a1.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    for needle in [
        "steermap 1.1",
        "dimas",
        "test/policy",
        "layer 14",
        "hidden size d   2",
        "steps M         2",
        "[0]",
        "speed",
        "per-token",
        "plan none",
        "source F32 [2, 2]",
        "provenance",
        "prepared index",
    ] {
        assert!(s.contains(needle), "missing {needle:?} in\n{s}");
    }
    let o = run(&["inspect", "--json", a1.to_str().unwrap()]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["manifest"]["method"], "dimas");
    assert_eq!(v["manifest"]["target"]["hidden_size"], 2);
    assert_eq!(
        v["steps"][1]["tensors"]["source"]["shape"],
        serde_json::json!([2, 2])
    );
    assert_eq!(v["steps"][0]["tensors"]["gate.weight"]["dtype"], "F32");
    assert_eq!(v["steps"].as_array().unwrap().len(), 2);
    // The prepared index's own memory is reported and bounded (≤ 1.5× the sample bytes).
    let extra = v["prepared"]["extra_bytes"].as_u64().unwrap();
    let samples = v["prepared"]["sample_bytes_f32"].as_u64().unwrap();
    assert!(
        extra > 0 && samples > 0 && 2 * extra <= 3 * samples,
        "{extra} {samples}"
    );
}

#[test]
fn apply_single_step_and_all_steps() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let input = dir.join("in.safetensors");
    let output = dir.join("out.safetensors");
    // token 0 fires (A.1), token 1 is not selected
    write_input(&input, &[("hidden", vec![2, 2], vec![2.9, 0.2, 7.0, 7.0])]);
    let o = run(&[
        "apply",
        a1.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
        "--step",
        "1",
        "--alpha",
        "0.5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&output).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let h = read_f32(&st, "hidden");
    assert!((h[0] - 1.45).abs() < 1e-6 && (h[1] - 1.6).abs() < 1e-6);
    assert_eq!(&h[2..], &[7.0, 7.0]);
    assert_eq!(st.tensor("steered").unwrap().data(), &[1u8, 0]);

    // all steps, custom tensor name, default alpha (0.5)
    write_input(
        &input,
        &[
            ("steps.0.act", vec![1, 2], vec![2.9, 0.2]),
            ("steps.1.act", vec![2], vec![-1.0, 0.0]),
        ],
    );
    let o = run(&[
        "apply",
        a1.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
        "--tensor",
        "act",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&output).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let h0 = read_f32(&st, "steps.0.act");
    assert!((h0[0] - 1.45).abs() < 1e-6);
    assert_eq!(read_f32(&st, "steps.1.act"), vec![-1.0, 0.0]);
    assert_eq!(st.tensor("steps.0.steered").unwrap().data(), &[1u8]);
    assert_eq!(st.tensor("steps.1.steered").unwrap().data(), &[0u8]);
    // no temp files left behind
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn apply_errors() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let input = dir.join("in.safetensors");
    let output = dir.join("out.safetensors");
    write_input(&input, &[("hidden", vec![1, 2], vec![f32::NAN, 0.2])]);
    let args = |extra: &[&str]| {
        let mut v: Vec<String> = vec![
            "apply".into(),
            a1.to_str().unwrap().into(),
            "--input".into(),
            input.to_str().unwrap().into(),
            "--output".into(),
            output.to_str().unwrap().into(),
        ];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let o = bin().args(args(&["--step", "0"])).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("error[non_finite_input]"),
        "{}",
        stderr(&o)
    );
    assert!(!output.exists());
    let o = bin().args(args(&["--step", "5"])).output().unwrap();
    assert!(
        stderr(&o).contains("error[step_out_of_range]"),
        "{}",
        stderr(&o)
    );
    let o = bin()
        .args(args(&["--step", "0", "--alpha", "1.5"]))
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("error[invalid_alpha]"),
        "{}",
        stderr(&o)
    );
    let o = bin()
        .args(args(&["--step", "0", "--alpha", "-0.5"]))
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("error[invalid_alpha]"),
        "{}",
        stderr(&o)
    );
    let o = bin().args(args(&[])).output().unwrap();
    assert!(
        stderr(&o).contains("error[missing_tensor]") && stderr(&o).contains("--step"),
        "{}",
        stderr(&o)
    );
    write_input(&input, &[("hidden", vec![1, 3], vec![0.0; 3])]);
    let o = bin().args(args(&["--step", "0"])).output().unwrap();
    assert!(
        stderr(&o).contains("error[hidden_size_mismatch]"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bench_runs() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let o = run(&[
        "bench",
        a1.to_str().unwrap(),
        "--iters",
        "50",
        "--tokens",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("mean") && s.contains("median") && s.contains("us"),
        "{s}"
    );
    let o = run(&["bench", a1.to_str().unwrap(), "--step", "9"]);
    assert!(stderr(&o).contains("error[step_out_of_range]"));
}

#[test]
fn bench_calls_times_apply_batch() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let a1 = a1.to_str().unwrap();
    let o = run(&[
        "bench", a1, "--iters", "20", "--tokens", "3", "--calls", "4",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    let lines: Vec<&str> = s.lines().collect();
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("apply per step over 20 calls: mean")),
        "{s}"
    );
    let batch = lines
        .iter()
        .find(|l| l.starts_with("apply_batch of 4 calls per step over 20 batches: mean"))
        .unwrap_or_else(|| panic!("no apply_batch line: {s}"));
    assert!(
        batch.contains("us per call") && batch.contains("p99"),
        "{batch}"
    );
    // every batch has 4 calls of |T| selected tokens; the count is printed exactly
    let total = batch
        .rsplit('(')
        .next()
        .and_then(|t| t.split(' ').next())
        .and_then(|t| t.split('/').nth(1))
        .unwrap_or_default();
    let t_len: usize = s
        .lines()
        .next()
        .and_then(|l| l.split("|T| = ").nth(1))
        .and_then(|t| t.split(',').next())
        .and_then(|t| t.parse().ok())
        .unwrap();
    assert_eq!(total, (20 * 4 * t_len).to_string(), "{batch}");
    // without --calls: no batch line
    let o = run(&["bench", a1, "--iters", "5", "--tokens", "3"]);
    assert!(o.status.success() && !stdout(&o).contains("apply_batch"));
    // out of range: usage errors (exit 2)
    for bad in ["0", "4097", "-1", "x"] {
        let o = run(&["bench", a1, "--iters", "5", "--calls", bad]);
        assert_eq!(o.status.code(), Some(2), "--calls {bad}: {}", stderr(&o));
    }
    // a batch beyond 2^28 values is refused before it is allocated
    let o = run(&[
        "bench", a1, "--iters", "1", "--tokens", "40000", "--calls", "4096",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("error[limit_exceeded]"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn conformance_dir() {
    let vectors = Path::new(env!("CARGO_MANIFEST_DIR")).join("../spec/vectors");
    if vectors.join("manifest.json").exists() {
        let o = run(&["conformance", vectors.to_str().unwrap()]);
        let s = stdout(&o);
        let last = s.lines().last().unwrap_or_default();
        assert!(last.ends_with(" passed, 0 failed"), "{s}");
        assert!(o.status.success());
    }
    // a failing directory: one case expecting the wrong code
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    std::fs::copy(&a1, dir.join("a.steer.safetensors")).unwrap();
    let manifest = serde_json::json!({
        "format": "steermap-conformance", "spec_version": "1.0", "defaults": {"atol": 1e-5, "rtol": 1e-4},
        "cases": [
            {"id": "ok", "artifact": "a.steer.safetensors", "expect": "valid"},
            {"id": "wrong", "artifact": "a.steer.safetensors", "expect": "invalid", "error": "truncated"}
        ]
    });
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    let o = run(&["conformance", dir.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let s = stdout(&o);
    let lines: Vec<&str> = s.lines().collect();
    assert_eq!(lines.len(), 2, "{s}");
    assert!(lines[0].contains("wrong"));
    assert_eq!(lines[1], "1 passed, 1 failed");
}

/// The CLI convention: `error[<code>]: <message>` on stderr and exit 1 for a steermap error,
/// exit 2 (clap) for usage errors; the help lists every §8 code with its meaning.
#[test]
fn error_convention_and_generated_code_table() {
    let o = run(&["inspect", "/nonexistent/artifact.steer.safetensors"]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.starts_with("error[io]: ") && err.lines().count() == 1,
        "{err}"
    );
    let o = run(&["frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
    let o = run(&["apply", "x", "--alpha"]);
    assert_eq!(o.status.code(), Some(2));
    for args in [&["--help"][..], &["validate", "--help"][..]] {
        let o = run(args);
        assert!(o.status.success());
        let help = stdout(&o);
        for code in steermap::ErrorCode::ALL {
            let line = help
                .lines()
                .find(|l| l.split_whitespace().next() == Some(code.as_str()))
                .unwrap_or_else(|| panic!("{code} missing from {args:?}"));
            assert!(line.ends_with(code.description()), "{line}");
        }
    }
}

/// §6.1: α is parsed as binary64 (`1.00000001` would round to 1.0 in f32, `-1e-50` to -0.0)
/// and checked first: α, then the step, then the input (here of the wrong shape and missing).
#[test]
fn apply_alpha_binary64_and_check_order() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let input = dir.join("in.safetensors");
    let output = dir.join("out.safetensors");
    // d = 2 for the artifact; this input has d = 3 (hidden_size_mismatch if it were looked at)
    write_input(&input, &[("hidden", vec![1, 3], vec![0.0; 3])]);
    let apply = |extra: &[&str]| {
        let mut v: Vec<&str> = vec![
            "apply",
            a1.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap(),
        ];
        v.extend_from_slice(extra);
        run(&v)
    };
    for alpha in ["1.00000001", "-1e-50", "1.0000000000000002", "NaN", "inf"] {
        let o = apply(&["--step", "0", "--alpha", alpha]);
        assert_eq!(o.status.code(), Some(1), "alpha {alpha}: {}", stderr(&o));
        assert!(
            stderr(&o).starts_with("error[invalid_alpha]: "),
            "alpha {alpha}: {}",
            stderr(&o)
        );
        // α before the step
        let o = apply(&["--step", "9", "--alpha", alpha]);
        assert!(
            stderr(&o).starts_with("error[invalid_alpha]: "),
            "alpha {alpha}: {}",
            stderr(&o)
        );
    }
    // the step before the input
    let o = apply(&["--step", "9", "--alpha", "1"]);
    assert!(
        stderr(&o).starts_with("error[step_out_of_range]: "),
        "{}",
        stderr(&o)
    );
    // α = 1 and α = 0 are in range: now the input's shape is reported
    for alpha in ["1", "0", "-0"] {
        let o = apply(&["--step", "0", "--alpha", alpha]);
        assert!(
            stderr(&o).starts_with("error[hidden_size_mismatch]: "),
            "alpha {alpha}: {}",
            stderr(&o)
        );
    }
    // α and step are checked before the input is even read
    let missing = dir.join("missing.safetensors");
    let o = run(&[
        "apply",
        a1.to_str().unwrap(),
        "--input",
        missing.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
        "--step",
        "0",
        "--alpha",
        "1.00000001",
    ]);
    assert!(
        stderr(&o).starts_with("error[invalid_alpha]: "),
        "{}",
        stderr(&o)
    );
    assert!(!output.exists());
}

/// §7 / §2.1 step 2: an input whose header length N exceeds max_header_bytes (16 MiB) is
/// `limit_exceeded`, decided on N before anything else (the file itself is 16 bytes).
#[test]
fn apply_input_header_over_max_header_bytes() {
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let output = dir.join("out.safetensors");
    for (n, code) in [
        ((16u64 << 20) + 1, "limit_exceeded"),
        (u64::MAX, "limit_exceeded"),
    ] {
        let input = dir.join("big-header.safetensors");
        let mut bytes = n.to_le_bytes().to_vec();
        bytes.extend_from_slice(b"{}      ");
        std::fs::write(&input, &bytes).unwrap();
        let o = run(&[
            "apply",
            a1.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap(),
            "--step",
            "0",
        ]);
        assert_eq!(o.status.code(), Some(1));
        assert!(
            stderr(&o).starts_with(&format!("error[{code}]: ")),
            "N = {n}: {}",
            stderr(&o)
        );
        assert!(!output.exists());
    }
}

/// `validate /dev/stdin`: a pipe is read like a file (its length is unknown), so a valid
/// artifact fed on stdin validates and garbage is reported with its code. The limit on pipes
/// (a read stops after max_file_bytes + 1 bytes) is tested with a small limit in `io.rs`
/// (`read_file_bounds_pipes_and_devices`): the CLI's limit is the spec's 4 GiB.
#[test]
fn validate_stdin_pipe() {
    use std::io::Write;
    use std::process::Stdio;
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let bytes = std::fs::read(&a1).unwrap();
    for (feed, ok) in [(bytes.clone(), true), (bytes[..20].to_vec(), false)] {
        let mut child = bin()
            .args(["validate", "/dev/stdin"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(&feed).unwrap();
        let o = child.wait_with_output().unwrap();
        if ok {
            assert!(o.status.success(), "{}", stderr(&o));
            assert_eq!(stdout(&o).trim(), "valid");
        } else {
            assert_eq!(o.status.code(), Some(1));
            assert!(
                stderr(&o).starts_with("error[truncated]: "),
                "{}",
                stderr(&o)
            );
        }
    }
}

/// Binding behaviour (docs/wasm.md and docs/python-binding.md "Argument types"): activations
/// are F32, or F16/BF16 (widened exactly); any other dtype is `dtype_mismatch` naming the
/// expectation, never converted; a rank above 3 is `hidden_size_mismatch` naming the shapes.
#[test]
fn apply_input_dtype_and_rank() {
    struct V(safetensors::Dtype, Vec<usize>, Vec<u8>);
    impl safetensors::View for &V {
        fn dtype(&self) -> safetensors::Dtype {
            self.0
        }
        fn shape(&self) -> &[usize] {
            &self.1
        }
        fn data(&self) -> std::borrow::Cow<'_, [u8]> {
            std::borrow::Cow::Borrowed(&self.2)
        }
        fn data_len(&self) -> usize {
            self.2.len()
        }
    }
    let dir = tmpdir();
    let a1 = write_a1(&dir);
    let input = dir.join("in.safetensors");
    let output = dir.join("out.safetensors");
    let apply = |v: V| {
        let bytes = safetensors::serialize([("hidden", &v)], None).unwrap();
        std::fs::write(&input, bytes).unwrap();
        run(&[
            "apply",
            a1.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap(),
            "--step",
            "0",
        ])
    };
    use safetensors::Dtype as D;
    for (dtype, size) in [(D::F64, 8), (D::I32, 4), (D::U8, 1), (D::I64, 8)] {
        let o = apply(V(dtype, vec![1, 2], vec![0; 2 * size]));
        assert_eq!(o.status.code(), Some(1));
        let err = stderr(&o);
        assert!(
            err.starts_with("error[dtype_mismatch]: ")
                && err.contains("activations must be F32, F16 or BF16"),
            "{dtype:?}: {err}"
        );
    }
    // F16 and BF16 are widened (exactly): 1.0 is 0x3c00 / 0x3f80
    for (dtype, one) in [(D::F16, 0x3c00u16), (D::BF16, 0x3f80u16)] {
        let data = [one, 0].iter().flat_map(|x| x.to_le_bytes()).collect();
        let o = apply(V(dtype, vec![1, 2], data));
        assert!(o.status.success(), "{dtype:?}: {}", stderr(&o));
        let bytes = std::fs::read(&output).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("hidden").unwrap().dtype(), D::F32);
    }
    let o = apply(V(D::F32, vec![1, 1, 1, 2], vec![0; 8]));
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.starts_with("error[hidden_size_mismatch]: ")
            && err.contains("[calls, n_tokens, 2], [n_tokens, 2] or [2]"),
        "{err}"
    );
}

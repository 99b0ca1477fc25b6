//! Compiles the C example (`examples/apply.c`, linked to the shared library) and the C++ wrapper
//! example (`examples/apply.cpp`, linked to the static library) with the system compilers (`cc`,
//! `c++`, or `$CC`, `$CXX`) and runs both over every case of `spec/vectors`: an invalid case must
//! fail to load with its error code; a valid case must load (and pass deep validation when the
//! case says `deep`) and every call must give the recorded block (within the §10.3 tolerance)
//! and steered tokens, or the recorded error code with the block unchanged.
//!
//! The driver decodes the MessagePack calls with the core's conformance module and hands the
//! programs raw f32 files and a line-based script (the format is described in `apply.c`).
#![cfg(unix)]
// A test reports failures by panicking.
#![allow(clippy::panic)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use steermap::conformance::{Call, Expect, Tolerances, parse_manifest};
use steermap::f32s_from_le;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// The directory with `libsteermap_capi.{so,a}`: cargo builds every crate type of the library
/// next to the test binaries (`target/<profile>/deps`).
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let dir = exe.parent().expect("test binary directory").to_path_buf();
    for lib in ["libsteermap_capi.so", "libsteermap_capi.a"] {
        assert!(
            dir.join(lib).is_file(),
            "{lib} not found in {}",
            dir.display()
        );
    }
    dir
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!("steermap-capi-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create temp dir");
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn run(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e} (install build-essential)"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

fn compiler(var: &str, default: &str) -> String {
    std::env::var(var)
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| default.to_owned())
}

/// Builds `examples/apply.c` against the shared library (with an rpath to it).
fn build_c(tmp: &Path) -> PathBuf {
    let (root, lib, exe) = (root(), lib_dir(), tmp.join("apply_c"));
    run(Command::new(compiler("CC", "cc"))
        .args([
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-O1",
        ])
        .arg("-I")
        .arg(root.join("include"))
        .arg(root.join("examples/apply.c"))
        .arg("-L")
        .arg(&lib)
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-lsteermap_capi")
        .arg("-o")
        .arg(&exe));
    exe
}

/// Builds `examples/apply.cpp` (the header-only wrapper) against the static library.
fn build_cpp(tmp: &Path) -> PathBuf {
    let (root, lib, exe) = (root(), lib_dir(), tmp.join("apply_cpp"));
    run(Command::new(compiler("CXX", "c++"))
        .args([
            "-std=c++17",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-O1",
            "-pthread",
        ])
        .arg("-I")
        .arg(root.join("include"))
        .arg(root.join("examples/apply.cpp"))
        .arg(lib.join("libsteermap_capi.a"))
        .args(["-lpthread", "-ldl", "-lm"])
        .arg("-o")
        .arg(&exe));
    exe
}

/// What one script line must print (and, for a call, what the block must become).
enum Want {
    Load(Result<(), String>),
    Call {
        input: Vec<f32>,
        output: PathBuf,
        outcome: Result<(Vec<usize>, Vec<f32>), String>,
        tol: Tolerances,
        d: usize,
    },
}

struct Plan {
    script: String,
    wants: Vec<(String, Want)>,
    cases: usize,
    valid: usize,
    calls: usize,
}

/// Writes every call's input block and the script; records what each line must give.
fn plan(tmp: &Path) -> Plan {
    let vectors = root().join("../spec/vectors");
    let vectors = vectors.canonicalize().expect("spec/vectors");
    let manifest = parse_manifest(&std::fs::read(vectors.join("manifest.json")).expect("manifest"))
        .expect("conformance manifest");
    let mut p = Plan {
        script: String::new(),
        wants: Vec::new(),
        cases: 0,
        valid: 0,
        calls: 0,
    };
    for (c, case) in manifest.cases.iter().enumerate() {
        let artifact = vectors.join(&case.artifact);
        let path = artifact.to_str().expect("UTF-8 path");
        assert!(!path.contains(char::is_whitespace), "{path}");
        writeln!(p.script, "load {} {path}", u8::from(case.deep)).expect("write");
        p.cases += 1;
        let want = match case.expect {
            Expect::Valid => Ok(()),
            Expect::Invalid => Err(case.error.clone().expect("invalid case without error")),
        };
        p.wants.push((case.id.clone(), Want::Load(want)));
        if case.expect == Expect::Invalid {
            continue;
        }
        p.valid += 1;
        let Some(calls) = &case.calls else { continue };
        let calls: Vec<Call> =
            rmp_serde::from_slice(&std::fs::read(vectors.join(calls)).expect("calls"))
                .expect("decode calls");
        let d = steermap::Artifact::from_bytes(&std::fs::read(&artifact).expect("artifact"))
            .expect("valid artifact")
            .hidden_size();
        let tol = Tolerances {
            atol: case.atol.unwrap_or(manifest.defaults.atol),
            rtol: case.rtol.unwrap_or(manifest.defaults.rtol),
        };
        for (i, call) in calls.iter().enumerate() {
            // The same mapping as the core's conformance runner (`check_call`).
            let mut hidden = f32s_from_le(&call.hidden);
            let n_tokens = u64::try_from(call.n_tokens).unwrap_or(u64::MAX);
            if call.hidden.len() % 4 != 0
                && usize::try_from(n_tokens)
                    .ok()
                    .and_then(|n| n.checked_mul(d))
                    == Some(hidden.len())
            {
                hidden.push(0.0);
            }
            let step = u64::try_from(call.step).unwrap_or(u64::MAX);
            let alpha = if call.alpha.is_finite() && (0.0..=1.0).contains(&call.alpha) {
                call.alpha as f32
            } else {
                f32::NAN
            };
            let input = tmp.join(format!("{c}-{i}.in"));
            let bytes: Vec<u8> = hidden.iter().flat_map(|v| v.to_le_bytes()).collect();
            std::fs::write(&input, bytes).expect("write input");
            let output = tmp.join(format!("{c}-{i}.out"));
            writeln!(
                p.script,
                "call {step} {n_tokens} {alpha} {} {} {}",
                hidden.len(),
                input.display(),
                output.display()
            )
            .expect("write");
            let outcome = match &call.error {
                Some(code) => Err(code.clone()),
                None => Ok((
                    call.steered
                        .as_deref()
                        .unwrap_or(&[])
                        .iter()
                        .map(|&t| usize::try_from(t).expect("token"))
                        .collect(),
                    f32s_from_le(call.expected.as_deref().expect("expected block")),
                )),
            };
            p.wants.push((
                format!("{} call {i}", case.id),
                Want::Call {
                    input: hidden,
                    output,
                    outcome,
                    tol,
                    d,
                },
            ));
            p.calls += 1;
        }
    }
    p
}

// The negated comparison is deliberate: a NaN output must not match. `g == w` first: an
// expected ±Inf (§6.8 overflow) must be the same infinity (§10.3), and `inf − inf` is NaN.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn check(what: &str, want: &Want, line: &str) -> Result<(), String> {
    let words: Vec<&str> = line.split_whitespace().collect();
    match want {
        Want::Load(Ok(())) if words.first() == Some(&"ok") => Ok(()),
        Want::Load(Err(code)) if words == ["error", code.as_str()] => Ok(()),
        Want::Load(w) => Err(format!("{what}: expected {w:?}, got `{line}`")),
        Want::Call {
            input,
            output,
            outcome,
            tol,
            d,
        } => {
            let block = std::fs::read(output).map_err(|e| format!("{what}: no output: {e}"))?;
            let block = f32s_from_le(&block);
            match outcome {
                Err(code) => {
                    if words != ["error", code.as_str()] {
                        return Err(format!("{what}: expected error {code}, got `{line}`"));
                    }
                    let same = block.len() == input.len()
                        && block
                            .iter()
                            .zip(input)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                    if !same {
                        return Err(format!("{what}: error {code} but the block was modified"));
                    }
                    Ok(())
                }
                Ok((steered, expected)) => {
                    let mut want_line = format!("ok {}", steered.len());
                    for t in steered {
                        write!(want_line, " {t}").expect("write");
                    }
                    if line.trim() != want_line {
                        return Err(format!("{what}: expected `{want_line}`, got `{line}`"));
                    }
                    if block.len() != expected.len() {
                        return Err(format!("{what}: block length {}", block.len()));
                    }
                    for (i, (&g, &w)) in block.iter().zip(expected).enumerate() {
                        let (g, w) = (f64::from(g), f64::from(w));
                        if !(g == w || (g - w).abs() <= tol.atol + tol.rtol * w.abs()) {
                            return Err(format!(
                                "{what}: token {}, dim {}: got {g}, expected {w}",
                                i / d.max(&1),
                                i % d.max(&1)
                            ));
                        }
                    }
                    Ok(())
                }
            }
        }
    }
}

fn run_vectors(tag: &str, build: fn(&Path) -> PathBuf) {
    let tmp = TempDir::new(tag);
    let exe = build(&tmp.0);
    let plan = plan(&tmp.0);
    let script = tmp.0.join("script.txt");
    std::fs::write(&script, &plan.script).expect("write script");
    let stdout = run(Command::new(&exe).arg("--script").arg(&script));
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(
        lines.len(),
        plan.wants.len(),
        "{tag}: {} output lines for {} commands",
        lines.len(),
        plan.wants.len()
    );
    let failures: Vec<String> = plan
        .wants
        .iter()
        .zip(&lines)
        .filter_map(|((what, want), line)| check(what, want, line).err())
        .collect();
    assert!(
        failures.is_empty(),
        "{tag}: {} of {} checks failed:\n{}",
        failures.len(),
        plan.wants.len(),
        failures.join("\n")
    );
    println!(
        "{tag}: all {} cases of spec/vectors passed ({} valid, {} invalid; {} calls)",
        plan.cases,
        plan.valid,
        plan.cases - plan.valid,
        plan.calls
    );
}

#[test]
fn c_example_passes_every_vector() {
    run_vectors("c", build_c);
}

#[test]
fn cpp_wrapper_passes_every_vector() {
    run_vectors("cpp", build_cpp);
}

/// The examples' simple mode (load, deep validation, manifest, one apply; the C++ one from two
/// threads sharing one prepared runtime) runs on a paper-like DiMaS vector.
#[test]
fn examples_demo_mode_runs() {
    let tmp = TempDir::new("demo");
    let artifact = root().join("../spec/vectors/cases/appendix-a1-dimas.steer.safetensors");
    for exe in [build_c(&tmp.0), build_cpp(&tmp.0)] {
        let out = run(Command::new(&exe).arg(&artifact));
        assert!(out.contains("manifest: {"), "{out}");
        assert!(out.contains("step 0: "), "{out}");
    }
    let out = Command::new(build_c(&tmp.0))
        .arg("/nonexistent.steer.safetensors")
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("load: io: /nonexistent"));
}

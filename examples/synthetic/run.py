"""The synthetic example: fit artifacts on synthetic activations and run them through every runtime.

    python examples/synthetic/run.py --out out/demo [--steermap target/release/steermap]

What it does, on data with known structure (two activation clusters whose position along one
direction per step sets the action's speed; `steermap_export.data.make_synthetic`):

1. makes the data and a held-out split (setting 2: held-out episodes of every task);
2. fits six artifacts: DiMaS (exact OT, `emd`), mean-difference and regression, each to
   decrease and to increase speed, with the paper's gate (linear SVM, C = 0.1, Platt);
3. validates each with the Rust CLI (`steermap validate --deep`) and prints one `inspect`;
4. steers the held-out activations of every step with the Rust CLI (`steermap apply`) and with
   the Python reference, and checks that both agree element by element;
5. measures what steering did: how often the gate fired on held-out source-tail and
   target-tail rows, and the speed a ridge probe (fitted on the training rows) reads off the
   activations before and after steering;
6. writes `summary.md` (and prints it).

No number here says anything about a real policy; the paper demo (examples/paper_demo) runs a
real (tiny) one.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from steermap_export import __version__
from steermap_export.data import make_synthetic
from steermap_export.data.features import speed
from steermap_export.fit import (
    DIRECTIONS,
    FitConfig,
    SolverConfig,
    SplitConfig,
    StorageConfig,
    TargetBinding,
    fit_artifact,
    write_artifact,
)
from steermap_export.fit.splits import make_split
from steermap_export.fit.tails import compute_tails
from steermap_export.native import find_cli
from steermap_export.reference import Steerer

CREATED_AT = "2026-01-01T00:00:00Z"  # fixed, so the demo's artifacts are byte-reproducible
#: (method, solver) fitted to each direction (DIRECTIONS, from steermap_export.fit)
METHODS = [("dimas", "emd"), ("mean-difference", None), ("regression", None)]
TARGET = TargetBinding(policy_id="synthetic/two-clusters", policy_type="synthetic", hook="synthetic.layer", tokens=[0])
#: the git checkout this example lives in (its Rust build)
REPO = Path(__file__).resolve().parents[2]


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if res.returncode != 0:
        raise SystemExit(f"command failed ({res.returncode}): {' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return res


def _find_steermap(explicit: str | None) -> str:
    """--steermap, $STEERMAP_CLI, this checkout's build (release, then debug), then PATH."""
    try:
        found = find_cli(
            explicit, prefer=[REPO / "target" / "release" / "steermap", REPO / "target" / "debug" / "steermap"]
        )
    except FileNotFoundError as e:
        raise SystemExit(f"--steermap: {e}") from None
    if found is None:
        raise SystemExit("steermap CLI not found: build it with `cargo build --release` or pass --steermap")
    return str(found)


def _ridge_probe(h: np.ndarray, y: np.ndarray, lam: float = 1.0):
    """Closed-form ridge on centred data: returns predict(h) for the demo's readout."""
    mu, ym = h.mean(0), y.mean()
    hc = h - mu
    w = np.linalg.solve(hc.T @ hc + lam * np.eye(h.shape[1]), hc.T @ (y - ym))
    return lambda x: (x - mu) @ w + ym


def _apply_with_cli(steermap: str, artifact: Path, step: int, hidden: np.ndarray, alpha: float, tmp: Path):
    """Applies one step to each row (one call per row, one token) with the Rust CLI.

    Returns the steered rows and the per-row steered mask."""
    from safetensors.numpy import load_file, save_file

    src = tmp / f"in-{step}.safetensors"
    dst = tmp / f"out-{step}.safetensors"
    # [calls, n_tokens = 1, d]: every leading index is one independent apply call.
    block = np.ascontiguousarray(hidden[:, None, :], dtype=np.float32)
    save_file({"hidden": block}, str(src))
    _run(
        [
            steermap,
            "apply",
            str(artifact),
            "--input",
            str(src),
            "--output",
            str(dst),
            "--step",
            str(step),
            "--alpha",
            repr(float(alpha)),
        ]
    )
    out = load_file(str(dst))
    return out["hidden"][:, 0, :], out["steered"].astype(bool).reshape(-1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="examples/synthetic/run.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    ap.add_argument(
        "--steermap", default=None, help="path of the Rust CLI (default: $STEERMAP_CLI, target/release/steermap, PATH)"
    )
    ap.add_argument("--alpha", type=float, default=None, help="override every artifact's default alpha")
    ap.add_argument("--d", type=int, default=64, help="hidden size of the synthetic activations")
    ap.add_argument("--steps", type=int, default=4, help="flow-matching steps M")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    steermap = _find_steermap(args.steermap)

    print(f"[1/5] synthetic activations: d={args.d}, M={args.steps}", flush=True)
    data = make_synthetic(d=args.d, num_steps=args.steps, episodes_per_task=10, frames=30, seed=7)
    split = make_split(data, "episodes-suite", train_episodes=0.7)
    phi = speed(data.action)
    train, test = split.train, split.test
    tails = compute_tails(phi[train], tau=0.25)
    low_test = test & (phi < tails.q_low)
    high_test = test & (phi > tails.q_high)
    print(
        f"      rows: {data.num_rows}, train {int(train.sum())}, held out {int(test.sum())} "
        f"(low tail {int(low_test.sum())}, high tail {int(high_test.sum())}); "
        f"q_low={tails.q_low:.3f} q_high={tails.q_high:.3f}",
        flush=True,
    )

    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        for i, ((method, solver), direction) in enumerate([(m, dr) for m in METHODS for dr in DIRECTIONS]):
            name = f"{method}-{direction}"
            path = out / f"speed-{name}.steer.safetensors"
            print(f"[2/5] fit {name} ({i + 1}/6)", flush=True)
            cfg = FitConfig(
                feature="speed",
                direction=direction,
                method=method,
                target=TARGET,
                solver=SolverConfig(solver or "emd"),
                split=SplitConfig(split),
                storage=StorageConfig(plan=(method == "dimas"), created_at=CREATED_AT),
            )
            art = fit_artifact(data, cfg)
            write_artifact(path, art)
            _run([steermap, "validate", "--deep", str(path)])
            if i == 0:
                print("[3/5] steermap inspect " + str(path))
                print(_run([steermap, "inspect", str(path)]).stdout)

            alpha = art.manifest["alpha"] if args.alpha is None else args.alpha
            src_rows = high_test if direction == "decrease" else low_test
            tgt_rows = low_test if direction == "decrease" else high_test
            steerer = Steerer(art)
            fired_src = fired_tgt = 0
            max_diff = 0.0
            before, after = [], []
            for m in range(data.num_steps):
                h = np.asarray(data.hidden[m], dtype=np.float32)
                probe = _ridge_probe(h[train].astype(np.float64), phi[train])
                rust_out, rust_mask = _apply_with_cli(steermap, path, m, h[test], alpha, tmp)
                ref_out = np.empty_like(h[test])
                ref_mask = np.zeros(int(test.sum()), dtype=bool)
                for r, row in enumerate(h[test]):
                    o, steered = steerer.apply(m, row[None, :], 1, alpha)
                    ref_out[r] = o[0]
                    ref_mask[r] = bool(steered)
                if not np.array_equal(rust_mask, ref_mask):
                    raise SystemExit(
                        f"{name} step {m}: Rust and reference gates disagree on "
                        f"{int((rust_mask != ref_mask).sum())} rows"
                    )
                max_diff = max(max_diff, float(np.max(np.abs(rust_out - ref_out))))
                sel_src = src_rows[test]
                fired_src += int(ref_mask[sel_src].sum())
                fired_tgt += int(ref_mask[tgt_rows[test]].sum())
                before.append(probe(h[test][sel_src].astype(np.float64)))
                after.append(probe(ref_out[sel_src].astype(np.float64)))
            n_src = int(src_rows.sum()) * data.num_steps
            n_tgt = int(tgt_rows.sum()) * data.num_steps
            b, a = np.concatenate(before), np.concatenate(after)
            rows.append(
                {
                    "artifact": path.name,
                    "method": method,
                    "direction": direction,
                    "alpha": alpha,
                    "gate_fired_source": fired_src / max(n_src, 1),
                    "gate_fired_target": fired_tgt / max(n_tgt, 1),
                    "probe_speed_before": float(b.mean()),
                    "probe_speed_after": float(a.mean()),
                    "rust_vs_reference_max_abs_diff": max_diff,
                }
            )
            print(
                f"[4/5] {name}: Rust CLI == reference (max |diff| {max_diff:.2e}); "
                f"probe speed {b.mean():.3f} -> {a.mean():.3f}",
                flush=True,
            )

    md = [
        "# steermap demo (synthetic activations)",
        "",
        f"steermap-export {__version__}; data: `make_synthetic(d={args.d}, num_steps={args.steps}, seed=7)`, "
        "split: held-out episodes of every task (70 % train). Speed read by a ridge probe fitted on the "
        "training rows; steered rows are the held-out source tail.",
        "",
        "| artifact | method | direction | alpha | gate fired on source tail | gate fired on target tail "
        "| probe speed before | after | Rust vs reference max abs diff |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['artifact']} | {r['method']} | {r['direction']} | {r['alpha']:.2f} | "
            f"{100 * r['gate_fired_source']:.1f} % | {100 * r['gate_fired_target']:.1f} % | "
            f"{r['probe_speed_before']:.3f} | {r['probe_speed_after']:.3f} | "
            f"{r['rust_vs_reference_max_abs_diff']:.1e} |"
        )
    (out / "summary.md").write_text("\n".join(md) + "\n")
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("[5/5] " + str(out / "summary.md") + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())

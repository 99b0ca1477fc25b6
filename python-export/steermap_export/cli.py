"""``steermap-export``: fit, convert and synthesise steering artifacts.

    steermap-export fit --input data.npz --feature speed --direction decrease \\
        --method dimas --solver pot-lowrank --output speed-down.steer.safetensors
    steermap-export convert-legacy FM_steering_vecs_OT_speed.pt --direction decrease \\
        --policy-id lerobot/smolvla_libero --policy-type smolvla --output speed-down.steer.safetensors
    steermap-export synth --output synth.npz

Exit status: 0 ok, 2 bad input/option (message ``error [code]: ...``), 1 other failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from .errors import ExportError

__all__ = ["main", "build_parser"]


def _int_list(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _target_args(p):
    g = p.add_argument_group("target (default: the input's meta)")
    g.add_argument("--policy-id")
    g.add_argument("--policy-type")
    g.add_argument("--hook", help="module path of the steered residual stream")
    g.add_argument("--layer", type=int)
    g.add_argument("--tokens", type=_int_list, help="selected token positions, e.g. 0 or 0,1,2")
    g.add_argument("--aggregation", choices=["per-token", "majority", "token-mean"])
    g.add_argument("--activation-dtype", choices=["f32", "f16", "bf16"])
    g.add_argument("--storage-dtype", choices=["f32", "f16", "bf16"], default="f32",
                   help="dtype of source/image/target samples (f16/bf16 set requires=[half-precision])")
    g.add_argument("--created-at", default=os.environ.get("STEERMAP_CREATED_AT"),
                   help="RFC 3339 time for provenance (never taken from the clock)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="steermap-export", description="Fit and export steermap steering artifacts.")
    sub = ap.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit DiMaS or a linear baseline from an input file")
    f.add_argument("--input", required=True, help=".npz, directory of .npy, or .safetensors (docs/exporter.md)")
    f.add_argument("--output", required=True)
    f.add_argument("--feature", default="speed", help="speed | z-displacement")
    f.add_argument("--direction", required=True, choices=["decrease", "increase"])
    f.add_argument("--method", default="dimas", help="dimas | mean-difference | regression")
    f.add_argument("--solver", default="pot-lowrank", help="pot-lowrank | emd | sinkhorn")
    f.add_argument("--solver-params", default=None, help='JSON object, e.g. \'{"numItermax": 1000}\'')
    f.add_argument("--steps", default="all", help="all | comma-separated steps (others never fire)")
    f.add_argument("--tau", type=float, default=0.25)
    f.add_argument("--low-rule", choices=["lt", "le"], default="lt",
                   help="low tail phi < q_low (authors' code, default) or phi <= q_low (paper's equation)")
    f.add_argument("--alpha", type=float, default=None, help="default: 0.5 dimas, 1.0 baselines")
    f.add_argument("--store-plan", action="store_true", help="store plan + target samples (enables validate --deep)")
    f.add_argument("--max-tail-samples", type=int, default=None, help="subsample each tail for the OT")
    f.add_argument("--min-tail-samples", type=int, default=10)
    f.add_argument("--include-failed", action="store_true", help="keep rows of failed episodes")
    f.add_argument("--split", default="all",
                   help="all | episodes-one-task | episodes-suite | tasks-suite | cross-suite (or 1-4)")
    f.add_argument("--task", type=int)
    f.add_argument("--suite")
    f.add_argument("--train-suite")
    f.add_argument("--test-suite")
    f.add_argument("--train-episodes", type=float, default=0.8, help="per task: count (>=1) or fraction")
    f.add_argument("--train-tasks", default="0.5", help="count, fraction, or comma-separated task ids")
    f.add_argument("--gate-c", type=float, default=0.1)
    f.add_argument("--gate-threshold", type=float, default=0.5)
    f.add_argument("--no-gate-cv", action="store_true", help="skip the out-of-fold gate accuracy (saves SVM fits)")
    f.add_argument("--ridge-alpha", type=float, default=1.0)
    f.add_argument("--ridge-standardize", action="store_true")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--no-progress", action="store_true")
    _target_args(f)

    c = sub.add_parser("convert-legacy", help="convert an authors' FM_steering_vecs_OT_*.pt file")
    c.add_argument("legacy", metavar="IN.pt")
    c.add_argument("--direction", required=True, choices=["decrease", "increase"])
    c.add_argument("--output", required=True)
    c.add_argument("--feature", default=None, help="default: inferred from the file name")
    c.add_argument("--alpha", type=float, default=0.5)
    c.add_argument("--store-plan", action="store_true")
    _target_args(c)

    s = sub.add_parser("synth", help="write synthetic input data with known structure")
    s.add_argument("--output", required=True, help="path ending in .npz, or a directory")
    s.add_argument("--d", type=int, default=16)
    s.add_argument("--num-steps", type=int, default=3)
    s.add_argument("--suites", type=int, default=2)
    s.add_argument("--tasks-per-suite", type=int, default=2)
    s.add_argument("--episodes-per-task", type=int, default=6)
    s.add_argument("--frames", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    _register_lerobot(sub)
    return ap


def _register_lerobot(sub) -> None:
    """`record` and `eval` need the `lerobot` extra; without it they explain how to get it."""
    try:
        from .lerobot.cli import register
    except ImportError as e:  # torch/lerobot/mujoco not installed, or an unsupported LeRobot
        why = str(e)
        for name, text in (("record", "record LeRobot rollouts with activations"),
                           ("eval", "evaluate baseline vs steered rollouts")):
            p = sub.add_parser(name, help=f"{text} (needs: pip install 'steermap-export[lerobot]')")
            p.set_defaults(func=lambda _a, why=why: _missing_lerobot(why))
        return
    register(sub)


def _missing_lerobot(why: str) -> int:
    print(f"error [missing_dependency]: {why}\ninstall the extra: pip install 'steermap-export[lerobot]'",
          file=sys.stderr)
    return 2


def _split_args(a) -> dict:
    out = {}
    if a.task is not None:
        out["task"] = a.task
    for k in ("suite", "train_suite", "test_suite"):
        v = getattr(a, k)
        if v is not None:
            out[k] = v
    te = a.train_episodes
    out["train_episodes"] = int(te) if te >= 1 else te
    tt = a.train_tasks
    if "," in tt:
        out["train_tasks"] = [int(x) for x in tt.split(",") if x.strip()]
    else:
        v = float(tt)
        out["train_tasks"] = int(v) if v >= 1 else v
    return out


def _summary(art, path) -> str:
    man = art.manifest
    prov = man["provenance"]
    acc = [a for a in prov.get("gate_accuracy") or [] if a is not None]
    s = (f"wrote {path}: {man['method']} {man['feature']['name']} {man['feature']['direction']}, "
         f"{man['target']['num_steps']} steps, d={man['target']['hidden_size']}")
    if acc:
        s += f", gate accuracy ({prov.get('gate_accuracy_kind')}) mean {sum(acc) / len(acc):.3f}"
    sol = prov.get("solver") or {}
    if man["method"] == "dimas" and sol.get("converged") is not None:
        s += f", solver {sol.get('name')} converged={sol.get('converged')} marginal_error={sol.get('marginal_error'):.2e}"
    return s


def _cmd_fit(a) -> int:
    from .fit import fit_artifact, write_artifact

    params = None
    if a.solver_params:
        try:
            params = json.loads(a.solver_params)
        except ValueError as e:
            raise ExportError("invalid_argument", f"--solver-params is not JSON: {e}") from None
        if not isinstance(params, dict):
            raise ExportError("invalid_argument", "--solver-params must be a JSON object")
    art = fit_artifact(
        a.input, feature=a.feature, direction=a.direction, method=a.method, solver=a.solver, solver_params=params,
        steps=a.steps, tau=a.tau, low_rule=a.low_rule, alpha=a.alpha, split=a.split, split_args=_split_args(a),
        success_only=not a.include_failed, store_plan=a.store_plan, storage_dtype=a.storage_dtype,
        max_tail_samples=a.max_tail_samples, min_tail_samples=a.min_tail_samples, gate_C=a.gate_c,
        gate_threshold=a.gate_threshold, gate_oof_accuracy=not a.no_gate_cv,
        aggregation=a.aggregation or "per-token", ridge_alpha=a.ridge_alpha, ridge_standardize=a.ridge_standardize,
        policy_id=a.policy_id, policy_type=a.policy_type, hook=a.hook, layer=a.layer, tokens=a.tokens,
        activation_dtype=a.activation_dtype, created_at=a.created_at, seed=a.seed, progress=not a.no_progress,
    )
    back = write_artifact(a.output, art)
    print(_summary(back, a.output))
    return 0


def _cmd_convert(a) -> int:
    from .fit import write_artifact
    from .legacy import convert_legacy

    if not a.policy_id or not a.policy_type:
        raise ExportError("invalid_argument", "convert-legacy needs --policy-id and --policy-type")
    art = convert_legacy(
        a.legacy, a.direction, policy_id=a.policy_id, policy_type=a.policy_type, hook=a.hook, layer=a.layer,
        tokens=a.tokens, aggregation=a.aggregation, feature=a.feature, alpha=a.alpha, store_plan=a.store_plan,
        storage_dtype=a.storage_dtype, activation_dtype=a.activation_dtype or "f32", created_at=a.created_at,
    )
    back = write_artifact(a.output, art)
    print(_summary(back, a.output))
    return 0


def _cmd_synth(a) -> int:
    from .dataset import save_input
    from .synth import make_synthetic

    data = make_synthetic(d=a.d, num_steps=a.num_steps, n_suites=a.suites, tasks_per_suite=a.tasks_per_suite,
                          episodes_per_task=a.episodes_per_task, frames=a.frames, seed=a.seed)
    p = save_input(a.output, data)
    print(f"wrote {p}: {data.num_rows} rows, d={data.hidden_size}, {data.num_steps} steps")
    return 0


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from .reference import SteermapError

    try:
        commands = {"fit": _cmd_fit, "convert-legacy": _cmd_convert, "synth": _cmd_synth}
        return commands[a.command](a) if a.command in commands else a.func(a)
    except ExportError as e:
        print(f"error [{e.code}]: {e.message}", file=sys.stderr)
        return 2
    except SteermapError as e:
        print(f"error [{e.code}]: {e.message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; no artifact written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""``steermap-export``: fit, convert and synthesise steering artifacts; record and evaluate rollouts.

    steermap-export fit --input data.npz --output speed-down.steer.safetensors \\
        --feature speed --direction decrease --method dimas --solver.name lowrank --gate.C 0.1
    steermap-export convert-legacy FM_steering_vecs_OT_speed.pt --direction decrease \\
        --target.policy_id lerobot/smolvla_libero --target.policy_type smolvla --output speed-down.steer.safetensors
    steermap-export synth --output synth.npz
    steermap-export record ... / eval ...      (the ``lerobot`` extra; steermap_export.lerobot.cli)

The ``fit`` and ``convert-legacy`` options are generated from the config dataclasses of
:mod:`steermap_export.fit.config` in LeRobot's dotted style: a top-level field is ``--name``, a
section's field is ``--section.name`` (``--gate.C``, ``--solver.params``, ``--target.tokens``,
``--storage.plan``, ``--split.setting``). Booleans take ``true``/``false`` (a bare flag means
true). The 0.1 spellings (``--gate-c``, ``--solver``, ``--policy-id``, ``--store-plan``, ...) are
accepted as hidden aliases for one release.

Errors: ``error[<code>]: <message>`` on stderr and exit status 1 for an exporter
(:class:`~steermap_export.errors.ExportError`) or format
(:class:`~steermap_export.reference.SteermapError`) error; exit status 2 for a usage error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from ._util import argtype, parse_bool, parse_ints
from .errors import ExportError

__all__ = ["build_parser", "main"]


# ------------------------------------------------------------------ options from the config dataclasses
def _json_object(s: str) -> dict:
    try:
        v = json.loads(s)
    except ValueError as e:
        raise ExportError("invalid_argument", f"--solver.params is not JSON: {e}") from None
    if not isinstance(v, dict):
        raise ExportError("invalid_argument", "--solver.params must be a JSON object")
    return v


def _count_or_fraction(s: str):
    v = float(s)
    return int(v) if v >= 1 else v


def _train_tasks(s: str):
    return parse_ints(s) if "," in s else _count_or_fraction(s)


#: special parsers by dotted name; otherwise the annotation decides (str / int / float / bool)
_PARSERS = {"target.tokens": parse_ints, "split.train_episodes": _count_or_fraction, "split.train_tasks": _train_tasks}
_DEFERRED = {"solver.params": _json_object}  # parsed after argparse: their errors are ExportErrors


def _parser_for(name: str, annotation: str):
    if name in _PARSERS:
        return argtype(_PARSERS[name])
    base = annotation.split("|")[0].strip()
    return {"int": int, "float": float, "bool": argtype(parse_bool)}.get(base, str)


def _add_fields(group, cls, prefix: str, skip=()) -> None:
    for f in dataclasses.fields(cls):
        name = f"{prefix}{f.name}"
        if name in skip or "help" not in f.metadata:
            continue
        md = f.metadata
        default = f.default if f.default is not dataclasses.MISSING else None
        shown = "" if default is None or "default" in md["help"] else f" (default: {default})"
        kw = dict(dest=name, default=argparse.SUPPRESS, help=md["help"] + shown, metavar=f.name.upper())
        if md.get("choices"):
            kw["choices"] = md["choices"]
            del kw["metavar"]
        if md.get("required"):
            kw.update(required=True, help=md["help"])
        if str(f.type).startswith("bool"):
            kw.update(nargs="?", const=True, metavar="BOOL")
        if name not in _DEFERRED:
            kw["type"] = _parser_for(name, str(f.type))
        group.add_argument(f"--{name}", **kw)


def _add_config_args(p, sections: dict, top: type | None = None, skip=()) -> None:
    """``--field`` for ``top``'s scalar fields, ``--section.field`` for each section dataclass."""
    if top is not None:
        _add_fields(p.add_argument_group("fit"), top, "", skip)
    for section, cls in sections.items():
        _add_fields(p.add_argument_group(section, (cls.__doc__ or "").split("\n\n")[0]), cls, f"{section}.", skip)


def _alias(p, flag: str, dest: str, **kw) -> None:
    """A hidden 0.1 spelling of ``--dest``."""
    p.add_argument(flag, dest=dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kw)


_TARGET_ALIASES = {
    "--policy-id": "target.policy_id",
    "--policy-type": "target.policy_type",
    "--hook": "target.hook",
    "--layer": "target.layer",
    "--tokens": "target.tokens",
    "--aggregation": "target.aggregation",
    "--activation-dtype": "target.activation_dtype",
    "--storage-dtype": "storage.dtype",
    "--created-at": "storage.created_at",
}
_FIT_ALIASES = {
    "--solver": "solver.name",
    "--solver-params": "solver.params",
    "--tau": "tails.tau",
    "--low-rule": "tails.low_rule",
    "--max-tail-samples": "tails.max_samples",
    "--min-tail-samples": "tails.min_samples",
    "--split": "split.setting",
    "--task": "split.task",
    "--suite": "split.suite",
    "--train-suite": "split.train_suite",
    "--test-suite": "split.test_suite",
    "--train-episodes": "split.train_episodes",
    "--train-tasks": "split.train_tasks",
    "--gate-c": "gate.C",
    "--gate-threshold": "gate.threshold",
    "--ridge-alpha": "ridge.alpha",
}
#: flag -> (dest, value) for the 0.1 switches
_FIT_SWITCHES = {
    "--store-plan": ("storage.plan", True),
    "--include-failed": ("split.success_only", False),
    "--no-gate-cv": ("gate.oof_accuracy", False),
    "--ridge-standardize": ("ridge.standardize", True),
}


def _add_aliases(p, aliases: dict, switches: dict) -> None:
    types = {a.dest: a.type for a in p._actions}
    for flag, dest in aliases.items():
        _alias(p, flag, dest, type=types.get(dest))
    for flag, (dest, value) in switches.items():
        _alias(p, flag, dest, action="store_const", const=value)


def _config_parts(ns: argparse.Namespace) -> dict:
    """The given options as ``{field: value, section: {field: value}}`` (unset ones left out)."""
    parts: dict = {}
    for key, value in vars(ns).items():
        if key in _DEFERRED:
            value = _DEFERRED[key](value)
        if "." in key:
            section, name = key.split(".", 1)
            parts.setdefault(section, {})[name] = value
        elif key not in ("command", "func", "input", "output", "legacy", "progress"):
            parts[key] = value
    storage = parts.setdefault("storage", {})
    if "created_at" not in storage and os.environ.get("STEERMAP_CREATED_AT"):
        storage["created_at"] = os.environ["STEERMAP_CREATED_AT"]
    return parts


# ------------------------------------------------------------------ the parser
def build_parser() -> argparse.ArgumentParser:
    from .fit.config import SECTIONS as FIT_SECTIONS
    from .fit.config import FitConfig, StorageConfig, TargetBinding

    ap = argparse.ArgumentParser(prog="steermap-export", description="Fit and export steermap steering artifacts.")
    sub = ap.add_subparsers(dest="command", required=True)

    f = sub.add_parser(
        "fit",
        help="fit DiMaS or a linear baseline from an input file",
        description="Fit one artifact. Options: steermap_export.fit.config (docs/exporter.md).",
    )
    f.add_argument("--input", required=True, help=".npz, directory of .npy, or .safetensors (docs/exporter.md)")
    f.add_argument("--output", required=True)
    f.add_argument("--progress", type=argtype(parse_bool), nargs="?", const=True, default=True, metavar="BOOL")
    _add_config_args(f, FIT_SECTIONS, FitConfig)
    _add_aliases(f, {**_FIT_ALIASES, **_TARGET_ALIASES}, _FIT_SWITCHES)
    _alias(f, "--no-progress", "progress", action="store_const", const=False)
    f.add_argument(
        "--quiet", dest="progress", action="store_const", const=False, default=argparse.SUPPRESS, help="no progress bar"
    )
    f.set_defaults(func=_cmd_fit)

    c = sub.add_parser("convert-legacy", help="convert an authors' FM_steering_vecs_OT_*.pt file")
    c.add_argument("legacy", metavar="IN.pt")
    c.add_argument("--direction", required=True, choices=["decrease", "increase"])
    c.add_argument("--output", required=True)
    c.add_argument("--feature", default=argparse.SUPPRESS, help="default: inferred from the file name")
    c.add_argument("--alpha", type=float, default=argparse.SUPPRESS, help="default artifact alpha (default: 0.5)")
    _add_config_args(c, {"target": TargetBinding, "storage": StorageConfig}, skip=("storage.targets",))
    _add_aliases(c, _TARGET_ALIASES, {"--store-plan": ("storage.plan", True)})
    c.set_defaults(func=_cmd_convert)

    s = sub.add_parser("synth", help="write synthetic input data with known structure")
    s.add_argument("--output", required=True, help="path ending in .npz, or a directory")
    s.add_argument("--d", type=int, default=16)
    s.add_argument("--num-steps", type=int, default=3)
    s.add_argument("--suites", type=int, default=2)
    s.add_argument("--tasks-per-suite", type=int, default=2)
    s.add_argument("--episodes-per-task", type=int, default=6)
    s.add_argument("--frames", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=_cmd_synth)
    _add_sweep(sub)
    _register_lerobot(sub)
    return ap


#: the sweep's axis flags: flag -> grid option (comma-separated values)
_SWEEP_AXES = {
    "feature": "feature",
    "direction": "direction",
    "layer": "layer",
    "method": "method",
    "solver": "solver.name",
    "tau": "tails.tau",
    "alpha": "alpha",
}


def _add_sweep(sub) -> None:
    w = sub.add_parser(
        "sweep",
        help="fit a grid of artifacts (features x directions x layers x methods x solvers ...)",
        description="Fit one artifact per grid cell into OUT/cells/ and write OUT/index.json and "
        "OUT/index.csv (docs/sweeps.md). Axis values are comma-separated; --grid FILE (JSON or TOML) "
        "and --set add axes or fixed options.",
    )
    w.add_argument("--input", required=True, help="input file (as for fit); with a layer axis a path with {layer}")
    w.add_argument("--output", required=True, metavar="OUT", help="output folder")
    w.add_argument("--grid", metavar="FILE", help='JSON/TOML: {"grid": {option: [values]}, "base": {option: value}}')
    for flag, opt in _SWEEP_AXES.items():
        w.add_argument(f"--{flag}", dest=f"axis:{opt}", metavar="V1,V2", help=f"values of {opt}")
    w.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="OPTION=V1[,V2]",
        help="any other fit option (gate.C=0.05,0.1; seed=0,1; storage.plan=true): one value fixes it, more make an axis",
    )
    w.add_argument("--executor", choices=("local", "ray"), default="local")
    w.add_argument("--jobs", type=int, default=None, help="local executor: worker processes (default: the CPU count)")
    w.add_argument("--ray-address", default=None, help="ray: the cluster address (default: start or join a local one)")
    w.add_argument("--resume", action="store_true", help="keep cells whose artifact and record are already there")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(func=_cmd_sweep)


def _sweep_value(s: str):
    """One comma-separated value: a JSON scalar (1, 0.25, true, null) or else the string."""
    try:
        v = json.loads(s)
    except ValueError:
        return s
    return v if not isinstance(v, (dict, list)) else s


def _cmd_sweep(a) -> int:
    from .fit.sweep import load_grid, run_sweep

    grid, base = load_grid(a.grid) if a.grid else ({}, {})
    grid, base = dict(grid), dict(base)
    given = [(k.split(":", 1)[1], v) for k, v in vars(a).items() if k.startswith("axis:") and v is not None]
    for item in a.set:
        if "=" not in item:
            raise ExportError("invalid_argument", f"--set takes OPTION=VALUES, got {item!r}")
        k, v = item.split("=", 1)
        given.append((k.strip(), v))
    for opt, text in given:
        values = [_sweep_value(x.strip()) for x in text.split(",") if x.strip()]
        if not values:
            raise ExportError("invalid_argument", f"no values for {opt}")
        base.pop(opt, None)
        if len(values) == 1 and opt not in _SWEEP_AXES.values():
            base[opt] = values[0]
        else:
            grid[opt] = values
    if os.environ.get("STEERMAP_CREATED_AT") and "storage.created_at" not in base:
        base["storage.created_at"] = os.environ["STEERMAP_CREATED_AT"]

    rows = run_sweep(
        a.input,
        grid,
        a.output,
        base=base,
        executor=a.executor,
        jobs=a.jobs,
        ray_address=a.ray_address,
        resume=a.resume,
        progress=not a.quiet,
    )
    bad = [r for r in rows if r["status"] != "ok"]
    for r in bad:
        print(f"{r['cell']}: error[{r['error_code']}]: {r['error_message']}", file=sys.stderr)
    print(f"wrote {len(rows) - len(bad)} of {len(rows)} artifacts and the index to {a.output} ({len(bad)} failed)")
    return 0


def _register_lerobot(sub) -> None:
    """`record` and `eval` need the `lerobot` extra; without it they explain how to get it."""
    try:
        from .lerobot.cli import register
    except ImportError as e:  # torch/lerobot/mujoco not installed, or an unsupported LeRobot
        why = str(e)
        for name, text in (
            ("record", "record LeRobot rollouts with activations"),
            ("eval", "evaluate baseline vs steered rollouts"),
        ):
            p = sub.add_parser(name, help=f"{text} (needs: pip install 'steermap-export[lerobot]')")
            p.set_defaults(func=lambda _a, why=why: _missing_lerobot(why))
        return
    register(sub)


def _missing_lerobot(why: str) -> int:
    raise ExportError("missing_dependency", f"{why}\ninstall the extra: pip install 'steermap-export[lerobot]'")


# ------------------------------------------------------------------ commands
def _summary(art, path) -> str:
    man = art.manifest
    prov = man["provenance"]
    acc = [a for a in prov.get("gate_accuracy") or [] if a is not None]
    s = (
        f"wrote {path}: {man['method']} {man['feature']['name']} {man['feature']['direction']}, "
        f"{man['target']['num_steps']} steps, d={man['target']['hidden_size']}"
    )
    if acc:
        s += f", gate accuracy ({prov.get('gate_accuracy_kind')}) mean {sum(acc) / len(acc):.3f}"
    sol = prov.get("solver") or {}
    if man["method"] == "dimas" and sol.get("converged") is not None:
        s += (
            f", solver {sol.get('name')} converged={sol.get('converged')} "
            f"marginal_error={sol.get('marginal_error'):.2e}"
        )
    return s


def _cmd_fit(a) -> int:
    from .fit import fit_artifact, write_artifact
    from .fit.config import FitConfig, build

    cfg = build(FitConfig, _config_parts(a))
    art = fit_artifact(a.input, cfg, progress=a.progress)
    back = write_artifact(a.output, art)
    print(_summary(back, a.output))
    return 0


def _cmd_convert(a) -> int:
    from .fit import StorageConfig, TargetBinding, convert_legacy, write_artifact

    parts = _config_parts(a)
    target, storage = TargetBinding(**parts.get("target", {})), StorageConfig(**parts["storage"])
    if not target.policy_id or not target.policy_type:
        raise ExportError("invalid_argument", "convert-legacy needs --target.policy_id and --target.policy_type")
    art = convert_legacy(
        a.legacy,
        a.direction,
        target=target,
        storage=storage,
        feature=parts.get("feature"),
        alpha=parts.get("alpha", 0.5),
    )
    back = write_artifact(a.output, art)
    print(_summary(back, a.output))
    return 0


def _cmd_synth(a) -> int:
    from .data import make_synthetic, save_input

    data = make_synthetic(
        d=a.d,
        num_steps=a.num_steps,
        n_suites=a.suites,
        tasks_per_suite=a.tasks_per_suite,
        episodes_per_task=a.episodes_per_task,
        frames=a.frames,
        seed=a.seed,
    )
    p = save_input(a.output, data)
    print(f"wrote {p}: {data.num_rows} rows, d={data.hidden_size}, {data.num_steps} steps")
    return 0


def report_error(e) -> int:
    """Print ``error[<code>]: <message>`` (the convention of both CLIs) and return exit status 1."""
    print(f"error[{e.code}]: {e.message}", file=sys.stderr)
    return 1


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from .reference import SteermapError

    try:
        return int(a.func(a) or 0)
    except (ExportError, SteermapError) as e:
        return report_error(e)
    except KeyboardInterrupt:
        print("interrupted; no artifact written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""Fit a steering artifact (DiMaS or a linear baseline) from exporter inputs.

Library API::

    from steermap_export.fit import fit_artifact, write_artifact
    art = fit_artifact("data.npz", feature="speed", direction="decrease",
                       method="dimas", solver="pot-lowrank")
    write_artifact("speed-down.steer.safetensors", art)   # atomic, re-read + validated

Everything that can be checked is checked before the first solve (names,
ranges, shapes, finiteness, tail sizes, gate classes), so bad input fails in
seconds with an :class:`~steermap_export.errors.ExportError`.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .baselines import fit_ridge, mean_difference, regression_target
from .dataset import StepData, load_input
from .errors import ExportError
from .features import Feature, resolve_feature
from .gate import LinearGate, check_gate_inputs, fit_gate
from .splits import Split, Tails, apply_tails, compute_tails, make_split
from .transport import Plan, check_solver, solve

__all__ = ["fit_artifact", "write_artifact", "parse_steps", "METHODS", "DIRECTIONS", "DEFAULT_ALPHA",
           "plan_tensors", "dimas_step_tensors", "json_safe"]

METHODS = ("dimas", "mean-difference", "regression")
DIRECTIONS = ("decrease", "increase")
AGGREGATIONS = ("per-token", "majority", "token-mean")
STORAGE_DTYPES = ("f32", "f16", "bf16")
ACTIVATION_DTYPES = ("f32", "f16", "bf16")
#: default artifact alpha: the paper's 0.5 for DiMaS; the baselines are applied fully.
DEFAULT_ALPHA = {"dimas": 0.5, "mean-difference": 1.0, "regression": 1.0}
EXPORTER = "steermap-export"


def json_safe(x):
    """Convert numpy scalars/arrays to JSON types; non-finite floats become None."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        f = float(x)
        return f if math.isfinite(f) else None
    return x


def parse_steps(steps, num_steps: int) -> list[int]:
    """``"all"``, ``None``, ``"0,1,4"`` or a list of ints -> sorted unique step indices."""
    if steps is None or (isinstance(steps, str) and steps.strip().lower() == "all"):
        return list(range(num_steps))
    if isinstance(steps, str):
        try:
            steps = [int(s) for s in steps.split(",") if s.strip() != ""]
        except ValueError:
            raise ExportError("step_mismatch", f"steps must be 'all' or comma-separated integers, got {steps!r}") from None
    try:
        out = sorted({int(s) for s in steps})
    except (TypeError, ValueError):
        raise ExportError("step_mismatch", f"steps must be integers, got {steps!r}") from None
    if not out:
        raise ExportError("step_mismatch", "no steps selected")
    bad = [s for s in out if not 0 <= s < num_steps]
    if bad:
        raise ExportError("step_mismatch", f"steps {bad} are not in the input (it has steps 0..{num_steps - 1})")
    return out


def _check_unit_interval(name, v, lo_open=False, hi_open=False):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ExportError("invalid_argument", f"{name} must be a number, got {v!r}") from None
    ok = math.isfinite(f) and (f > 0 if lo_open else f >= 0) and (f < 1 if hi_open else f <= 1)
    if not ok:
        raise ExportError("invalid_argument", f"{name} = {v!r} is outside its allowed range")
    return f


# ------------------------------------------------------------------ tensors
def plan_tensors(m: int, plan: Plan) -> dict:
    p = f"steps.{m}."
    pl = plan.astype(np.float32)
    if pl.kind == "dense":
        return {p + "plan.dense": pl.dense}
    if pl.kind == "low-rank":
        return {p + "plan.q": pl.q, p + "plan.r": pl.r, p + "plan.g": pl.g.reshape(-1)}
    return {
        p + "plan.rows": np.ascontiguousarray(pl.rows, dtype=np.int64),
        p + "plan.cols": np.ascontiguousarray(pl.cols, dtype=np.int64),
        p + "plan.values": pl.values,
    }


def _round_to(x, dtype: str) -> np.ndarray:
    """Values exactly as they will be stored (f32 / f16 / bf16), as float64."""
    from .reference import to_half
    from .reference.halfprec import BF16Array

    v = to_half(np.asarray(x, dtype=np.float64).astype(np.float32), dtype)
    return (v.to_float32() if isinstance(v, BF16Array) else np.asarray(v, dtype=np.float32)).astype(np.float64)


def dimas_step_tensors(m: int, source, plan: Plan, targets, *, store_plan: bool, store_targets: bool,
                       dtype: str = "f32") -> tuple[dict, np.ndarray]:
    """``steps.{m}.source/image[/target][/plan.*]`` for a plan oriented source rows x target cols.

    Images are the barycentric projection computed in f64 from the plan and
    targets *as stored* (f32 plan, ``dtype`` targets), so that §4.4 deep
    validation re-derives them within its tolerance. Returns (tensors, images).
    """
    from .reference import builder

    if store_plan:
        t_used = _round_to(targets, dtype)
        p_used = plan.astype(np.float32)
    else:
        t_used = np.asarray(targets, dtype=np.float64)
        p_used = plan
    images = p_used.barycentric(t_used)
    t = builder.dimas_tensors(m, source, images, targets if store_targets else None, dtype=dtype)
    if store_plan:
        t |= plan_tensors(m, plan)
    return t, images


def _disabled_step_tensors(m: int, d: int, method: str, threshold: float, plan_kind: str, store_targets: bool,
                           dtype: str) -> dict:
    """Tensors for a step the user did not select: a gate that never fires (w = 0, A = 0, B > bound)."""
    from .reference import builder

    bound = math.log(1.0 / threshold - 1.0)
    t = builder.gate_tensors(m, np.zeros(d), 0.0, platt=(0.0, max(1.0, bound + 1.0)))
    if method == "dimas":
        z = np.zeros((1, d))
        t |= builder.dimas_tensors(m, z, z, z if store_targets else None, dtype=dtype)
        if plan_kind != "none":
            one = np.ones((1, 1))
            pl = {"dense": Plan("dense", (1, 1), dense=one),
                  "low-rank": Plan("low-rank", (1, 1), q=one, r=one, g=np.ones(1)),
                  "sparse": Plan("sparse", (1, 1), rows=np.zeros(1, np.int64), cols=np.zeros(1, np.int64),
                                 values=np.ones(1))}[plan_kind]
            t |= plan_tensors(m, pl)
    elif method == "mean-difference":
        t |= builder.mean_difference_tensors(m, np.zeros(d))
    else:
        e0 = np.zeros(d)
        e0[0] = 1.0
        t |= builder.regression_tensors(m, e0, 0.0, 0.0)
    return t


_PLAN_KIND = {"pot-lowrank": "low-rank", "emd": "sparse", "sinkhorn": "dense"}


@dataclass
class _Prepared:
    data: StepData
    split: Split
    feature: Feature
    phi: np.ndarray
    tails: Tails
    src_idx: np.ndarray  # indices into train rows
    tgt_idx: np.ndarray
    test_src: np.ndarray  # indices into all rows
    test_tgt: np.ndarray
    ot_src: np.ndarray  # (sub)samples used for OT, indices into train rows
    ot_tgt: np.ndarray


def fit_artifact(
    data,
    *,
    feature="speed",
    feature_definition: str | None = None,
    direction: str = "decrease",
    method: str = "dimas",
    solver: str = "pot-lowrank",
    solver_params: dict | None = None,
    steps="all",
    tau: float = 0.25,
    low_rule: str = "lt",
    alpha: float | None = None,
    split="all",
    split_args: dict | None = None,
    success_only: bool = True,
    store_plan: bool = False,
    store_targets: bool | None = None,
    storage_dtype: str = "f32",
    max_tail_samples: int | None = None,
    min_tail_samples: int = 10,
    gate_C: float = 0.1,
    gate_cv: int = 5,
    gate_threshold: float = 0.5,
    gate_oof_accuracy: bool = True,
    aggregation: str = "per-token",
    ridge_alpha: float = 1.0,
    ridge_standardize: bool = False,
    policy_id: str | None = None,
    policy_type: str | None = None,
    hook: str | None = None,
    layer: int | None = None,
    tokens=None,
    activation_dtype: str | None = None,
    created_at: str | None = None,
    data_description=None,
    seed: int = 0,
    progress: bool = False,
):
    """Fit one artifact (one direction, one method, every selected step).

    ``data``: a :class:`StepData` or a path for :func:`load_input`.
    ``feature``: ``"speed"``, ``"z-displacement"``, another registered name, or a
    callable ``phi(action[N, A]) -> [N]``. ``split``: a :class:`Split` or a setting
    name of :data:`steermap_export.splits.SETTINGS` with ``split_args``.
    Unselected steps are exported with a gate that never fires (listed in
    ``provenance.disabled_steps``) so that ``num_steps`` stays the policy's M.
    Returns a validated :class:`steermap_export.reference.Artifact`.
    """
    from .reference import Artifact, builder, decode, encode, validate_deep

    # ---- 1. names and options (no data touched yet)
    if method not in METHODS:
        raise ExportError("unknown_method", f"unknown method {method!r}; known: {', '.join(METHODS)}")
    if direction not in DIRECTIONS:
        raise ExportError("invalid_argument", f"direction must be one of {DIRECTIONS}, got {direction!r}")
    feat = resolve_feature(feature, feature_definition)
    solver_p = check_solver(solver, solver_params) if method == "dimas" else None
    if aggregation not in AGGREGATIONS:
        raise ExportError("invalid_argument", f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    if storage_dtype not in STORAGE_DTYPES:
        raise ExportError("invalid_argument", f"storage_dtype must be one of {STORAGE_DTYPES}, got {storage_dtype!r}")
    if not (isinstance(tau, numbers.Real) and 0 < float(tau) <= 0.5):
        raise ExportError("invalid_argument", f"tau must be in (0, 0.5], got {tau!r}")
    alpha = DEFAULT_ALPHA[method] if alpha is None else _check_unit_interval("alpha", alpha)
    gate_threshold = _check_unit_interval("gate_threshold", gate_threshold, True, True)
    if not (isinstance(gate_C, numbers.Real) and gate_C > 0):
        raise ExportError("invalid_argument", f"gate_C must be > 0, got {gate_C!r}")
    if not (isinstance(gate_cv, numbers.Integral) and gate_cv >= 2):
        raise ExportError("invalid_argument", f"gate_cv must be an integer >= 2, got {gate_cv!r}")
    if not (isinstance(min_tail_samples, numbers.Integral) and min_tail_samples >= 1):
        raise ExportError("invalid_argument", "min_tail_samples must be an integer >= 1")
    if max_tail_samples is not None and not (isinstance(max_tail_samples, numbers.Integral) and max_tail_samples >= 1):
        raise ExportError("invalid_argument", "max_tail_samples must be a positive integer or None")
    if store_targets is None:
        store_targets = bool(store_plan)
    if store_plan and not store_targets:
        raise ExportError("invalid_argument", "a stored plan needs the target samples (store_targets=True), spec §4.1")

    # ---- 2. data
    if not isinstance(data, StepData):
        data = load_input(data)
    data.validate()
    meta = data.meta
    policy_id = policy_id or meta.get("policy_id")
    policy_type = policy_type or meta.get("policy_type")
    hook = hook or meta.get("hook")
    for nm, v in (("policy_id", policy_id), ("policy_type", policy_type), ("hook", hook)):
        if not isinstance(v, str) or not v:
            raise ExportError("invalid_argument", f"{nm} is required (pass it or put it in the input's meta)")
    if layer is None:
        layer = meta.get("layer")
    if layer is not None and not (isinstance(layer, numbers.Integral) and not isinstance(layer, bool)):
        raise ExportError("invalid_argument", f"layer must be an integer or None, got {layer!r}")
    tokens = list(tokens if tokens is not None else meta.get("tokens", [0]))
    if (not tokens or any(not isinstance(t, numbers.Integral) or isinstance(t, bool) or t < 0 for t in tokens)
            or any(b <= a for a, b in zip(tokens, tokens[1:]))):
        raise ExportError("invalid_argument", f"tokens must be a non-empty strictly increasing list of uints, got {tokens!r}")
    activation_dtype = activation_dtype or meta.get("activation_dtype") or data.activation_dtype()
    if activation_dtype not in ACTIVATION_DTYPES:
        raise ExportError("invalid_argument", f"activation_dtype must be one of {ACTIVATION_DTYPES}")
    M, d = data.num_steps, data.hidden_size
    fit_steps = parse_steps(steps, M)

    # ---- 3. split, feature, tails, sizes
    if isinstance(split, Split):
        sp = split
        if sp.train.shape != (data.num_rows,):
            raise ExportError("shape_mismatch", "split masks do not match the input's rows")
    else:
        sp = make_split(data, split, success_only=success_only, **(split_args or {}))
    phi_all = feat(data.action)
    train_rows = np.flatnonzero(sp.train)
    phi = phi_all[train_rows]
    tails = compute_tails(phi, tau, low_rule)
    src_idx, tgt_idx = (tails.high, tails.low) if direction == "decrease" else (tails.low, tails.high)
    check_gate_inputs(len(src_idx), len(tgt_idx), gate_cv)
    need = max(int(min_tail_samples), 1)
    for nm, idx in (("source", src_idx), ("target", tgt_idx)):
        if len(idx) < need:
            raise ExportError(
                "too_few_samples",
                f"the {nm} tail has {len(idx)} training rows, fewer than min_tail_samples={need} "
                f"(tau={tau}, q_low={tails.q_low:.6g}, q_high={tails.q_high:.6g}, {len(train_rows)} training rows)",
            )
    test_rows = np.flatnonzero(sp.test)
    tl, th = apply_tails(phi_all[test_rows], tails.q_low, tails.q_high, low_rule)
    test_src, test_tgt = (test_rows[th], test_rows[tl]) if direction == "decrease" else (test_rows[tl], test_rows[th])
    rng = np.random.default_rng(seed)

    def sub(idx):
        if max_tail_samples is None or len(idx) <= max_tail_samples:
            return idx
        return np.sort(rng.choice(idx, size=max_tail_samples, replace=False))

    if method == "dimas":
        ot_high, ot_low = sub(tails.high), sub(tails.low)
    else:
        ot_high, ot_low = tails.high, tails.low
    plan_kind = _PLAN_KIND[solver] if (method == "dimas" and store_plan) else "none"

    # ---- 4. per-step fitting
    tensors: dict = {}
    per_step = []
    gate_acc, gate_train_acc, n_src, n_tgt = [], [], [], []
    it = fit_steps
    if progress:
        from tqdm import tqdm

        it = tqdm(fit_steps, desc=f"fit {method}", unit="step")
    for m in it:
        X = np.asarray(data.hidden[m][train_rows], dtype=np.float64)
        gate = fit_gate(X[src_idx], X[tgt_idx], C=gate_C, cv=gate_cv, seed=seed, threshold=gate_threshold,
                        oof_accuracy=gate_oof_accuracy and not sp.has_test)
        tensors |= builder.gate_tensors(m, gate.weight, gate.bias, platt=(gate.A, gate.B))
        if sp.has_test:
            Xh = data.hidden[m]
            acc = gate.accuracy(np.asarray(Xh[test_src], np.float64), np.asarray(Xh[test_tgt], np.float64),
                                gate_threshold)
        else:
            acc = gate.oof_accuracy
        gate_acc.append(acc)
        gate_train_acc.append(gate.train_accuracy)
        step_info = {"step": m}
        if method == "dimas":
            res = solve(solver, X[ot_high], X[ot_low], solver_p)  # rows = high tail (the authors' orientation)
            if direction == "decrease":
                plan, src, tgt = res.plan, X[ot_high], X[ot_low]
            else:
                plan, src, tgt = res.plan.transpose(), X[ot_low], X[ot_high]
            t, _ = dimas_step_tensors(m, src, plan, tgt, store_plan=store_plan, store_targets=store_targets,
                                      dtype=storage_dtype)
            tensors |= t
            info = {k: v for k, v in res.info.items() if k not in ("solver", "params")}
            step_info.update(info)
            n_src.append(len(src))
            n_tgt.append(len(tgt))
        elif method == "mean-difference":
            shift = mean_difference(X[src_idx], X[tgt_idx])
            tensors |= builder.mean_difference_tensors(m, shift)
            step_info["shift_norm"] = float(np.linalg.norm(shift))
            n_src.append(len(src_idx))
            n_tgt.append(len(tgt_idx))
        else:
            w, b = fit_ridge(X, phi, alpha=ridge_alpha, standardize=ridge_standardize)
            s_star = regression_target(direction, tails.q_low, tails.q_high)
            tensors |= builder.regression_tensors(m, w, b, s_star)
            pred = X @ w + b
            ss = float(np.sum((phi - phi.mean()) ** 2))
            step_info["r2_train"] = 1.0 - float(np.sum((phi - pred) ** 2)) / ss if ss > 0 else None
            n_src.append(len(src_idx))
            n_tgt.append(len(tgt_idx))
        per_step.append(step_info)
    disabled = [m for m in range(M) if m not in fit_steps]
    for m in disabled:
        tensors |= _disabled_step_tensors(m, d, method, gate_threshold, plan_kind, store_targets, storage_dtype)

    # ---- 5. manifest
    if method == "dimas":
        solver_prov = {
            "name": solver,
            "params": solver_p,
            "iterations": [s.get("iterations") for s in per_step],
            "converged": all(bool(s.get("converged")) for s in per_step),
            "marginal_error": max(float(s.get("marginal_error", 0.0)) for s in per_step),
            "orientation": "solved with the high tail as rows, low tail as columns"
            + ("" if direction == "decrease" else "; plan transposed (column normalisation)"),
            "per_step": per_step,
        }
    elif method == "mean-difference":
        solver_prov = {"name": "mean-difference", "params": {}, "per_step": per_step}
    else:
        solver_prov = {"name": "ridge", "params": {"alpha": ridge_alpha, "standardize": ridge_standardize,
                                                    "fit_on": "all training rows", "s_star": "q_low" if direction == "decrease" else "q_high"},
                       "per_step": per_step}
    acc_kind = ("held-out split rows" if sp.has_test else
                (f"out-of-fold ({gate_cv}-fold CV of the training tails)" if gate_oof_accuracy else None))
    prov = {
        "exporter": EXPORTER,
        "exporter_version": __version__,
        "solver": solver_prov,
        "samples": {"source": n_src, "target": n_tgt, "train_rows": int(len(train_rows)),
                    "train_tail_low": int(len(tails.low)), "train_tail_high": int(len(tails.high)),
                    "held_out_source": int(len(test_src)), "held_out_target": int(len(test_tgt))},
        "gate_accuracy": gate_acc,
        "gate_accuracy_kind": acc_kind,
        "gate_train_accuracy": gate_train_acc,
        "gate": {"model": f"SVC(kernel='linear', C={gate_C})",
                 "calibration": f"CalibratedClassifierCV(method='sigmoid', ensemble=False, cv=StratifiedKFold({gate_cv}, shuffle=True, random_state={seed}))",
                 "labels": "1 = source tail"},
        "tails": {"rule": ("phi <= q_low" if low_rule == "le" else "phi < q_low") + " | phi > q_high",
                  "quantiles": "numpy.quantile (linear) on the training rows"},
        "data": {"split": sp.info, "description": data_description if data_description is not None
                 else meta.get("description"), "num_rows": data.num_rows},
        "fitted_steps": fit_steps,
        "disabled_steps": disabled,
        "seed": seed,
    }
    if max_tail_samples is not None:
        prov["samples"]["max_tail_samples"] = int(max_tail_samples)
    man = builder.new_manifest(
        policy_id=policy_id, policy_type=policy_type, hook=hook, hidden_size=d, num_steps=M, tokens=tokens,
        feature_name=feat.name, feature_definition=feat.definition, tau=float(tau), q_low=tails.q_low,
        q_high=tails.q_high, direction=direction, method=method, alpha=alpha, calibration="platt",
        threshold=gate_threshold, aggregation=aggregation, plan=plan_kind, target_samples=bool(store_targets),
        activation_dtype=activation_dtype, layer=layer, half_precision=storage_dtype != "f32",
        created_at=created_at, provenance=json_safe(prov),
    )
    art = Artifact(man, tensors)
    out = decode(encode(art))  # the reader's own checks
    if plan_kind != "none":
        validate_deep(out)
    return art


def write_artifact(path, artifact, *, deep: bool | None = None):
    """Atomically write ``artifact``, read it back, decode and (when a plan is stored) deep-validate.

    Returns the decoded artifact. Nothing is left at ``path`` if writing fails.
    """
    from .reference import read_file, validate_deep, write_file

    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    write_file(path, artifact)
    back = read_file(path)
    if deep is None:
        deep = back.manifest.get("method") == "dimas" and back.manifest.get("map", {}).get("plan", "none") != "none"
    if deep:
        validate_deep(back)
    return back

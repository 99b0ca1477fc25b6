"""The fit driver: prepare the data, fit every selected step, finalize the artifact.

Library API::

    from steermap_export.fit import FitConfig, fit_artifact, write_artifact
    cfg = FitConfig(direction="decrease", method="dimas", solver=SolverConfig("emd"))
    art = fit_artifact("data.npz", cfg)          # or fit_artifact(data, direction=..., solver=...)
    write_artifact("speed-down.steer.safetensors", art)   # atomic, re-read + validated

Everything that can be checked is checked before the first solve (names, ranges in
:class:`FitConfig`; shapes, finiteness, tail sizes, gate classes in :func:`prepare`), so bad
input fails in seconds with an :class:`~steermap_export.errors.ExportError`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import pickle
import warnings
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from .._util import parse_ints
from ..data import Feature, StepData, load_input
from ..errors import ExportError
from ..reference import builder
from .config import ACTIVATION_DTYPES, FitConfig
from .finalize import ResolvedTarget, finalize
from .gate import check_gate_inputs, fit_gate
from .methods import STEP_FITTERS, StepFit
from .provenance import fit_provenance
from .splits import Split, make_split
from .tails import Tails, apply_tails, compute_tails
from .transport import PLAN_KINDS

__all__ = [
    "Prepared",
    "cpu_count",
    "end_with_parent",
    "fit_artifact",
    "limit_threads",
    "parse_steps",
    "pool_of",
    "prepare",
    "process_context",
    "resolve_jobs",
]


def parse_steps(steps, num_steps: int) -> list[int]:
    """``"all"``, ``None``, ``"0,1,4"`` or a list of ints -> sorted unique step indices."""
    if steps is None or (isinstance(steps, str) and steps.strip().lower() == "all"):
        return list(range(num_steps))
    if isinstance(steps, str):
        try:
            steps = parse_ints(steps)
        except ValueError:
            raise ExportError(
                "step_mismatch", f"steps must be 'all' or comma-separated integers, got {steps!r}"
            ) from None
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


@dataclass
class Prepared:
    """The data of one fit, cut into tails, before any step is fitted."""

    data: StepData
    target: ResolvedTarget
    steps: list[int]  # the fitted steps
    split: Split
    feature: Feature
    train_rows: np.ndarray  # indices into all rows
    phi: np.ndarray  # feature of the training rows
    tails: Tails
    src_idx: np.ndarray  # indices into train rows
    tgt_idx: np.ndarray
    test_src: np.ndarray  # indices into all rows
    test_tgt: np.ndarray
    ot_high: np.ndarray  # (sub)samples used for OT, indices into train rows
    ot_low: np.ndarray
    plan_kind: str
    solver_params: dict | None


def resolve_target(cfg: FitConfig, data: StepData) -> ResolvedTarget:
    """The target binding with the input's ``meta`` filling what the config leaves unset."""
    t, meta = cfg.target, data.meta
    policy_id = t.policy_id or meta.get("policy_id")
    policy_type = t.policy_type or meta.get("policy_type")
    hook = t.hook or meta.get("hook")
    for nm, v in (("policy_id", policy_id), ("policy_type", policy_type), ("hook", hook)):
        if not isinstance(v, str) or not v:
            raise ExportError("invalid_argument", f"{nm} is required (pass it or put it in the input's meta)")
    layer = meta.get("layer") if t.layer is None else t.layer
    if layer is not None and not (isinstance(layer, numbers.Integral) and not isinstance(layer, bool)):
        raise ExportError("invalid_argument", f"layer must be an integer or None, got {layer!r}")
    tokens = list(t.tokens if t.tokens is not None else meta.get("tokens", [0]))
    if (
        not tokens
        or any(not isinstance(k, numbers.Integral) or isinstance(k, bool) or k < 0 for k in tokens)
        or any(b <= a for a, b in zip(tokens, tokens[1:], strict=False))
    ):
        raise ExportError(
            "invalid_argument", f"tokens must be a non-empty strictly increasing list of uints, got {tokens!r}"
        )
    activation_dtype = t.activation_dtype or meta.get("activation_dtype") or data.activation_dtype()
    if activation_dtype not in ACTIVATION_DTYPES:
        raise ExportError("invalid_argument", f"activation_dtype must be one of {ACTIVATION_DTYPES}")
    return ResolvedTarget(policy_id, policy_type, hook, layer, tokens, cfg.aggregation, activation_dtype)


def _resolve_split(cfg: FitConfig, data: StepData) -> Split:
    s = cfg.split
    if isinstance(s.setting, Split):
        if s.setting.train.shape != (data.num_rows,):
            raise ExportError("input_shape", "split masks do not match the input's rows")
        return s.setting
    return make_split(data, s.setting, success_only=s.success_only, **s.make_split_kwargs())


def _check_tail_sizes(cfg: FitConfig, src_idx, tgt_idx, tails: Tails, n_train: int) -> None:
    check_gate_inputs(len(src_idx), len(tgt_idx), cfg.gate.cv)
    need = max(int(cfg.tails.min_samples), 1)
    for nm, idx in (("source", src_idx), ("target", tgt_idx)):
        if len(idx) < need:
            raise ExportError(
                "too_few_samples",
                f"the {nm} tail has {len(idx)} training rows, fewer than min_tail_samples={need} "
                f"(tau={cfg.tails.tau}, q_low={tails.q_low:.6g}, q_high={tails.q_high:.6g}, {n_train} training rows)",
            )


def _ot_samples(cfg: FitConfig, tails: Tails) -> tuple[np.ndarray, np.ndarray]:
    """(high, low) tail rows for the OT: subsampled to ``tails.max_samples`` (DiMaS only).

    The draws are made high tail first, from ``default_rng(seed)``."""
    if cfg.method != "dimas":
        return tails.high, tails.low
    rng = np.random.default_rng(cfg.seed)
    cap = cfg.tails.max_samples

    def sub(idx):
        if cap is None or len(idx) <= cap:
            return idx
        return np.sort(rng.choice(idx, size=cap, replace=False))

    high = sub(tails.high)
    return high, sub(tails.low)


def prepare(data, cfg: FitConfig) -> Prepared:
    """Load and check ``data``, resolve the target, split, compute the feature and its tails."""
    if not isinstance(data, StepData):
        data = load_input(data)
    data.validate()
    target = resolve_target(cfg, data)
    steps = parse_steps(cfg.steps, data.num_steps)
    sp = _resolve_split(cfg, data)
    feat = cfg.feature_fn
    phi_all = feat(data.action)
    train_rows = np.flatnonzero(sp.train)
    phi = phi_all[train_rows]
    tails = compute_tails(phi, cfg.tails.tau, cfg.tails.low_rule)
    decrease = cfg.direction == "decrease"
    src_idx, tgt_idx = (tails.high, tails.low) if decrease else (tails.low, tails.high)
    _check_tail_sizes(cfg, src_idx, tgt_idx, tails, len(train_rows))
    test_rows = np.flatnonzero(sp.test)
    tl, th = apply_tails(phi_all[test_rows], tails.q_low, tails.q_high, cfg.tails.low_rule)
    test_src, test_tgt = (test_rows[th], test_rows[tl]) if decrease else (test_rows[tl], test_rows[th])
    ot_high, ot_low = _ot_samples(cfg, tails)
    plan_kind = PLAN_KINDS[cfg.solver.name] if (cfg.method == "dimas" and cfg.storage.plan) else "none"
    return Prepared(
        data,
        target,
        steps,
        sp,
        feat,
        train_rows,
        phi,
        tails,
        src_idx,
        tgt_idx,
        test_src,
        test_tgt,
        ot_high,
        ot_low,
        plan_kind,
        cfg.solver_params(),
    )


@dataclass
class GateFit:
    accuracy: float | None  # held-out (split) or out-of-fold accuracy
    train_accuracy: float | None
    iterations: list | None = None  # SVM iterations per fit (folds, then all rows)
    converged: bool | None = None


def _fit_step(m: int, prep: Prepared, cfg: FitConfig) -> tuple[dict, GateFit, StepFit]:
    """The gate and the method's map for step ``m``, with one BLAS thread: OpenBLAS's sums depend
    on its thread count (POT's cost matrix differs in the last bit between 1 and 2 threads, enough
    to change an exact plan), so the artifact would depend on ``jobs`` otherwise."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_step_here(m, prep, cfg)


def _fit_step_here(m: int, prep: Prepared, cfg: FitConfig) -> tuple[dict, GateFit, StepFit]:
    X = np.asarray(prep.data.hidden[m][prep.train_rows], dtype=np.float64)
    has_test, threshold = prep.split.has_test, cfg.threshold
    gate = fit_gate(
        X[prep.src_idx],
        X[prep.tgt_idx],
        C=cfg.gate.C,
        cv=cfg.gate.cv,
        seed=cfg.seed,
        threshold=threshold,
        oof_accuracy=cfg.gate.oof_accuracy and not has_test,
        backend=cfg.gate.backend,
    )
    tensors = builder.gate_tensors(m, gate.weight, gate.bias, platt=(gate.A, gate.B))
    if has_test:
        Xh = prep.data.hidden[m]
        acc = gate.accuracy(
            np.asarray(Xh[prep.test_src], np.float64), np.asarray(Xh[prep.test_tgt], np.float64), threshold
        )
    else:
        acc = gate.oof_accuracy
    return (
        tensors,
        GateFit(acc, gate.train_accuracy, gate.iterations, gate.converged),
        STEP_FITTERS[cfg.method].fit_step(m, X, prep, cfg),
    )


def _disabled_step(m: int, prep: Prepared, cfg: FitConfig) -> dict:
    """Tensors for a step the user did not select: a gate that never fires (w = 0, A = 0, B > bound)."""
    d = prep.data.hidden_size
    bound = math.log(1.0 / cfg.threshold - 1.0)
    t = builder.gate_tensors(m, np.zeros(d), 0.0, platt=(0.0, max(1.0, bound + 1.0)))
    return t | STEP_FITTERS[cfg.method].disabled_tensors(m, d, cfg, prep.plan_kind)


@dataclass
class StepsResult:
    tensors: dict
    per_step: list  # provenance.solver.per_step
    gates: list  # GateFit per fitted step
    n_source: list
    n_target: list
    disabled: list  # the steps not fitted


def cpu_count() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


#: below this many tail values (rows x d) per step, ``jobs=None`` fits in this process: starting
#: a Python worker (numpy, scikit-learn, POT imports) costs more than such a step
AUTO_PARALLEL_MIN_VALUES = 1_000_000


def resolve_jobs(jobs: int | None, n_tasks: int, values_per_task: int | None = None) -> int:
    """Worker processes for ``n_tasks`` tasks: ``jobs``, at most one per task. ``None``: the CPU
    count, or 1 when the tasks are small (``values_per_task < AUTO_PARALLEL_MIN_VALUES``)."""
    if jobs is None:
        small = values_per_task is not None and values_per_task < AUTO_PARALLEL_MIN_VALUES
        jobs = 1 if small else cpu_count()
    return max(1, min(int(jobs), n_tasks))


def limit_threads(threads: int) -> None:
    """Give this worker process ``threads`` threads for the native solvers and gate
    (``STEERMAP_NUM_THREADS``, what their ``threads=0`` means; results do not depend on it),
    OpenMP and a not yet started Rayon pool. BLAS is pinned to one thread inside every step
    (:func:`_fit_step`), in the parent as in a worker."""
    os.environ["STEERMAP_NUM_THREADS"] = str(threads)
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)


def _slim(prep: Prepared, m: int) -> Prepared:
    """What one step's worker needs: ``prep`` with only step ``m``'s hidden states (and no feature)."""
    return dataclasses.replace(prep, data=_OneStep({m: prep.data.hidden[m]}), feature=None)


@dataclass
class _OneStep:
    hidden: dict  # {step: [N, d]}


def _step_worker(m: int, prep: Prepared, cfg: FitConfig, threads: int):
    """Runs in a worker process; ExportError does not survive pickling (its args are one string),
    so it travels as (code, message) and is raised again by the parent."""
    limit_threads(threads)
    try:
        return m, _fit_step(m, prep, cfg), None
    except ExportError as e:
        return m, None, (e.code, e.message)


def _picklable(obj) -> bool:
    try:
        pickle.dumps(obj)
    except Exception:  # noqa: BLE001 - a custom feature lambda, an open file in meta, ...
        return False
    return True


#: imported once by the fork server, so that a worker starts in milliseconds, not seconds
_PRELOAD = ["steermap_export.fit.fitter", "sklearn.svm", "sklearn.calibration", "ot"]


def end_with_parent(parent: int, poll_s: float = 1.0) -> None:
    """Pool initializer: end this worker process soon after the process ``parent`` is gone.

    A pool's workers notice a dead parent only between tasks, and a paper-sized step runs for
    minutes, so a fit killed with SIGTERM (a scheduler's cancel, ``kill``) would leave its
    workers computing for nobody. A daemon thread polls ``parent`` and exits the worker."""
    import threading
    import time

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            try:
                os.kill(parent, 0)
            except ProcessLookupError:
                os._exit(1)  # nothing to clean up: the results had nowhere to go
            except PermissionError:  # pragma: no cover - alive, another user's pid
                pass

    threading.Thread(target=watch, name="steermap-parent-watch", daemon=True).start()


def pool_of(jobs: int):
    """The step and sweep pools: ``jobs`` workers of :func:`process_context` that end with this
    process (:func:`end_with_parent`)."""
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(
        max_workers=jobs, mp_context=process_context(), initializer=end_with_parent, initargs=(os.getpid(),)
    )


def process_context():
    """The multiprocessing context of the step and sweep pools: ``forkserver`` where the OS has it
    (the workers fork from a clean single-threaded server that imported :data:`_PRELOAD`, so a
    native thread pool started here never reaches them), else ``spawn``."""
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")  # pragma: no cover - Windows


def _fit_steps_parallel(prep: Prepared, cfg: FitConfig, jobs: int, bar, done: dict) -> None:
    """Steps in ``jobs`` worker processes, into ``done``; each step's data goes to its worker."""
    from concurrent.futures import as_completed

    threads = max(1, cpu_count() // jobs)
    with pool_of(jobs) as pool:
        futures = [pool.submit(_step_worker, m, _slim(prep, m), cfg, threads) for m in prep.steps]
        try:
            for fut in as_completed(futures):
                m, out, err = fut.result()
                if err is not None:
                    raise ExportError(*err)
                done[m] = out
                bar.update(1)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def fit_steps(prep: Prepared, cfg: FitConfig, progress: bool = False) -> StepsResult:
    """Fit every selected step (in ``cfg.jobs`` processes), then add the never-firing ones.

    The steps are merged in step order whatever order they finish in, so the artifact does not
    depend on ``jobs``. ``progress``: a bar per step on stderr (only when it is a terminal)."""
    from tqdm import tqdm

    res = StepsResult({}, [], [], [], [], [])
    values = (len(prep.src_idx) + len(prep.tgt_idx)) * prep.data.hidden_size
    jobs = resolve_jobs(cfg.jobs, len(prep.steps), values)
    if jobs > 1 and not _picklable(cfg):  # a lambda feature: cannot reach a spawned worker
        jobs = 1
    with tqdm(
        total=len(prep.steps), desc=f"fit {cfg.method}", unit="step", disable=True if not progress else None
    ) as bar:
        done: dict = {}
        if jobs > 1:
            try:
                _fit_steps_parallel(prep, cfg, jobs, bar, done)
            except BrokenProcessPool as e:
                warnings.warn(
                    f"the step worker processes stopped ({e}); fitting the remaining steps in this process. "
                    "A script that fits with jobs != 1 needs the `if __name__ == '__main__':` guard "
                    "(its workers import it), or pass jobs=1",
                    RuntimeWarning,
                    stacklevel=3,
                )
        for m in prep.steps:
            if m not in done:
                done[m] = _fit_step(m, prep, cfg)
                bar.update(1)
    for m in prep.steps:
        gate_t, gate, step = done[m]
        res.tensors |= gate_t
        res.tensors |= step.tensors
        res.gates.append(gate)
        res.per_step.append({"step": m, **step.info})
        res.n_source.append(step.n_source)
        res.n_target.append(step.n_target)
    res.disabled = [m for m in range(prep.data.num_steps) if m not in prep.steps]
    for m in res.disabled:
        res.tensors |= _disabled_step(m, prep, cfg)
    return res


def fit_artifact(data, cfg: FitConfig | None = None, /, *, progress: bool = False, **kwargs):
    """Fit one artifact (one direction, one method, every selected step).

    ``data``: a :class:`~steermap_export.data.StepData` or a path for
    :func:`~steermap_export.data.load_input`. ``cfg``: a :class:`FitConfig`; or, for one
    release, the flat keywords of 0.1 (``feature=``, ``solver=``, ``gate_C=``, ...; see
    :meth:`FitConfig.from_kwargs`). Unselected steps are exported with a gate that never fires
    (listed in ``provenance.disabled_steps``) so that ``num_steps`` stays the policy's M.
    Returns a validated :class:`steermap_export.reference.Artifact`.
    """
    if cfg is None:
        cfg = FitConfig.from_kwargs(**kwargs)
    elif kwargs:
        raise TypeError("pass either a FitConfig or keyword options, not both")
    prep = prepare(data, cfg)
    res = fit_steps(prep, cfg, progress)
    d, tails = prep.data, prep.tails
    return finalize(
        res.tensors,
        target=prep.target,
        storage=cfg.storage,
        deep=prep.plan_kind != "none",
        provenance=fit_provenance(cfg, prep, res),
        hidden_size=d.hidden_size,
        num_steps=d.num_steps,
        feature_name=prep.feature.name,
        feature_definition=prep.feature.definition,
        tau=float(cfg.tails.tau),
        q_low=tails.q_low,
        q_high=tails.q_high,
        direction=cfg.direction,
        method=cfg.method,
        alpha=cfg.alpha_value,
        calibration="platt",
        threshold=cfg.threshold,
        plan=prep.plan_kind,
    )

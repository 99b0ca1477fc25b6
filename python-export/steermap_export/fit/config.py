"""What a fit is asked to do: frozen config dataclasses, checked before any data is touched.

:class:`FitConfig` holds the run-wide choices (method, direction, feature, steps, alpha, seed)
and one sub-config per concern. The ``steermap-export fit`` flags are generated from these
fields (``--gate.C``, ``--solver.name``, ``--target.tokens``, ...; see :mod:`steermap_export.cli`),
so a field's ``metadata["help"]`` is its command-line help. :class:`TargetBinding` and
:class:`StorageConfig` are shared with :func:`steermap_export.fit.legacy.convert_legacy`.

:meth:`FitConfig.from_kwargs` maps the flat keywords of ``fit_artifact(data, **kwargs)``
(``gate_C=``, ``solver=``, ``store_plan=``, ...) onto the config; that keyword facade is kept
for one release.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from ..data import resolve_feature
from ..errors import ExportError
from .gate import GATE_BACKENDS
from .splits import Split
from .transport import check_solver

__all__ = [
    "ACTIVATION_DTYPES",
    "AGGREGATIONS",
    "DEFAULT_ALPHA",
    "DIRECTIONS",
    "METHODS",
    "STORAGE_DTYPES",
    "FitConfig",
    "GateConfig",
    "RidgeConfig",
    "SolverConfig",
    "SplitConfig",
    "StorageConfig",
    "TailConfig",
    "TargetBinding",
]

METHODS = ("dimas", "mean-difference", "regression")
DIRECTIONS = ("decrease", "increase")
AGGREGATIONS = ("per-token", "majority", "token-mean")
STORAGE_DTYPES = ("f32", "f16", "bf16")
ACTIVATION_DTYPES = ("f32", "f16", "bf16")
#: default artifact alpha: the paper's 0.5 for DiMaS; the baselines are applied fully.
DEFAULT_ALPHA = {"dimas": 0.5, "mean-difference": 1.0, "regression": 1.0}


def _opt(default: Any = None, help: str = "", **cli) -> Any:
    """A dataclass field whose metadata carries its command-line help (and parser hints)."""
    return field(default=default, metadata={"help": help, **cli})


@dataclass(frozen=True)
class TargetBinding:
    """Where the artifact steers (manifest ``target`` + ``gate.aggregation``); unset fields
    come from the input's ``meta`` (fit) or the policy type's defaults (legacy)."""

    policy_id: str | None = _opt(help="policy id recorded in the manifest")
    policy_type: str | None = _opt(help="policy type, e.g. smolvla or pi05")
    hook: str | None = _opt(help="module path of the steered residual stream")
    layer: int | None = _opt(help="layer index (informative; negative counts from the end)")
    tokens: tuple[int, ...] | list[int] | None = _opt(help="selected token positions, e.g. 0 or 0,1,2")
    aggregation: str | None = _opt(help="per-token | majority | token-mean (default: per-token)", choices=AGGREGATIONS)
    activation_dtype: str | None = _opt(help="dtype of the policy's activations", choices=ACTIVATION_DTYPES)


@dataclass(frozen=True)
class StorageConfig:
    """What the artifact stores besides the map itself."""

    dtype: str = _opt(
        "f32", "dtype of source/image/target samples (f16/bf16 set requires=[half-precision])", choices=STORAGE_DTYPES
    )
    plan: bool = _opt(False, "store the transport plan and the target samples (enables validate --deep)")
    targets: bool | None = _opt(None, "store the target samples (default: with the plan)")
    created_at: str | None = _opt(
        help="RFC 3339 time for provenance (never taken from the clock; default: $STEERMAP_CREATED_AT)"
    )

    @property
    def store_targets(self) -> bool:
        return bool(self.plan) if self.targets is None else self.targets


@dataclass(frozen=True)
class TailConfig:
    """The source and target tails of the feature (DiMaS §3.2)."""

    tau: float = _opt(0.25, "tail mass: q_low = quantile(phi, tau), q_high = quantile(phi, 1 - tau)")
    low_rule: str = _opt(
        "lt", "low tail phi < q_low (authors' code, default) or phi <= q_low (paper's equation)", choices=("lt", "le")
    )
    min_samples: int = _opt(10, "fail unless each training tail has at least this many rows")
    max_samples: int | None = _opt(None, "subsample each tail for the OT (DiMaS only)")


@dataclass(frozen=True)
class GateConfig:
    """The per-step linear gate: SVC(kernel='linear', C) + Platt calibration (fit/gate.py)."""

    C: float = _opt(0.1, "SVM regularisation")
    cv: int = _opt(5, "calibration folds")
    threshold: float = _opt(0.5, "gate fires when the calibrated probability >= threshold, in (0, 1)")
    oof_accuracy: bool = _opt(True, "report the out-of-fold gate accuracy (the calibration's fold SVMs)")
    backend: str = _opt(
        "native", "native (Rust, steermap.ot) | sklearn (libsvm via scikit-learn)", choices=GATE_BACKENDS
    )


@dataclass(frozen=True)
class SolverConfig:
    """The optimal-transport solver (DiMaS only; fit/transport.py)."""

    name: str = _opt("lowrank", "lowrank (native, the paper's) | pot-lowrank | emd | pot-emd | sinkhorn | pot-sinkhorn")
    params: Mapping | None = _opt(None, "JSON object merged over the solver defaults, e.g. '{\"numItermax\": 1000}'")


@dataclass(frozen=True)
class RidgeConfig:
    """The regression baseline's ridge probe (fit/baselines.py)."""

    alpha: float = _opt(1.0, "ridge regularisation")
    standardize: bool = _opt(False, "fit on StandardScaler(h) and fold the scaler back (authors' OT script)")


@dataclass(frozen=True)
class SplitConfig:
    """Which rows train and which are held out (fit/splits.py, DiMaS §4.2)."""

    setting: str | Split = _opt("all", "all | episodes-one-task | episodes-suite | tasks-suite | cross-suite (or 1-4)")
    success_only: bool = _opt(True, "keep only rows of successful episodes")
    task: int | None = _opt(help="episodes-one-task: the task id")
    suite: str | None = _opt(help="episodes-suite / tasks-suite: restrict to this suite")
    train_suite: str | None = _opt(help="cross-suite: the training suite")
    test_suite: str | None = _opt(help="cross-suite: the held-out suite")
    train_episodes: float = _opt(0.8, "per task: count (>= 1) or fraction of training episodes")
    train_tasks: Any = _opt(0.5, "count, fraction, or comma-separated task ids")

    def make_split_kwargs(self) -> dict:
        """Keywords for :func:`steermap_export.fit.splits.make_split` (unset options left out)."""
        out = {
            k: getattr(self, k) for k in ("task", "suite", "train_suite", "test_suite") if getattr(self, k) is not None
        }
        out["train_episodes"] = self.train_episodes
        out["train_tasks"] = self.train_tasks
        return out


def _unit_interval(name, v, lo_open=False, hi_open=False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ExportError("invalid_argument", f"{name} must be a number, got {v!r}") from None
    ok = math.isfinite(f) and (f > 0 if lo_open else f >= 0) and (f < 1 if hi_open else f <= 1)
    if not ok:
        raise ExportError("invalid_argument", f"{name} = {v!r} is outside its allowed range")
    return f


@dataclass(frozen=True)
class FitConfig:
    """One fit: one method, one direction, every selected step.

    ``feature``: a registered name (``speed``, ``z-displacement``), a
    :class:`~steermap_export.data.Feature` or a callable ``phi(action[N, A]) -> [N]``.
    ``steps``: ``"all"`` or the steps to fit (the others get a gate that never fires).
    ``alpha``: the artifact's default interpolation (``None``: :data:`DEFAULT_ALPHA`).
    Construction checks every option (names, ranges) and raises
    :class:`~steermap_export.errors.ExportError`.
    """

    method: str = _opt("dimas", "dimas | mean-difference | regression")
    direction: str = _opt(
        "decrease", "steer the feature down (decrease) or up (increase)", choices=DIRECTIONS, required=True
    )
    feature: Any = _opt("speed", "speed | z-displacement")
    feature_definition: str | None = _opt(help="formula recorded for a custom feature")
    steps: Any = _opt("all", "all | comma-separated steps (others never fire)")
    alpha: float | None = _opt(None, "default alpha (default: 0.5 dimas, 1.0 baselines)")
    seed: int = _opt(0, "seed of the gate's folds and the tail subsampling")
    jobs: int | None = _opt(
        None,
        "steps fitted in parallel, one process each (default: the CPU count, 1 for small inputs); "
        "never changes the result",
    )
    data_description: str | None = _opt(help="recorded as provenance.data.description (default: the input's)")
    target: TargetBinding = field(default_factory=TargetBinding)
    storage: StorageConfig = field(default_factory=StorageConfig)
    tails: TailConfig = field(default_factory=TailConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    ridge: RidgeConfig = field(default_factory=RidgeConfig)
    split: SplitConfig = field(default_factory=SplitConfig)

    def __post_init__(self) -> None:
        # the order of the checks is the order of the messages a user sees; keep it stable
        if self.method not in METHODS:
            raise ExportError("unknown_method", f"unknown method {self.method!r}; known: {', '.join(METHODS)}")
        if self.direction not in DIRECTIONS:
            raise ExportError("invalid_argument", f"direction must be one of {DIRECTIONS}, got {self.direction!r}")
        resolve_feature(self.feature, self.feature_definition)
        self.solver_params()
        agg = self.aggregation
        if agg not in AGGREGATIONS:
            raise ExportError("invalid_argument", f"aggregation must be one of {AGGREGATIONS}, got {agg!r}")
        if self.storage.dtype not in STORAGE_DTYPES:
            raise ExportError(
                "invalid_argument", f"storage_dtype must be one of {STORAGE_DTYPES}, got {self.storage.dtype!r}"
            )
        self._check_numbers()
        if self.storage.plan and not self.storage.store_targets:
            raise ExportError(
                "invalid_argument", "a stored plan needs the target samples (store_targets=True), spec §4.1"
            )

    def _check_numbers(self) -> None:
        tau, g, t = self.tails.tau, self.gate, self.tails
        if not (isinstance(tau, numbers.Real) and 0 < float(tau) <= 0.5):
            raise ExportError("invalid_argument", f"tau must be in (0, 0.5], got {tau!r}")
        if self.alpha is not None:
            _unit_interval("alpha", self.alpha)
        _unit_interval("gate_threshold", g.threshold, True, True)
        if not (isinstance(g.C, numbers.Real) and g.C > 0):
            raise ExportError("invalid_argument", f"gate_C must be > 0, got {g.C!r}")
        if g.backend not in GATE_BACKENDS:
            raise ExportError("invalid_argument", f"gate backend must be one of {GATE_BACKENDS}, got {g.backend!r}")
        if not (isinstance(g.cv, numbers.Integral) and g.cv >= 2):
            raise ExportError("invalid_argument", f"gate_cv must be an integer >= 2, got {g.cv!r}")
        if not (isinstance(t.min_samples, numbers.Integral) and t.min_samples >= 1):
            raise ExportError("invalid_argument", "min_tail_samples must be an integer >= 1")
        if self.jobs is not None and not (
            isinstance(self.jobs, numbers.Integral) and not isinstance(self.jobs, bool) and self.jobs >= 1
        ):
            raise ExportError("invalid_argument", f"jobs must be an integer >= 1 or None, got {self.jobs!r}")
        if t.max_samples is not None and not (isinstance(t.max_samples, numbers.Integral) and t.max_samples >= 1):
            raise ExportError("invalid_argument", "max_tail_samples must be a positive integer or None")

    # ---- resolved values (defaults filled in, numbers as they go into the manifest)
    @property
    def feature_fn(self):
        return resolve_feature(self.feature, self.feature_definition)

    @property
    def aggregation(self) -> str:
        return self.target.aggregation or "per-token"

    @property
    def alpha_value(self) -> float:
        return DEFAULT_ALPHA[self.method] if self.alpha is None else _unit_interval("alpha", self.alpha)

    @property
    def threshold(self) -> float:
        return _unit_interval("gate_threshold", self.gate.threshold, True, True)

    def solver_params(self) -> dict | None:
        """The solver's parameters merged over its defaults (DiMaS only, else ``None``)."""
        return check_solver(self.solver.name, self.solver.params) if self.method == "dimas" else None

    # ---- the keyword facade of fit_artifact
    @classmethod
    def from_kwargs(cls, **kw) -> FitConfig:
        """The config for ``fit_artifact(data, **kw)`` with the flat keywords of release 0.1."""
        unknown = sorted(set(kw) - set(_KWARGS))
        if unknown:
            raise TypeError(f"fit_artifact() got unexpected keyword arguments {unknown}")
        parts: dict[str, dict] = {}
        for name, value in kw.items():
            section, key = _KWARGS[name]
            if name == "split_args":
                parts.setdefault("split", {}).update(_split_args(value))
            elif section is None:
                parts[key] = value
            else:
                parts.setdefault(section, {})[key] = value
        return build(cls, parts)


def build(cls, parts: Mapping):
    """``cls(**parts)`` with nested dicts turned into the sub-config dataclasses."""
    kw = {}
    for f in fields(cls):
        if f.name in parts:
            v, sub = parts[f.name], SECTIONS.get(f.name)
            kw[f.name] = sub(**v) if sub is not None and isinstance(v, Mapping) else v
    return cls(**kw)


def _split_args(args) -> dict:
    known = {f.name for f in fields(SplitConfig)} - {"setting", "success_only"}
    bad = sorted(set(args or {}) - known)
    if bad:
        raise ExportError("unknown_split", f"unknown split arguments {bad}; known: {sorted(known)}")
    return dict(args or {})


#: FitConfig sections (field name -> dataclass); the CLI's dotted prefixes.
SECTIONS = {
    "target": TargetBinding,
    "storage": StorageConfig,
    "tails": TailConfig,
    "gate": GateConfig,
    "solver": SolverConfig,
    "ridge": RidgeConfig,
    "split": SplitConfig,
}

#: flat keyword of fit_artifact (release 0.1) -> (section or None, field)
_KWARGS = {
    "feature": (None, "feature"),
    "feature_definition": (None, "feature_definition"),
    "direction": (None, "direction"),
    "method": (None, "method"),
    "steps": (None, "steps"),
    "alpha": (None, "alpha"),
    "seed": (None, "seed"),
    "jobs": (None, "jobs"),
    "data_description": (None, "data_description"),
    "solver": ("solver", "name"),
    "solver_params": ("solver", "params"),
    "tau": ("tails", "tau"),
    "low_rule": ("tails", "low_rule"),
    "min_tail_samples": ("tails", "min_samples"),
    "max_tail_samples": ("tails", "max_samples"),
    "split": ("split", "setting"),
    "split_args": ("split", None),
    "success_only": ("split", "success_only"),
    "store_plan": ("storage", "plan"),
    "store_targets": ("storage", "targets"),
    "storage_dtype": ("storage", "dtype"),
    "created_at": ("storage", "created_at"),
    "gate_C": ("gate", "C"),
    "gate_cv": ("gate", "cv"),
    "gate_threshold": ("gate", "threshold"),
    "gate_oof_accuracy": ("gate", "oof_accuracy"),
    "gate_backend": ("gate", "backend"),
    "ridge_alpha": ("ridge", "alpha"),
    "ridge_standardize": ("ridge", "standardize"),
    "policy_id": ("target", "policy_id"),
    "policy_type": ("target", "policy_type"),
    "hook": ("target", "hook"),
    "layer": ("target", "layer"),
    "tokens": ("target", "tokens"),
    "aggregation": ("target", "aggregation"),
    "activation_dtype": ("target", "activation_dtype"),
}
#: the keywords shared by fit_artifact and convert_legacy (target binding + storage)
BINDING_KWARGS = {k: v for k, v in _KWARGS.items() if v[0] in ("target", "storage")}


def binding_from_kwargs(kw: Mapping) -> tuple[TargetBinding, StorageConfig]:
    """(TargetBinding, StorageConfig) from flat keywords (``policy_id=``, ``store_plan=``, ...)."""
    parts: dict[str, dict] = {"target": {}, "storage": {}}
    for name, value in kw.items():
        if name not in BINDING_KWARGS:
            raise TypeError(f"unexpected keyword argument {name!r}")
        section, key = BINDING_KWARGS[name]
        parts[section][key] = value
    return TargetBinding(**parts["target"]), StorageConfig(**parts["storage"])

"""Tensor table and checks of spec §4.1–§4.3 (structure, finiteness, values, in that order)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import ErrorCode, SteermapError
from .halfprec import BF16Array, bf16_bits_to_f32
from .limits import Limits
from .manifest import has_half_precision

HALF_DTYPES = ("F16", "BF16")
SAMPLE_TENSORS = ("source", "image", "target")


@dataclass(frozen=True)
class Required:
    """One row of the §4.1 table instantiated for a step."""

    name: str  # full tensor name, e.g. "steps.3.gate.weight"
    kind: str  # the part after "steps.{m}.", e.g. "gate.weight"
    dtypes: tuple[str, ...]


def required_tensors(manifest: dict, m: int) -> list[Required]:
    """The tensors present at step ``m``, in the table order of §4.1."""
    method = manifest["method"]
    calibration = manifest["gate"]["calibration"]
    half = has_half_precision(manifest)
    sample_dtypes = ("F32", "F16", "BF16") if half else ("F32",)
    rows: list[tuple[str, tuple[str, ...]]] = [("gate.weight", ("F32",)), ("gate.bias", ("F32",))]
    if calibration == "platt":
        rows.append(("gate.platt", ("F32",)))
    if method == "dimas":
        mp = manifest["map"]
        rows += [("source", sample_dtypes), ("image", sample_dtypes)]
        if mp["target_samples"]:
            rows.append(("target", sample_dtypes))
        plan = mp["plan"]
        if plan == "dense":
            rows.append(("plan.dense", ("F32",)))
        elif plan == "low-rank":
            rows += [("plan.q", ("F32",)), ("plan.r", ("F32",)), ("plan.g", ("F32",))]
        elif plan == "sparse":
            rows += [("plan.rows", ("I64",)), ("plan.cols", ("I64",)), ("plan.values", ("F32",))]
    elif method == "mean-difference":
        rows.append(("shift", ("F32",)))
    elif method == "regression":
        rows += [("regression.weight", ("F32",)), ("regression.bias", ("F32",)), ("regression.target", ("F32",))]
    return [Required(f"steps.{m}.{kind}", kind, dts) for kind, dts in rows]


def as_f32(value) -> np.ndarray:
    """A tensor value (numpy array or BF16Array) as float32 (exact for F16/BF16)."""
    if isinstance(value, BF16Array):
        return value.to_float32()
    return np.asarray(value).astype(np.float32, copy=False)


class TensorSource:
    """What the checks need: dtype/shape per name and lazy access to the values."""

    def __init__(
        self,
        dtypes: dict[str, str],
        shapes: dict[str, tuple[int, ...]],
        values: Callable[[str], np.ndarray],
    ) -> None:
        self.dtypes = dtypes
        self.shapes = shapes
        self._values = values

    def values(self, name: str) -> np.ndarray:
        """Raw values: F16 as float16, BF16 as uint16 bits, others native."""
        return self._values(name)

    def f32(self, name: str) -> np.ndarray:
        v = self.values(name)
        if self.dtypes[name] == "BF16":
            return bf16_bits_to_f32(v)
        return v


def _shape_error(name: str, shape, want: str) -> SteermapError:
    return SteermapError(ErrorCode.SHAPE_MISMATCH, f"{name} has shape {list(shape)}, expected {want}")


def check_structure(manifest: dict, src: TensorSource, limits: Limits = Limits()) -> list[dict]:
    """§4.3.1 for every step; returns per-step dims {n, k, r, z}."""
    d = manifest["target"]["hidden_size"]
    M = manifest["target"]["num_steps"]
    all_dims = []
    for m in range(M):
        dims: dict[str, int] = {}
        for req in required_tensors(manifest, m):
            name = req.name
            if name not in src.dtypes:
                raise SteermapError(ErrorCode.MISSING_TENSOR, f"required tensor {name} is absent")
            dt = src.dtypes[name]
            if dt not in req.dtypes:
                hint = ""
                if dt in HALF_DTYPES and req.kind in SAMPLE_TENSORS:
                    hint = ' (half precision needs requires: ["half-precision"])'
                raise SteermapError(ErrorCode.DTYPE_MISMATCH, f"{name} is {dt}, allowed: {'/'.join(req.dtypes)}{hint}")
            shape = src.shapes[name]
            _check_shape(req.kind, name, shape, d, dims, limits)
        all_dims.append(dims)
    return all_dims


def _check_shape(kind: str, name: str, shape, d: int, dims: dict, limits: Limits) -> None:
    def want(*expected):
        if tuple(shape) != tuple(expected):
            raise _shape_error(name, shape, str(list(expected)))

    def limit(value: int, maximum: int, what: str):
        if value > maximum:
            raise SteermapError(ErrorCode.LIMIT_EXCEEDED, f"{name}: {what} = {value} exceeds {maximum}")

    if kind in ("gate.weight", "shift", "regression.weight"):
        want(d)
    elif kind in ("gate.bias", "regression.bias", "regression.target"):
        want(1)
    elif kind == "gate.platt":
        want(2)
    elif kind == "source":
        if len(shape) != 2 or shape[1] != d or shape[0] == 0:
            raise _shape_error(name, shape, f"[n >= 1, {d}]")
        dims["n"] = shape[0]
        limit(shape[0], limits.max_samples, "n")
    elif kind == "image":
        want(dims["n"], d)
    elif kind == "target":
        if len(shape) != 2 or shape[1] != d or shape[0] == 0:
            raise _shape_error(name, shape, f"[k >= 1, {d}]")
        dims["k"] = shape[0]
        limit(shape[0], limits.max_samples, "k")
    elif kind == "plan.dense":
        want(dims["n"], dims["k"])
    elif kind == "plan.q":
        if len(shape) != 2 or shape[0] != dims["n"] or shape[1] == 0:
            raise _shape_error(name, shape, f"[{dims['n']}, r >= 1]")
        dims["r"] = shape[1]
        limit(shape[1], limits.max_rank, "r")
    elif kind == "plan.r":
        want(dims["k"], dims["r"])
    elif kind == "plan.g":
        want(dims["r"])
    elif kind == "plan.rows":
        if len(shape) != 1:
            raise _shape_error(name, shape, "[z]")
        dims["z"] = shape[0]
        limit(shape[0], limits.max_samples, "z")
    elif kind in ("plan.cols", "plan.values"):
        want(dims["z"])
    else:  # pragma: no cover - table and checks are kept in sync
        raise AssertionError(kind)


def check_finite(manifest: dict, src: TensorSource) -> None:
    """§4.3.2 in table order."""
    for m in range(manifest["target"]["num_steps"]):
        for req in required_tensors(manifest, m):
            if src.dtypes[req.name] in ("I64",):
                continue
            v = src.f32(req.name)
            if v.size and not np.isfinite(v).all():
                raise SteermapError(ErrorCode.NON_FINITE, f"{req.name} holds NaN or Inf")


def check_values(manifest: dict, src: TensorSource, dims: list[dict]) -> None:
    """§4.3.3 in table order (plan mass per source row after the step's plan tensors)."""

    def bad(msg: str) -> SteermapError:
        return SteermapError(ErrorCode.INVALID_VALUE, msg)

    plan = manifest["map"]["plan"] if manifest["method"] == "dimas" else "none"
    for m in range(manifest["target"]["num_steps"]):
        for req in required_tensors(manifest, m):
            kind, name = req.kind, req.name
            if kind == "regression.weight":
                w = src.f32(name).astype(np.float64)
                if float(np.dot(w, w)) == 0.0:
                    raise bad(f"{name} has zero norm")
            elif kind in ("plan.dense", "plan.q", "plan.r", "plan.values"):
                if (src.f32(name) < 0).any():
                    raise bad(f"{name} has negative entries")
            elif kind == "plan.g":
                if (src.f32(name) <= 0).any():
                    raise bad(f"{name} has entries <= 0")
            elif kind in ("plan.rows", "plan.cols"):
                bound = dims[m]["n"] if kind == "plan.rows" else dims[m]["k"]
                idx = src.values(name)
                if idx.size and (idx.min() < 0 or idx.max() >= bound):
                    raise bad(f"{name} has indices outside [0, {bound})")
        if plan != "none":
            mass = plan_row_mass(plan, src, m, dims[m]["n"])
            zero = np.flatnonzero(mass == 0.0)
            if zero.size:
                raise bad(f"steps.{m}: source row {int(zero[0])} has zero plan mass")


def plan_row_mass(plan: str, src: TensorSource, m: int, n: int) -> np.ndarray:
    """Σ_j P_ij per source row, in f64 (entries are known non-negative here)."""
    p = f"steps.{m}.plan."
    if plan == "dense":
        return src.f32(p + "dense").astype(np.float64).sum(axis=1)
    if plan == "low-rank":
        q = src.f32(p + "q").astype(np.float64)
        r = src.f32(p + "r").astype(np.float64)
        g = src.f32(p + "g").astype(np.float64)
        return (q / g) @ r.sum(axis=0)
    if plan == "sparse":
        rows = src.values(p + "rows").astype(np.int64)
        vals = src.f32(p + "values").astype(np.float64)
        mass = np.zeros(n, dtype=np.float64)
        np.add.at(mass, rows, vals)
        return mass
    raise AssertionError(plan)


def check_tensors(manifest: dict, src: TensorSource, limits: Limits = Limits()) -> list[dict]:
    """All of §4.3, in order. Returns the per-step dims."""
    dims = check_structure(manifest, src, limits)
    check_finite(manifest, src)
    check_values(manifest, src, dims)
    return dims

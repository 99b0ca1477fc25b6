"""Sweeps: one artifact per cell of a grid of fit options, fitted in a process pool or on Ray.

A grid maps option names to lists of values; its cells are the cartesian product, in the order the
axes and values are given. Option names are those of ``steermap-export fit`` without the dashes
(``feature``, ``direction``, ``method``, ``alpha``, ``seed``, ``solver.name``, ``tails.tau``,
``gate.C``, ...; the short forms ``solver`` and ``tau`` are accepted), plus ``layer``, which picks
the input: ``input`` is then a path template with ``{layer}``. The solver only matters for DiMaS:
a baseline's cells drop the solver options, and duplicates collapse into one.

Every cell is fitted by :func:`run_cell` (``jobs=1`` inside a cell: the pool or the cluster is the
parallelism) into ``<out>/cells/<cell>.steer.safetensors``, where ``<cell>`` is built from the
cell's values, so names are deterministic and do not depend on the executor. A failing cell (an
unknown feature, too few tail rows, a solver failure) becomes a row with its error code and message;
the others still run. The index (``index.json``, ``index.csv``) lists every cell: its options, status,
error, fit time, gate accuracies, artifact path and sha256. ``resume=True`` keeps a cell whose
artifact and ``.cell.json`` record (same options, same input, same bytes) are already there.

Artifacts do not depend on the executor or the number of workers: the same cell gives the same
bytes in a local pool and on Ray (``tests/test_sweep_ray.py``).
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

from .._util import json_safe
from ..errors import ExportError
from .config import SECTIONS, FitConfig, build
from .finalize import write_artifact
from .fitter import cpu_count, fit_artifact, limit_threads, pool_of

__all__ = ["ALIASES", "INDEX_COLUMNS", "Cell", "expand_grid", "load_grid", "run_cell", "run_sweep"]

#: short axis names -> option names
ALIASES = {"solver": "solver.name", "tau": "tails.tau", "C": "gate.C"}
#: options of FitConfig a sweep may not set: the pool decides the jobs, fit's progress bar is off
_FORBIDDEN = {"jobs", "target", "storage", "tails", "gate", "solver", "ridge", "split"}
INDEX_COLUMNS = [
    "cell",
    "status",
    "error_code",
    "error_message",
    "fit_seconds",
    "gate_accuracy_mean",
    "gate_accuracy_min",
    "gate_accuracy_kind",
    "solver_converged",
    "artifact",
    "sha256",
    "reused",
]


def _known_options() -> set[str]:
    top = {f.name for f in fields(FitConfig)} - _FORBIDDEN
    dotted = {f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in fields(cls)}
    return top | dotted | {"layer"}


def _option(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in _known_options():
        raise ExportError(
            "invalid_argument",
            f"sweep option {name!r} is not a fit option; known: {', '.join(sorted(_known_options()))}",
        )
    return name


@dataclass(frozen=True)
class Cell:
    """One grid cell: its options (option -> value) and its deterministic file stem."""

    name: str
    options: dict


def _slug(v) -> str:
    s = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else str(v)
    s = re.sub(r"[^A-Za-z0-9.+-]+", "_", s).strip("_")
    return s or "_"


def expand_grid(grid: Mapping[str, Sequence], base: Mapping | None = None) -> list[Cell]:
    """The cells of ``grid`` (option -> values), in product order, with ``base`` options underneath.

    A cell's name joins ``option=value`` for every axis with more than one value (and the method,
    direction, feature and solver always), so it is stable as long as the grid's axes are."""
    axes: dict[str, list] = {}
    for k, values in grid.items():
        vs = list(values) if isinstance(values, (list, tuple)) else [values]
        if not vs:
            raise ExportError("invalid_argument", f"sweep axis {k!r} has no values")
        uniq = []
        for v in vs:
            if v not in uniq:
                uniq.append(v)
        axes[_option(k)] = uniq
    base_opts = {_option(k): v for k, v in (base or {}).items()}
    always = ("feature", "direction", "layer", "method", "solver.name")
    named = [k for k in axes if len(axes[k]) > 1 or k in always]
    cells: dict[str, Cell] = {}
    for combo in itertools.product(*axes.values()):
        opts = dict(base_opts) | dict(zip(axes, combo, strict=True))
        if opts.get("method", "dimas") != "dimas":  # the solver is DiMaS's only
            opts = {k: v for k, v in opts.items() if not k.startswith("solver.")}
        bare = ("feature", "direction", "method", "solver.name")  # values that explain themselves
        name = "-".join(
            _slug(opts[k]) if k in bare else f"{k.split('.')[-1]}={_slug(opts[k])}" for k in named if k in opts
        )
        name = name or "cell"
        if name not in cells:
            cells[name] = Cell(name, opts)
    return list(cells.values())


def load_grid(path) -> tuple[dict, dict]:
    """``(grid, base)`` from a JSON or TOML file: ``{"grid": {...}, "base": {...}}``, or a bare grid."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as e:
        raise ExportError("input_io", f"cannot read the grid file {str(p)!r}: {e}") from None
    try:
        if p.suffix == ".toml":
            import tomllib

            raw = tomllib.loads(text.decode("utf-8"))
        else:
            raw = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise ExportError(
            "invalid_input", f"the grid file {str(p)!r} is not valid {p.suffix[1:] or 'JSON'}: {e}"
        ) from None
    if not isinstance(raw, dict):
        raise ExportError("invalid_input", f"the grid file {str(p)!r} must hold an object")
    if "grid" in raw or "base" in raw:
        extra = sorted(set(raw) - {"grid", "base"})
        if extra:
            raise ExportError("invalid_input", f"the grid file has unknown sections {extra} (known: grid, base)")
        grid, base = raw.get("grid") or {}, raw.get("base") or {}
    else:
        grid, base = raw, {}
    if not isinstance(grid, dict) or not isinstance(base, dict):
        raise ExportError("invalid_input", "grid and base must be tables/objects of option -> value(s)")
    return grid, base


# ------------------------------------------------------------------ one cell
def _parts(options: Mapping) -> dict:
    parts: dict = {"jobs": 1}
    for k, v in options.items():
        if k == "layer":
            continue
        if "." in k:
            section, name = k.split(".", 1)
            parts.setdefault(section, {})[name] = v
        else:
            parts[k] = v
    return parts


def _input_for(input_template: str, options: Mapping) -> str:
    if "layer" in options:
        if "{layer}" not in input_template:
            raise ExportError("invalid_argument", "a layer axis needs an input path with {layer} in it")
        return input_template.replace("{layer}", str(options["layer"]))
    if "{layer}" in input_template:
        raise ExportError("invalid_argument", "the input path has {layer} but the grid has no layer axis")
    return input_template


def _input_stamp(path: str) -> dict:
    try:
        st = os.stat(path)
    except OSError:
        return {"path": path}
    return {"path": path, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


_LOADED: dict = {}


def _load(path: str):
    """The input, loaded once per worker process (the cells of one worker share it)."""
    from ..data import load_input

    stamp = json.dumps(_input_stamp(path), sort_keys=True)
    if stamp not in _LOADED:
        _LOADED.clear()  # one input at a time: a layer's arrays can be large
        _LOADED[stamp] = load_input(path)
    return _LOADED[stamp]


def _record(cell: Cell, input_path: str) -> dict:
    return {"cell": cell.name, "options": json_safe(cell.options), "input": _input_stamp(input_path)}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _row(cell: Cell, **kw) -> dict:
    row = {"cell": cell.name, "options": dict(cell.options)}
    row |= {c: None for c in INDEX_COLUMNS if c not in row}
    row["reused"] = False
    row.update(kw)
    return row


def _summary(manifest: dict) -> dict:
    prov = manifest.get("provenance") or {}
    acc = [a for a in prov.get("gate_accuracy") or [] if a is not None]
    sol = prov.get("solver") or {}
    return {
        "gate_accuracy_mean": sum(acc) / len(acc) if acc else None,
        "gate_accuracy_min": min(acc) if acc else None,
        "gate_accuracy_kind": prov.get("gate_accuracy_kind"),
        "solver_converged": sol.get("converged") if manifest.get("method") == "dimas" else None,
    }


def run_cell(cell: Cell, input_template: str, out_dir, resume: bool = False, threads: int | None = None) -> dict:
    """Fit one cell into ``<out_dir>/cells/<cell>.steer.safetensors``; an index row, never raises
    for a bad cell (an ExportError becomes ``status = "error"`` with its code)."""
    from ..reference import read_file

    if threads is not None:
        limit_threads(threads)
    cells = Path(out_dir) / "cells"
    art_path = cells / f"{cell.name}.steer.safetensors"
    rec_path = cells / f"{cell.name}.cell.json"
    rel = str(Path("cells") / art_path.name)
    t0 = time.perf_counter()
    try:
        path = _input_for(input_template, cell.options)
        record = _record(cell, path)
        if resume and art_path.is_file() and rec_path.is_file():
            old = json.loads(rec_path.read_text(encoding="utf-8"))
            sha = _sha256(art_path)
            if old.get("record") == record and old.get("sha256") == sha:
                return _row(cell, status="ok", artifact=rel, sha256=sha, reused=True, **old.get("summary", {}))
        cfg = build(FitConfig, _parts(cell.options))
        art = fit_artifact(_load(path), cfg)
        seconds = time.perf_counter() - t0
        cells.mkdir(parents=True, exist_ok=True)
        write_artifact(art_path, art)
        sha = _sha256(art_path)
        summary = _summary(read_file(str(art_path)).manifest)
        tmp = rec_path.with_name(rec_path.name + ".tmp")
        tmp.write_text(json.dumps({"record": record, "sha256": sha, "summary": summary}, sort_keys=True, indent=1))
        os.replace(tmp, rec_path)
        return _row(cell, status="ok", fit_seconds=round(seconds, 3), artifact=rel, sha256=sha, **summary)
    except ExportError as e:
        return _row(cell, status="error", error_code=e.code, error_message=e.message, fit_seconds=None)
    except Exception as e:  # noqa: BLE001 - a bug must not stop the grid; the index names it
        return _row(cell, status="error", error_code="unexpected_error", error_message=f"{type(e).__name__}: {e}")


# ------------------------------------------------------------------ executors
def _local(cells, input_template, out_dir, resume, jobs, on_done):
    from concurrent.futures import as_completed

    workers = max(1, min(jobs or cpu_count(), len(cells)))
    threads = max(1, cpu_count() // workers)
    if workers == 1:
        for i, c in enumerate(cells):
            on_done(i, run_cell(c, input_template, out_dir, resume, threads))
        return
    with pool_of(workers) as pool:
        futs = {pool.submit(run_cell, c, input_template, out_dir, resume, threads): i for i, c in enumerate(cells)}
        for fut in as_completed(futs):
            on_done(futs[fut], fut.result())


def _ray(cells, input_template, out_dir, resume, address, on_done):
    try:
        import ray
    except ImportError as e:
        raise ExportError(
            "missing_dependency",
            f"--executor ray needs Ray ({e}); install the extra: pip install 'steermap-export[ray]'",
        ) from None
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(run_cell)  # one CPU per cell, one BLAS thread: cells share nodes
    pending = {remote.remote(c, input_template, str(out_dir), resume, 1): i for i, c in enumerate(cells)}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            on_done(pending.pop(ref), ray.get(ref))


def run_sweep(
    input_template: str,
    grid: Mapping[str, Sequence],
    out_dir,
    *,
    base: Mapping | None = None,
    executor: str = "local",
    jobs: int | None = None,
    ray_address: str | None = None,
    resume: bool = False,
    progress: bool = False,
    on_row: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Fit every cell of ``grid`` from ``input_template``; write the artifacts and the index.

    ``executor``: ``"local"`` (a process pool of ``jobs`` workers, default the CPU count) or
    ``"ray"`` (``ray_address``: a cluster's address, ``None`` starts or joins a local one; the input
    and ``out_dir`` must be on a file system every node sees). Returns the index rows in grid order."""
    from tqdm import tqdm

    if executor not in ("local", "ray"):
        raise ExportError("invalid_argument", f"executor must be local or ray, got {executor!r}")
    if jobs is not None and not (isinstance(jobs, int) and not isinstance(jobs, bool) and jobs >= 1):
        raise ExportError("invalid_argument", f"jobs must be an integer >= 1, got {jobs!r}")
    cells = expand_grid(grid, base)
    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    rows: list = [None] * len(cells)
    with tqdm(total=len(cells), desc="sweep", unit="cell", disable=True if not progress else None) as bar:

        def on_done(i, row):
            rows[i] = row
            bar.update(1)
            if on_row is not None:
                on_row(row)

        if executor == "local":
            _local(cells, input_template, out, resume, jobs, on_done)
        else:
            _ray(cells, input_template, out, resume, ray_address, on_done)
    write_index(out, rows, input_template=input_template, grid=grid, base=base or {}, executor=executor)
    return rows


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def write_index(out: Path, rows: list[dict], **info) -> tuple[Path, Path]:
    """``index.json`` (the rows with their options, plus the sweep's inputs) and ``index.csv``
    (one column per option, then :data:`INDEX_COLUMNS`), both atomically."""
    options: list[str] = []
    for r in rows:
        for k in r["options"]:
            if k not in options:
                options.append(k)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", *options, *INDEX_COLUMNS[1:]])
    for r in rows:
        w.writerow(
            [
                r["cell"],
                *[_csv_value(r["options"].get(k)) for k in options],
                *[_csv_value(r[c]) for c in INDEX_COLUMNS[1:]],
            ]
        )
    doc = {"sweep": json_safe(info), "columns": ["cell", "options", *INDEX_COLUMNS[1:]], "cells": json_safe(rows)}
    paths = []
    for name, text in (
        ("index.json", json.dumps(doc, indent=1, sort_keys=False) + "\n"),
        ("index.csv", buf.getvalue()),
    ):
        p = out / name
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
        paths.append(p)
    return paths[0], paths[1]

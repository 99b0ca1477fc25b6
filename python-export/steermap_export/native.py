"""Finding the native tools: the Rust ``steermap`` CLI and the wasm build.

The installed package never looks for a git checkout. Callers that live in one (the examples,
the tests) pass its build outputs as ``prefer``:

* :func:`find_cli` - ``explicit`` -> ``$STEERMAP_CLI`` -> ``prefer`` -> ``steermap`` on ``PATH``;
* :func:`find_wasm_pkg` - ``explicit`` -> ``$STEERMAP_WASM_PKG`` -> ``prefer``: a wasm-pack output
  directory (``wasm/pkg`` of a checkout, holding ``node/`` and ``web/``);
* :func:`find_node` - ``node`` on ``PATH``.

Each returns a :class:`~pathlib.Path` or ``None``; an ``explicit`` path that does not exist is an
error (``FileNotFoundError``), never silently replaced.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path

__all__ = ["CLI_ENV", "WASM_ENV", "find_cli", "find_node", "find_wasm_pkg"]

CLI_ENV = "STEERMAP_CLI"
WASM_ENV = "STEERMAP_WASM_PKG"


def _executable(p: Path) -> bool:
    return p.is_file() and os.access(p, os.X_OK)


def _first(explicit, env: str, prefer: Iterable, ok) -> Path | None:
    if explicit:
        p = Path(explicit)
        if not ok(p):
            raise FileNotFoundError(f"{p} does not exist (or is not usable)")
        return p
    for cand in (os.environ.get(env), *prefer):
        if cand and ok(Path(cand)):
            return Path(cand)
    return None


def find_cli(explicit: str | os.PathLike | None = None, *, prefer: Iterable = ()) -> Path | None:
    """The ``steermap`` CLI: ``explicit``, ``$STEERMAP_CLI``, the ``prefer`` paths, then ``PATH``."""
    found = _first(explicit, CLI_ENV, prefer, _executable)
    if found is not None:
        return found
    which = shutil.which("steermap")
    return Path(which) if which else None


def find_wasm_pkg(explicit: str | os.PathLike | None = None, *, prefer: Iterable = ()) -> Path | None:
    """A wasm-pack output directory with the Node build (``node/steermap_wasm.js``)."""
    return _first(explicit, WASM_ENV, prefer, lambda p: (p / "node" / "steermap_wasm.js").is_file())


def find_node() -> Path | None:
    which = shutil.which("node")
    return Path(which) if which else None

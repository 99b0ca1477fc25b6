"""Small helpers shared across the package (ground floor: imports nothing of ours).

* :func:`json_safe` - numpy scalars/arrays to JSON types, non-finite floats to ``None``;
* :func:`parse_ints` - ``"0,1,4"`` -> ``[0, 1, 4]``, the one comma-separated integer parser
  (``--steps``, ``--target.tokens``, ``--record.layers``, ...);
* :func:`parse_bool` - the command lines' boolean values (``true``/``false``, ``1``/``0``, ...).
"""

from __future__ import annotations

import argparse
import math
import numbers

import numpy as np

__all__ = ["argtype", "json_safe", "parse_bool", "parse_ints"]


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


def parse_ints(s: str) -> list[int]:
    """Comma-separated integers (empty items ignored); raises ``ValueError`` otherwise."""
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {s!r}") from None


def parse_bool(s: str) -> bool:
    """``1/true/yes/on`` or ``0/false/no/off`` (any case); raises ``ValueError`` otherwise."""
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected a boolean, got {s!r}")


def argtype(parse):
    """``parse`` as an argparse ``type=``: its ``ValueError`` becomes the usage error's message."""

    def convert(s: str):
        try:
            return parse(s)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    convert.__name__ = parse.__name__
    return convert

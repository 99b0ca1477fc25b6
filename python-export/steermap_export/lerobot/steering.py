"""Loading a steering artifact and binding it to a policy.

The apply function is pluggable: a *backend* is a factory ``path -> object`` with
``.manifest`` (the parsed manifest dict) and
``.apply(step, block (n_tokens, d) float32, n_tokens, alpha) -> (block, steered)``
(spec §6). The built-in ``reference`` backend is the Python reference implementation
(:class:`steermap_export.reference.Steerer`); a native binding registers itself with
:func:`register_backend` and is chosen with ``--steer.backend=NAME``.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .adapters import HookPointError, PolicyAdapter, check_artifact_fits, get_adapter, policy_type_of
from .hooks import ExpertHooks

BACKENDS: dict[str, Callable[[str], Any]] = {}


def register_backend(name: str, factory: Callable[[str], Any]) -> None:
    BACKENDS[name] = factory


class _ReferenceBackend:
    def __init__(self, path: str):
        from ..reference import Steerer, read_file

        art = read_file(path)
        self.manifest = art.manifest
        self._steerer = Steerer(art)

    def apply(self, step, block, n_tokens, alpha):
        return self._steerer.apply(step, block, n_tokens, alpha)


register_backend("reference", _ReferenceBackend)


def layer_from_target(target: dict) -> int | None:
    if target.get("layer") is not None:
        return int(target["layer"])
    m = re.search(r"\.(\d+)$", target.get("hook", ""))
    return int(m.group(1)) if m else None


@dataclass
class SteeringPlan:
    """An artifact bound to a policy: where, which apply function, which alpha."""

    backend: Any
    layer: int  # normalised (non-negative)
    alpha: float
    manifest: dict

    def install(self, hooks: ExpertHooks) -> ExpertHooks:
        return hooks.steer(self.layer, self.backend.apply, self.alpha)


def load_steering(
    policy,
    artifact: str | Path,
    alpha: float | None = None,
    layer: int | None = None,
    backend: str = "reference",
    adapter: PolicyAdapter | None = None,
    allow_policy_mismatch: bool = False,
) -> SteeringPlan:
    """Load ``artifact`` with ``backend`` and check that it fits ``policy``.

    ``layer`` defaults to the artifact's ``target.layer`` (or the index ending its
    ``target.hook``); ``alpha`` to the manifest's default. Raises
    :class:`HookPointError` on a mismatch (policy type, layer range, hidden size,
    number of steps, tokens).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown steering backend {backend!r}; registered: {sorted(BACKENDS)}")
    adapter = adapter or get_adapter(policy)
    be = BACKENDS[backend](str(artifact))
    man = be.manifest
    target = man["target"]
    if target["policy_type"] != adapter.policy_type and not allow_policy_mismatch:
        raise HookPointError(
            f"artifact was fitted for policy type {target['policy_type']!r}, this policy is {policy_type_of(policy)!r}"
        )
    if layer is None:
        layer = layer_from_target(target)
        if layer is None:
            raise HookPointError(f"artifact names no layer (target.hook={target.get('hook')!r}); pass layer=")
    i = check_artifact_fits(policy, adapter, layer, target)
    a = float(man["alpha"] if alpha is None else alpha)
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {a}")
    return SteeringPlan(backend=be, layer=i, alpha=a, manifest=man)

"""Loading a steering artifact and binding it to a policy.

The apply function is pluggable: a *backend* is a factory ``path -> object`` with
``.manifest`` (the parsed manifest dict) and
``.apply(step, block (n_tokens, d) float32, n_tokens, alpha) -> (block, steered)``
(spec §6; the input block is not modified). A backend may also have
``.steer_tensor(step, hidden (batch, n_tokens, d) tensor, alpha) -> (tensor or None, steered per
batch element)``, which the hooks then call once per layer call instead of ``apply`` per batch
element.

Built-in backends:

* ``native``: the Rust runtime through the ``steermap`` wheel (a dependency of this package),
  registered when it imports; the default then. ``steer_tensor`` steers a CPU tensor in place
  (zero copy; float16/bfloat16 steered in f32 and written back) and, for a tensor on a GPU,
  moves only the selected tokens (``len(T) × d`` per batch element) to the CPU and back.
* ``reference``: the Python reference implementation (:class:`steermap_export.reference.Steerer`),
  the oracle; the default when ``steermap`` is not installed.

Other implementations register with :func:`register_backend` and are chosen with
``--steer.backend=NAME``.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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


class _NativeBackend:
    """The Rust runtime (``steermap`` wheel). Errors are raised as the reference's
    :class:`~steermap_export.reference.SteermapError` (same spec code and message)."""

    def __init__(self, path: str):
        import steermap

        self._native_error = steermap.SteermapError
        try:
            art = steermap.read_file(path)
        except steermap.SteermapError as e:
            raise _reference_error(e) from e
        self.manifest = art.manifest
        self.steerer = art.prepare()
        self.tokens = list(self.steerer.tokens)
        self._token_index: dict = {}  # device -> index tensor of T

    def apply(self, step, block, n_tokens, alpha):
        out = np.array(block, dtype=np.float32, copy=True, order="C")
        try:
            steered = self.steerer.apply(step, out, n_tokens, alpha)
        except self._native_error as e:
            raise _reference_error(e) from e
        return out, steered

    def steer_tensor(self, step: int, h, alpha: float):
        """Steer ``h`` (batch, n_tokens, d) in place. Returns ``(h or None, steered per batch
        element)``: ``h`` when it was changed, ``None`` when nothing was steered (or α = 0)."""
        import torch

        x = h.detach()
        n_tokens = int(x.shape[1])
        try:
            if x.device.type == "cpu":
                steered = self._steer_cpu(step, x, n_tokens, alpha)
            else:
                steered = self._steer_device(step, x, n_tokens, alpha, torch)
        except self._native_error as e:
            raise _reference_error(e) from e
        changed = alpha != 0.0 and any(steered)
        return (h if changed else None), steered

    def _steer_cpu(self, step, x, n_tokens, alpha):
        import torch

        if x.is_contiguous() and x.dtype in (torch.float32, torch.float16, torch.bfloat16):
            return self.steerer.apply(step, x, n_tokens, alpha)  # in place, no copy
        y = x.to(torch.float32).contiguous()
        steered = self.steerer.apply(step, y, n_tokens, alpha)
        if alpha != 0.0 and any(steered):
            x.copy_(y)
        return steered

    def _steer_device(self, step, x, n_tokens, alpha, torch):
        """Only the selected tokens cross: gather T on the device, move (batch, |T|, d) to the
        CPU, steer there, move back and scatter the rows. §6.1's non-finite check over the whole
        block runs on the device; if it fails, the full block is moved so that the error is
        exactly the one ``apply`` raises."""
        idx = self._token_index.get(x.device)
        if idx is None:
            idx = self._token_index[x.device] = torch.tensor(self.tokens, dtype=torch.long, device=x.device)
        finite = torch.isfinite(x).all()
        if max(self.tokens) >= n_tokens:  # token_out_of_range, from the core
            return self.steerer.apply(step, x.to("cpu", torch.float32).contiguous(), n_tokens, alpha)
        rows = x.index_select(1, idx).to("cpu", torch.float32)
        if not bool(finite):
            return self.steerer.apply(step, x.to("cpu", torch.float32).contiguous(), n_tokens, alpha)
        steered = self.steerer.apply_tokens(step, rows, n_tokens, alpha)
        if alpha != 0.0 and any(steered):
            x.index_copy_(1, idx, rows.to(device=x.device, dtype=x.dtype))
        return steered


def _reference_error(e):
    from ..reference import SteermapError

    return SteermapError(e.code, e.message)


try:  # the wheel is a dependency; without it (a source checkout not set up) use the reference
    import steermap as _steermap  # noqa: F401

    register_backend("native", _NativeBackend)
except ImportError:
    pass


def default_backend() -> str:
    """``native`` when the ``steermap`` wheel is installed, else ``reference``."""
    return "native" if "native" in BACKENDS else "reference"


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
        steer_tensor = getattr(self.backend, "steer_tensor", None)
        return hooks.steer(self.layer, self.backend.apply, self.alpha, steer_tensor=steer_tensor)


def load_steering(
    policy,
    artifact: str | Path,
    alpha: float | None = None,
    layer: int | None = None,
    backend: str | None = None,
    adapter: PolicyAdapter | None = None,
    allow_policy_mismatch: bool = False,
) -> SteeringPlan:
    """Load ``artifact`` with ``backend`` and check that it fits ``policy``.

    ``layer`` defaults to the artifact's ``target.layer`` (or the index ending its
    ``target.hook``); ``alpha`` to the manifest's default; ``backend`` to
    :func:`default_backend` (``native`` when the ``steermap`` wheel is installed). Raises
    :class:`HookPointError` on a mismatch (policy type, layer range, hidden size,
    number of steps, tokens).
    """
    backend = backend or default_backend()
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

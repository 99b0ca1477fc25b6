"""Capture and steer the action-expert residual stream of a stock LeRobot policy.

:class:`ExpertHooks` installs, for the lifetime of a ``with`` block:

* a wrapper around the instance attribute ``<flow model>.sample_actions``: marks the
  start/end of one action chunk (``chunk_index`` counts chunks);
* a wrapper around the instance attribute ``<flow model>.denoise_step``: sets the
  current flow-matching step ``m`` (0..M-1 within the chunk);
* one hook per requested layer (via the policy's adapter), active only inside
  ``denoise_step``. It first steers (if a steering binding is set for that layer), then
  captures (a float32 CPU copy, i.e. what the rest of the network sees).

Nothing of LeRobot is modified; leaving the block removes the hooks and the two
instance attributes (the class methods show through again).

After each chunk, ``last_chunk[layer]`` is a float32 array (M, batch, chunk, d) and
``last_steer_log[layer]`` a list over steps of lists over the batch of steered token
positions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .adapters import PolicyAdapter, Wrapped, get_adapter, restore_attributes, wrap_attribute

#: ``apply(step, block (n_tokens, d) float32, n_tokens, alpha) -> (new block, steered positions)``
ApplyFn = Callable[[int, np.ndarray, int, float], "tuple[np.ndarray, list[int]]"]
#: ``steer_tensor(step, hidden (batch, n_tokens, d), alpha) -> (hidden or a replacement or None,
#: steered positions per batch element)``: steers the whole tensor at once, on its device
SteerTensorFn = Callable[[int, torch.Tensor, float], "tuple[torch.Tensor | None, list[list[int]]]"]


@dataclass
class SteerBinding:
    apply: ApplyFn
    alpha: float
    enabled: bool = True
    steer_tensor: SteerTensorFn | None = None


@dataclass
class _ChunkState:
    steps: dict[int, list] = field(default_factory=dict)  # layer -> per step tensor (B, T, d)
    steer: dict[int, list] = field(default_factory=dict)  # layer -> per step [per batch steered list]


class ExpertHooks:
    """Context manager: capture and/or steer action-expert layers of ``policy``."""

    def __init__(self, policy, adapter: PolicyAdapter | None = None, keep_history: bool = False):
        self.policy = policy
        self.adapter = adapter or get_adapter(policy)
        self.keep_history = keep_history
        self.capture_layers: set[int] = set()
        self.steering: dict[int, SteerBinding] = {}
        self.step: int | None = None
        self.chunk_index = -1
        self.last_chunk: dict[int, np.ndarray] = {}
        self.last_steer_log: dict[int, list] = {}
        self.history: list[dict[int, np.ndarray]] = []
        self.observed_dtype: dict[int, torch.dtype] = {}  # layer -> dtype of the policy's activations
        self.steer_history: list[dict[int, list]] = []
        self._counter = 0
        self._chunk: _ChunkState | None = None
        self._handles: list[Any] = []
        self._wrapped: Wrapped = []
        self._layers_hooked: set[int] = set()
        self.active = False

    # ------------------------------------------------------------- config
    def capture(self, *layers: int) -> ExpertHooks:
        for layer in layers:
            self.capture_layers.add(self.adapter.resolve_layer(self.policy, layer))
        if self.active:
            self._hook_missing_layers()
        return self

    def steer(self, layer: int, apply: ApplyFn, alpha: float, steer_tensor: SteerTensorFn | None = None) -> ExpertHooks:
        """Steer ``layer`` with ``apply`` (per batch element, on a float32 CPU copy) or, when
        given, ``steer_tensor`` (the whole tensor in one call, e.g. the native backend's)."""
        i = self.adapter.resolve_layer(self.policy, layer)
        self.steering[i] = SteerBinding(apply=apply, alpha=float(alpha), steer_tensor=steer_tensor)
        if self.active:
            self._hook_missing_layers()
        return self

    # ------------------------------------------------------------ install
    def __enter__(self) -> ExpertHooks:
        self.install()
        return self

    def __exit__(self, *exc) -> None:
        self.remove()

    def install(self) -> None:
        if self.active:
            return
        fm = self.adapter.flow_model(self.policy)
        self._wrap(fm, "sample_actions", self._wrap_sample)
        self._wrap(fm, "denoise_step", self._wrap_denoise)
        self.active = True
        self._hook_missing_layers()

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self._layers_hooked.clear()
        restore_attributes(self._wrapped)
        self.active = False
        self.step = None

    def _wrap(self, obj, name: str, make) -> None:
        wrap_attribute(self._wrapped, obj, name, make)

    def _hook_missing_layers(self) -> None:
        for i in sorted(self.capture_layers | set(self.steering)):
            if i in self._layers_hooked:
                continue
            self._handles.append(self.adapter.register(self.policy, i, self._make_hook(i)))
            self._layers_hooked.add(i)

    # ---------------------------------------------------------- wrappers
    def _wrap_sample(self, orig):
        def sample_actions(*args, **kwargs):
            self._begin_chunk()
            try:
                return orig(*args, **kwargs)
            finally:
                self._end_chunk()

        return sample_actions

    def _wrap_denoise(self, orig):
        def denoise_step(*args, **kwargs):
            self.step = self._counter
            self._counter += 1
            try:
                return orig(*args, **kwargs)
            finally:
                self.step = None

        return denoise_step

    def _begin_chunk(self) -> None:
        self.chunk_index += 1
        self._counter = 0
        self._chunk = _ChunkState()

    def _end_chunk(self) -> None:
        ch = self._chunk
        self._chunk = None
        if ch is None:
            return
        self.last_chunk = {i: torch.stack(steps).numpy() for i, steps in ch.steps.items() if steps}
        self.last_steer_log = ch.steer
        if self.keep_history:
            self.history.append(self.last_chunk)
            self.steer_history.append(self.last_steer_log)

    # -------------------------------------------------------------- hook
    def _make_hook(self, layer: int):
        def fn(h: torch.Tensor):
            step = self.step
            if step is None or self._chunk is None:
                return None  # not inside denoising (training forward, prefix pass, ...)
            self.observed_dtype[layer] = h.dtype
            out = None
            binding = self.steering.get(layer)
            if binding is not None and binding.enabled:
                out, log = self._apply_steer(binding, step, h)
                self._chunk.steer.setdefault(layer, []).append(log)
            if layer in self.capture_layers:
                src = h if out is None else out
                self._chunk.steps.setdefault(layer, []).append(src.detach().to("cpu", torch.float32).clone())
            return out

        return fn

    def activation_dtype(self, layer: int) -> str:
        """The spec's ``target.activation_dtype`` for what was seen at ``layer`` (f32 if nothing yet)."""
        dt = self.observed_dtype.get(self.adapter.resolve_layer(self.policy, layer))
        return {torch.bfloat16: "bf16", torch.float16: "f16"}.get(dt, "f32")

    @staticmethod
    def _apply_steer(binding: SteerBinding, step: int, h: torch.Tensor):
        if binding.steer_tensor is not None:
            with torch.no_grad():
                out, log = binding.steer_tensor(step, h, binding.alpha)
            return out, [[int(p) for p in s] for s in log]
        x = h.detach().to("cpu", torch.float32).numpy()
        n_tokens = x.shape[1]
        new_rows = []
        log = []
        changed = False
        for b in range(x.shape[0]):
            block, steered = binding.apply(step, x[b], n_tokens, binding.alpha)
            steered = [int(p) for p in steered]
            log.append(steered)
            if steered and binding.alpha != 0.0:
                changed = True
                new_rows.append(np.asarray(block, dtype=np.float32).reshape(x[b].shape))
            else:
                new_rows.append(x[b])
        if not changed:
            return None, log
        new = torch.from_numpy(np.stack(new_rows)).to(device=h.device, dtype=h.dtype)
        return new, log

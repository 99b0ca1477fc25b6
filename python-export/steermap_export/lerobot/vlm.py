"""Capture and steer SmolVLA's VLM (the prefix) at every layer: the paper's VLM baselines.

The paper's appendix (Baseline Details) places its mean-difference and regression baselines in
the VLM backbone, at *every* layer, on the token-averaged residual stream
``h̄_l = mean_p h_l^p`` (p over every prefix position), with the additive shift added to every
prefix token at every layer, gated per layer by a linear classifier evaluated on ``h̄_l``. The
authors' code (``pegah-kh/dimas``) does the same: it saves the token mean of each VLM layer's
output in the prefix pass and, at steering time, adds ``alpha * shift`` (alpha 1) to all tokens of
that layer's output when the layer's SVM says the representation is in the source tail.

Where this is in stock LeRobot 0.6.1 (no file patched): ``SmolVLMWithExpertModel.forward`` calls
each VLM text layer's submodules directly, never the layer, so the residual leaving VLM layer
``i`` is ``args[0]`` of a forward pre-hook on ``text_model.layers[i+1].input_layernorm`` (on
``text_model.norm`` after the last layer), shape (batch, prefix length, d_V). It is edited in
place, which changes the real residual (the same tensor is added back after layer i+1's
attention), so a shift at layer i is seen by layer i+1's gate and every later layer.

When: the prefix (image, language and state tokens) goes through the VLM once per action chunk,
inside ``sample_actions`` and before the flow-matching steps; its key/value cache is then read by
the action expert at every flow step. The shift is therefore applied once per chunk, in that
prefix pass, and reaches the actions only through the cached keys and values. (The output of the
last VLM layer feeds only the final norm, whose prefix output SmolVLA's inference discards: a
shift there is applied, as in the authors' code, but cannot change the actions.) The hooks are
active only inside ``sample_actions`` and outside ``denoise_step`` (where the VLM layers are not
run), so a training forward is never touched.

One steermap artifact per VLM layer expresses this within the format (spec §3, §6): ``target.hook``
the layer's module path, ``num_steps`` 1 (the one prefix pass per chunk is "step 0"), method
``mean-difference``, and as the call's block the paper's representation itself, the layer's token
mean ``h̄`` (one row: ``target.tokens`` ``[0]``, ``gate.aggregation`` ``token-mean``). The runtime
gates ``h̄`` and returns ``h̄ + α·δ`` or ``h̄``; the hook adds the change to every prefix position.
That is the spec's ``token-mean`` rule over all positions, but it does not need the prefix length
in the artifact: SmolVLA does not pad the language tokens at batch size 1, so the prefix length
differs between instructions (10 and 13 tokens for the demo's two tasks). The hook adds the
change in f64 and rounds once to the activations' dtype.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .adapters import HookPointError, Wrapped, restore_attributes, wrap_attribute

__all__ = [
    "VLMBinding",
    "VLMHooks",
    "check_vlm_artifact_fits",
    "vlm_hidden_size",
    "vlm_hook_path",
    "vlm_layers",
    "record_vlm_means",
    "resolve_vlm_layer",
]

#: the VLM's text decoder layers, relative to a SmolVLA policy
VLM_LAYERS_PATH = "model.vlm_with_expert.vlm.model.text_model.layers"

#: ``apply(step, block (n_tokens, d) float32, n_tokens, alpha) -> (new block, steered positions)``
ApplyFn = Callable[[int, np.ndarray, int, float], "tuple[np.ndarray, list[int]]"]


def _text_model(policy):
    t = getattr(getattr(policy, "config", None), "type", None)
    if t != "smolvla":
        raise HookPointError(f"VLM hooks are implemented for SmolVLA only, got policy type {t!r}")
    return policy.model.vlm_with_expert.get_vlm_model().text_model


def vlm_layers(policy) -> torch.nn.ModuleList:
    return _text_model(policy).layers


def vlm_hidden_size(policy) -> int:
    return int(policy.model.vlm_with_expert.config.text_config.hidden_size)


def vlm_hook_path(layer: int) -> str:
    """``target.hook`` of a VLM-layer artifact: the layer whose output is steered."""
    return f"{VLM_LAYERS_PATH}.{int(layer)}"


def _reader(policy, i: int) -> torch.nn.Module:
    tm = _text_model(policy)
    return tm.layers[i + 1].input_layernorm if i + 1 < len(tm.layers) else tm.norm


def resolve_vlm_layer(policy, layer: int) -> int:
    n = len(vlm_layers(policy))
    if isinstance(layer, bool) or not isinstance(layer, (int, np.integer)) or not -n <= int(layer) < n:
        raise HookPointError(f"VLM layer {layer!r} is out of range: the VLM has {n} layers ({-n}..{n - 1})")
    return int(layer) % n


def check_vlm_artifact_fits(policy, manifest: dict) -> int:
    """The VLM layer a VLM-layer artifact steers; :class:`HookPointError` if it does not fit."""
    t = manifest["target"]
    hook = str(t.get("hook", ""))
    if not hook.startswith(VLM_LAYERS_PATH + "."):
        raise HookPointError(f"artifact hook {hook!r} is not a VLM layer ({VLM_LAYERS_PATH}.<i>)")
    tail = hook[len(VLM_LAYERS_PATH) + 1 :]
    if not tail.isdigit():
        raise HookPointError(f"artifact hook {hook!r} does not end in a layer index")
    i = resolve_vlm_layer(policy, int(tail))
    if int(t["hidden_size"]) != vlm_hidden_size(policy):
        raise HookPointError(
            f"artifact hidden_size {t['hidden_size']} differs from the VLM's {vlm_hidden_size(policy)}"
        )
    if int(t["num_steps"]) != 1:
        raise HookPointError(f"a VLM-layer artifact has one step (the prefix pass), this one has {t['num_steps']}")
    if manifest["gate"]["aggregation"] != "token-mean" or list(t["tokens"]) != [0]:
        raise HookPointError("a VLM-layer artifact steers the token mean as one row (tokens [0], token-mean)")
    return i


@dataclass
class VLMBinding:
    apply: ApplyFn
    alpha: float


class VLMHooks:
    """Context manager: capture the token mean of, and/or steer, the residual leaving VLM layers
    in SmolVLA's prefix pass (once per action chunk).

    After each prefix pass ``last[i]`` is the float32 token mean (batch, d_V) of layer ``i``'s output
    as the rest of the network sees it (after steering); with ``keep_history`` every pass's dict is
    appended to ``history`` (index = prefix pass, i.e. action chunk, since the hooks were entered),
    and ``steer_log`` gets, per pass, {layer: [steered positions per batch element]}.
    Enter it *outside* :class:`~steermap_export.lerobot.hooks.ExpertHooks` (both wrap the
    ``sample_actions`` instance attribute; they must be removed in reverse order)."""

    def __init__(self, policy, capture: bool = True, keep_history: bool = True, capture_full: bool = False):
        self.policy = policy
        self.n_layers = len(vlm_layers(policy))
        self.capture = capture
        self.capture_full = capture_full  # also keep the whole (batch, prefix, d_V) tensors in ``last_full``
        self.last_full: dict[int, torch.Tensor] = {}
        self.keep_history = keep_history
        self.steering: dict[int, VLMBinding] = {}
        self.prefix_lengths: set[int] = set()  # every prefix length seen (one per instruction)
        self.last: dict[int, np.ndarray] = {}
        self.history: list[dict[int, np.ndarray]] = []
        self.steer_log: list[dict[int, list[list[int]]]] = []
        self._in_sample = False
        self._in_denoise = False
        self._handles: list[Any] = []
        self._wrapped: Wrapped = []
        self.active = False

    def steer(self, layer: int, apply: ApplyFn, alpha: float) -> VLMHooks:
        self.steering[resolve_vlm_layer(self.policy, layer)] = VLMBinding(apply, float(alpha))
        return self

    def __enter__(self) -> VLMHooks:
        fm = self.policy.model
        self._wrap(fm, "sample_actions", self._wrap_sample)
        self._wrap(fm, "denoise_step", self._wrap_denoise)
        for i in range(self.n_layers):
            self._handles.append(_reader(self.policy, i).register_forward_pre_hook(self._make_hook(i)))
        self.active = True
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()
        restore_attributes(self._wrapped)
        self.active = False

    def _wrap(self, obj, name: str, make) -> None:
        wrap_attribute(self._wrapped, obj, name, make)

    def _wrap_sample(self, orig):
        def sample_actions(*args, **kwargs):
            self._in_sample = True
            self.last = {}
            log: dict[int, list[list[int]]] = {}
            self._log = log
            try:
                return orig(*args, **kwargs)
            finally:
                self._in_sample = False
                if self.keep_history:
                    self.history.append(self.last)
                    self.steer_log.append(log)

        return sample_actions

    def _wrap_denoise(self, orig):
        def denoise_step(*args, **kwargs):
            self._in_denoise = True
            try:
                return orig(*args, **kwargs)
            finally:
                self._in_denoise = False

        return denoise_step

    def _make_hook(self, layer: int):
        def pre_hook(_module, args):
            if not self._in_sample or self._in_denoise:
                return None  # a training forward, or (never in 0.6.1) a VLM layer inside a flow step
            h = args[0]
            self.prefix_lengths.add(int(h.shape[1]))
            b = self.steering.get(layer)
            if b is not None:
                # the block of the call is h̄ (one row per batch element); the change goes to every position
                mean = h.detach().to("cpu", torch.float32).mean(dim=1).numpy()
                log, delta, changed = [], np.zeros(mean.shape, np.float64), False
                for k in range(mean.shape[0]):
                    out, steered = b.apply(0, mean[k : k + 1], 1, b.alpha)
                    log.append([int(p) for p in steered])
                    if steered and b.alpha != 0.0:
                        changed = True
                        delta[k] = np.asarray(out, np.float64).reshape(-1) - mean[k].astype(np.float64)
                self._log[layer] = log
                if changed:
                    with torch.no_grad():
                        new = h.detach().to("cpu", torch.float64) + torch.from_numpy(delta)[:, None, :]
                        h.copy_(new.to(device=h.device, dtype=h.dtype))
            if self.capture:
                self.last[layer] = h.detach().to("cpu", torch.float32).mean(dim=1).numpy()
            if self.capture_full:
                self.last_full[layer] = h.detach().to("cpu", torch.float32).clone()
            return None

        return pre_hook


def record_vlm_means(policy, runs, preprocessor=None, postprocessor=None, progress: bool = True) -> dict:
    """Roll ``policy`` out over ``runs`` ((env, seed) pairs, unsteered) and return, per executed
    frame, the token mean of every VLM layer's output in the prefix pass of the chunk that
    produced the frame's action: ``means`` (N, L, d_V) float32, with ``action`` (N, A),
    ``episode`` (N, run index), ``frame`` (N, index in its episode), ``success`` (N, the episode's)
    and ``prefix_lengths`` (those seen). Same seeds, same loop as :func:`.record.record`, so a rerun of the same
    runs gives the same frames and actions (the caller can check them against a recording)."""
    from tqdm.auto import tqdm

    from .hooks import ExpertHooks
    from .rollout import run_episode

    means, action, episode, frame, success = [], [], [], [], []
    with VLMHooks(policy, capture=True, keep_history=True) as vh, ExpertHooks(policy) as hooks:
        for e, (env, seed) in enumerate(tqdm(runs, desc="VLM capture", disable=not progress)):
            ep = run_episode(policy, env, seed, hooks, preprocessor=preprocessor, postprocessor=postprocessor)
            if len(vh.history) != hooks.chunk_index + 1:
                raise RuntimeError(f"{len(vh.history)} prefix passes for {hooks.chunk_index + 1} chunks")
            for t, fr in enumerate(ep.frames):
                h = vh.history[fr.chunk]
                means.append(np.stack([h[i][0] for i in range(vh.n_layers)]))
                action.append(fr.action)
                episode.append(e)
                frame.append(t)
                success.append(ep.success)
    return {
        "means": np.stack(means).astype(np.float32),
        "action": np.stack(action).astype(np.float32),
        "episode": np.asarray(episode, dtype=np.int64),
        "frame": np.asarray(frame, dtype=np.int64),
        "success": np.asarray(success, dtype=bool),
        "prefix_lengths": np.asarray(sorted(vh.prefix_lengths), dtype=np.int64),
    }

"""Policy adapters: where a flow-matching VLA's action-expert residual stream is.

An adapter answers, for one LeRobot policy type:

* where the residual stream leaving action-expert layer ``l`` is, and how to read and
  edit it from outside (a forward hook or pre-hook: no LeRobot file is patched);
* how the flow-matching step index is observed (the policy's flow model exposes
  ``sample_actions`` (one call per action chunk) and ``denoise_step`` (one call per
  flow-matching step); :class:`~steermap_export.lerobot.hooks.ExpertHooks` wraps both
  instance attributes);
* which token of the chunk produced which executed action (``action_token``).

SmolVLA and pi0.5 are built in. Adding a policy is one subclass of
:class:`PolicyAdapter` plus :func:`register_adapter`.

Layer indices accept negatives (``-1`` is the last expert layer, ``-2`` the paper's
second-to-last). Errors: :class:`UnknownPolicyError` for an unregistered policy type,
:class:`HookPointError` for a layer out of range or an artifact that does not fit the
policy (hidden size, number of flow-matching steps, tokens).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

HiddenFn = Callable[[torch.Tensor], "torch.Tensor | None"]


class UnknownPolicyError(ValueError):
    pass


#: what :func:`wrap_attribute` replaced: (object, attribute, was in its __dict__, old value)
Wrapped = list[tuple[Any, str, bool, Any]]


def wrap_attribute(wrapped: Wrapped, obj, name: str, make) -> None:
    """Sets ``obj.name`` (an instance attribute, so the class and other instances are untouched)
    to ``make(current value)`` and records how to undo it in ``wrapped``."""
    had = name in obj.__dict__
    current = getattr(obj, name)
    wrapped.append((obj, name, had, obj.__dict__.get(name)))
    obj.__dict__[name] = make(current)


def restore_attributes(wrapped: Wrapped) -> None:
    """Undoes every :func:`wrap_attribute` in ``wrapped``, last first, and empties it."""
    for obj, name, had, orig in reversed(wrapped):
        if had:
            obj.__dict__[name] = orig
        else:
            obj.__dict__.pop(name, None)
    wrapped.clear()


class HookPointError(ValueError):
    pass


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
    return obj


def policy_type_of(policy: Any) -> str:
    """The LeRobot policy type (``policy.config.type``, else ``policy.name``)."""
    cfg = getattr(policy, "config", None)
    t = None
    if cfg is not None:
        try:
            t = cfg.type
        except Exception:  # noqa: BLE001 - a config outside the draccus registry
            t = getattr(cfg, "policy_type", None)
    return t or getattr(policy, "name", None) or type(policy).__name__


class PolicyAdapter(abc.ABC):
    """Base class; subclasses set the paths and how hooks read/edit the residual."""

    policy_type: str = ""
    flow_model_path: str = "model"  # the module with sample_actions / denoise_step
    layers_path: str = ""  # ModuleList of action-expert decoder layers (relative to the policy)
    default_aggregation: str = "per-token"

    # ----------------------------------------------------------------- shape
    def flow_model(self, policy) -> nn.Module:
        return _get(policy, self.flow_model_path)

    def layers(self, policy) -> nn.ModuleList:
        return _get(policy, self.layers_path)

    def num_layers(self, policy) -> int:
        return len(self.layers(policy))

    def resolve_layer(self, policy, layer: int) -> int:
        n = self.num_layers(policy)
        if isinstance(layer, bool) or not isinstance(layer, int):
            raise HookPointError(f"layer must be an integer, got {layer!r}")
        if not -n <= layer < n:
            raise HookPointError(
                f"layer {layer} is out of range for {self.policy_type}: its action expert has {n} layers "
                f"(valid: {-n}..{n - 1}; negative counts from the end, -2 is the second-to-last)"
            )
        return layer % n

    def hook_path(self, policy, layer: int) -> str:
        """The module path recorded as ``target.hook`` (the layer whose output is steered)."""
        return f"{self.layers_path}.{self.resolve_layer(policy, layer)}"

    @abc.abstractmethod
    def hidden_size(self, policy) -> int:
        """Per policy type."""

    @abc.abstractmethod
    def num_steps(self, policy) -> int:
        """Per policy type."""

    def chunk_size(self, policy) -> int:
        return int(policy.config.chunk_size)

    def n_action_steps(self, policy) -> int:
        return int(getattr(policy.config, "n_action_steps", self.chunk_size(policy)))

    def action_token(self, policy, k: int) -> int:
        """Token position (in the chunk's suffix) that produced the k-th executed action of the chunk."""
        return k

    def default_tokens(self, policy) -> list[int]:
        return list(range(min(self.n_action_steps(policy), self.chunk_size(policy))))

    # ----------------------------------------------------------------- hooks
    @abc.abstractmethod
    def register(self, policy, layer: int, fn: HiddenFn):
        """Call ``fn(hidden)`` with the residual (batch, tokens, d) leaving ``layer``; a returned
        tensor replaces it in the real forward. Returns a removable handle."""

    def describe(self, policy) -> dict:
        return {
            "policy_type": self.policy_type,
            "num_layers": self.num_layers(policy),
            "hidden_size": self.hidden_size(policy),
            "num_steps": self.num_steps(policy),
            "chunk_size": self.chunk_size(policy),
            "n_action_steps": self.n_action_steps(policy),
        }


class SmolVLAAdapter(PolicyAdapter):
    """SmolVLA (``lerobot.policies.smolvla``).

    ``SmolVLMWithExpertModel.forward`` calls each expert layer's submodules (norms,
    projections, mlp) directly, never the layer, so a hook on the layer never fires.
    The residual leaving expert layer ``i`` is the first argument of the next call that
    reads it: ``lm_expert.layers[i+1].input_layernorm`` (or ``lm_expert.norm`` after the
    last layer). A forward pre-hook there sees it as ``args[0]``, shape
    (batch, chunk_size, expert hidden); it is edited in place, which changes the real
    residual (that tensor is also the residual added back after attention). With fewer
    expert layers than VLM layers the skipped positions pass the tensor through
    unchanged, so the same rule holds. In inference the expert runs only inside
    ``denoise_step`` (the prefix pass has no expert input), once per flow-matching step.
    """

    policy_type = "smolvla"
    layers_path = "model.vlm_with_expert.lm_expert.layers"

    def hidden_size(self, policy) -> int:
        return int(policy.model.vlm_with_expert.expert_hidden_size)

    def num_steps(self, policy) -> int:
        return int(policy.config.num_steps)

    def reader_module(self, policy, layer: int) -> nn.Module:
        i = self.resolve_layer(policy, layer)
        expert = policy.model.vlm_with_expert.lm_expert
        if i + 1 < len(expert.layers):
            return expert.layers[i + 1].input_layernorm
        return expert.norm

    def register(self, policy, layer: int, fn: HiddenFn):
        module = self.reader_module(policy, layer)

        def pre_hook(_module, args):
            h = args[0]
            new = fn(h)
            if new is not None and new is not h:
                with torch.no_grad():
                    h.copy_(new.to(dtype=h.dtype, device=h.device))
            return None

        return module.register_forward_pre_hook(pre_hook)


class PI05Adapter(PolicyAdapter):
    """pi0.5 (``lerobot.policies.pi05``).

    At inference ``denoise_step`` runs the expert alone
    (``PaliGemmaWithExpertModel.forward`` with no prefix embeddings), through
    ``PiGemmaModel.forward``, which calls each ``gemma_expert.model.layers[i]`` as a
    module; a forward hook sees the layer's output (batch, 50, 1024) and may return a
    replacement. The paper steers tokens 0..9 with a majority gate (the default here).
    (Training forwards run the layers through ``compute_layer_complete``, which the hooks
    do not see; steering is an inference-time intervention.)
    """

    policy_type = "pi05"
    layers_path = "model.paligemma_with_expert.gemma_expert.model.layers"
    default_aggregation = "majority"

    def hidden_size(self, policy) -> int:
        return int(policy.model.paligemma_with_expert.gemma_expert.config.hidden_size)

    def num_steps(self, policy) -> int:
        return int(policy.config.num_inference_steps)

    def default_tokens(self, policy) -> list[int]:
        return list(range(min(10, self.chunk_size(policy))))

    def register(self, policy, layer: int, fn: HiddenFn):
        module = self.layers(policy)[self.resolve_layer(policy, layer)]

        def hook(_module, _args, output):
            h = output[0] if isinstance(output, tuple) else output
            new = fn(h)
            if new is None or new is h:
                return None
            new = new.to(dtype=h.dtype, device=h.device)
            return (new, *output[1:]) if isinstance(output, tuple) else new

        return module.register_forward_hook(hook)


ADAPTERS: dict[str, PolicyAdapter] = {}


def register_adapter(adapter: PolicyAdapter, override: bool = False) -> PolicyAdapter:
    if not adapter.policy_type:
        raise ValueError("an adapter needs a policy_type")
    if adapter.policy_type in ADAPTERS and not override:
        raise ValueError(f"an adapter for {adapter.policy_type!r} is already registered (pass override=True)")
    ADAPTERS[adapter.policy_type] = adapter
    return adapter


register_adapter(SmolVLAAdapter())
register_adapter(PI05Adapter())


def get_adapter(policy_or_type: Any) -> PolicyAdapter:
    t = policy_or_type if isinstance(policy_or_type, str) else policy_type_of(policy_or_type)
    try:
        return ADAPTERS[t]
    except KeyError:
        raise UnknownPolicyError(
            f"no steermap adapter for policy type {t!r}; supported: {sorted(ADAPTERS)}. "
            "Add one with steermap_export.lerobot.register_adapter(...) (see docs/lerobot.md)."
        ) from None


def check_artifact_fits(policy, adapter: PolicyAdapter, layer: int, target: dict) -> int:
    """Raise :class:`HookPointError` if an artifact's ``target`` does not fit the policy; return the layer."""
    i = adapter.resolve_layer(policy, layer)
    d = adapter.hidden_size(policy)
    if int(target["hidden_size"]) != d:
        raise HookPointError(
            f"artifact hidden_size {target['hidden_size']} differs from the {adapter.policy_type} "
            f"action expert's hidden size {d} at layer {layer}"
        )
    m = adapter.num_steps(policy)
    if int(target["num_steps"]) != m:
        raise HookPointError(
            f"artifact has {target['num_steps']} flow-matching steps, the policy runs {m} "
            f"(set the policy's num_steps / num_inference_steps to match)"
        )
    c = adapter.chunk_size(policy)
    if max(target["tokens"]) >= c:
        raise HookPointError(f"artifact selects token {max(target['tokens'])}, the policy's chunk has {c} tokens")
    return i

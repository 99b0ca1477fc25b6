"""The VLM hooks (``steermap_export.lerobot.vlm``) on a tiny stock SmolVLA (offline): what they
capture is the VLM's own per-layer output, a zero shift changes nothing, a shift at every layer
reaches the actions (one at the last layer alone cannot: only the final norm reads it), and the
hooks leave nothing behind."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.skip_policy import require

torch = require("torch", "lerobot", "transformers")

from steermap_export.lerobot import ExpertHooks  # noqa: E402
from steermap_export.lerobot.adapters import HookPointError  # noqa: E402
from steermap_export.lerobot.tiny import build_tiny_smolvla  # noqa: E402
from steermap_export.lerobot.vlm import (  # noqa: E402
    VLMHooks,
    check_vlm_artifact_fits,
    vlm_hidden_size,
    vlm_hook_path,
    vlm_layers,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    return build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)


@pytest.fixture(scope="module")
def batch(smolvla):
    _, pre, _ = smolvla
    g = torch.Generator().manual_seed(1)
    raw = {
        "observation.images.image": torch.rand(1, 3, 64, 64, generator=g),
        "observation.state": torch.randn(1, 8, generator=g),
        "task": ["pick up the red cube"],
    }
    return pre(raw)


def _noise(policy, seed=3):
    c = policy.config
    return torch.randn(1, c.chunk_size, c.max_action_dim, generator=torch.Generator().manual_seed(seed))


def _chunk(policy, batch):
    with torch.inference_mode():
        return policy.predict_action_chunk(batch, noise=_noise(policy))


def _shift(delta, fire=True):
    """An apply function (the runtime's signature) that adds ``delta`` to the one-row block."""

    def apply(step, block, n_tokens, alpha):
        assert step == 0 and n_tokens == 1 and block.shape == (1, delta.size)
        return (block + alpha * delta, [0]) if fire else (block, [])

    return apply


def _prefix_residuals_by_hand(policy, batch):
    """The residual leaving each VLM layer, from the stock forward alone: record the prefix pass's
    arguments, then rerun it on the first i+1 layers with the final norm replaced by the identity."""
    vwe = policy.model.vlm_with_expert
    calls = []
    orig = vwe.forward

    def spy(*args, **kwargs):
        if kwargs.get("inputs_embeds", [None])[0] is not None and kwargs.get("past_key_values") is None:
            calls.append({k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in kwargs.items()})
            calls[-1]["inputs_embeds"] = [kwargs["inputs_embeds"][0].clone(), None]
        return orig(*args, **kwargs)

    vwe.forward = spy
    try:
        _chunk(policy, batch)
    finally:
        del vwe.forward
    (kw,) = calls
    tm = vwe.get_vlm_model().text_model
    layers, norm, n = tm.layers, tm.norm, vwe.num_vlm_layers
    out = []
    try:
        tm.norm = torch.nn.Identity()
        for i in range(len(layers)):
            tm.layers = layers[: i + 1]
            vwe.num_vlm_layers = i + 1
            with torch.inference_mode():
                (h, _), _ = vwe.forward(**{**kw, "inputs_embeds": [kw["inputs_embeds"][0].clone(), None]})
            out.append(h.clone())
    finally:
        tm.layers, tm.norm, vwe.num_vlm_layers = layers, norm, n
    return out


def test_capture_is_the_vlm_layer_outputs_of_a_manual_forward(smolvla, batch):
    policy = smolvla[0]
    by_hand = _prefix_residuals_by_hand(policy, batch)
    assert len(by_hand) == len(vlm_layers(policy)) == 4
    with VLMHooks(policy, capture_full=True) as vh:
        _chunk(policy, batch)
    assert len(vh.history) == 1 and sorted(vh.last) == [0, 1, 2, 3]
    for i, h in enumerate(by_hand):
        assert h.shape[-1] == vlm_hidden_size(policy)
        torch.testing.assert_close(vh.last_full[i], h.float(), rtol=0, atol=0)
        np.testing.assert_array_equal(vh.last[i], h.float().mean(dim=1).numpy())
    assert vh.prefix_lengths == {by_hand[0].shape[1]}


def test_zero_shift_is_the_identity_and_capture_changes_nothing(smolvla, batch):
    policy = smolvla[0]
    base = _chunk(policy, batch)
    d = vlm_hidden_size(policy)
    with VLMHooks(policy) as vh:
        for i in range(4):
            vh.steer(i, _shift(np.zeros(d, np.float32)), 1.0)
        zero = _chunk(policy, batch)
    assert torch.equal(zero, base)
    assert vh.steer_log[0] == {i: [[0]] for i in range(4)}  # every gate fired, nothing moved


def test_a_shift_at_every_layer_reaches_the_actions(smolvla, batch):
    policy = smolvla[0]
    base = _chunk(policy, batch)
    d = vlm_hidden_size(policy)
    delta = np.full(d, 0.5, np.float32)

    def steered(layers, fire=True, alpha=1.0):
        with VLMHooks(policy, capture_full=True) as vh:
            for i in layers:
                vh.steer(i, _shift(delta, fire), alpha)
            return _chunk(policy, batch), vh

    every, vh = steered(range(4))
    assert (every - base).abs().max() > 1e-3
    # the shift is added to every prefix position of the layer's output
    with VLMHooks(policy, capture_full=True) as ref:
        _chunk(policy, batch)
    torch.testing.assert_close(vh.last_full[0] - ref.last_full[0], torch.full_like(ref.last_full[0], 0.5))
    # the last layer's output feeds only the final norm, whose prefix output inference discards
    assert torch.equal(steered([3])[0], base)
    assert not torch.equal(steered([0])[0], base)
    # a gate that does not fire, and alpha 0, leave the actions unchanged
    assert torch.equal(steered(range(4), fire=False)[0], base)
    assert torch.equal(steered(range(4), alpha=0.0)[0], base)


def test_the_hooks_touch_only_the_prefix_pass_and_leave_nothing_behind(smolvla, batch):
    policy = smolvla[0]
    fm = policy.model
    n_hooks = sum(len(m._forward_pre_hooks) for m in policy.modules())
    with VLMHooks(policy) as vh, ExpertHooks(policy) as eh:
        for _ in range(3):
            _chunk(policy, batch)
        assert len(vh.history) == eh.chunk_index + 1 == 3  # one prefix pass per chunk
    assert "sample_actions" not in fm.__dict__ and "denoise_step" not in fm.__dict__
    assert sum(len(m._forward_pre_hooks) for m in policy.modules()) == n_hooks
    # outside sample_actions (a training-style prefix forward) nothing is captured
    with VLMHooks(policy) as vh:
        images, img_masks = policy.prepare_images(batch)
        state = policy.prepare_state(batch)
        lang, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
        with torch.inference_mode():
            embs, pad, att = fm.embed_prefix(images, img_masks, lang, mask, state=state)
            from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks

            fm.vlm_with_expert.forward(
                attention_mask=make_att_2d_masks(pad, att),
                position_ids=torch.cumsum(pad, dim=1) - 1,
                past_key_values=None,
                inputs_embeds=[embs, None],
                use_cache=True,
            )
    assert vh.history == [] and vh.last == {}


def test_vlm_artifact_checks(smolvla):
    policy = smolvla[0]
    man = {
        "target": {"hook": vlm_hook_path(2), "hidden_size": vlm_hidden_size(policy), "num_steps": 1, "tokens": [0]},
        "gate": {"aggregation": "token-mean"},
    }
    assert check_vlm_artifact_fits(policy, man) == 2
    bad = [
        {**man["target"], "hook": "model.vlm_with_expert.lm_expert.layers.2"},
        {**man["target"], "hook": vlm_hook_path(4)},
        {**man["target"], "hook": vlm_hook_path(1) + ".mlp"},
        {**man["target"], "hidden_size": 96},
        {**man["target"], "num_steps": 10},
        {**man["target"], "tokens": [0, 1]},
    ]
    for t in bad:
        with pytest.raises(HookPointError):
            check_vlm_artifact_fits(policy, {**man, "target": t})
    with pytest.raises(HookPointError):
        check_vlm_artifact_fits(policy, {**man, "gate": {"aggregation": "per-token"}})

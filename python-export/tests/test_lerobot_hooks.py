"""Capture and steering hooks on a tiny stock SmolVLA and on a hand-assembled pi0.5 expert stack (offline).

The ``test_pi05_expert_stack_*`` tests run on ``helpers/tiny_pi05.py`` (LeRobot's Gemma expert
layers and ``denoise_step`` inside a stand-in policy), not on LeRobot's ``PI05Policy``; the stock
policy is tested (opt-in, it is ~4 B parameters) in test_lerobot_pi05_stock.py."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.skip_policy import require

torch = require("torch", "lerobot", "transformers")

from helpers.artifacts import write_always_on_artifact  # noqa: E402
from helpers.tiny_pi05 import build_tiny_pi05_policy  # noqa: E402
from steermap_export.lerobot import (  # noqa: E402
    ExpertHooks,
    HookPointError,
    PolicyAdapter,
    UnknownPolicyError,
    check_lerobot_version,
    get_adapter,
)
from steermap_export.lerobot.adapters import ADAPTERS, register_adapter  # noqa: E402
from steermap_export.lerobot.steering import load_steering  # noqa: E402
from steermap_export.lerobot.tiny import build_tiny_smolvla  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    policy, pre, post = build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)
    return policy, pre, post


@pytest.fixture(scope="module")
def smol_batch(smolvla):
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


def _chunk(policy, batch, noise):
    with torch.inference_mode():
        return policy.predict_action_chunk(batch, noise=noise.clone())


# ---------------------------------------------------------------- SmolVLA


def test_version_check_messages():
    from steermap_export.lerobot import UnsupportedLeRobotVersion

    assert check_lerobot_version("0.6.1") == "0.6.1"
    with pytest.raises(UnsupportedLeRobotVersion, match=r">=0.6,<0.7"):
        check_lerobot_version("0.5.2")
    with pytest.raises(UnsupportedLeRobotVersion, match=r"found lerobot 0.7.0"):
        check_lerobot_version("0.7.0")


def test_smolvla_last_layer_capture_equals_velocity(smolvla, smol_batch):
    """The captured residual leaving the last layer, through norm + action_out_proj, is the step's velocity."""
    policy, _, _ = smolvla
    fm = policy.model
    velocities = []
    h_out = fm.action_out_proj.register_forward_hook(lambda m, a, o: velocities.append(o.detach().clone()))
    try:
        with ExpertHooks(policy) as hooks:
            hooks.capture(-1)
            _chunk(policy, smol_batch, _noise(policy))
            cap = hooks.last_chunk[hooks.adapter.num_layers(policy) - 1]
    finally:
        h_out.remove()
    M = policy.config.num_steps
    assert cap.shape == (M, 1, policy.config.chunk_size, 96)
    assert len(velocities) == M
    expert = fm.vlm_with_expert.lm_expert
    with torch.no_grad():
        for m in range(M):
            v = fm.action_out_proj(expert.norm(torch.from_numpy(cap[m])).float())
            assert torch.equal(v, velocities[m]), m


@pytest.mark.parametrize("layer", [0, -2])
def test_smolvla_intermediate_capture_equals_layer_output(smolvla, smol_batch, layer):
    """Layer i's output recomputed from its own parts (attention residual + MLP) equals the capture."""
    policy, _, _ = smolvla
    adapter = get_adapter(policy)
    i = adapter.resolve_layer(policy, layer)
    lay = policy.model.vlm_with_expert.lm_expert.layers[i]
    resid, mlp_out = [], []
    hs = [
        lay.post_attention_layernorm.register_forward_pre_hook(lambda m, a: resid.append(a[0].detach().clone())),
        lay.mlp.register_forward_hook(lambda m, a, o: mlp_out.append(o.detach().clone())),
    ]
    try:
        with ExpertHooks(policy) as hooks:
            hooks.capture(layer)
            _chunk(policy, smol_batch, _noise(policy))
            cap = hooks.last_chunk[i]
    finally:
        for h in hs:
            h.remove()
    M = policy.config.num_steps
    assert len(resid) == len(mlp_out) == M
    for m in range(M):
        assert torch.equal(torch.from_numpy(cap[m]), (mlp_out[m] + resid[m]).float()), m


def test_smolvla_hooks_removed_and_no_effect_when_idle(smolvla, smol_batch):
    policy, _, _ = smolvla
    noise = _noise(policy)
    base = _chunk(policy, smol_batch, noise)
    with ExpertHooks(policy) as hooks:
        hooks.capture(-2)
        assert "denoise_step" in policy.model.__dict__
        same = _chunk(policy, smol_batch, noise)
    assert torch.equal(base, same)  # capture alone changes nothing
    assert "denoise_step" not in policy.model.__dict__ and "sample_actions" not in policy.model.__dict__
    for mod in policy.modules():
        assert not mod._forward_pre_hooks and not mod._forward_hooks


def test_smolvla_steering_edits_residual_and_alpha0_is_identity(smolvla, smol_batch, tmp_path):
    policy, _, _ = smolvla
    art = write_always_on_artifact(tmp_path / "a.steer.safetensors", policy, layer=-2, method="dimas")
    noise = _noise(policy)
    base = _chunk(policy, smol_batch, noise)

    plan0 = load_steering(policy, art, alpha=0.0)
    with ExpertHooks(policy) as hooks:
        plan0.install(hooks)
        out0 = _chunk(policy, smol_batch, noise)
        log0 = hooks.last_steer_log[plan0.layer]
    assert torch.equal(out0, base)  # alpha = 0: bit-for-bit unchanged
    assert len(log0) == policy.config.num_steps and all(entry == [plan0.manifest["target"]["tokens"]] for entry in log0)

    plan1 = load_steering(policy, art, alpha=1.0)
    with ExpertHooks(policy) as hooks:
        plan1.install(hooks)
        hooks.capture(-2)
        out1 = _chunk(policy, smol_batch, noise)
        cap = hooks.last_chunk[plan1.layer]
    assert not torch.allclose(out1, base, atol=1e-3)  # actions change
    # the residual downstream of the hook really is the steered one: alpha = 1 gives exactly y
    toks = plan1.manifest["target"]["tokens"]
    from steermap_export.reference import read_file

    a = read_file(art)
    for m in range(policy.config.num_steps):
        img = a.f32(f"steps.{m}.image")
        for p in toks:
            row = cap[m, 0, p]
            assert any(np.array_equal(row, y) for y in img)


def test_smolvla_mean_difference_changes_actions(smolvla, smol_batch, tmp_path):
    policy, _, _ = smolvla
    art = write_always_on_artifact(tmp_path / "md.steer.safetensors", policy, layer=-1, method="mean-difference")
    noise = _noise(policy)
    base = _chunk(policy, smol_batch, noise)
    plan = load_steering(policy, art, alpha=0.5)
    with ExpertHooks(policy) as hooks:
        plan.install(hooks)
        out = _chunk(policy, smol_batch, noise)
    assert not torch.allclose(out, base, atol=1e-3)


def test_smolvla_errors(smolvla, tmp_path):
    policy, _, _ = smolvla
    adapter = get_adapter(policy)
    n = adapter.num_layers(policy)
    assert adapter.resolve_layer(policy, -1) == n - 1
    assert adapter.hook_path(policy, -2) == f"model.vlm_with_expert.lm_expert.layers.{n - 2}"
    with pytest.raises(HookPointError, match="out of range"):
        adapter.resolve_layer(policy, n)
    with pytest.raises(HookPointError, match="out of range"):
        ExpertHooks(policy).capture(-n - 1)
    with pytest.raises(UnknownPolicyError, match="smolvla"):
        get_adapter("act")
    # an artifact fitted for another width
    pi = build_tiny_pi05_policy(hidden=32, layers=2, chunk_size=10)
    art = write_always_on_artifact(tmp_path / "pi.steer.safetensors", pi, layer=-1)
    with pytest.raises(HookPointError, match="policy type"):
        load_steering(policy, art)
    with pytest.raises(HookPointError, match="hidden_size 32"):
        load_steering(policy, art, allow_policy_mismatch=True)


def test_adding_an_adapter_is_one_class(smolvla):
    policy, _, _ = smolvla

    class Alias(type(get_adapter("smolvla"))):
        policy_type = "my_smolvla"

    register_adapter(Alias())
    try:
        assert get_adapter("my_smolvla").hidden_size(policy) == 96
    finally:
        ADAPTERS.pop("my_smolvla")
    assert issubclass(Alias, PolicyAdapter)


# ---------------------------------------------------------------- pi0.5 expert stack


@pytest.fixture(scope="module")
def pi05():
    return build_tiny_pi05_policy(hidden=32, layers=3, chunk_size=50, n_action_steps=10)


def test_pi05_expert_stack_capture_equals_layer_output(pi05):
    """On the hand-assembled pi0.5 stand-in (helpers/tiny_pi05.py: LeRobot's Gemma expert layers and
    ``denoise_step``, no PaliGemma prefix, not ``PI05Policy``): captures equal the layer's own output.
    The stock policy: test_lerobot_pi05_stock.py."""
    policy = pi05
    state = torch.randn(1, 8, generator=torch.Generator().manual_seed(0))
    noise = _noise(policy)
    layers = policy.model.paligemma_with_expert.gemma_expert.model.layers
    norm = policy.model.paligemma_with_expert.gemma_expert.model.norm
    calls = []  # (args, kwargs) of layer 1 and the velocity of each step
    from lerobot.policies.common.vla_utils import clone_past_key_values

    def pre(m, a, k):  # snapshot the inputs (the cache is appended to by the layer itself)
        k = dict(k)
        k["past_key_values"] = clone_past_key_values(k["past_key_values"])
        calls.append((tuple(x.detach().clone() for x in a), k))

    h1 = layers[1].register_forward_pre_hook(pre, with_kwargs=True)
    vel = []
    h2 = policy.model.action_out_proj.register_forward_hook(lambda m, a, o: vel.append(o.detach().clone()))
    try:
        with ExpertHooks(policy) as hooks:
            hooks.capture(1, -1)
            with torch.no_grad():
                policy.predict_action_chunk({"observation.state": state}, noise=noise)
            cap1, cap_last = hooks.last_chunk[1], hooks.last_chunk[2]
    finally:
        h1.remove()
        h2.remove()
    M = policy.config.num_inference_steps
    assert cap1.shape == (M, 1, 50, 32) and len(calls) == M == len(vel)
    with torch.no_grad():
        for m in range(M):
            args, kwargs = calls[m]
            recomputed = layers[1](*args, **kwargs)  # the layer itself, run again on its own inputs
            assert torch.equal(torch.from_numpy(cap1[m]), recomputed.float()), m
            cond = kwargs["adarms_cond"]
            v = policy.model.action_out_proj(norm(torch.from_numpy(cap_last[m]), cond)[0].float())
            assert torch.equal(v, vel[m]), m


def test_pi05_expert_stack_steering_majority_and_alpha0(pi05, tmp_path):
    """On the pi0.5 stand-in (helpers/tiny_pi05.py, not ``PI05Policy``): alpha 0 is the identity, the
    majority gate steers tokens 0..9 together, steering changes the chunk."""
    policy = pi05
    adapter = get_adapter(policy)
    assert adapter.policy_type == "pi05" and adapter.default_tokens(policy) == list(range(10))
    art = write_always_on_artifact(tmp_path / "pi.steer.safetensors", policy, layer=-2, method="dimas")
    state = torch.randn(1, 8, generator=torch.Generator().manual_seed(0))
    noise = _noise(policy)

    def run(alpha=None):
        with ExpertHooks(policy) as hooks:
            if alpha is not None:
                load_steering(policy, art, alpha=alpha).install(hooks)
            with torch.no_grad():
                out = policy.predict_action_chunk({"observation.state": state}, noise=noise.clone())
            return out, hooks.last_steer_log

    base, _ = run()
    out0, log0 = run(0.0)
    out1, log1 = run(0.5)
    assert torch.equal(base, out0)
    assert not torch.allclose(base, out1, atol=1e-3)
    assert log1[1][0][0] == list(range(10))  # majority gate: all ten tokens steered together
    assert len(log1[1]) == policy.config.num_inference_steps
    with pytest.raises(HookPointError, match="out of range"):
        adapter.resolve_layer(policy, 3)


def test_no_lerobot_file_is_modified():
    """Every installed LeRobot .py file still matches its wheel RECORD hash."""
    import base64
    import hashlib
    import importlib.metadata

    dist = importlib.metadata.distribution("lerobot")
    checked = 0
    for f in dist.files or []:
        if f.hash is None or not str(f).endswith(".py"):
            continue
        p = f.locate()
        if not p.exists():
            continue
        digest = hashlib.new(f.hash.mode, p.read_bytes()).digest()
        assert base64.urlsafe_b64encode(digest).rstrip(b"=").decode() == f.hash.value, str(f)
        checked += 1
    if checked == 0:
        pytest.skip("LeRobot installed without a RECORD (editable install?)")

"""LeRobot's stock ``PI05Policy`` (built from its own ``PI05Config``, random weights, offline) under the
steermap capture and steering hooks: not the tiny pi0.5 expert stack of ``helpers.tiny_pi05``.

Opt-in (``STEERMAP_STOCK_PI05=1``), declared in ``helpers/skip_policy.ALLOWED_SKIPS``: the smallest
pi0.5 that runs is the real size, about 4.1 B parameters (``helpers/stock_pi05.py`` says why);
measured on 2 shared CPU cores: ~17 GiB peak RSS, 2-7 min to build, ~30 s per action chunk
(``benchmarks/pi05_stock.py``).
"""

from __future__ import annotations

import os

import pytest

from helpers.skip_policy import STOCK_PI05_REASON, require

torch = require("torch", "lerobot", "transformers")
if os.environ.get("STEERMAP_STOCK_PI05") != "1":
    pytest.skip(STOCK_PI05_REASON, allow_module_level=True)

from helpers.artifacts import write_always_on_artifact  # noqa: E402
from helpers.stock_pi05 import build_stock_pi05, stock_pi05_batch, stock_pi05_noise  # noqa: E402
from steermap_export.lerobot import ExpertHooks, get_adapter  # noqa: E402
from steermap_export.lerobot.steering import load_steering  # noqa: E402


@pytest.fixture(scope="module")
def pi05():
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    return build_stock_pi05()


def test_stock_pi05_policy_capture_and_steering(pi05, tmp_path):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch

    policy = pi05
    assert type(policy) is PI05Policy and type(policy.model) is PI05Pytorch  # LeRobot's own classes
    adapter = get_adapter(policy)
    assert adapter.policy_type == "pi05" and adapter.hidden_size(policy) == 1024
    assert adapter.num_steps(policy) == 10 and adapter.default_tokens(policy) == list(range(10))
    layers = policy.model.paligemma_with_expert.gemma_expert.model.layers
    i = adapter.resolve_layer(policy, -2)
    assert i == len(layers) - 2 == 16
    batch, noise = stock_pi05_batch(policy), stock_pi05_noise(policy)

    # capture: what the hooks record is the layer's own output, at every denoising step
    seen = []
    h = layers[i].register_forward_hook(
        lambda m, a, o: seen.append((o[0] if isinstance(o, tuple) else o).detach().clone())
    )
    try:
        with ExpertHooks(policy) as hooks, torch.no_grad():
            hooks.capture(-2)
            base = policy.predict_action_chunk(batch, noise=noise.clone())
            cap = hooks.last_chunk[i]
    finally:
        h.remove()
    assert cap.shape == (10, 1, 50, 1024) and len(seen) == 10  # the expert runs once per step, never in the prefix pass
    for m in range(10):
        assert torch.equal(torch.from_numpy(cap[m]), seen[m].float()), m

    # steering: alpha 0 is the identity, alpha 0.5 changes the chunk, majority gate over tokens 0..9
    art = write_always_on_artifact(tmp_path / "pi.steer.safetensors", policy, layer=-2, method="dimas")

    def run(alpha):
        with ExpertHooks(policy) as hooks, torch.no_grad():
            load_steering(policy, art, alpha=alpha).install(hooks)
            out = policy.predict_action_chunk(batch, noise=noise.clone())
            return out, hooks.last_steer_log

    out0, _ = run(0.0)
    out1, log1 = run(0.5)
    assert base.shape == (1, 50, 7)
    assert torch.equal(base, out0)
    assert not torch.allclose(base, out1, atol=1e-4)
    assert len(log1[i]) == 10 and all(step[0] == list(range(10)) for step in log1[i])

"""The ``native`` steering backend (the ``steermap`` wheel) in LeRobot rollouts: registered and
the default, identical to the ``reference`` oracle inside a tiny stock SmolVLA, in place on CPU
tensors, and the device path that moves only the selected tokens (run here on CPU tensors)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.skip_policy import require

torch = require("torch", "lerobot", "transformers")
pytest.importorskip("steermap")

from helpers.artifacts import write_always_on_artifact  # noqa: E402
from steermap_export.lerobot import ExpertHooks  # noqa: E402
from steermap_export.lerobot.steering import BACKENDS, default_backend, load_steering  # noqa: E402
from steermap_export.lerobot.tiny import build_tiny_smolvla  # noqa: E402
from steermap_export.reference import SteermapError  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    return build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)


@pytest.fixture(scope="module")
def smol_batch(smolvla):
    _, pre, _ = smolvla
    g = torch.Generator().manual_seed(1)
    raw = {
        "observation.images.image": torch.rand(2, 3, 64, 64, generator=g),
        "observation.state": torch.randn(2, 8, generator=g),
        "task": ["pick up the red cube", "lift the cube"],
    }
    return pre(raw)


def _chunk(policy, batch, plan=None, seed=3):
    c = policy.config
    noise = torch.randn(2, c.chunk_size, c.max_action_dim, generator=torch.Generator().manual_seed(seed))
    with ExpertHooks(policy) as hooks:
        if plan is not None:
            plan.install(hooks)
        hooks.capture(-2)
        with torch.inference_mode():
            out = policy.predict_action_chunk(batch, noise=noise)
        layer = plan.layer if plan is not None else None
        return out, hooks.last_chunk, (hooks.last_steer_log.get(layer) if plan is not None else None)


def test_native_is_registered_and_the_default(smolvla, tmp_path):
    policy, _, _ = smolvla
    assert {"native", "reference"} <= set(BACKENDS)
    assert default_backend() == "native"
    art = write_always_on_artifact(tmp_path / "a.steer.safetensors", policy, layer=-2)
    plan = load_steering(policy, art)
    assert type(plan.backend).__name__ == "_NativeBackend"
    assert plan.backend.manifest == load_steering(policy, art, backend="reference").manifest


@pytest.mark.parametrize("method", ["dimas", "mean-difference"])
@pytest.mark.parametrize("alpha", [0.5, 1.0, 0.3])
def test_native_rollout_equals_reference(smolvla, smol_batch, tmp_path, method, alpha):
    policy, _, _ = smolvla
    art = write_always_on_artifact(tmp_path / f"{method}.steer.safetensors", policy, layer=-2, method=method)
    base, _, _ = _chunk(policy, smol_batch)
    nat, nat_cap, nat_log = _chunk(policy, smol_batch, load_steering(policy, art, alpha=alpha, backend="native"))
    ref, ref_cap, ref_log = _chunk(policy, smol_batch, load_steering(policy, art, alpha=alpha, backend="reference"))
    assert nat_log == ref_log and len(nat_log) == policy.config.num_steps
    assert not torch.allclose(nat, base, atol=1e-3)
    if alpha in (0.5, 1.0):  # alpha exact in f32: the runtimes agree bit for bit
        assert torch.equal(nat, ref)
        for layer in ref_cap:
            np.testing.assert_array_equal(nat_cap[layer], ref_cap[layer])
    else:  # the blend may round differently by an ulp
        torch.testing.assert_close(nat, ref, rtol=1e-4, atol=1e-5)


def _backend(policy, tmp_path, **kw):
    art = write_always_on_artifact(tmp_path / "b.steer.safetensors", policy, layer=-2, **kw)
    return load_steering(policy, art, backend="native").backend, load_steering(policy, art, backend="reference").backend


def _reference_steer(ref, step, h, alpha):
    x = h.to(torch.float32).numpy()
    out, log = [], []
    for b in range(x.shape[0]):
        o, s = ref.apply(step, x[b], x.shape[1], alpha)
        out.append(o)
        log.append(list(s))
    return torch.from_numpy(np.stack(out)).to(h.dtype), log


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_steer_tensor_cpu_in_place(smolvla, tmp_path, dtype):
    policy, _, _ = smolvla
    nat, ref = _backend(policy, tmp_path, tokens=[0, 3, 5])
    d = policy.config.chunk_size
    h = torch.randn(3, d, nat.steerer.hidden_size, generator=torch.Generator().manual_seed(0)).to(dtype)
    want, want_log = _reference_steer(ref, 1, h, 0.5)
    ptr = h.data_ptr()
    out, log = nat.steer_tensor(1, h, 0.5)
    assert out is h and h.data_ptr() == ptr  # steered in place
    assert log == want_log == [[0, 3, 5]] * 3
    assert torch.equal(h, want)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_device_path_moves_only_the_selected_tokens(smolvla, tmp_path, dtype, monkeypatch):
    """``_steer_device`` (the path of GPU tensors) on CPU tensors: the same result as the CPU
    path, and what goes to the CPU is (batch, len(T), d)."""
    policy, _, _ = smolvla
    nat, ref = _backend(policy, tmp_path, tokens=[1, 4])
    n = policy.config.chunk_size
    h = torch.randn(2, n, nat.steerer.hidden_size, generator=torch.Generator().manual_seed(1)).to(dtype)
    want, want_log = _reference_steer(ref, 0, h, 0.5)
    crossed = []
    real = nat.steerer
    monkeypatch.setattr(nat, "steerer", _Spy(real, crossed))
    steered = nat._steer_device(0, h, n, 0.5, torch)
    assert steered == want_log
    assert torch.equal(h, want)
    assert crossed == [("apply_tokens", (2, 2, real.hidden_size))]


def test_device_path_errors_are_the_spec_errors(smolvla, tmp_path):
    policy, _, _ = smolvla
    nat, _ = _backend(policy, tmp_path, tokens=[1, 4])
    n, d = policy.config.chunk_size, nat.steerer.hidden_size
    h = torch.zeros(2, n, d)
    h[1, n - 1, 3] = float("nan")  # not a selected token: still non_finite_input (§6.1)
    before = h.clone()
    import steermap

    with pytest.raises(steermap.SteermapError) as e:  # steer_tensor re-raises it as the reference's
        nat._steer_device(0, h, n, 0.5, torch)
    assert e.value.code == "non_finite_input" and "batch element 1" in e.value.message
    assert torch.equal(h.nan_to_num(), before.nan_to_num())
    with pytest.raises(SteermapError) as e:
        nat.steer_tensor(0, torch.zeros(1, 3, d), 0.5)
    assert e.value.code == "token_out_of_range"
    with pytest.raises(SteermapError) as e:
        nat.steer_tensor(0, torch.zeros(1, n, d), 1.5)
    assert e.value.code == "invalid_alpha"
    with pytest.raises(SteermapError) as e:
        nat.apply(99, np.zeros((n, d), np.float32), n, 0.5)
    assert e.value.code == "step_out_of_range"


def test_apply_keeps_the_backend_contract(smolvla, tmp_path):
    """``apply`` (the per-block contract of every backend) returns a new block, input untouched."""
    policy, _, _ = smolvla
    nat, ref = _backend(policy, tmp_path)
    n, d = policy.config.chunk_size, nat.steerer.hidden_size
    x = np.random.default_rng(0).normal(size=(n, d)).astype(np.float32)
    before = x.copy()
    out, steered = nat.apply(0, x, n, 1.0)
    np.testing.assert_array_equal(x, before)
    r_out, r_steered = ref.apply(0, x, n, 1.0)
    assert steered == list(r_steered)
    np.testing.assert_array_equal(out, r_out)


class _Spy:
    """Records the shape of every block handed to the native steerer."""

    def __init__(self, inner, log):
        self._inner, self._log = inner, log

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def apply_tokens(self, step, rows, n_tokens, alpha=None):
        self._log.append(("apply_tokens", tuple(rows.shape)))
        return self._inner.apply_tokens(step, rows, n_tokens, alpha)

    def apply(self, step, hidden, n_tokens, alpha=None):
        self._log.append(("apply", tuple(hidden.shape)))
        return self._inner.apply(step, hidden, n_tokens, alpha)

"""torch CPU tensors: steered in place through the tensor's numpy view, no copy."""

from __future__ import annotations

import numpy as np
import pytest
import steermap
from _vectors import artifact_path, blocks

torch = pytest.importorskip("torch")

CID = "dimas-noncontiguous-tokens"


@pytest.fixture
def s():
    return steermap.read_file(artifact_path(CID)).prepare()


def batch(seed=0):
    n, bs = blocks(CID, 6, seed=seed)
    return n, np.stack(bs)


def test_float32_tensor_in_place(s):
    n, x = batch()
    t = torch.from_numpy(x.copy())
    ptr = t.data_ptr()
    want = s.apply(0, x, n, 0.5)
    assert s.apply(0, t, n, 0.5) == want and any(want)
    assert t.data_ptr() == ptr
    np.testing.assert_array_equal(t.numpy(), x)
    one = t[2].clone()
    s.apply(0, one, n, 0.5)  # 2-D tensor


@pytest.mark.parametrize("dtype", ["bfloat16", "float16"])
def test_half_tensors_are_converted_and_written_back(s, dtype):
    n, x = batch(1)
    t = torch.from_numpy(x).to(getattr(torch, dtype))
    wide = t.float().numpy().copy()
    want = s.apply(0, wide, n, 0.5)
    before = t.clone()
    assert s.apply(0, t, n, 0.5) == want and any(want)
    assert torch.equal(t, torch.from_numpy(wide).to(t.dtype))  # same rounding as torch's cast
    for b, st in enumerate(want):
        rest = [p for p in range(n) if p not in st]
        assert torch.equal(t[b, rest], before[b, rest])


def test_tensor_argument_errors(s):
    n, x = batch()
    with pytest.raises(ValueError, match="requires grad"):
        s.apply(0, torch.from_numpy(x).requires_grad_(), n)
    with pytest.raises(ValueError, match="C-contiguous"):
        s.apply(0, torch.from_numpy(x).transpose(0, 1), x.shape[0])
    with pytest.raises(TypeError, match="float64"):
        s.apply(0, torch.from_numpy(x).double(), n)
    with pytest.raises(ValueError, match="on meta.*CPU"):  # stands for a GPU tensor here
        s.apply(0, torch.empty(x.shape, device="meta"), n)


def test_apply_tokens_on_gathered_rows(s):
    n, x = batch(2)
    t = torch.from_numpy(x.copy())
    T = torch.tensor(s.tokens)
    rows = t.index_select(1, T).to(torch.bfloat16)
    full = t.to(torch.bfloat16).float().numpy().copy()
    want = s.apply(0, full, n, 0.5)
    assert s.apply_tokens(0, rows, n, 0.5) == want
    assert torch.equal(rows, torch.from_numpy(full[:, s.tokens]).to(torch.bfloat16))

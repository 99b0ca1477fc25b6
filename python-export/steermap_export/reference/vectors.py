"""Conformance vector generator (spec §10).

    python -m steermap_export.reference.vectors spec/vectors

Deterministic: every case draws from its own ``numpy.random.default_rng`` seeded from the
case id, provenance (incl. ``created_at``) is fixed, and every generated input is checked
against the §10.4 margins (generation fails rather than emit a fragile case). Every case is
also checked against this reference implementation before it is written.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import sys
import zlib
from dataclasses import dataclass

import msgpack
import numpy as np

from . import synth
from .apply import Steerer
from .artifact import Artifact
from .codec import decode, encode, encode_unchecked
from .container import build_raw, parse_container
from .deep import validate_deep
from .errors import ErrorCode as E
from .errors import SteermapError
from .halfprec import BF16Array
from .manifest import canonical_manifest_json
from .margins import MarginError, check_call_margins

BASE_SEED = 20250101
DEFAULT_ATOL = 1e-5
DEFAULT_RTOL = 1e-4


@dataclass
class Case:
    id: str
    clause: str
    description: str
    data: bytes
    expect: str  # "valid" | "invalid"
    error: str | None = None
    deep: bool = False
    calls: list | None = None
    atol: float | None = None
    rtol: float | None = None


def rng_for(case_id: str) -> np.random.Generator:
    return np.random.default_rng([BASE_SEED, zlib.crc32(case_id.encode())])


# ====================================================================== calls


class Calls:
    """Builds the calls of one valid case, recording the reference's behaviour."""

    def __init__(self, artifact: Artifact, rng: np.random.Generator) -> None:
        self.a = artifact
        self.s = Steerer(artifact)
        self.rng = rng
        self.d = artifact.hidden_size
        self.calls: list[dict] = []

    # -- inputs

    def _token(self, m: int, fire: bool) -> np.ndarray:
        rng, a = self.rng, self.a
        if a.method == "dimas":
            if fire:
                X = a.f64(f"steps.{m}.source")
                h = X[rng.integers(0, X.shape[0])] + 0.05 * rng.normal(size=self.d)
            else:
                Y = a.f64(f"steps.{m}.image")
                h = Y[rng.integers(0, Y.shape[0])] + 0.3 * rng.normal(size=self.d)
        else:
            h = 0.7 * rng.normal(size=self.d)
        return synth.with_gate_value(h, a, m, synth.gate_value_for(rng, a, m, fire))

    def block(self, m: int, n_tokens: int, pattern=None, mean_fire: bool | None = None) -> np.ndarray:
        """A block whose selected tokens fire as ``pattern`` (per token) or whose token mean
        fires as ``mean_fire``; unselected tokens are noise. Retries until margins hold."""
        T = self.s.tokens
        for _ in range(500):
            H = self.rng.normal(size=(n_tokens, self.d))
            if self.s.aggregation == "token-mean":
                fire = bool(mean_fire)
                for p in T:
                    H[p] = self._token(m, bool(self.rng.integers(0, 2)))
                hbar = H[T].mean(axis=0)
                shifted = synth.with_gate_value(hbar, self.a, m, synth.gate_value_for(self.rng, self.a, m, fire))
                H[T] += shifted - hbar
            else:
                for p, fire in zip(T, pattern):
                    H[p] = self._token(m, fire)
            H32 = H.astype(np.float32)
            try:
                check_call_margins(self.s, m, H32)
            except MarginError:
                continue
            got = self.s.steered_tokens(m, H32)
            if self.s.aggregation == "token-mean":
                want = list(T) if mean_fire else []
            elif self.s.aggregation == "majority":
                want = list(T) if 2 * sum(pattern) > len(T) else []
            else:
                want = [p for p, f in zip(T, pattern) if f]
            if got == want:
                return H32
        raise MarginError(f"could not generate a block for step {m}")

    # -- records

    def add(self, m: int, H: np.ndarray, n_tokens: int, alpha: float) -> None:
        check_call_margins(self.s, m, H)
        before = H.copy()
        out, steered = self.s.apply(m, H, n_tokens, alpha)
        assert np.array_equal(before, H)
        if alpha == 0.0:
            assert out.tobytes() == H.astype("<f4").tobytes()
        self.calls.append(
            {
                "step": m,
                "n_tokens": n_tokens,
                "alpha": float(alpha),
                "hidden": np.ascontiguousarray(H, dtype="<f4").tobytes(),
                "expected": np.ascontiguousarray(out, dtype="<f4").tobytes(),
                "steered": [int(p) for p in steered],
            }
        )

    def call(self, m: int, n_tokens: int, alpha: float, pattern=None, mean_fire=None) -> np.ndarray:
        H = self.block(m, n_tokens, pattern, mean_fire)
        self.add(m, H, n_tokens, alpha)
        return H

    def error(self, m: int, hidden, n_tokens: int, alpha: float, code: str) -> None:
        hidden = np.ascontiguousarray(np.asarray(hidden, dtype="<f4").reshape(-1))
        before = hidden.copy()
        try:
            self.s.apply(m, hidden, n_tokens, alpha)
        except SteermapError as e:
            assert e.code == code, (e.code, code)
        else:
            raise AssertionError(f"expected {code}")
        assert before.tobytes() == hidden.tobytes()
        self.calls.append(
            {"step": m, "n_tokens": n_tokens, "alpha": float(alpha), "hidden": hidden.tobytes(), "error": code}
        )

    def error_raw(self, m: int, raw: bytes, n_tokens: int, alpha: float, code: str) -> None:
        """A call whose ``hidden`` blob need not hold whole f32 values (§10.2)."""
        count = len(raw) // 4
        if len(raw) % 4 and count == n_tokens * self.a.hidden_size:
            count += 1  # a length that is not a multiple of 4 never equals n_tokens * d
        hidden = np.zeros(count, "<f4")
        hidden[: len(raw) // 4] = np.frombuffer(raw[: 4 * (len(raw) // 4)], "<f4")
        try:
            self.s.apply(m, hidden, n_tokens, alpha)
        except SteermapError as e:
            assert e.code == code, (e.code, code)
        else:
            raise AssertionError(f"expected {code}")
        self.calls.append({"step": m, "n_tokens": n_tokens, "alpha": float(alpha), "hidden": bytes(raw), "error": code})

    def standard(self, alphas=(0.5, 1.0, 0.0, 0.3), extra_tokens: int = 2) -> None:
        """For each step: a firing and a non-firing block at several alphas (incl. the default)."""
        T = self.s.tokens
        nt = T[-1] + 1
        for m in range(self.a.num_steps):
            for j, alpha in enumerate(list(alphas) + [self.s.default_alpha]):
                n_tokens = nt + (extra_tokens if j % 2 else 0)
                if self.s.aggregation == "token-mean":
                    self.call(m, n_tokens, alpha, mean_fire=True)
                else:
                    self.call(m, n_tokens, alpha, pattern=[True] * len(T))
            if self.s.aggregation == "token-mean":
                self.call(m, nt, self.s.default_alpha, mean_fire=False)
            else:
                self.call(m, nt, self.s.default_alpha, pattern=[False] * len(T))
                if len(T) > 1 and self.s.aggregation == "per-token":
                    self.call(m, nt + 1, 0.7, pattern=[bool(i % 2) for i in range(len(T))])


# ====================================================================== helpers for bad files


def split(data: bytes) -> tuple[dict, bytes]:
    c = parse_container(data)
    header = json.loads(bytes(data[8 : 8 + c.header_len]).decode("utf-8"))
    return header, bytes(data[8 + c.header_len :])


def rebuild(header: dict, buffer: bytes) -> bytes:
    return build_raw(header, buffer)


def sorted_entries(header: dict) -> list[str]:
    return sorted((k for k in header if k != "__metadata__"), key=lambda k: tuple(header[k]["data_offsets"]))


def tensors_copy(a: Artifact) -> dict:
    return dict(a.tensors)


def with_manifest(a: Artifact, edit) -> bytes:
    man = copy.deepcopy(a.manifest)
    edit(man)
    return encode_unchecked(man, a.tensors)


def with_tensors(a: Artifact, edit, man_edit=None) -> bytes:
    t = tensors_copy(a)
    man = copy.deepcopy(a.manifest)
    edit(t)
    if man_edit:
        man_edit(man)
    return encode_unchecked(man, t)


def manifest_text_edit(a: Artifact, old: str, new: str) -> bytes:
    from .manifest import canonical_manifest_json

    text = canonical_manifest_json(a.manifest)
    assert old in text, old
    return encode_unchecked(text.replace(old, new, 1), a.tensors)


def setp(path: str, value):
    """Manifest edit: set a dotted path (value ``DELETE`` removes it)."""

    def edit(man: dict) -> None:
        keys = path.split(".")
        obj = man
        for k in keys[:-1]:
            obj = obj[k]
        if value is DELETE:
            del obj[keys[-1]]
        else:
            obj[keys[-1]] = value

    return edit


DELETE = object()


# ====================================================================== cases


def valid_cases() -> list[Case]:
    cases: list[Case] = []

    def add(cid: str, clause: str, desc: str, artifact: Artifact, calls: Calls | None, **kw):
        data = encode(artifact)
        cases.append(Case(cid, clause, desc, data, "valid", calls=calls.calls if calls else None, **kw))

    # ---------------- Appendix A
    rng = rng_for("appendix-a1-dimas")
    man = synth.manifest(d=2, M=1, tokens=[0], method="dimas", alpha=0.5)
    a = Artifact(
        man,
        synth.builder.gate_tensors(0, [1, 0], [0])
        | synth.builder.dimas_tensors(0, [[1, 0], [3, 0]], [[0, 1], [0, 3]]),
    )
    c = Calls(a, rng)
    c.add(0, np.array([[2.9, 0.2]], np.float32), 1, 0.5)
    c.add(0, np.array([[-1, 0]], np.float32), 1, 0.5)
    assert np.allclose(np.frombuffer(c.calls[0]["expected"], "<f4"), [1.45, 1.6], atol=1e-6)
    assert c.calls[0]["steered"] == [0] and c.calls[1]["steered"] == []
    add("appendix-a1-dimas", "A.1", "Worked example A.1: dimas, d=2, nearest neighbour i*=1, alpha 0.5 -> (1.45, 1.6); second call does not fire.", a, c)

    man = synth.manifest(d=2, M=1, tokens=[0, 1, 2], method="mean-difference", aggregation="majority", alpha=1.0)
    a = Artifact(man, synth.builder.gate_tensors(0, [1, 0], [0]) | synth.builder.mean_difference_tensors(0, [0, 1]))
    c = Calls(a, rng_for("appendix-a2-majority"))
    c.add(0, np.array([[1, 0], [-1, 0], [1, 0]], np.float32), 3, 1.0)
    c.add(0, np.array([[-1, 0], [1, 0], [-1, 0]], np.float32), 3, 1.0)
    assert c.calls[0]["steered"] == [0, 1, 2] and c.calls[1]["steered"] == []
    add("appendix-a2-majority", "A.2", "Worked example A.2: majority over T=[0,1,2]; fires on 0 and 2 -> all steered; fires on 1 only -> none.", a, c)

    man = synth.manifest(d=2, M=1, tokens=[0], method="regression", alpha=1.0)
    a = Artifact(man, synth.builder.gate_tensors(0, [1, 0], [0]) | synth.builder.regression_tensors(0, [0, 2], [1], [0]))
    c = Calls(a, rng_for("appendix-a3-regression"))
    c.add(0, np.array([[5, 1]], np.float32), 1, 1.0)
    assert np.array_equal(np.frombuffer(c.calls[0]["expected"], "<f4"), np.array([5, -0.5], np.float32))
    add("appendix-a3-regression", "A.3", "Worked example A.3: regression, w_r=(0,2), b_r=1, s*=0, h=(5,1) -> (5,-0.5).", a, c)

    man = synth.manifest(d=2, M=1, tokens=[0], method="mean-difference", calibration="platt", threshold=0.5, alpha=1.0)
    a = Artifact(man, synth.builder.gate_tensors(0, [1, 0], [0], platt=(-2, 0.5)) | synth.builder.mean_difference_tensors(0, [0, 1]))
    c = Calls(a, rng_for("appendix-a4-platt"))
    c.add(0, np.array([[0.3, 0]], np.float32), 1, 1.0)
    c.add(0, np.array([[0.2, 0]], np.float32), 1, 1.0)
    assert c.calls[0]["steered"] == [0] and c.calls[1]["steered"] == []
    add("appendix-a4-platt", "A.4", "Worked example A.4: Platt A=-2, B=0.5, t=0.5; s=0.3 fires (A*s+B=-0.1), s=0.2 does not.", a, c)

    # ---------------- dimas, directions, calibrations
    def dimas_case(cid, clause, desc, calls_fn=None, deep=False, atol=None, rtol=None, **kw):
        rng = rng_for(cid)
        a = synth.dimas_artifact(rng, **kw)
        c = Calls(a, rng)
        (calls_fn or (lambda c: c.standard()))(c)
        add(cid, clause, desc, a, c, deep=deep, atol=atol, rtol=rtol)

    dimas_case("dimas-decrease-per-token", "6.4", "dimas, direction decrease (source = high tail), per-token gate, calibration none, M=2 with n=12/9; alphas 0.5, 1, 0, 0.3 and the manifest default 0.4; extra unselected tokens.",
               d=8, ns=[12, 9], tokens=[0], alpha=0.4)
    dimas_case("dimas-increase-per-token", "6.4", "dimas, direction increase (source = low tail, gate oriented towards it), per-token, calibration none.",
               d=8, ns=[10, 11], tokens=[0], direction="increase")
    dimas_case("dimas-platt-threshold-0.5", "6.2", "dimas with Platt calibration, threshold 0.5 (bound ln(1/t-1) = 0).",
               d=8, ns=[10], tokens=[0, 1], calibration="platt")
    dimas_case("dimas-platt-threshold-0.3", "6.2", "Platt calibration with threshold 0.3: fires iff A*s+B < ln(1/0.3-1) ~ 0.847; inputs lie on both sides, incl. between 0 and 0.847.",
               d=8, ns=[10], tokens=[0, 1, 2], calibration="platt", threshold=0.3)
    dimas_case("dimas-platt-threshold-0.8", "6.2", "Platt calibration with threshold 0.8: fires iff A*s+B < ln(0.25) ~ -1.386.",
               d=8, ns=[10], tokens=[0, 1, 2], calibration="platt", threshold=0.8, direction="increase")
    dimas_case("dimas-threshold-ignored-without-platt", "6.2", "calibration none with threshold 0.9: the gate fires iff s > 0, the threshold is not used.",
               d=6, ns=[8], tokens=[0, 1, 2], threshold=0.9)

    def majority_odd(c: Calls):
        for pattern in ([True, True, True, False, False], [False, True, False, True, False], [True] * 5,
                        [False] * 5, [False, False, True, True, True], [True, False, False, False, True]):
            c.call(0, 6, 0.5, pattern=pattern)
            c.call(0, 5, 1.0, pattern=pattern)

    dimas_case("dimas-majority-odd", "6.3", "majority over |T|=5: c=3 (2c=6>5, all steered, just above half) vs c=2 (just below, none), c=5, c=0.",
               majority_odd, d=8, ns=[14], tokens=[0, 1, 2, 3, 4], aggregation="majority", calibration="platt")

    def majority_even(c: Calls):
        for pattern in ([True, True, False, False], [False, True, True, True], [True, False, True, False], [True] * 4, [False, False, False, True]):
            c.call(0, 6, 0.5, pattern=pattern)
            c.call(0, 7, 0.25, pattern=pattern)

    dimas_case("dimas-majority-even", "6.3", "majority over |T|=4: c=2 gives 2c=|T|, not steered; c=3 steers all; c=1 none.",
               majority_even, d=8, ns=[12], tokens=[0, 2, 4, 5], aggregation="majority")

    def token_mean_calls(c: Calls):
        for j in range(8):
            c.call(0, 5 + j % 3, [0.5, 1.0, 0.2, 0.0][j % 4], mean_fire=bool(j % 3 != 2))

    dimas_case("dimas-token-mean", "6.3", "token-mean: the gate is evaluated once on the mean of T=[0,2,3]; individual tokens may fire or not; each steered token uses its own nearest neighbour.",
               token_mean_calls, d=8, ns=[12], tokens=[0, 2, 3], aggregation="token-mean")

    def noncontig(c: Calls):
        for j, pattern in enumerate(([True, False, True], [False, True, True], [True, True, True], [False, False, False], [True, False, False])):
            c.call(0, 6 + j % 2, [0.5, 0.8][j % 2], pattern=pattern)

    dimas_case("dimas-noncontiguous-tokens", "6.3", "per-token with non-contiguous T=[1,3,4] in blocks of 6 and 7 tokens; tokens 0, 2, 5, 6 are never read nor changed.",
               noncontig, d=8, ns=[10], tokens=[1, 3, 4])

    def many_steps(c: Calls):
        for m in range(10):
            c.call(m, 3 + m % 4, [0.5, 1.0, 0.25][m % 3], pattern=[True, m % 2 == 0])
            c.call(m, 3, 0.5, pattern=[False, True])

    dimas_case("dimas-many-steps", "4.1", "M=10 steps with n = 4..13 source rows per step; calls at every step with different n_tokens per call.",
               many_steps, d=6, ns=[4 + m for m in range(10)], tokens=[0, 2])

    def alpha_zero(c: Calls):
        for j in range(4):
            H = c.block(0, 3, pattern=[True, True])
            H[2] = [-0.0, 1e-40, -1e-42, 3.0, -0.0, 7.5][: c.d]  # unselected: signed zero, subnormals
            if j % 2:
                H[0, 1] = -0.0
                H[1, 0] = np.float32(1e-39)
            c.add(0, H, 3, 0.0)
        c.add(0, c.block(0, 3, pattern=[False, True]), 3, 0.0)

    dimas_case("dimas-alpha-zero-bit-exact", "6.5", "alpha 0: the gate fires and the steered set is reported, but the block is returned bit-for-bit unchanged (atol=rtol=0; inputs include -0.0 and subnormals).",
               alpha_zero, atol=0.0, rtol=0.0, d=6, ns=[8], tokens=[0, 1])

    def alpha_one(c: Calls):
        for j in range(5):
            c.call(0, 2, 1.0, pattern=[True, j % 2 == 0])

    dimas_case("dimas-alpha-one-exact", "6.5", "alpha 1: a steered token becomes exactly its nearest source row's image (atol=rtol=0).",
               alpha_one, atol=0.0, rtol=0.0, d=6, ns=[9], tokens=[0, 1])

    def tie(c: Calls):
        X = c.a.f64("steps.0.source")
        for j, noise in enumerate([0.0, 0.03, 0.05]):
            for _attempt in range(200):
                h = X[2] + noise * c.rng.normal(size=c.d)
                h = synth.with_gate_value(h, c.a, 0, synth.gate_value_for(c.rng, c.a, 0, True))
                H = h.astype(np.float32)[None, :] if noise else X[2].astype(np.float32)[None, :]
                try:
                    check_call_margins(c.s, 0, H)
                except MarginError:
                    continue
                if c.s.nearest(c.s._step(0), H[0].astype(np.float64)) == 2:
                    break
            else:
                raise MarginError("tie case")
            c.add(0, H, 1, [1.0, 0.5, 1.0][j])

    dimas_case("dimas-nn-tie-lowest-index", "6.4", "source rows 2 and 5 are exact duplicates with different images: the nearest-neighbour tie goes to the lowest index (2); first call is an exact copy of row 2 (best distance 0).",
               tie, d=6, ns=[8], tokens=[0], duplicate_rows=(2, 5))

    dimas_case("dimas-target-samples-no-plan", "4.1", "map.target_samples true with map.plan none: steps.{m}.target is stored but no plan; images are used as stored.",
               d=8, ns=[9, 7], tokens=[0], target_samples=True, ks=[11, 6])
    dimas_case("dimas-f16-samples", "4.2", "source, image and target stored as F16 (requires half-precision); readers convert exactly to f32.",
               d=8, ns=[10], tokens=[0], target_samples=True, ks=[8], dtypes=("f16", "f16", "f16"))
    dimas_case("dimas-bf16-samples", "4.2", "source, image and target stored as BF16 (requires half-precision).",
               d=8, ns=[10], tokens=[0, 1], target_samples=True, ks=[8], dtypes=("bf16", "bf16", "bf16"), calibration="platt")
    dimas_case("dimas-mixed-precision", "4.2", "source F16, image BF16, target F32 in one artifact (each sample tensor chooses its dtype).",
               d=8, ns=[10], tokens=[0], target_samples=True, ks=[7], dtypes=("f16", "bf16", "f32"))
    dimas_case("dimas-dense-plan-deep", "4.4", "dense plan [n,k] with target samples; images are the barycentric projection (deep validation passes).",
               deep=True, d=8, ns=[10, 8], tokens=[0], plan="dense", ks=[12, 9])
    dimas_case("dimas-low-rank-plan-deep", "4.4", "low-rank plan P = Q diag(1/g) R^T; images are its barycentric projection (deep).",
               deep=True, d=8, ns=[10, 9], tokens=[0], plan="low-rank", ks=[11, 12], rank=4)
    dimas_case("dimas-sparse-plan-deep", "4.4", "sparse plan (rows, cols, values) with duplicate (row, col) triples that are summed; deep validation passes.",
               deep=True, d=8, ns=[10], tokens=[0], plan="sparse", ks=[9])
    dimas_case("dimas-f16-dense-plan-deep", "4.4", "F16 source/image/target with a dense plan; images within the F16 tolerance 1e-3 (deep).",
               deep=True, d=8, ns=[10], tokens=[0], plan="dense", ks=[9], dtypes=("f16", "f16", "f16"))
    dimas_case("dimas-bf16-low-rank-plan-deep", "4.4", "BF16 source/image/target with a low-rank plan; images within the BF16 tolerance 8e-3 (deep).",
               deep=True, d=8, ns=[10], tokens=[0], plan="low-rank", ks=[9], rank=3, dtypes=("bf16", "bf16", "bf16"))
    dimas_case("dimas-f16-sparse-plan-deep", "4.4", "F16 samples with a sparse plan (deep).",
               deep=True, d=6, ns=[9], tokens=[0], plan="sparse", ks=[7], dtypes=("f16", "f16", "f16"))

    # half-precision required but unused
    rng = rng_for("requires-half-precision-unused")
    a = synth.dimas_artifact(rng, d=6, ns=[8], tokens=[0])
    a.manifest["requires"] = ["half-precision"]
    c = Calls(a, rng)
    c.standard()
    add("requires-half-precision-unused", "3.2", "requires lists half-precision but every tensor is F32: valid.", a, c)

    # ---------------- linear methods
    def linear_case(cid, clause, desc, calls_fn=None, **kw):
        rng = rng_for(cid)
        a = synth.linear_artifact(rng, **kw)
        c = Calls(a, rng)
        (calls_fn or (lambda c: c.standard()))(c)
        add(cid, clause, desc, a, c)

    linear_case("mean-difference-per-token", "6.4", "mean-difference with gate (Platt), per-token over T=[0,1], M=3: H_p <- h + alpha*shift.",
                d=8, M=3, tokens=[0, 1], method="mean-difference", calibration="platt")
    linear_case("mean-difference-majority", "6.3", "mean-difference with majority aggregation over T=[0,1,2].",
                lambda c: [c.call(0, 4, 0.5, pattern=p) for p in ([True, True, False], [True, False, False], [False, True, True], [False] * 3)],
                d=8, M=1, tokens=[0, 1, 2], method="mean-difference", aggregation="majority")
    linear_case("mean-difference-token-mean-increase", "6.3", "mean-difference, direction increase, token-mean gate over T=[1,2].",
                d=8, M=2, tokens=[1, 2], method="mean-difference", aggregation="token-mean", direction="increase")
    linear_case("regression-per-token", "6.4", "regression with gate, per-token over T=[0,2]: delta = (s* - s_hat) w_r/|w_r|^2 computed per token.",
                d=8, M=2, tokens=[0, 2], method="regression")
    linear_case("regression-token-mean", "6.4", "regression with token-mean: s_hat is computed once on the token mean and the same delta is added to every token of T=[0,1,2].",
                d=8, M=2, tokens=[0, 1, 2], method="regression", aggregation="token-mean", calibration="platt", threshold=0.4)
    linear_case("regression-majority-increase", "6.4", "regression, direction increase (s* = q_high), majority over T=[0,1,3].",
                lambda c: [c.call(m, 5, al, pattern=p) for m in range(2) for al in (0.5, 1.0) for p in ([True, True, False], [False, True, False], [True, True, True])],
                d=8, M=2, tokens=[0, 1, 3], method="regression", aggregation="majority", direction="increase")

    # linear method ignores map and dimas tensors
    rng = rng_for("linear-ignores-map")
    a = synth.linear_artifact(rng, d=6, M=1, tokens=[0], method="mean-difference")
    a.manifest["map"] = "not an object: map is ignored for linear methods"
    a.tensors["steps.0.source"] = np.full((1,), np.nan, np.float64)
    a.tensors["steps.0.plan.dense"] = np.zeros((2, 2), np.int32)
    c = Calls(a, rng)
    c.standard()
    add("linear-ignores-map", "3.4", "mean-difference artifact whose map field is not an object and which carries dimas-named tensors of odd dtype/shape/values: all ignored for linear methods.", a, c)

    # ---------------- manifest / container forms
    rng = rng_for("unknown-fields-and-tensors")
    a = synth.dimas_artifact(rng, d=6, ns=[8, 7], tokens=[0, 1])
    man = a.manifest
    man["x_future"] = {"nested": [1, 2.5, None, True]}
    man["target"]["layer"] = -2
    man["target"]["x_shard"] = "a"
    man["feature"]["x_units"] = "m/s"
    man["gate"]["x_svm_c"] = 0.1
    man["map"]["x_solver"] = "lowrank-sinkhorn"
    man["provenance"] |= {"solver": {"name": "lowrank_sinkhorn", "params": {"reg": 1e-4, "rank": 8}, "iterations": 5000, "converged": True, "marginal_error": 3.2e-6},
                          "samples": {"source": [8, 7], "target": [9, 9]}, "gate_accuracy": [0.97, 0.95], "legacy_source": "x.pt"}
    a.tensors |= {
        "extra.debug": np.arange(7, dtype=np.uint8),
        "extra.empty": np.zeros((0, 3), np.float32),
        "steps.0.gate.extra": np.array([np.nan, np.inf], np.float64),
        "steps.2.gate.weight": np.ones(3, np.float16),
        "steps.0.source.norms": np.array([np.inf], np.float32),
    }
    c = Calls(a, rng)
    c.standard()
    add("unknown-fields-and-tensors", "3.5", "unknown manifest fields at every level, negative target.layer, rich provenance, and unknown tensors (incl. NaN/Inf values, a zero-size tensor, steps.{M}.*, F16 under an unknown name): all ignored.", a, c)

    rng = rng_for("json-depth-64")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])
    deep = 1
    for _ in range(62):  # manifest (1) > provenance (2) > 62 arrays = depth 64, the limit
        deep = [deep]
    a.manifest["provenance"]["x_deep"] = deep
    add("json-depth-64", "3.1", "manifest nested exactly 64 levels deep (the limit): accepted.", a, None)

    rng = rng_for("all-dtypes-unknown-tensors")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])
    for i, dt in enumerate(["bool", "uint8", "int8", "uint16", "int16", "float16", "uint32", "int32", "float32", "uint64", "int64", "float64"]):
        a.tensors[f"x.{dt}"] = (np.arange(3) % 2).astype(dt) if dt == "bool" else np.arange(i, i + 3).astype(dt)
        a.tensors[f"x.{dt}.empty"] = np.zeros((2, 0), dt)
    a.tensors["x.bfloat16"] = BF16Array.from_float32([1.0, -2.5, 3.0])
    a.tensors["x.scalar"] = np.array(1.5, np.float64)
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    add("all-dtypes-unknown-tensors", "2.2", "unknown tensors of all 13 dtypes, zero-size tensors (their begin ties with the next tensor's, ordered by end), and a 0-d scalar: the container is valid.", a, c)

    rng = rng_for("minor-version-1-7")
    a = synth.dimas_artifact(rng, d=6, ns=[7], tokens=[0])
    a.manifest["format_version"] = "1.7"
    a.manifest["x_added_in_1_7"] = {"whatever": 1}
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    add("minor-version-1-7", "3.2", "format_version 1.7 (any minor version is accepted; its unknown fields ignored).", a, c)

    rng = rng_for("minor-version-1-10")
    a = synth.linear_artifact(rng, d=6, M=1, tokens=[0], method="regression")
    a.manifest["format_version"] = "1.10"
    add("minor-version-1-10", "3.2", "format_version 1.10 (minor compared as a number, not as text).", a, None)

    # manifest written with non-canonical but valid JSON
    rng = rng_for("manifest-json-forms")
    a = synth.linear_artifact(rng, d=4, M=1, tokens=[0], method="mean-difference")
    text = (
        '{\n  "requires" : [ ],\n  "format_version": "1.0", "format": "steer\\u006dap",\n'
        '  "target": {"policy_id": "lerobot/smolvla_libero", "policy_type": "smol\\u0076la",'
        ' "hook": "model.vlm_with_expert.lm_expert.layers.14", "layer": null, "hidden_size": 4,'
        ' "num_steps": 1, "tokens": [0], "activation_dtype": "bf16"},\n'
        '  "feature": {"name": "vitesse \u00e9lev\u00e9e \u2192 \U0001F916", "tau": 2.5E-1, "q_low": 0, "q_high": 1,'
        ' "direction": "decrease"},\n'
        '  "method": "mean-difference", "alpha": 5e-1,\n'
        '  "gate": {"kind": "linear", "calibration": "none", "threshold": 0.50, "aggregation": "per-token"},\n'
        '  "provenance": {}\n}\n'
    )
    data = encode_unchecked(text, a.tensors)
    b = decode(data)
    assert b.manifest["alpha"] == 0.5 and b.manifest["format"] == "steermap"
    c = Calls(b, rng)
    c.standard(alphas=(0.5, 1.0))
    cases.append(Case("manifest-json-forms", "3.1", "manifest text with insignificant whitespace, unsorted keys, \\u escapes, non-ASCII (incl. astral) characters, exponent numbers (2.5E-1, 5e-1), integer-valued numbers for number fields, layer null: valid, compared by value.", data, "valid", calls=c.calls))

    # header padded with extra spaces
    rng = rng_for("header-space-padding")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])
    base = encode(a)
    hdr, buf = split(base)
    raw = json.dumps(hdr, separators=(",", ":"), ensure_ascii=False).encode() + b" " * 61
    data = build_raw(raw, buf)
    decode(data)
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    cases.append(Case("header-space-padding", "2.1", "header padded at its end with 61 ASCII spaces (not a multiple of 8).", data, "valid", calls=c.calls))

    # zero-element tensors with huge dimensions (no overflow: partial products stay < 2^64)
    rng = rng_for("zero-size-huge-dims")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])
    hdr, buf = split(encode(a))
    hdr["x.zero.a"] = {"dtype": "F64", "shape": [0, 1 << 40], "data_offsets": [0, 0]}
    hdr["x.zero.b"] = {"dtype": "U8", "shape": [1 << 32, 0, 1 << 31], "data_offsets": [len(buf), len(buf)]}
    hdr["x.zero.c"] = {"dtype": "I16", "shape": [0, (1 << 64) - 1], "data_offsets": [0, 0]}
    hdr["x.zero.d"] = {"dtype": "U8", "shape": [1 << 31, 4, 0], "data_offsets": [0, 0]}  # 2^33: past a 32-bit usize
    data = rebuild(hdr, buf)
    decode(data)
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    cases.append(Case("zero-size-huge-dims", "2.2.6", "unknown zero-element tensors with shapes [0, 2^40], [2^32, 0, 2^31], [0, 2^64-1] and [2^31, 4, 0] (a partial product of 2^33 although every dimension fits in 32 bits): no partial product reaches 2^64, so the container is valid on every platform, wasm32 included (§2.3; readers must not allocate by shape).", data, "valid", calls=c.calls))

    # ---------------- format 1.1 decisions (§2.4, §3.3, §3.5, §6.8)
    rng = rng_for("negative-zero-number-fields")
    a = synth.linear_artifact(rng, d=4, M=1, tokens=[0], method="mean-difference")
    text = canonical_manifest_json(a.manifest)
    for old, new in (('"alpha":0.5', '"alpha":-0'), ('"num_steps":1', '"num_steps":1,"x_zero":-0,"x_zero_float":-0.0')):
        assert old in text, old
        text = text.replace(old, new, 1)
    data = encode_unchecked(text, a.tensors)
    b = decode(data)
    assert b.manifest["alpha"] == 0
    c = Calls(b, rng)
    c.standard(alphas=(0.5,))
    cases.append(Case("negative-zero-number-fields", "2.4", "the literal -0 is the binary64 -0.0: a valid number (alpha -0 is 0, so 0 <= alpha <= 1 holds; also in unknown fields), though not an integer literal.", data, "valid", calls=c.calls))

    rng = rng_for("number-fields-binary64")
    a = synth.linear_artifact(rng, d=4, M=1, tokens=[0], method="mean-difference")
    a.manifest["feature"]["q_low"] = 0.05
    a.manifest["feature"]["q_high"] = 0.35
    a.manifest["feature"]["tau"] = 0.25
    text = canonical_manifest_json(a.manifest)
    for old, new in (('"q_high":0.35', '"q_high":9007199254740992'), ('"q_low":0.05', '"q_low":9007199254740993'),
                     ('"tau":0.25', '"tau":0.50000000000000000001'), ('"alpha":0.5', '"alpha":1.00000000000000000001')):
        assert old in text, old
        text = text.replace(old, new, 1)
    data = encode_unchecked(text, a.tensors)
    b = decode(data)
    cases.append(Case("number-fields-binary64", "3.3", "number fields are evaluated as binary64: q_low 2^53+1 and q_high 2^53 are both 2^53 (q_low <= q_high holds), tau 0.50000000000000000001 is 0.5, alpha 1.00000000000000000001 is 1.", data, "valid"))

    rng = rng_for("number-underflow")
    a = synth.linear_artifact(rng, d=4, M=1, tokens=[0], method="regression")
    data = manifest_text_edit(a, '"alpha":0.5', '"x_tiny":1e-400,"x_neg_tiny":-2.5e-999,"alpha":0.5')
    decode(data)
    cases.append(Case("number-underflow", "2.4", "number literals that underflow binary64 (1e-400, -2.5e-999) are valid JSON numbers (0 and -0): only overflow to an infinity is rejected.", data, "valid"))

    rng = rng_for("header-whitespace-padding")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])
    hdr, buf = split(encode(a))
    raw = json.dumps(hdr, separators=(",", ":"), ensure_ascii=False).encode() + b" \t\n\r\t  \n"
    data = build_raw(raw, buf)
    decode(data)
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    cases.append(Case("header-whitespace-padding", "2.1", "header padded at its end with a mix of the four JSON whitespace characters (space, tab, LF, CR).", data, "valid", calls=c.calls))

    rng = rng_for("unused-configuration-tensors")
    a = synth.dimas_artifact(rng, d=4, ns=[5], tokens=[0])  # plan none, no target samples, calibration none
    assert a.manifest["map"] == {"plan": "none", "target_samples": False} and a.manifest["gate"]["calibration"] == "none"
    a.tensors |= {
        "steps.0.gate.platt": np.array([np.nan, np.inf, 1.0], np.float64),
        "steps.0.target": np.full((2, 3), np.nan, np.float32),
        "steps.0.plan.dense": np.full((5, 2), -np.inf, np.float32),
        "steps.0.plan.rows": np.array([1.5], np.float32),
        "steps.0.shift": np.full((4,), np.nan, np.float32),
        "steps.0.regression.weight": np.zeros((4,), np.float32),
        "steps.1.gate.weight": np.full((4,), np.nan, np.float32),
    }
    c = Calls(a, rng)
    c.standard(alphas=(0.5,))
    add("unused-configuration-tensors", "3.5", "tensors under §4.1 names this configuration does not use (gate.platt with calibration none, target without target_samples, plan tensors with plan none, linear-method tensors on dimas, a step >= M), with wrong dtypes, shapes and NaN/Inf/zero values: unknown tensors, ignored (no §4.2-§4.4 check).", a, c)

    man = synth.manifest(d=4, M=1, tokens=[0, 1], method="mean-difference", alpha=1.0)
    a = Artifact(man, synth.builder.gate_tensors(0, [0, 0, 1, 0], [0]) | synth.builder.mean_difference_tensors(0, [3.0e38, -3.0e38, 0, 1]))
    c = Calls(a, rng_for("overflow-to-infinity"))
    c.add(0, np.array([[1e38, -1e38, 1, 0.5], [2e38, -2e38, 2, 0.1], [1, 2, -1, 0]], np.float32), 3, 1.0)
    c.add(0, np.array([[1e38, -1e38, 1, 0.5], [2e38, -2e38, 2, 0.1]], np.float32), 2, 0.25)
    out = np.frombuffer(c.calls[0]["expected"], "<f4").reshape(3, 4)
    assert np.isposinf(out[:2, 0]).all() and np.isneginf(out[:2, 1]).all() and np.isfinite(out[:, 2:]).all()
    add("overflow-to-infinity", "6.8", "mean-difference shift near the f32 range: h + alpha*delta rounds to +Inf and -Inf (§6.8: returned as computed); §10.3 matches an infinite expected value by equality.", a, c)

    # ---------------- runtime errors (§6.1)
    rng = rng_for("apply-errors")
    a = synth.dimas_artifact(rng, d=4, ns=[6, 6], tokens=[1, 2])
    c = Calls(a, rng)
    good = c.block(0, 3, pattern=[True, True])
    c.add(0, good, 3, 0.5)
    for bad_alpha in (-0.1, 1.5, math.nan, math.inf, -math.inf, 1.0000001, 1.0000000000000002, -1e-50):
        c.error(0, good, 3, bad_alpha, E.INVALID_ALPHA)
    c.error(2, good, 3, 0.5, E.STEP_OUT_OF_RANGE)
    c.error(1000, good, 3, 0.5, E.STEP_OUT_OF_RANGE)
    c.error(0, good.reshape(-1)[:-1], 3, 0.5, E.HIDDEN_SIZE_MISMATCH)
    c.error(0, np.concatenate([good.reshape(-1), [1.0]]), 3, 0.5, E.HIDDEN_SIZE_MISMATCH)
    c.error(0, good, 4, 0.5, E.HIDDEN_SIZE_MISMATCH)
    c.error(0, good, (1 << 62) + 1, 0.5, E.HIDDEN_SIZE_MISMATCH)  # n_tokens * d overflows 64 bits
    c.error_raw(0, good.astype("<f4").tobytes()[:-1], 3, 0.5, E.HIDDEN_SIZE_MISMATCH)  # 47 bytes: not f32s
    c.error_raw(0, good.astype("<f4").tobytes() + b"\x00\x00", 3, 0.5, E.HIDDEN_SIZE_MISMATCH)
    c.error_raw(0, b"\x00", 3, 1.5, E.INVALID_ALPHA)  # α is checked before the length
    c.error(0, np.zeros(0, np.float32), 0, 0.5, E.TOKEN_OUT_OF_RANGE)
    c.error(0, good[:2], 2, 0.5, E.TOKEN_OUT_OF_RANGE)
    for p, j, v in ((1, 0, math.nan), (0, 3, math.inf), (2, 1, -math.inf)):
        H = good.copy()
        H[p, j] = v
        c.error(0, H, 3, 0.5, E.NON_FINITE_INPUT)
    # check order
    c.error(5, good, 3, 1.5, E.INVALID_ALPHA)
    c.error(5, good.reshape(-1)[:-1], 3, 0.5, E.STEP_OUT_OF_RANGE)
    c.error(0, good[:1], 2, 0.5, E.HIDDEN_SIZE_MISMATCH)
    Hn = good[:2].copy()
    Hn[0, 0] = math.nan
    c.error(0, Hn, 2, 0.5, E.TOKEN_OUT_OF_RANGE)
    c.add(1, c.block(1, 4, pattern=[True, False]), 4, 1.0)
    add("apply-errors", "6.1", "every §6.1 rule: invalid_alpha (-0.1, 1.5, NaN, +-Inf, 1.0000001, 1+2^-52 and -1e-50, which are out of range in binary64), step_out_of_range (m = M, 1000), hidden_size_mismatch (short, long, wrong n_tokens, n_tokens*d overflowing 64 bits, hidden blobs whose length is not a multiple of 4 (§10.2)), token_out_of_range (n_tokens 0 and max(T)), non_finite_input (NaN/Inf in selected and unselected tokens), and the check order; each error leaves the block unchanged.", a, c)

    rng = rng_for("apply-errors-regression")
    a = synth.linear_artifact(rng, d=5, M=1, tokens=[0], method="regression", aggregation="token-mean")
    c = Calls(a, rng)
    good = c.block(0, 2, mean_fire=True)
    c.add(0, good, 2, 1.0)
    c.error(0, good, 2, -0.5, E.INVALID_ALPHA)
    c.error(1, good, 2, 0.5, E.STEP_OUT_OF_RANGE)
    c.error(0, good, 3, 0.5, E.HIDDEN_SIZE_MISMATCH)
    H = good.copy()
    H[1, 4] = math.nan
    c.error(0, H, 2, 0.5, E.NON_FINITE_INPUT)
    add("apply-errors-regression", "6.1", "§6.1 errors on a regression/token-mean artifact (NaN in an unselected token is still non_finite_input).", a, c)
    return cases


def invalid_cases() -> list[Case]:
    cases: list[Case] = []

    def bad(cid: str, clause: str, desc: str, data: bytes, error: str, deep: bool = False):
        cases.append(Case(cid, clause, desc, data, "invalid", error=error, deep=deep))

    rng = rng_for("bases")
    base = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0])
    base_b = encode(base)
    platt = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0], calibration="platt")
    two = synth.dimas_artifact(rng, d=4, ns=[3, 4], tokens=[0])
    dense = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0], plan="dense", ks=[4])
    lowrank = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0], plan="low-rank", ks=[4], rank=2)
    sparse = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0], plan="sparse", ks=[4])
    half = synth.dimas_artifact(rng, d=4, ns=[3], tokens=[0], target_samples=True, ks=[2], dtypes=("f16", "f16", "bf16"))
    regr = synth.linear_artifact(rng, d=4, M=2, tokens=[0], method="regression")
    for x in (platt, two, dense, lowrank, sparse, half, regr):
        encode(x)

    # ---------------- §2.2 container
    hdr, buf = split(base_b)
    n = int.from_bytes(base_b[:8], "little")
    bad("bad-empty-file", "2.2.1", "empty file (0 bytes).", b"", E.TRUNCATED)
    bad("bad-file-7-bytes", "2.2.1", "file of 7 bytes: shorter than the 8-byte length field.", base_b[:7], E.TRUNCATED)
    bad("bad-header-length-2-63", "2.2.2", "header length N = 2^63 (far beyond max_header_bytes; a reader must not allocate it).", (1 << 63).to_bytes(8, "little") + base_b[8:], E.LIMIT_EXCEEDED)
    bad("bad-header-length-u64-max", "2.2.2", "header length N = 2^64-1.", b"\xff" * 8 + base_b[8:], E.LIMIT_EXCEEDED)
    bad("bad-header-length-over-limit", "2.2.2", "N = 16 MiB + 1 in a small file: limit_exceeded is checked before truncated.", (16 * 1024 * 1024 + 1).to_bytes(8, "little") + base_b[8:], E.LIMIT_EXCEEDED)
    bad("bad-truncated-header", "2.2.3", "N claims 1000 bytes more than the file holds.", (len(base_b) - 8 + 1000).to_bytes(8, "little") + base_b[8:], E.TRUNCATED)
    bad("bad-truncated-header-cut", "2.2.3", "file cut in the middle of its header.", base_b[: 8 + n // 2], E.TRUNCATED)
    bad("bad-truncated-buffer", "2.2.6", "last 4 bytes of the tensor buffer missing: the header is complete, so this is the last-end != buffer-length rule (invalid_offsets), not truncated.", base_b[:-4], E.INVALID_OFFSETS)
    bad("bad-header-length-zero", "2.2.4", "N = 0: empty header, first byte is not '{'.", (0).to_bytes(8, "little"), E.INVALID_HEADER)

    hb = base_b[8 : 8 + n]
    key = b'"steps.0.gate.bias"'
    assert key in hb
    bad("bad-header-not-utf8", "2.2.4", "a tensor name in the header contains byte 0xFF (not UTF-8).", base_b[:8] + hb.replace(key, b'"steps.0.gate.bia\xff"') + buf, E.INVALID_HEADER)
    bad("bad-header-overlong-utf8", "2.2.4", "header contains the overlong UTF-8 sequence C0 AF.", base_b[:8] + hb.replace(key, b'"steps.0.gate.b\xc0\xaf"') + buf, E.INVALID_HEADER)
    text = json.dumps(hdr, separators=(",", ":"), ensure_ascii=False)
    bad("bad-header-leading-space", "2.2.4", "header starts with a space instead of '{'.", build_raw(" " + text, buf), E.INVALID_HEADER)
    bad("bad-header-utf8-bom", "2.2.4", "header starts with a UTF-8 byte order mark.", build_raw(b"\xef\xbb\xbf" + text.encode(), buf), E.INVALID_HEADER)
    bad("bad-header-array", "2.2.4", "header is a JSON array.", build_raw("[" + text + "]", buf), E.INVALID_HEADER)
    bad("bad-header-json-invalid", "2.2.4", "header is cut-off JSON padded with spaces.", build_raw(text[: len(text) // 2] + " " * 8, buf), E.INVALID_HEADER)
    bad("bad-header-trailing-garbage", "2.2.4", "header JSON object followed by a non-space character.", build_raw(text + "x", buf), E.INVALID_HEADER)
    bad("bad-header-nan-literal", "2.2.4", "a tensor entry has an extra field with the non-JSON literal NaN.", build_raw(text.replace('"dtype":"F32"', '"x":NaN,"dtype":"F32"', 1), buf), E.INVALID_HEADER)

    too_deep = "[" * 63 + "1" + "]" * 63  # inside a tensor entry (level 2): depth 65
    bad("bad-header-too-deep", "2.2.4", "a tensor entry has an extra field nested so that the header is 65 levels deep (limit 64).", build_raw(text.replace('"dtype":"F32"', '"x":' + too_deep + ',"dtype":"F32"', 1), buf), E.INVALID_HEADER)

    def hedit(edit) -> bytes:
        h = copy.deepcopy(hdr)
        b2 = edit(h)
        return rebuild(h, b2 if isinstance(b2, bytes) else buf)

    first = sorted_entries(hdr)
    bad("bad-metadata-value-not-string", "2.2.5", "__metadata__.steermap is a JSON object instead of a string.", hedit(lambda h: h["__metadata__"].update(steermap=json.loads(h["__metadata__"]["steermap"]))), E.INVALID_HEADER)
    bad("bad-metadata-not-object", "2.2.5", "__metadata__ is a string.", hedit(lambda h: h.update(__metadata__=h["__metadata__"]["steermap"])), E.INVALID_HEADER)
    bad("bad-metadata-extra-number", "2.2.5", "__metadata__ has a second key whose value is a number.", hedit(lambda h: h["__metadata__"].update(other=1)), E.INVALID_HEADER)
    bad("bad-tensor-entry-not-object", "2.2.5", "a tensor entry is an array.", hedit(lambda h: h.update({"steps.0.gate.bias": [1]})), E.INVALID_HEADER)
    bad("bad-tensor-missing-dtype", "2.2.5", "a tensor entry has no dtype.", hedit(lambda h: h["steps.0.gate.bias"].pop("dtype")), E.INVALID_HEADER)
    bad("bad-tensor-unknown-dtype", "2.2.5", "dtype 'F8_E4M3' (a safetensors dtype not in this spec's list).", hedit(lambda h: h["steps.0.gate.bias"].update(dtype="F8_E4M3", shape=[4])), E.INVALID_HEADER)
    bad("bad-tensor-dtype-lowercase", "2.2.5", "dtype 'f32' (dtype strings are case-sensitive).", hedit(lambda h: h["steps.0.gate.bias"].update(dtype="f32")), E.INVALID_HEADER)
    bad("bad-tensor-negative-shape", "2.2.5", "shape [-1].", hedit(lambda h: h["steps.0.gate.bias"].update(shape=[-1])), E.INVALID_HEADER)
    bad("bad-tensor-shape-float", "2.2.5", "shape [1.0] (not an integer).", hedit(lambda h: h["steps.0.gate.bias"].update(shape=[1.0])), E.INVALID_HEADER)
    bad("bad-tensor-shape-not-array", "2.2.5", "shape is the integer 1.", hedit(lambda h: h["steps.0.gate.bias"].update(shape=1)), E.INVALID_HEADER)
    bad("bad-tensor-shape-2-64", "2.2.5", "shape [2^64]: integers in the header must be below 2^64.", hedit(lambda h: h["steps.0.gate.bias"].update(shape=[1 << 64])), E.INVALID_HEADER)
    bad("bad-tensor-missing-offsets", "2.2.5", "a tensor entry has no data_offsets.", hedit(lambda h: h["steps.0.gate.bias"].pop("data_offsets")), E.INVALID_HEADER)
    bad("bad-tensor-offsets-reversed", "2.2.5", "data_offsets with begin > end.", hedit(lambda h: h[first[-1]].update(data_offsets=h[first[-1]]["data_offsets"][::-1])), E.INVALID_HEADER)
    bad("bad-tensor-offsets-three", "2.2.5", "data_offsets with three integers.", hedit(lambda h: h[first[-1]]["data_offsets"].append(0)), E.INVALID_HEADER)
    bad("bad-tensor-offsets-negative", "2.2.5", "data_offsets [-4, 0].", hedit(lambda h: h[first[0]].update(data_offsets=[-4, 0])), E.INVALID_HEADER)

    def overlap(h):
        b0, e0 = h[first[1]]["data_offsets"]
        h[first[1]]["data_offsets"] = [b0 - 4, e0 - 4]

    def gap(h):
        for k in first[1:]:
            h[k]["data_offsets"] = [o + 4 for o in h[k]["data_offsets"]]
        e0 = hdr[first[0]]["data_offsets"][1]
        return buf[:e0] + b"\0" * 4 + buf[e0:]

    def not_zero(h):
        for k in first:
            h[k]["data_offsets"] = [o + 4 for o in h[k]["data_offsets"]]
        return b"\0" * 4 + buf

    bad("bad-offsets-overlap", "2.2.6", "the second tensor (in offset order) starts 4 bytes before the first one ends.", hedit(overlap), E.INVALID_OFFSETS)
    bad("bad-offsets-gap", "2.2.6", "4 unused bytes between the first and second tensor.", hedit(gap), E.INVALID_OFFSETS)
    bad("bad-offsets-not-at-zero", "2.2.6", "the first tensor starts at byte 4 of the buffer.", hedit(not_zero), E.INVALID_OFFSETS)
    bad("bad-offsets-byte-length", "2.2.6", "gate.bias claims shape [2] (8 bytes) but its offsets span 4 bytes.", hedit(lambda h: h["steps.0.gate.bias"].update(shape=[2])), E.INVALID_OFFSETS)
    bad("bad-offsets-buffer-longer", "2.2.6", "4 bytes after the last tensor.", base_b + b"\0" * 4, E.INVALID_OFFSETS)
    endb = len(buf)
    bad("bad-offsets-shape-overflow", "2.2.6", "an extra tensor of shape [2^32, 2^32, 1] U8: the element count overflows 64 bits.", hedit(lambda h: h.update({"x.huge": {"dtype": "U8", "shape": [1 << 32, 1 << 32, 1], "data_offsets": [endb, endb]}})), E.INVALID_OFFSETS)
    bad("bad-offsets-bytes-overflow", "2.2.6", "an extra F32 tensor of shape [2^62]: the byte size overflows 64 bits.", hedit(lambda h: h.update({"x.huge": {"dtype": "F32", "shape": [1 << 62], "data_offsets": [endb, endb]}})), E.INVALID_OFFSETS)
    bad("bad-offsets-partial-product-overflow", "2.2.6", "an extra U8 tensor of shape [2^32, 2^32, 0]: the left-to-right product overflows before the factor 0.", hedit(lambda h: h.update({"x.huge": {"dtype": "U8", "shape": [1 << 32, 1 << 32, 0], "data_offsets": [endb, endb]}})), E.INVALID_OFFSETS)
    bad("bad-offsets-huge-claim", "2.2.6", "an extra F32 tensor claiming 2^63 bytes: consistent with its shape but past the buffer (no allocation may follow).", hedit(lambda h: h.update({"x.huge": {"dtype": "F32", "shape": [1 << 61], "data_offsets": [endb, endb + (1 << 63)]}})), E.INVALID_OFFSETS)
    bad("bad-offsets-zero-size-tie-wrong-length", "2.2.6", "a zero-size tensor ([b, b]) whose shape says 4 bytes.", hedit(lambda h: h.update({"x.empty": {"dtype": "F32", "shape": [1], "data_offsets": [0, 0]}})), E.INVALID_OFFSETS)

    # ---------------- §3.1
    bad("bad-no-metadata", "3.1", "no __metadata__ in the header.", hedit(lambda h: h.pop("__metadata__")), E.MISSING_MANIFEST)
    bad("bad-no-steermap-key", "3.1", "__metadata__ has only the key 'steermap_manifest'.", hedit(lambda h: h.update(__metadata__={"steermap_manifest": h["__metadata__"]["steermap"]})), E.MISSING_MANIFEST)
    bad("bad-metadata-empty", "3.1", "__metadata__ is an empty object.", hedit(lambda h: h.update(__metadata__={})), E.MISSING_MANIFEST)
    bad("bad-manifest-not-json", "3.1", "manifest string is not JSON.", encode_unchecked("{format: steermap}", base.tensors), E.INVALID_MANIFEST)
    bad("bad-manifest-nan", "3.1", "manifest has alpha: NaN (not RFC 8259 JSON).", manifest_text_edit(base, '"alpha":0.5', '"alpha":NaN'), E.INVALID_MANIFEST)
    bad("bad-manifest-infinity", "3.1", "manifest has q_high: Infinity.", manifest_text_edit(base, '"q_high":0.35', '"q_high":Infinity'), E.INVALID_MANIFEST)
    bad("bad-manifest-too-deep", "3.1", "a top-level field holds 64 nested arrays, so the manifest is 65 levels deep (limit 64).", manifest_text_edit(base, '"alpha":0.5', '"x_deep":' + "[" * 64 + "1" + "]" * 64 + ',"alpha":0.5'), E.INVALID_MANIFEST)
    bad("bad-manifest-not-object", "3.1", "manifest is a JSON array.", encode_unchecked("[1, 2]", base.tensors), E.INVALID_MANIFEST)
    bad("bad-manifest-empty-string", "3.1", "manifest is the empty string.", encode_unchecked("", base.tensors), E.INVALID_MANIFEST)
    bad("bad-manifest-trailing-comma", "3.1", "manifest object with a trailing comma.", manifest_text_edit(base, '"alpha":0.5,', '"alpha":0.5,,'), E.INVALID_MANIFEST)

    # ---------------- §2.4 strict JSON (format 1.1): duplicates, surrogates, number range, -0
    def htext(old: str, new: str) -> bytes:
        assert text.count(old) >= 1, old
        return build_raw(text.replace(old, new, 1), buf)

    md_start = text.index('{"steermap":')
    md_end = text.index('"steps.') - 1  # the "," before the first tensor entry
    md_obj = text[md_start:md_end]
    bad("bad-header-duplicate-metadata", "2.4", "the header has the key __metadata__ twice (the same object both times): duplicate keys are rejected.", htext('"__metadata__":' + md_obj, '"__metadata__":' + md_obj + ',"__metadata__":' + md_obj), E.INVALID_HEADER)
    bias_entry = json.dumps(hdr["steps.0.gate.bias"], separators=(",", ":"))
    bad("bad-header-duplicate-tensor", "2.4", "a tensor entry appears twice with identical content.", htext('"steps.0.gate.bias":' + bias_entry, '"steps.0.gate.bias":' + bias_entry + ',"steps.0.gate.bias":' + bias_entry), E.INVALID_HEADER)
    bad("bad-header-duplicate-escaped", "2.4", "two tensor names equal after unescaping (steps.0.gate.bias and steps.0.gate.bia\\u0073).", htext('"steps.0.gate.bias":' + bias_entry, '"steps.0.gate.bias":' + bias_entry + ',"steps.0.gate.bia\\u0073":' + bias_entry), E.INVALID_HEADER)
    bad("bad-header-duplicate-entry-field", "2.4", "a tensor entry repeats its dtype field (same value).", htext('"dtype":"F32"', '"dtype":"F32","dtype":"F32"'), E.INVALID_HEADER)
    man_str = json.dumps(hdr["__metadata__"]["steermap"], ensure_ascii=False)
    bad("bad-header-duplicate-metadata-key", "2.4", "__metadata__ holds the key steermap twice (the same valid manifest both times).", htext('"steermap":' + man_str, '"steermap":' + man_str + ',"steermap":' + man_str), E.INVALID_HEADER)
    bad("bad-header-surrogate-under-duplicate", "2.4", "a tensor entry has an extra field holding a lone surrogate escape, repeated later with a clean value: every value of the text is checked (a reader keeping the last occurrence would miss it; duplicates are rejected anyway).", htext('"dtype":"F32"', '"x":"\\ud800","x":"ok","dtype":"F32"'), E.INVALID_HEADER)
    bad("bad-header-lone-surrogate-ignored-field", "2.4", "an ignored extra field of a tensor entry holds the lone high surrogate escape \\ud834 followed by a non-surrogate escape.", htext('"dtype":"F32"', '"x":"\\ud834\\u0041","dtype":"F32"'), E.INVALID_HEADER)
    bad("bad-header-lone-surrogate-key", "2.4", "a tensor name holds the lone low surrogate escape \\udc00.", htext('"steps.0.gate.bias":', '"x.\\udc00":' + bias_entry + ',"steps.0.gate.bias":'), E.INVALID_HEADER)
    bad("bad-header-number-overflow", "2.4", "an ignored extra field of a tensor entry holds 1e400 (beyond binary64).", htext('"dtype":"F32"', '"x":1e400,"dtype":"F32"'), E.INVALID_HEADER)
    bad("bad-header-deep-under-duplicate", "2.4", "an extra field nested 65 levels deep, then repeated with a flat value.", htext('"dtype":"F32"', '"x":' + too_deep + ',"x":1,"dtype":"F32"'), E.INVALID_HEADER)
    bad("bad-manifest-duplicate-key", "2.4", "the manifest has the key alpha twice (same value).", manifest_text_edit(base, '"alpha":0.5', '"alpha":0.5,"alpha":0.5'), E.INVALID_MANIFEST)
    bad("bad-manifest-duplicate-nested", "2.4", "a provenance object repeats a key.", manifest_text_edit(base, '"provenance":{', '"provenance":{"x":{"k":1,"k":2},'), E.INVALID_MANIFEST)
    bad("bad-manifest-duplicate-escaped", "2.4", "the manifest has format and \\u0066ormat (equal after unescaping).", manifest_text_edit(base, '"format":"steermap"', '"format":"steermap","\\u0066ormat":"steermap"'), E.INVALID_MANIFEST)
    bad("bad-manifest-lone-surrogate", "2.4", "a provenance string holds the lone high surrogate escape \\ud800.", manifest_text_edit(base, '"provenance":{', '"provenance":{"x":"a\\ud800b",'), E.INVALID_MANIFEST)
    bad("bad-manifest-lone-low-surrogate", "2.4", "a provenance string holds the lone low surrogate escape \\udfff.", manifest_text_edit(base, '"provenance":{', '"provenance":{"x":"\\udfff",'), E.INVALID_MANIFEST)
    bad("bad-manifest-surrogate-under-duplicate", "2.4", "an unknown field holding a lone surrogate, repeated later with a clean value.", manifest_text_edit(base, '"alpha":0.5', '"x":"\\ud800","x":"ok","alpha":0.5'), E.INVALID_MANIFEST)
    bad("bad-manifest-number-overflow", "2.4", "a provenance number 1e400 (beyond binary64).", manifest_text_edit(base, '"provenance":{', '"provenance":{"x":1e400,'), E.INVALID_MANIFEST)
    bad("bad-manifest-negative-number-overflow", "2.4", "an unknown field -1.8e308 (beyond binary64).", manifest_text_edit(base, '"alpha":0.5', '"x":-1.8e308,"alpha":0.5'), E.INVALID_MANIFEST)
    bad("bad-manifest-integer-overflow", "2.4", "a provenance integer literal of 310 digits (rounds to an infinite binary64).", manifest_text_edit(base, '"provenance":{', '"provenance":{"x":1' + "0" * 309 + ","), E.INVALID_MANIFEST)
    bad("bad-type-layer-beyond-i64", "3.3", "target.layer 2^63 (an integer is below 2^63).", manifest_text_edit(base, '"num_steps":1', '"layer":9223372036854775808,"num_steps":1'), E.INVALID_MANIFEST)
    bad("bad-type-layer-below-i64", "3.3", "target.layer -2^63-1.", manifest_text_edit(base, '"num_steps":1', '"layer":-9223372036854775809,"num_steps":1'), E.INVALID_MANIFEST)
    bad("bad-type-definition-null", "3.3", "feature.definition is null (optional, but null is a type error).", manifest_text_edit(base, '"direction":', '"definition":null,"direction":') if '"definition"' not in canonical_manifest_json(base.manifest) else with_manifest(base, setp("feature.definition", None)), E.INVALID_MANIFEST)
    bad("bad-type-hidden-size-negative-zero-float", "3.3", "target.hidden_size is -0.0 (a fraction: not an integer literal, unlike -0).", manifest_text_edit(base, '"hidden_size":4', '"hidden_size":-0.0'), E.INVALID_MANIFEST)
    bad("bad-type-tokens-negative-zero", "3.3", "target.tokens [-0]: -0 is not an integer literal (it is -0.0).", manifest_text_edit(base, '"tokens":[0]', '"tokens":[-0]'), E.INVALID_MANIFEST)
    bad("bad-type-layer-negative-zero", "3.3", "target.layer -0 (not an integer literal).", manifest_text_edit(base, '"layer":14', '"layer":-0'), E.INVALID_MANIFEST)
    bad("bad-tensor-offsets-negative-zero", "2.2.5", "data_offsets [-0, ...]: -0 is not an integer literal (the safetensors library rejects it too).", htext('"data_offsets":[0,', '"data_offsets":[-0,'), E.INVALID_HEADER)
    zero_entry = '"x.zero":{"dtype":"F32","shape":[3,-0],"data_offsets":[0,0]},'
    bad("bad-tensor-shape-negative-zero", "2.2.5", "an unknown zero-size tensor with shape [3, -0].", htext('"steps.0.gate.bias":', zero_entry + '"steps.0.gate.bias":'), E.INVALID_HEADER)
    bad("bad-tensor-offsets-negative-zero-float", "2.2.5", "data_offsets [-0.0, ...] (a fraction, not an integer literal).", htext('"data_offsets":[0,', '"data_offsets":[-0.0,'), E.INVALID_HEADER)

    # ---------------- §3.2
    M = lambda edit: with_manifest(base, edit)  # noqa: E731
    bad("bad-format-name", "3.2", "format 'steermap-v2'.", M(setp("format", "steermap-v2")), E.UNSUPPORTED_FORMAT)
    bad("bad-format-missing", "3.2", "no format field.", M(setp("format", DELETE)), E.UNSUPPORTED_FORMAT)
    bad("bad-format-not-string", "3.2", "format is an array.", M(setp("format", ["steermap"])), E.UNSUPPORTED_FORMAT)
    bad("bad-version-major-2", "3.2", "format_version '2.0' (unknown major).", M(setp("format_version", "2.0")), E.UNSUPPORTED_VERSION)
    bad("bad-version-major-0", "3.2", "format_version '0.9'.", M(setp("format_version", "0.9")), E.UNSUPPORTED_VERSION)
    bad("bad-version-three-parts", "3.2", "format_version '1.0.0'.", M(setp("format_version", "1.0.0")), E.INVALID_MANIFEST)
    bad("bad-version-leading-zero", "3.2", "format_version '1.01' (leading zero).", M(setp("format_version", "1.01")), E.INVALID_MANIFEST)
    bad("bad-version-number", "3.2", "format_version is the JSON number 1.0.", M(setp("format_version", 1.0)), E.INVALID_MANIFEST)
    bad("bad-version-missing", "3.2", "no format_version.", M(setp("format_version", DELETE)), E.INVALID_MANIFEST)
    bad("bad-version-sign", "3.2", "format_version '+1.0'.", M(setp("format_version", "+1.0")), E.INVALID_MANIFEST)
    bad("bad-requires-unknown-feature", "3.2", "requires ['sparse-images'] (unknown feature).", M(setp("requires", ["sparse-images"])), E.UNSUPPORTED_FEATURE)
    bad("bad-requires-not-array", "3.2", "requires is a string.", M(setp("requires", "half-precision")), E.INVALID_MANIFEST)
    bad("bad-requires-missing", "3.2", "no requires field.", M(setp("requires", DELETE)), E.INVALID_MANIFEST)
    bad("bad-requires-number-entry", "3.2", "requires ['half-precision', 1]: entries must all be strings.", M(setp("requires", ["half-precision", 1])), E.INVALID_MANIFEST)

    # ---------------- §3.3/§3.4 types
    bad("bad-type-hidden-size-string", "3.3", "target.hidden_size is the string '4'.", M(setp("target.hidden_size", "4")), E.INVALID_MANIFEST)
    bad("bad-type-hidden-size-float", "3.3", "target.hidden_size is 4.0 (a uint has no fraction).", manifest_text_edit(base, '"hidden_size":4', '"hidden_size":4.0'), E.INVALID_MANIFEST)
    bad("bad-type-hidden-size-exponent", "3.3", "target.hidden_size is 4e0 (a uint has no exponent).", manifest_text_edit(base, '"hidden_size":4', '"hidden_size":4e0'), E.INVALID_MANIFEST)
    bad("bad-type-hidden-size-negative", "3.3", "target.hidden_size is -4.", M(setp("target.hidden_size", -4)), E.INVALID_MANIFEST)
    bad("bad-type-num-steps-bool", "3.3", "target.num_steps is true.", M(setp("target.num_steps", True)), E.INVALID_MANIFEST)
    bad("bad-type-num-steps-2-64", "3.3", "target.num_steps is 2^64 (a uint is < 2^64).", M(setp("target.num_steps", 1 << 64)), E.INVALID_MANIFEST)
    bad("bad-type-tokens-not-array", "3.3", "target.tokens is 0.", M(setp("target.tokens", 0)), E.INVALID_MANIFEST)
    bad("bad-type-tokens-negative", "3.3", "target.tokens [-1].", M(setp("target.tokens", [-1])), E.INVALID_MANIFEST)
    bad("bad-type-alpha-string", "3.3", "alpha is the string '0.5'.", M(setp("alpha", "0.5")), E.INVALID_MANIFEST)
    bad("bad-type-tau-null", "3.3", "feature.tau is null.", M(setp("feature.tau", None)), E.INVALID_MANIFEST)
    bad("bad-type-empty-policy-id", "3.3", "target.policy_id is the empty string (strings are non-empty).", M(setp("target.policy_id", "")), E.INVALID_MANIFEST)
    bad("bad-type-layer-float", "3.3", "target.layer is 14.5.", M(setp("target.layer", 14.5)), E.INVALID_MANIFEST)
    bad("bad-type-definition-number", "3.3", "feature.definition (optional) is a number.", M(setp("feature.definition", 3)), E.INVALID_MANIFEST)
    bad("bad-type-target-not-object", "3.3", "target is a string.", M(setp("target", "lerobot/smolvla_libero")), E.INVALID_MANIFEST)
    bad("bad-type-target-samples-string", "3.3", "map.target_samples is 'yes'.", M(setp("map.target_samples", "yes")), E.INVALID_MANIFEST)
    bad("bad-type-provenance-array", "3.3", "provenance is an array.", M(setp("provenance", [])), E.INVALID_MANIFEST)
    bad("bad-missing-hook", "3.4", "target.hook is missing.", M(setp("target.hook", DELETE)), E.INVALID_MANIFEST)
    bad("bad-missing-provenance", "3.4", "provenance is missing.", M(setp("provenance", DELETE)), E.INVALID_MANIFEST)
    bad("bad-missing-map-dimas", "3.4", "method dimas without map.", M(setp("map", DELETE)), E.INVALID_MANIFEST)
    bad("bad-missing-gate-threshold", "3.4", "gate.threshold is missing (required even with calibration none).", M(setp("gate.threshold", DELETE)), E.INVALID_MANIFEST)
    bad("bad-enum-method", "3.4", "method 'optimal-transport'.", M(setp("method", "optimal-transport")), E.INVALID_MANIFEST)
    bad("bad-enum-aggregation", "3.4", "gate.aggregation 'mean'.", M(setp("gate.aggregation", "mean")), E.INVALID_MANIFEST)
    bad("bad-enum-direction", "3.4", "feature.direction 'up'.", M(setp("feature.direction", "up")), E.INVALID_MANIFEST)
    bad("bad-enum-activation-dtype", "3.4", "target.activation_dtype 'fp32'.", M(setp("target.activation_dtype", "fp32")), E.INVALID_MANIFEST)
    bad("bad-enum-calibration", "3.4", "gate.calibration 'isotonic'.", M(setp("gate.calibration", "isotonic")), E.INVALID_MANIFEST)
    bad("bad-enum-gate-kind", "3.4", "gate.kind 'mlp'.", M(setp("gate.kind", "mlp")), E.INVALID_MANIFEST)
    bad("bad-enum-plan", "3.4", "map.plan 'full'.", M(setp("map.plan", "full")), E.INVALID_MANIFEST)
    bad("bad-enum-method-case", "3.4", "method 'DiMaS' (enumerations are case-sensitive).", M(setp("method", "DiMaS")), E.INVALID_MANIFEST)

    # limits
    bad("bad-limit-hidden-size", "3.4", "target.hidden_size 65537 > max_hidden_size.", M(setp("target.hidden_size", 65537)), E.LIMIT_EXCEEDED)
    bad("bad-limit-num-steps", "3.4", "target.num_steps 1025 > max_num_steps.", M(setp("target.num_steps", 1025)), E.LIMIT_EXCEEDED)
    bad("bad-limit-token-index", "3.4", "target.tokens [65536]: an index >= max_token_index.", M(setp("target.tokens", [65536])), E.LIMIT_EXCEEDED)
    bad("bad-limit-token-count", "3.4", "4097 tokens > max_tokens.", M(setp("target.tokens", list(range(4097)))), E.LIMIT_EXCEEDED)

    # values
    bad("bad-value-alpha-1.5", "3.4", "alpha 1.5.", M(setp("alpha", 1.5)), E.INVALID_VALUE)
    bad("bad-value-alpha-negative", "3.4", "alpha -0.1.", M(setp("alpha", -0.1)), E.INVALID_VALUE)
    bad("bad-value-tau-0.7", "3.4", "feature.tau 0.7 > 0.5.", M(setp("feature.tau", 0.7)), E.INVALID_VALUE)
    bad("bad-value-tau-zero", "3.4", "feature.tau 0.", M(setp("feature.tau", 0)), E.INVALID_VALUE)
    bad("bad-value-q-order", "3.4", "feature.q_low 0.5 > q_high 0.35.", M(setp("feature.q_low", 0.5)), E.INVALID_VALUE)
    bad("bad-value-tokens-repeated", "3.4", "target.tokens [0, 0] (not strictly increasing).", M(setp("target.tokens", [0, 0])), E.INVALID_VALUE)
    bad("bad-value-tokens-decreasing", "3.4", "target.tokens [2, 1].", M(setp("target.tokens", [2, 1])), E.INVALID_VALUE)
    bad("bad-value-tokens-empty", "3.4", "target.tokens [].", M(setp("target.tokens", [])), E.INVALID_VALUE)
    bad("bad-value-threshold-one", "3.4", "gate.threshold 1.", M(setp("gate.threshold", 1)), E.INVALID_VALUE)
    bad("bad-value-threshold-zero", "3.4", "gate.threshold 0.", M(setp("gate.threshold", 0.0)), E.INVALID_VALUE)
    bad("bad-value-hidden-size-zero", "3.4", "target.hidden_size 0.", M(setp("target.hidden_size", 0)), E.INVALID_VALUE)
    bad("bad-value-num-steps-zero", "3.4", "target.num_steps 0.", M(setp("target.num_steps", 0)), E.INVALID_VALUE)
    bad("bad-value-plan-without-target-samples", "4.1", "map.plan dense with map.target_samples false.", with_manifest(dense, setp("map.target_samples", False)), E.INVALID_VALUE)

    # check order
    def two_edits(*edits):
        def f(man):
            for e in edits:
                e(man)
        return f

    bad("order-format-before-version", "3.2", "format 'other' and format_version '2.0': format is checked first.", M(two_edits(setp("format", "other"), setp("format_version", "2.0"))), E.UNSUPPORTED_FORMAT)
    bad("order-version-before-requires", "3.2", "format_version '2.0' and an unknown required feature: version first.", M(two_edits(setp("format_version", "2.0"), setp("requires", ["x"]))), E.UNSUPPORTED_VERSION)
    bad("order-types-before-limits", "3.4", "hidden_size 65537 (limit) and method 'x' (enum): type rules come first.", M(two_edits(setp("target.hidden_size", 65537), setp("method", "x"))), E.INVALID_MANIFEST)
    bad("order-limits-before-values", "3.4", "alpha 1.5 (value) and num_steps 1025 (limit): limits come first.", M(two_edits(setp("alpha", 1.5), setp("target.num_steps", 1025))), E.LIMIT_EXCEEDED)
    bad("order-manifest-before-tensors", "4.3", "alpha 1.5 and steps.0.image missing: manifest rules come before tensor checks.", with_tensors(base, lambda t: t.pop("steps.0.image"), setp("alpha", 1.5)), E.INVALID_VALUE)
    bad("order-offsets-before-manifest", "2.2", "no __metadata__ and 4 stray bytes after the last tensor: container checks come first.", hedit(lambda h: (h.pop("__metadata__"), buf + b"\0" * 4)[1]), E.INVALID_OFFSETS)

    # ---------------- §4.3 tensors
    T = with_tensors
    bad("bad-tensor-missing-image", "4.3", "steps.0.image is absent.", T(base, lambda t: t.pop("steps.0.image")), E.MISSING_TENSOR)
    bad("bad-tensor-missing-platt", "4.3", "calibration platt without steps.0.gate.platt.", T(platt, lambda t: t.pop("steps.0.gate.platt")), E.MISSING_TENSOR)
    bad("bad-tensor-missing-step-1", "4.3", "M=2, steps.1.gate.bias absent.", T(two, lambda t: t.pop("steps.1.gate.bias")), E.MISSING_TENSOR)
    bad("bad-tensor-step-leading-zero", "4.3", "tensor named steps.00.gate.weight instead of steps.0.gate.weight.", T(base, lambda t: t.update({"steps.00.gate.weight": t.pop("steps.0.gate.weight")})), E.MISSING_TENSOR)
    bad("bad-tensor-missing-target", "4.3", "map.target_samples true (dense plan) but steps.0.target absent.", T(dense, lambda t: t.pop("steps.0.target")), E.MISSING_TENSOR)
    bad("bad-tensor-missing-regression-target", "4.3", "regression without steps.1.regression.target.", T(regr, lambda t: t.pop("steps.1.regression.target")), E.MISSING_TENSOR)
    bad("bad-dtype-f64-gate-weight", "4.3", "steps.0.gate.weight stored as F64.", T(base, lambda t: t.update({"steps.0.gate.weight": t["steps.0.gate.weight"].astype(np.float64)})), E.DTYPE_MISMATCH)
    bad("bad-dtype-f16-without-half-precision", "4.2", "steps.0.source is F16 but requires does not list half-precision.", T(base, lambda t: t.update({"steps.0.source": t["steps.0.source"].astype(np.float16)})), E.DTYPE_MISMATCH)
    bad("bad-dtype-bf16-without-half-precision", "4.2", "steps.0.image is BF16 but requires is empty.", T(base, lambda t: t.update({"steps.0.image": BF16Array.from_float32(t["steps.0.image"])})), E.DTYPE_MISMATCH)
    bad("bad-dtype-f16-gate-weight", "4.2", "half-precision required, but steps.0.gate.weight is F16 (half precision is only for source/image/target).", T(half, lambda t: t.update({"steps.0.gate.weight": t["steps.0.gate.weight"].astype(np.float16)})), E.DTYPE_MISMATCH)
    bad("bad-dtype-f64-source", "4.2", "steps.0.source stored as F64.", T(base, lambda t: t.update({"steps.0.source": t["steps.0.source"].astype(np.float64)})), E.DTYPE_MISMATCH)
    bad("bad-dtype-plan-rows-i32", "4.3", "steps.0.plan.rows stored as I32.", T(sparse, lambda t: t.update({"steps.0.plan.rows": t["steps.0.plan.rows"].astype(np.int32)})), E.DTYPE_MISMATCH)
    bad("bad-shape-gate-weight-d", "4.3", "steps.0.gate.weight has 5 entries, d = 4.", T(base, lambda t: t.update({"steps.0.gate.weight": np.ones(5, np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-gate-bias-scalar", "4.3", "steps.0.gate.bias has shape [] instead of [1].", T(base, lambda t: t.update({"steps.0.gate.bias": np.array(0.1, np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-image-rows", "4.3", "steps.0.image has 2 rows, source has 3.", T(base, lambda t: t.update({"steps.0.image": np.ascontiguousarray(t["steps.0.image"][:2])})), E.SHAPE_MISMATCH)
    bad("bad-shape-source-zero-rows", "4.3", "steps.0.source and image with n = 0 rows.", T(base, lambda t: t.update({"steps.0.source": np.zeros((0, 4), np.float32), "steps.0.image": np.zeros((0, 4), np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-source-1d", "4.3", "steps.0.source flattened to rank 1.", T(base, lambda t: t.update({"steps.0.source": np.ascontiguousarray(t["steps.0.source"]).reshape(-1)})), E.SHAPE_MISMATCH)
    bad("bad-shape-source-transposed", "4.3", "steps.0.source stored [d, n] = [4, 3].", T(base, lambda t: t.update({"steps.0.source": np.ascontiguousarray(t["steps.0.source"].T)})), E.SHAPE_MISMATCH)
    bad("bad-shape-target-d", "4.3", "steps.0.target has 5 columns, d = 4.", T(dense, lambda t: t.update({"steps.0.target": np.ones((4, 5), np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-dense-plan", "4.3", "steps.0.plan.dense is [n, k+1].", T(dense, lambda t: t.update({"steps.0.plan.dense": np.full((3, 5), 0.1, np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-dense-plan-transposed", "4.3", "steps.0.plan.dense stored [k, n] (plans are oriented source rows x target columns).", T(dense, lambda t: t.update({"steps.0.plan.dense": np.ascontiguousarray(t["steps.0.plan.dense"].T)})), E.SHAPE_MISMATCH)
    bad("bad-shape-low-rank-zero-rank", "4.3", "low-rank plan with r = 0.", T(lowrank, lambda t: t.update({"steps.0.plan.q": np.zeros((3, 0), np.float32), "steps.0.plan.r": np.zeros((4, 0), np.float32), "steps.0.plan.g": np.zeros(0, np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-low-rank-g", "4.3", "steps.0.plan.g has r+1 entries.", T(lowrank, lambda t: t.update({"steps.0.plan.g": np.ones(3, np.float32)})), E.SHAPE_MISMATCH)
    bad("bad-shape-sparse-lengths", "4.3", "steps.0.plan.values is one shorter than rows/cols.", T(sparse, lambda t: t.update({"steps.0.plan.values": np.ascontiguousarray(t["steps.0.plan.values"][:-1])})), E.SHAPE_MISMATCH)
    bad("bad-shape-regression-target", "4.3", "steps.0.regression.target has shape [2].", T(regr, lambda t: t.update({"steps.0.regression.target": np.zeros(2, np.float32)})), E.SHAPE_MISMATCH)

    def put(name, idx, value):
        def edit(t):
            v = t[name]
            if isinstance(v, BF16Array):
                x = v.to_float32().copy()
                x[idx] = value
                t[name] = BF16Array.from_float32(x)
            else:
                x = np.array(v, copy=True)
                x[idx] = value
                t[name] = x
        return edit

    bad("bad-nan-source", "4.3", "a NaN in steps.0.source.", T(base, put("steps.0.source", (1, 2), np.nan)), E.NON_FINITE)
    bad("bad-inf-gate-bias", "4.3", "steps.0.gate.bias is +Inf.", T(base, put("steps.0.gate.bias", 0, np.inf)), E.NON_FINITE)
    bad("bad-neg-inf-platt", "4.3", "steps.0.gate.platt A is -Inf.", T(platt, put("steps.0.gate.platt", 0, -np.inf)), E.NON_FINITE)
    bad("bad-nan-f16-image", "4.3", "a NaN in the F16 steps.0.image.", T(half, put("steps.0.image", (0, 0), np.nan)), E.NON_FINITE)
    bad("bad-inf-bf16-target", "4.3", "an Inf in the BF16 steps.0.target.", T(half, put("steps.0.target", (1, 3), np.inf)), E.NON_FINITE)
    bad("bad-nan-plan", "4.3", "a NaN in steps.0.plan.dense.", T(dense, put("steps.0.plan.dense", (0, 0), np.nan)), E.NON_FINITE)
    bad("bad-regression-zero-weight", "4.3", "steps.1.regression.weight is all zeros (|w|^2 = 0).", T(regr, lambda t: t.update({"steps.1.regression.weight": np.zeros(4, np.float32)})), E.INVALID_VALUE)
    bad("bad-plan-negative-dense", "4.3", "a negative entry in steps.0.plan.dense.", T(dense, put("steps.0.plan.dense", (1, 1), -1e-3)), E.INVALID_VALUE)
    bad("bad-plan-negative-q", "4.3", "a negative entry in steps.0.plan.q.", T(lowrank, put("steps.0.plan.q", (0, 1), -0.5)), E.INVALID_VALUE)
    bad("bad-plan-g-zero", "4.3", "an entry of steps.0.plan.g is 0.", T(lowrank, put("steps.0.plan.g", 1, 0.0)), E.INVALID_VALUE)
    bad("bad-plan-negative-sparse-value", "4.3", "a negative steps.0.plan.values entry.", T(sparse, put("steps.0.plan.values", 2, -0.25)), E.INVALID_VALUE)
    bad("bad-sparse-row-out-of-range", "4.3", "a steps.0.plan.rows index equal to n.", T(sparse, put("steps.0.plan.rows", 0, 3)), E.INVALID_VALUE)
    bad("bad-sparse-col-negative", "4.3", "a steps.0.plan.cols index of -1.", T(sparse, put("steps.0.plan.cols", 1, -1)), E.INVALID_VALUE)
    bad("bad-sparse-col-out-of-range", "4.3", "a steps.0.plan.cols index equal to k.", T(sparse, put("steps.0.plan.cols", 1, 4)), E.INVALID_VALUE)
    bad("bad-plan-zero-mass-row-dense", "4.3", "source row 1 of steps.0.plan.dense sums to 0.", T(dense, put("steps.0.plan.dense", 1, 0.0)), E.INVALID_VALUE)
    bad("bad-plan-zero-mass-row-low-rank", "4.3", "row 2 of steps.0.plan.q is zero, so source row 2 has no mass.", T(lowrank, put("steps.0.plan.q", 2, 0.0)), E.INVALID_VALUE)

    def drop_row0(t):
        rows = t["steps.0.plan.rows"]
        keep = rows != 0
        for k in ("rows", "cols", "values"):
            t[f"steps.0.plan.{k}"] = np.ascontiguousarray(t[f"steps.0.plan.{k}"][keep])

    bad("bad-plan-zero-mass-row-sparse", "4.3", "no triple for source row 0 of the sparse plan.", T(sparse, drop_row0), E.INVALID_VALUE)
    bad("bad-plan-zero-mass-sparse-empty", "4.3", "a sparse plan with z = 0 triples (every source row has zero mass).", T(sparse, lambda t: t.update({f"steps.0.plan.{k}": np.zeros(0, np.int64 if k != "values" else np.float32) for k in ("rows", "cols", "values")})), E.INVALID_VALUE)
    bad("order-structure-before-finite", "4.3", "NaN in steps.0.source and steps.1.image missing: the structure pass over all steps comes first.", T(two, lambda t: (put("steps.0.source", (0, 0), np.nan)(t), t.pop("steps.1.image"))), E.MISSING_TENSOR)
    bad("order-finite-before-values", "4.3", "zero regression weight at step 0 and NaN in steps.1.gate.weight: the finiteness pass comes first.", T(regr, lambda t: (t.update({"steps.0.regression.weight": np.zeros(4, np.float32)}), put("steps.1.gate.weight", 2, np.nan)(t))), E.NON_FINITE)
    bad("order-dtype-before-shape", "4.3", "steps.0.gate.weight is F64 and of the wrong length: dtype is checked first.", T(base, lambda t: t.update({"steps.0.gate.weight": np.ones(5, np.float64)})), E.DTYPE_MISMATCH)

    # ---------------- §4.4 deep
    def perturb_image(t):
        x = np.array(t["steps.0.image"], copy=True)
        x[1, 2] += 0.05
        t["steps.0.image"] = x

    bad("bad-image-mismatch-dense", "4.4", "one image entry off the dense plan's barycentric projection by 0.05 (deep).", T(dense, perturb_image), E.IMAGE_MISMATCH, deep=True)
    bad("bad-image-mismatch-low-rank", "4.4", "one image entry off the low-rank plan's barycentric projection (deep).", T(lowrank, perturb_image), E.IMAGE_MISMATCH, deep=True)
    bad("bad-image-mismatch-sparse-duplicates-ignored", "4.4", "images computed with duplicate sparse triples counted once instead of summed (deep).", sparse_dup_wrong(sparse), E.IMAGE_MISMATCH, deep=True)
    return cases


def sparse_dup_wrong(a: Artifact) -> bytes:
    """Images that would be right if duplicate sparse triples were de-duplicated (not summed)."""
    t = dict(a.tensors)
    rows = np.asarray(t["steps.0.plan.rows"])
    cols = np.asarray(t["steps.0.plan.cols"])
    vals = np.asarray(t["steps.0.plan.values"]).astype(np.float64)
    tg = synth.stored(t["steps.0.target"])
    n = a.tensors["steps.0.source"].shape[0]
    seen = {}
    for r, c_, v in zip(rows, cols, vals):
        seen.setdefault((int(r), int(c_)), v)  # first occurrence only
    num = np.zeros((int(n), tg.shape[1]))
    mass = np.zeros(int(n))
    for (r, c_), v in seen.items():
        num[r] += v * tg[c_]
        mass[r] += v
    B = num / mass[:, None]
    t["steps.0.image"] = synth.f32(B)
    return encode_unchecked(a.manifest, t)


# ====================================================================== writing


def verify(case: Case) -> None:
    """The case must behave as recorded under this reference implementation."""
    try:
        art = decode(case.data)
        if case.deep:
            validate_deep(art)
    except SteermapError as e:
        if case.expect == "invalid" and e.code == case.error:
            return
        raise AssertionError(f"{case.id}: unexpected {e!r}") from None
    if case.expect == "invalid":
        raise AssertionError(f"{case.id}: expected {case.error}, decoded fine")


def all_cases() -> list[Case]:
    cases = valid_cases() + invalid_cases()
    ids = [c.id for c in cases]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    for c in cases:
        verify(c)
    return cases


def write_vectors(out_dir: str) -> list[Case]:
    cases = all_cases()
    cdir = os.path.join(out_dir, "cases")
    if os.path.isdir(cdir):
        shutil.rmtree(cdir)
    os.makedirs(cdir)
    entries = []
    for c in cases:
        art = f"cases/{c.id}.steer.safetensors"
        with open(os.path.join(out_dir, art), "wb") as fh:
            fh.write(c.data)
        e = {"id": c.id, "clause": c.clause, "description": c.description, "artifact": art, "expect": c.expect}
        if c.expect == "invalid":
            e["error"] = c.error
        if c.deep:
            e["deep"] = True
        if c.calls is not None:
            calls = f"cases/{c.id}.calls.msgpack"
            with open(os.path.join(out_dir, calls), "wb") as fh:
                fh.write(msgpack.packb(c.calls, use_bin_type=True))
            e["calls"] = calls
        if c.atol is not None:
            e["atol"] = c.atol
        if c.rtol is not None:
            e["rtol"] = c.rtol
        entries.append(e)
    doc = {
        "format": "steermap-conformance",
        "spec_version": "1.1",
        "generator": "python -m steermap_export.reference.vectors",
        "defaults": {"atol": DEFAULT_ATOL, "rtol": DEFAULT_RTOL},
        "cases": entries,
    }
    with open(os.path.join(out_dir, "manifest.json"), "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, ensure_ascii=False)
        fh.write("\n")
    return cases


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m steermap_export.reference.vectors OUT_DIR", file=sys.stderr)
        return 2
    os.makedirs(argv[0], exist_ok=True)
    cases = write_vectors(argv[0])
    nv = sum(c.expect == "valid" for c in cases)
    ncalls = sum(len(c.calls or []) for c in cases)
    print(f"wrote {len(cases)} cases ({nv} valid, {len(cases) - nv} invalid, {ncalls} calls) to {argv[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

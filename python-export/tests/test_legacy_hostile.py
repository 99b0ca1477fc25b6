"""Hostile legacy files (issue 10 items 14-16): every one ends in ``error[legacy_format]`` or
``error[unsafe_pickle]``, quickly and in bounded memory, and valid pre-1.6 torch files convert.

The pickles are written opcode by opcode (see ``pickletools``) so that each is a few bytes to a
few kB; the peak-memory cases run in a child process that reports the growth of its peak RSS
(``VmHWM``, reset after the imports) and must stay under 4 x the file size + a constant.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest

from steermap_export.errors import ExportError
from steermap_export.fit.legacy import convert_legacy, load_legacy

MIB = 1 << 20
SLACK = 64 * MIB
KW = dict(policy_id="lerobot/smolvla_libero", policy_type="smolvla", feature="speed")

P4 = b"\x80\x04"  # PROTO 4


def _u(s: str) -> bytes:  # SHORT_BINUNICODE
    b = s.encode()
    return b"\x8c" + bytes([len(b)]) + b


def _f(x: float) -> bytes:  # BINFLOAT
    return b"G" + struct.pack(">d", x)


def _dict(items: list[tuple[str, bytes]]) -> bytes:
    """``}( key value ... u`` : EMPTY_DICT MARK ... SETITEMS."""
    return b"}(" + b"".join(_u(k) + v for k, v in items) + b"u"


def _legacy_dict(**over: bytes) -> bytes:
    """A legacy dict pickle whose fields are raw opcode fragments (defaults: a plausible layout)."""
    fields = {
        "mode": _u("classifier"),
        "kernel": _u("linear"),
        "layer_num": b"K\x0e",
        "low_thresh": _f(0.1),
        "high_thresh": _f(0.4),
        "low_quantile": _f(0.25),
        "high_quantile": _f(0.75),
        "classifiers": b"]",
        "ot_couplings": b"]",
        "ot_Xs": b"]",
        "ot_Xt": b"]",
    }
    fields.update(over)
    return P4 + _dict(list(fields.items())) + b"."


def _shared_rows(rows: int, width: int) -> bytes:
    """[[0.5]*width] * rows as shared references: one row, memoised, then ``rows`` BINGETs."""
    row = b"](" + _f(0.5) * width + b"e" + b"q\x00"  # EMPTY_LIST MARK floats APPENDS BINPUT 0
    return b"](" + row + b"h\x00" * (rows - 1) + b"e"


def _laughs(levels: int, width: int = 10) -> bytes:
    """Billion laughs: level i is a list of ``width`` references to level i-1 (memo slots);
    leaves only the top level on the stack (``width ** levels`` strings when expanded)."""
    out = _u("lol") + b"q\x00"
    for i in range(1, levels + 1):
        out += b"0(" + (b"h" + bytes([i - 1])) * width + b"lq" + bytes([i])  # POP MARK BINGETs LIST BINPUT
    return out


def _deep_list(depth: int) -> bytes:
    return b"(" * depth + b"l" * depth  # MARK ... LIST, nested ``depth`` times


def _cyclic_list() -> bytes:
    return b"]q\x00h\x00a"  # L = []; L.append(L)


def _valid_with(**fragments: bytes) -> bytes:
    """The pickle of a valid small legacy dict (real SVC gate) whose ``fragments`` fields are
    replaced by raw opcode fragments; they come last, so their memo slots shadow nothing used later (protocol 3: no frames)."""
    import pickle

    obj = _small_legacy()
    for k in fragments:
        obj.pop(k)
    for k in fragments:
        obj[k] = f"@@{k}@@"
    data = pickle.dumps(obj, protocol=3)  # no FRAME opcodes, so the stream can be spliced
    for k, frag in fragments.items():
        text = f"@@{k}@@".encode()
        marker = re.compile(re.escape(b"X" + struct.pack("<I", len(text)) + text) + b"(q.|r....)", re.S)
        data, n = marker.subn(lambda _m, frag=frag: frag, data)  # BINUNICODE + BINPUT -> fragment
        assert n == 1
    return data


VALID_HOSTILE = {
    # a coupling of 200000 references to one 1000-wide row (expanded: 1.6 GB of f64)
    "valid-shared-rows-coupling": lambda: _valid_with(
        ot_couplings=b"](" + _shared_rows(200_000, 1000) + b"e",
        ot_Xs=b"](" + _shared_rows(200_000, 3) + b"e",
        ot_Xt=b"](" + _shared_rows(1000, 3) + b"e",
    ),
    "valid-laughs-in-kernel": lambda: _valid_with(kernel=_laughs(9)),
    "valid-laughs-in-layer": lambda: _valid_with(layer_num=_laughs(9)),
    "valid-laughs-in-quantile": lambda: _valid_with(high_quantile=_laughs(9)),
    "valid-deep-coupling": lambda: _valid_with(ot_couplings=b"](" + _deep_list(100_000) + b"e"),
    "valid-cyclic-coupling": lambda: _valid_with(ot_couplings=b"](" + _cyclic_list() + b"e"),
    "valid-thresh-is-list": lambda: _valid_with(low_thresh=b"]"),
    "valid-kernel-is-int": lambda: _valid_with(kernel=b"K\x01"),
}


@pytest.mark.parametrize("name", sorted(VALID_HOSTILE))
def test_hostile_fields_in_an_otherwise_valid_file(tmp_path, name):
    pytest.importorskip("sklearn")
    p = _write(tmp_path, name, VALID_HOSTILE[name]())
    t0 = time.monotonic()
    with pytest.raises(ExportError) as ei:
        convert_legacy(p, "decrease", **KW)
    assert time.monotonic() - t0 < 10, name
    assert ei.value.code == "legacy_format", (name, ei.value.message)


def test_valid_with_control(tmp_path):
    """The splicing helper itself yields a convertible file when the fragment is benign."""
    pytest.importorskip("sklearn")
    p = _write(tmp_path, "control", _valid_with(kernel=_u("linear"), layer_num=b"K\x0e"))
    art = convert_legacy(p, "decrease", **KW)
    assert art.manifest["provenance"]["legacy_source"]["kernel"] == "linear"


HOSTILE = {
    # item 14
    "memo-index": P4 + b"Nr\xff\xff\xff\x7f.",  # 9 bytes: LONG_BINPUT 2^31-1
    "shared-rows-coupling": _legacy_dict(
        classifiers=b"](N" + b"e",
        ot_couplings=b"](" + _shared_rows(200_000, 1000) + b"e",
        ot_Xs=b"](" + _shared_rows(200_000, 1) + b"e",
        ot_Xt=b"](" + _shared_rows(1000, 1) + b"e",
    ),
    "laughs-in-kernel": _legacy_dict(kernel=_laughs(9)),
    "laughs-in-layer": _legacy_dict(layer_num=_laughs(9)),
    "laughs-in-mode": _legacy_dict(mode=_laughs(9)),
    "laughs-in-quantile": _legacy_dict(low_quantile=_laughs(9)),
    "laughs-in-coupling": _legacy_dict(ot_couplings=b"](" + _laughs(8) + b"e"),
    # item 15
    "deep-list": _legacy_dict(ot_couplings=b"](" + _deep_list(100_000) + b"e"),
    "cyclic-list": _legacy_dict(ot_couplings=b"](" + _cyclic_list() + b"e", ot_Xs=_cyclic_list()),
    "thresh-is-list": _legacy_dict(low_thresh=b"]"),
    "thresh-is-str": _legacy_dict(high_thresh=_u("x")),
    "steps-not-list": _legacy_dict(ot_couplings=b"K\x03"),
    "mode-is-int": _legacy_dict(mode=b"K\x01"),
    "codec-lookup": P4 + b"\x8c\x07_codecs\x8c\x06encode\x93" + _u("x") + _u("no-such-codec") + b"\x86R.",
    "codec-chain": P4
    + b"\x8c\x07_codecs\x8c\x06encode\x93q\x00"
    + b"h\x00" * 20
    + _u("ab")
    + (_u("hex") + b"\x86R") * 20
    + b".",
    "reconstruct-1tib": P4
    + b"\x8c\x15numpy.core.multiarray\x8c\x0c_reconstruct\x93"
    + b"\x8c\x05numpy\x8c\x07ndarray\x93"
    + b"\x8a\x06\x00\x00\x00\x00\x00\x01\x85"  # (2**40,)
    + b"C\x01b\x87R.",
    "binbytes8-huge": P4 + b"\x8e" + struct.pack("<Q", 1 << 40) + b"x.",
    "truncated": P4 + b"}(" + _u("a"),
    "not-a-pickle": b"hello world, not a pickle",
    "empty-file": b"",
    # item 16 (unsafe_pickle, Python 3 spelling)
    "py2-builtin-eval": b"c__builtin__\neval\n(S'1'\ntR.",
}
UNSAFE = {"py2-builtin-eval"}


def _zip(members: dict[str, bytes], compress=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compress) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


_BOMB: list[bytes] = []


def _zip_bomb() -> bytes:
    """A 400 kB zip whose deflated member inflates to 400 MiB (built once)."""
    if not _BOMB:
        _BOMB.append(
            _zip({"archive/data.pkl": b"\x80\x02N.", "archive/data/0": b"\0" * (400 * MIB)}, zipfile.ZIP_DEFLATED)
        )
    return _BOMB[0]


HOSTILE_ZIP = {
    "empty-zip": lambda: _zip({}),
    "zip-bomb": _zip_bomb,
    "zip-no-data-pkl": lambda: _zip({"archive/version": b"3\n"}),
}


def _write(tmp_path, name: str, data: bytes):
    p = tmp_path / f"FM_steering_vecs_OT_speed-{name}.pt"
    p.write_bytes(data)
    return p


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_pickles_fail_cleanly(tmp_path, name):
    p = _write(tmp_path, name, HOSTILE[name])
    t0 = time.monotonic()
    with pytest.raises(ExportError) as ei:
        convert_legacy(p, "decrease", **KW)
    assert time.monotonic() - t0 < 10, name
    want = "unsafe_pickle" if name in UNSAFE else "legacy_format"
    assert ei.value.code == want, (name, ei.value.code, ei.value.message)
    assert len(ei.value.message) < 1000


def test_python2_globals_are_reported_in_python3_spelling(tmp_path):
    with pytest.raises(ExportError) as ei:
        convert_legacy(_write(tmp_path, "py2", HOSTILE["py2-builtin-eval"]), "decrease", **KW)
    assert "builtins.eval" in ei.value.message and "__builtin__" not in ei.value.message


@pytest.mark.parametrize("name", sorted(HOSTILE_ZIP))
def test_hostile_zips_fail_cleanly(tmp_path, name):
    pytest.importorskip("torch")
    p = _write(tmp_path, name, HOSTILE_ZIP[name]())
    with pytest.raises(ExportError) as ei:
        convert_legacy(p, "decrease", **KW)
    assert ei.value.code == "legacy_format", (name, ei.value.message)


def test_torch_unsafe_message_gives_no_weights_only_false_advice(tmp_path):
    torch = pytest.importorskip("torch")
    p = tmp_path / "evil.pt"
    torch.save({"x": subprocess.Popen}, p)
    with pytest.raises(ExportError) as ei:
        load_legacy(p)
    assert ei.value.code == "unsafe_pickle"
    assert "Popen" in ei.value.message
    assert "weights_only" not in ei.value.message and "False" not in ei.value.message


_SMALL: dict = {}


def _small_legacy(torch=None):
    """A tiny valid legacy dict (1 step, d=3) with a real SVC gate (fitted once)."""
    if not _SMALL:
        _SMALL.update(_fit_small())
    obj = dict(_SMALL)
    if torch is not None:
        for k in ("ot_couplings", "ot_Xs", "ot_Xt"):
            obj[k] = [torch.tensor(a) for a in obj[k]]
    return obj


def _fit_small():
    import warnings

    from sklearn.svm import SVC

    rng = np.random.default_rng(0)
    Xs = (rng.normal(size=(12, 3)) + 2).astype(np.float32)
    Xt = (rng.normal(size=(10, 3)) - 2).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clf = SVC(C=0.1, kernel="linear", probability=True).fit(
            np.concatenate([Xt, Xs]), np.r_[np.zeros(10), np.ones(12)]
        )
    C = np.full((12, 10), 1.0 / 10, dtype=np.float32)
    return {
        "mode": "classifier",
        "kernel": "linear",
        "layer_num": 14,
        "low_thresh": 0.1,
        "high_thresh": 0.4,
        "low_quantile": 0.25,
        "high_quantile": 0.75,
        "classifiers": [clf],
        "ot_couplings": [C],
        "ot_Xs": [Xs],
        "ot_Xt": [Xt],
    }


def test_pre_1_6_torch_file_converts(tmp_path):
    torch = pytest.importorskip("torch")
    obj = _small_legacy(torch)
    p = tmp_path / "FM_steering_vecs_OT_speed.pt"
    torch.save(obj, p, _use_new_zipfile_serialization=False)
    assert not zipfile.is_zipfile(p)
    loaded, fmt = load_legacy(p)
    assert fmt == "torch-legacy"
    art = convert_legacy(p, "decrease", policy_id="a", policy_type="smolvla", created_at="2025-01-01T00:00:00Z")
    ref = convert_legacy(
        _small_legacy(),
        "decrease",
        policy_id="a",
        policy_type="smolvla",
        feature="speed",
        feature_definition="sqrt(dx^2+dy^2+dz^2)",
        created_at="2025-01-01T00:00:00Z",
    )
    for k in ref.tensors:
        np.testing.assert_array_equal(np.asarray(art.tensors[k]), np.asarray(ref.tensors[k]))
    assert art.manifest["provenance"]["legacy_source"]["format"] == "torch-legacy"


def test_stride_zero_torch_tensor_is_not_expanded(tmp_path):
    """A zip torch file whose coupling is a 0-stride view (huge shape over one element)."""
    torch = pytest.importorskip("torch")
    obj = _small_legacy(torch)
    obj["ot_couplings"] = [torch.zeros(1).expand(200_000, 200_000)]
    obj["ot_Xs"] = [torch.zeros(1).expand(200_000, 3)]
    p = tmp_path / "FM_steering_vecs_OT_speed.pt"
    torch.save(obj, p)
    with pytest.raises(ExportError) as ei:
        convert_legacy(p, "decrease", **KW)
    assert ei.value.code == "legacy_format"


def test_cli_prints_error_code_not_traceback(tmp_path):
    p = _write(tmp_path, "cli", HOSTILE["memo-index"])
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "steermap_export.cli",
            "convert-legacy",
            str(p),
            "--direction",
            "decrease",
            "--target.policy_id",
            "a",
            "--target.policy_type",
            "smolvla",
            "--output",
            str(tmp_path / "o.steer.safetensors"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1, r.stderr
    assert "error[legacy_format]" in r.stderr and "Traceback" not in r.stderr


_CHILD = textwrap.dedent(
    """
    import json, sys, time
    from steermap_export.errors import ExportError
    from steermap_export.fit.legacy import convert_legacy
    if sys.argv[2] == "1":  # what the case reaches, imported before the peak mark is reset
        import sklearn.svm  # noqa: F401
    def status(key):
        with open("/proc/self/status") as fh:
            return next(int(x.split()[1]) * 1024 for x in fh if x.startswith(key + ":"))
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        base = status("VmRSS")
    except OSError:
        base = status("VmHWM")
    t0 = time.monotonic()
    out = {}
    try:
        convert_legacy(sys.argv[1], "decrease", policy_id="a", policy_type="smolvla", feature="speed")
        out["ok"] = True
    except ExportError as e:
        out["code"] = e.code
    except BaseException as e:
        out["raw"] = type(e).__name__
    out["seconds"] = time.monotonic() - t0
    out["peak_growth"] = status("VmHWM") - base
    print(json.dumps(out))
    """
)


def _child(path, sklearn: bool = False) -> dict:
    if not os.path.exists("/proc/self/status"):
        pytest.skip("needs /proc/self/status (Linux)")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), "1" if sklearn else "0"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


WORST = ["memo-index", "shared-rows-coupling", "laughs-in-kernel", "laughs-in-layer", "codec-chain", "reconstruct-1tib"]


@pytest.mark.parametrize("name", WORST + ["zip-bomb", "valid-shared-rows-coupling", "valid-laughs-in-kernel"])
def test_worst_files_peak_memory(tmp_path, name):
    if name == "zip-bomb":
        pytest.importorskip("torch")
        data = HOSTILE_ZIP[name]()
    elif name in VALID_HOSTILE:
        data = VALID_HOSTILE[name]()
    else:
        data = HOSTILE[name]
    p = _write(tmp_path, name, data)
    out = _child(p, sklearn=name == "shared-rows-coupling" or name in VALID_HOSTILE)
    assert out.get("code") in ("legacy_format", "unsafe_pickle"), out
    assert out["peak_growth"] <= 4 * len(data) + SLACK, (name, len(data), out)
    assert out["seconds"] < 10, out

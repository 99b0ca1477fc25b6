"""The fourth conformance runtime: every vector through the binding."""

from __future__ import annotations

import subprocess
import sys

import pytest
from _vectors import VECTORS


def test_every_vector_passes():
    pytest.importorskip("msgpack")
    from steermap.conformance import run_vectors

    results = run_vectors(str(VECTORS))
    failed = [(r.id, r.detail) for r in results if not r.ok]
    assert not failed
    assert len(results) >= 200


def test_runner_command_line():
    pytest.importorskip("msgpack")
    r = subprocess.run([sys.executable, "-m", "steermap.conformance", str(VECTORS)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1].endswith(" passed, 0 failed")

"""Fixtures for the repository-level Python tests (tests/cross, tests/wasmtime, tests/oracle).

The package's own tests have theirs in python-export/tests/conftest.py.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from steermap_export.native import find_cli

REPO_ROOT = Path(__file__).resolve().parents[1]
_PACKAGE_TESTS = str(REPO_ROOT / "python-export" / "tests")
if _PACKAGE_TESTS not in sys.path:  # the skip policy lives with the package's test helpers
    sys.path.insert(0, _PACKAGE_TESTS)

#: under CI a skip fails the run unless declared in python-export/tests/helpers/skip_policy.py
pytest_plugins = ["helpers.skip_policy"]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def steermap_cli() -> Path:
    """The Rust CLI: ``$STEERMAP_CLI``, this checkout's build (release, then debug), then ``PATH``.

    Fails (not skips) when it is missing: the cross-implementation tests are the point of tests/cross."""
    p = find_cli(prefer=[REPO_ROOT / "target" / "release" / "steermap", REPO_ROOT / "target" / "debug" / "steermap"])
    if p is None:
        pytest.fail("the Rust CLI is not built: run `cargo build --release` (scripts/setup.sh does)")
    return p


@pytest.fixture(scope="session")
def synthetic_example(repo_root):
    """The synthetic example's module (examples/synthetic/run.py), imported from its path."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("synthetic_example", repo_root / "examples" / "synthetic" / "run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod

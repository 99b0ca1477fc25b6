"""Fixtures for the package's tests: the checkout, the Rust CLI, tiny offline policies.

``helpers`` (this folder) holds what only tests need; the package ships none of it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from helpers import EXAMPLES, REPO_ROOT, steermap_cli

#: under CI a skip fails the run unless declared in helpers/skip_policy.py (tests/conftest.py loads it too)
pytest_plugins = ["helpers.skip_policy"]

if str(EXAMPLES) not in sys.path:  # the examples (paper_demo) are tested as packages
    sys.path.insert(0, str(EXAMPLES))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def steermap_bin() -> Path:
    """The Rust CLI; fails (not skips) the test when it is not built."""
    p = steermap_cli()
    if p is None:
        pytest.fail("the Rust CLI is not built: scripts/setup.sh or cargo build --release (or set STEERMAP_CLI)")
    return p


@pytest.fixture(scope="module")
def tiny_smolvla(tmp_path_factory):
    """(policy, preprocessor, postprocessor) of a tiny random stock SmolVLA (seed 0)."""
    from steermap_export.lerobot.tiny import build_tiny_smolvla

    return build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)


@pytest.fixture
def tiny_pi05():
    """A factory for tiny pi0.5-shaped policies (``helpers.tiny_pi05``)."""
    from helpers.tiny_pi05 import build_tiny_pi05_policy

    return build_tiny_pi05_policy

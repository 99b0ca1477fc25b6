"""Test-only helpers (not shipped): the checkout's paths and native tools.

* :mod:`.export` - small synthetic inputs and the paper's tails for the exporter tests;
* :mod:`.artifacts` - ``write_always_on_artifact``: a synthetic artifact that fits a policy;
* :mod:`.tiny_pi05` - a tiny pi0.5 action expert assembled from LeRobot's own modules.
"""

from __future__ import annotations

from pathlib import Path

from steermap_export.native import find_cli

#: the git checkout the tests run in
REPO_ROOT = Path(__file__).resolve().parents[3]
VECTORS = REPO_ROOT / "spec" / "vectors"
EXAMPLES = REPO_ROOT / "examples"


def steermap_cli() -> Path | None:
    """The Rust CLI: ``$STEERMAP_CLI``, this checkout's build (release, then debug), then ``PATH``."""
    return find_cli(prefer=[REPO_ROOT / "target" / "release" / "steermap", REPO_ROOT / "target" / "debug" / "steermap"])

"""The native runtime as users install it: the ``steermap`` wheel (abi3, built by maturin through
scripts/build-python-wheel.sh into target/wheels/) installs, not editable, into a fresh virtual
environment, and the binding's own test suite (bindings/python/tests) passes there against the
installed wheel.

Dependencies (numpy, torch, msgpack, pytest) come from the main ``.venv`` through a ``.pth`` line,
as in test_exporter_wheel.py; the fresh environment's own site-packages comes first, so the
``steermap`` it imports is the freshly installed wheel (checked), never the checkout's sources.
"""

from __future__ import annotations

import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
WHEELS = REPO_ROOT / "target" / "wheels"


def _run(cmd: list, cwd: Path, env: dict, timeout: float = 900) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{cmd} failed ({p.returncode}):\n{p.stdout[-4000:]}\n{p.stderr[-3000:]}"
    return p


@pytest.fixture(scope="module")
def wheel() -> Path:
    found = sorted(WHEELS.glob("steermap-*-cp312-abi3-*.whl"), key=lambda p: p.stat().st_mtime)
    if not found:
        pytest.fail("no steermap wheel in target/wheels: run scripts/build-python-wheel.sh (scripts/setup.sh does)")
    return found[-1]


@pytest.fixture(scope="module")
def fresh_env(wheel, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("binding-venv")
    env_dir = root / "env"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    _run([sys.executable, "-m", "venv", env_dir], cwd=root, env=env)
    py = env_dir / "bin" / "python"
    purelib = Path(
        _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=root, env=env).stdout.strip()
    )
    # Install first, then make the main environment visible: pip would otherwise see the main
    # environment's steermap as "already satisfied" and install nothing.
    _run([py, "-m", "pip", "install", "--no-index", "--no-deps", "--quiet", wheel], cwd=root, env=env)
    (purelib / "_steermap_test_deps.pth").write_text("".join(f"{p}\n" for p in site.getsitepackages()))
    return {"python": py, "env": env, "cwd": root, "purelib": purelib}


def test_wheel_installs_as_a_regular_package(fresh_env):
    code = (
        "import importlib.metadata as md, steermap;"
        "print(steermap.__file__); print(md.version('steermap'));"
        "print(md.distribution('steermap').read_text('direct_url.json') or '')"
    )
    out = _run([fresh_env["python"], "-c", code], cwd=fresh_env["cwd"], env=fresh_env["env"]).stdout.splitlines()
    path = Path(out[0]).resolve()
    assert path.is_relative_to(fresh_env["purelib"].resolve()), f"steermap imported from {path}"
    assert not path.is_relative_to(REPO_ROOT), f"imported from the checkout: {path}"
    assert '"editable": true' not in "".join(out[2:])
    files = _run(
        [fresh_env["python"], "-c", "import importlib.metadata as md; print(*md.files('steermap'), sep='\\n')"],
        cwd=fresh_env["cwd"],
        env=fresh_env["env"],
    ).stdout.split()
    assert any(f.endswith("py.typed") for f in files) and any(f.endswith(".pyi") for f in files), files


def test_binding_test_suite_passes_against_the_installed_wheel(fresh_env):
    """bindings/python/tests, run by the fresh environment's interpreter (with the tests' folder as
    working directory, so nothing from the checkout's package sources is importable)."""
    tests = REPO_ROOT / "bindings" / "python" / "tests"
    out = _run(
        [fresh_env["python"], "-m", "pytest", "-q", "-p", "no:cacheprovider", tests],
        cwd=fresh_env["cwd"],
        env=fresh_env["env"],
    ).stdout
    assert " passed" in out and " failed" not in out, out[-2000:]

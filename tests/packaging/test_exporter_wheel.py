"""The exporter as users install it: ``python -m build`` makes an sdist and a wheel from it, the
wheel installs (not editable) into a fresh virtual environment, and the installed package and its
``steermap-export`` command work there without the git checkout.

How the fresh environment gets the dependencies, fast and offline: the wheel is installed with
``pip install --no-index --no-deps``, and a ``.pth`` file appends this interpreter's site-packages
(the main ``.venv``, where scripts/setup.sh installed numpy, scipy, POT, ...) to the fresh
environment's ``sys.path``. A ``.pth`` line only adds a directory; the ``.pth`` files inside it are
not run, so the main environment's editable install of ``steermap_export`` (a ``.pth`` import
hook pointing into the checkout) is not active there; and the fresh environment's own
site-packages comes first. The tests check both: the module is imported from the installed wheel,
and every requirement the wheel declares is met by what it sees. Everything runs with a temporary
directory as working directory and without ``PYTHONPATH``.

Needs the ``build`` package in the main environment (``pip install build``); its absence fails.
"""

from __future__ import annotations

import os
import site
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
PROJECT = REPO_ROOT / "python-export"


def _run(cmd: list, cwd: Path, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{cmd} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def _version() -> str:
    import tomllib

    return tomllib.loads((PROJECT / "pyproject.toml").read_text())["project"]["version"]


@pytest.fixture(scope="module")
def dists(tmp_path_factory) -> dict[str, Path]:
    """The sdist and the wheel (built from the sdist, as ``python -m build`` does by default).

    ``--no-isolation``: the build backend (setuptools, as pinned by the build-system table) comes
    from this environment instead of a download, so the build works offline."""
    try:
        import build  # noqa: F401
    except ImportError:
        pytest.fail("the `build` package is missing: `.venv/bin/pip install build` (scripts/setup.sh)")
    out = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "build", "--no-isolation", "--outdir", out, PROJECT], cwd=out)
    wheels, sdists = list(out.glob("*.whl")), list(out.glob("*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, list(out.iterdir())
    return {"wheel": wheels[0], "sdist": sdists[0]}


@pytest.fixture(scope="module")
def venv(dists, tmp_path_factory) -> dict:
    """A fresh virtual environment with the wheel installed (``pip install --no-index --no-deps``)."""
    root = tmp_path_factory.mktemp("venv")
    env_dir = root / "env"
    _run([sys.executable, "-m", "venv", env_dir], cwd=root)
    py = env_dir / "bin" / "python"
    purelib = Path(
        _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=root).stdout.strip()
    )
    (purelib / "_steermap_test_deps.pth").write_text("".join(f"{p}\n" for p in site.getsitepackages()))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    _run([py, "-m", "pip", "install", "--no-index", "--no-deps", "--quiet", dists["wheel"]], cwd=root, env=env)
    work = root / "work"
    work.mkdir()
    return {"python": py, "bin": env_dir / "bin", "env": env, "cwd": work, "purelib": purelib}


def test_sdist_and_wheel_hold_the_package(dists):
    version = _version()
    assert dists["wheel"].name == f"steermap_export-{version}-py3-none-any.whl"
    assert dists["sdist"].name == f"steermap_export-{version}.tar.gz"
    with zipfile.ZipFile(dists["wheel"]) as z:
        names = z.namelist()
        entry_points = z.read(f"steermap_export-{version}.dist-info/entry_points.txt").decode()
    assert "steermap_export/__init__.py" in names
    assert "steermap_export/cli.py" in names
    assert "steermap_export/reference/__init__.py" in names
    assert not [n for n in names if n.startswith(("tests/", "examples/"))], "tests or examples in the wheel"
    assert "steermap-export = steermap_export.cli:main" in entry_points
    with tarfile.open(dists["sdist"]) as t:
        members = {m.name.split("/", 1)[1] for m in t.getmembers() if "/" in m.name}
    assert {"pyproject.toml", "README.md", "steermap_export/__init__.py"} <= members


def test_installed_package_is_the_wheel_not_the_checkout(venv):
    code = (
        "import importlib.metadata as md, steermap_export, steermap_export.reference as r;"
        "print(steermap_export.__file__); print(md.version('steermap-export'));"
        "print(md.distribution('steermap-export').read_text('direct_url.json') or '')"
    )
    out = _run([venv["python"], "-c", code], cwd=venv["cwd"], env=venv["env"]).stdout.splitlines()
    path = Path(out[0]).resolve()
    assert path.is_relative_to(venv["purelib"].resolve()), f"imported from {path}"
    assert not path.is_relative_to(REPO_ROOT), f"imported from the checkout: {path}"
    assert out[1] == _version()
    assert '"editable": true' not in "".join(out[2:])


def test_declared_requirements_are_met(venv):
    """Every unconditional ``Requires-Dist`` of the installed wheel is installed at a matching version."""
    code = """
import importlib.metadata as md
from packaging.requirements import Requirement
bad = []
for line in md.requires('steermap-export') or []:
    req = Requirement(line)
    if req.marker is not None and not req.marker.evaluate({'extra': ''}):
        continue
    try:
        have = md.version(req.name)
    except md.PackageNotFoundError:
        bad.append(f'{req}: not installed')
        continue
    if not req.specifier.contains(have, prereleases=True):
        bad.append(f'{req}: {have} installed')
print('\\n'.join(bad))
"""
    out = _run([venv["python"], "-c", code], cwd=venv["cwd"], env=venv["env"]).stdout.strip()
    assert out == "", f"unmet requirements:\n{out}"


def test_installed_cli_synth_fit_and_validate(venv, steermap_cli):
    """``steermap-export`` from the wheel: --help, synth, a DiMaS fit with a stored plan (deep-validated
    by the exporter), and the Rust CLI accepts the result with deep validation."""
    exe = venv["bin"] / "steermap-export"
    assert exe.is_file(), "the wheel installed no steermap-export script"
    cwd, env = venv["cwd"], venv["env"]
    helped = _run([exe, "--help"], cwd=cwd, env=env).stdout
    assert "fit" in helped and "synth" in helped
    # Small on purpose: the fit's cost grows with the rows; the point is the installed command.
    synth = ["synth", "--output", "synth.npz", "--d", "8", "--num-steps", "1", "--suites", "1"]
    synth += ["--tasks-per-suite", "2", "--episodes-per-task", "4", "--frames", "10"]
    _run([exe, *synth], cwd=cwd, env=env)
    fit = ["fit", "--input", "synth.npz", "--output", "speed-down.steer.safetensors", "--feature", "speed"]
    fit += ["--direction", "decrease", "--method", "dimas", "--storage.plan", "--progress", "false"]
    out = _run([exe, *fit], cwd=cwd, env=env).stdout
    assert "wrote speed-down.steer.safetensors" in out
    artifact = cwd / "speed-down.steer.safetensors"
    _run([steermap_cli, "validate", "--deep", artifact], cwd=cwd)

"""The package's dependency rule (README.md "Layout"), checked on the imports of every module.

* the ground floor (``errors``, ``_util``, ``_version``, ``native``) imports nothing else of ours;
* ``reference`` and ``sim`` import nothing else of ours;
* ``data`` imports only ``errors``;
* ``fit`` imports ``reference``, ``data`` and the ground floor;
* ``lerobot`` imports ``reference``, ``data``, ``sim`` and the ground floor;
* ``cli`` (the command line) may import every stage;
* ``examples/`` import only public names of ``steermap_export`` (no ``_private`` module or name);
* nothing in the installed package looks for the git checkout.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from helpers import EXAMPLES, REPO_ROOT

PKG = REPO_ROOT / "python-export" / "steermap_export"
GROUND = {"errors", "_util", "_version"}
ALLOWED = {
    "errors": set(),
    "_util": set(),
    "_version": set(),
    "native": set(),
    "reference": {"reference"},
    "sim": {"sim"},
    "data": {"data", "errors"},
    "fit": {"fit", "reference", "data"} | GROUND,
    "lerobot": {"lerobot", "reference", "data", "sim"} | GROUND,
    "cli": {"fit", "data", "reference", "lerobot"} | GROUND,
    "__init__": {"_version"},  # the public names are imported lazily (by name, not by import)
}


def _stage(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _module_of(path: Path) -> list[str]:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(absolute module, imported names, line) of every import, function-local ones included."""
    tree = ast.parse(path.read_text(), str(path))
    here = _module_of(path) if path.is_relative_to(PKG) else []
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            out.append((mod, names, node.lineno))
    return out


PKG_FILES = sorted(PKG.rglob("*.py"))


@pytest.mark.parametrize("path", PKG_FILES, ids=lambda p: str(p.relative_to(PKG)))
def test_package_dependency_rule(path):
    stage = _stage(path)
    allowed = ALLOWED[stage] | {stage}
    for mod, names, line in imports(path):
        parts = mod.split(".")
        if parts[0] != "steermap_export":
            continue
        targets = [parts[1]] if len(parts) > 1 else names  # `from steermap_export import x` -> x
        for t in targets:
            assert t in allowed, f"{path.relative_to(PKG)}:{line} ({stage}) imports steermap_export.{t}"


EXAMPLE_FILES = sorted(EXAMPLES.rglob("*.py"))


@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=lambda p: str(p.relative_to(EXAMPLES)))
def test_examples_use_only_public_names(path):
    for mod, names, line in imports(path):
        if not mod.startswith("steermap_export"):
            continue
        private = [p for p in [*mod.split("."), *names] if p.startswith("_") and not p.endswith("__")]
        assert not private, f"{path.relative_to(REPO_ROOT)}:{line} imports private {mod} {names}"


def test_examples_exist_and_are_not_in_the_package():
    assert (EXAMPLES / "paper_demo" / "run.py").is_file() and (EXAMPLES / "synthetic" / "run.py").is_file()
    assert (EXAMPLES / "paper_demo" / "checkpoints" / "seed0" / "model.safetensors").is_file()
    assert not (PKG / "paper_demo").exists() and not (PKG / "demo.py").exists()
    pyproject = (REPO_ROOT / "python-export" / "pyproject.toml").read_text()
    assert "package-data" not in pyproject and "checkpoint" not in pyproject


@pytest.mark.parametrize("path", PKG_FILES, ids=lambda p: str(p.relative_to(PKG)))
def test_the_package_never_looks_for_the_checkout(path):
    text = path.read_text()
    # a build folder spelled as a path or as path parts ("release" alone is also a sim phase)
    for needle in ("parents[", "target/release", '/ "release"', '"release" /', "tests/wasm", '"tests"'):
        assert needle not in text, f"{path.relative_to(PKG)} mentions {needle!r}"


def test_no_name_twins():
    """One name, one thing: no module name appears twice in the package. Exempt: ``__init__``,
    ``cli`` (the package's and lerobot's commands) and ``errors`` (spec §8 codes in ``reference``,
    the exporter's own, disjoint codes at the top; see test_error_catalogue.py)."""
    seen: dict[str, Path] = {}
    for p in PKG_FILES:
        if p.stem in ("__init__", "cli", "__main__", "errors"):
            continue
        assert p.stem not in seen, f"{p.relative_to(PKG)} and {seen[p.stem].relative_to(PKG)}"
        seen[p.stem] = p

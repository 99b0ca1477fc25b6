"""The test suite's skip policy (a pytest plugin; both conftest.py files load it).

Under ``CI`` (set and not ``0``/``false``/``no``), a skipped test, or a skipped module at
collection, fails the run, unless its reason starts with one of :data:`ALLOWED_SKIPS`. Outside CI
skips stay skips (``pytest -rs`` prints their reasons). Optional dependencies are imported with
:func:`require`: under CI a missing module is a collection error, never a skip.

The one list of skips CI accepts is :data:`ALLOWED_SKIPS`, each with why; every other test must run
in CI. Add an entry only with a reason that a reviewer accepts.
"""

from __future__ import annotations

import importlib
import os

import pytest

#: the opt-in test of LeRobot's stock PI05Policy (tests/test_lerobot_pi05_stock.py)
STOCK_PI05_REASON = "stock PI05Policy is opt-in (STEERMAP_STOCK_PI05=1)"

#: reason prefix -> why CI may skip it. Keep each entry explained; keep the list short.
ALLOWED_SKIPS: dict[str, str] = {
    STOCK_PI05_REASON: (
        "the smallest pi0.5 LeRobot can run is the real one (PaliGemma gemma_2b + expert gemma_300m, "
        "~4.1 B parameters: ~17 GiB peak RSS, minutes to build on 2 cores); CI's pi0.5 coverage is the "
        "expert stack (test_lerobot_hooks.py test_pi05_expert_stack_*); run it with STEERMAP_STOCK_PI05=1"
    ),
}

#: the declared skip outside CI: ``STEERMAP_NO_LEROBOT=1`` (scripts/setup.sh then installs no
#: LeRobot, torch or MuJoCo), documented in README.md. Under CI it fails like any other skip.
NO_LEROBOT_REASON = "STEERMAP_NO_LEROBOT=1: LeRobot/torch/MuJoCo tests are off"


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require(*modules: str, lerobot_stack: bool = True):
    """Import ``modules`` for a test module (at module level); returns the first one.

    Under CI a missing module fails the collection. Outside CI it skips the module, and so does
    ``STEERMAP_NO_LEROBOT=1`` when ``lerobot_stack`` (the module belongs to the LeRobot extra)."""
    if lerobot_stack and os.environ.get("STEERMAP_NO_LEROBOT") == "1":
        pytest.skip(NO_LEROBOT_REASON, allow_module_level=True)
    got = []
    for name in modules:
        try:
            got.append(importlib.import_module(name))
        except ImportError as e:
            msg = f"optional module {name!r} is not installed ({e}); scripts/setup.sh installs it"
            if in_ci():
                pytest.fail(f"CI=true: {msg}", pytrace=False)
            pytest.skip(msg, allow_module_level=True)
    return got[0] if got else None


def _reason(rep) -> str:
    lr = rep.longrepr
    if isinstance(lr, tuple) and len(lr) == 3:
        return str(lr[2]).removeprefix("Skipped: ")
    return str(lr)


def allowed(reason: str) -> bool:
    return any(reason.startswith(prefix) for prefix in ALLOWED_SKIPS)


def _enforce(rep) -> None:
    if not in_ci() or not rep.skipped or hasattr(rep, "wasxfail"):
        return
    reason = _reason(rep)
    if allowed(reason):
        return
    rep.outcome = "failed"
    rep.longrepr = f"skipped under CI, which runs every test (not in helpers/skip_policy.py ALLOWED_SKIPS): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _enforce(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _enforce(outcome.get_result())


def pytest_report_header(config):
    return f"steermap skip policy: CI={'on: skips fail' if in_ci() else 'off: skips allowed'}"

"""LeRobot integration: record action-expert activations, steer rollouts, evaluate.

Supported LeRobot versions: ``>=0.6,<0.7`` (checked at import; set
``STEERMAP_LEROBOT_SKIP_VERSION_CHECK=1`` to try another version at your own risk).
No LeRobot file is modified: capture and steering use forward hooks and wrap
two instance attributes of the policy's flow-matching model (``sample_actions``,
``denoise_step``); see :mod:`.hooks` and ``docs/lerobot.md``.

Modules:

* :mod:`.adapters` - policy-type registry: where layer ``l``'s residual stream is,
  how the flow-matching step is observed, which token produced which executed action.
* :mod:`.hooks` - :class:`ExpertHooks`, capture and steering inside the policy's forward.
* :mod:`.steering` - artifact loading and the pluggable apply function.
* :mod:`.rollout` - running a policy in a gymnasium / LeRobot env.
* :mod:`.record` - rollouts into a LeRobotDataset (v3) with activations.
* :mod:`.dataset_io` - a recorded dataset -> the fitting input (:class:`steermap_export.data.StepData`).
* :mod:`.evaluate` - baseline vs steered / prompt-steered runs, stats and box plot.
* :mod:`.cli` - ``steermap-export record`` and ``steermap-export eval``.
* :mod:`.vlm` - :class:`~.vlm.VLMHooks`, the VLM's per-layer prefix residual (SmolVLA): the
  token mean captured and the paper's VLM baselines applied at every layer, once per chunk.
* :mod:`.tiny` - a tiny offline SmolVLA (``--policy.path=tiny:smolvla``, smoke tests, the paper demo's training).
"""

from __future__ import annotations

import importlib.metadata
import os
import re

SUPPORTED_LEROBOT = (">=0.6", "<0.7")
_MIN, _MAX = (0, 6), (0, 7)


class UnsupportedLeRobotVersion(ImportError):
    pass


def _parse(v: str) -> tuple[int, ...]:
    m = re.match(r"^(\d+)\.(\d+)", v)
    if not m:
        raise UnsupportedLeRobotVersion(f"cannot parse the LeRobot version {v!r}")
    return int(m.group(1)), int(m.group(2))


def check_lerobot_version(version: str | None = None) -> str:
    """Return the installed LeRobot version, or raise a clear error if it is unsupported."""
    if version is None:
        try:
            version = importlib.metadata.version("lerobot")
        except importlib.metadata.PackageNotFoundError:
            raise UnsupportedLeRobotVersion(
                "steermap_export.lerobot needs LeRobot (supported: lerobot>=0.6,<0.7); "
                "install it with: pip install 'steermap-export[lerobot]'"
            ) from None
    if os.environ.get("STEERMAP_LEROBOT_SKIP_VERSION_CHECK") == "1":
        return version
    if not (_MIN <= _parse(version) < _MAX):
        raise UnsupportedLeRobotVersion(
            f"steermap_export.lerobot supports LeRobot >=0.6,<0.7, found lerobot {version}. "
            "Its hook points (SmolVLA's lm_expert layers and denoise_step, pi0.5's gemma_expert layers) "
            "are checked against that range only. Install a supported version "
            "(pip install 'lerobot>=0.6,<0.7') or set STEERMAP_LEROBOT_SKIP_VERSION_CHECK=1 to try anyway."
        )
    return version


LEROBOT_VERSION = check_lerobot_version()

from .adapters import (  # noqa: E402
    ADAPTERS,
    HookPointError,
    PolicyAdapter,
    UnknownPolicyError,
    get_adapter,
    register_adapter,
)
from .hooks import ExpertHooks  # noqa: E402

__all__ = [
    "ADAPTERS",
    "ExpertHooks",
    "HookPointError",
    "LEROBOT_VERSION",
    "PolicyAdapter",
    "SUPPORTED_LEROBOT",
    "UnknownPolicyError",
    "UnsupportedLeRobotVersion",
    "check_lerobot_version",
    "get_adapter",
    "register_adapter",
]

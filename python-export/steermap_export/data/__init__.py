"""Fitting inputs: what was recorded, and what is measured on it.

* :mod:`.dataset` - :class:`StepData` (hidden states per flow-matching step + per-row labels)
  and its readers/writers (``.npz``, a directory of ``.npy``, ``.safetensors``);
* :mod:`.features` - behavioural features of actions: per row (``speed``, ``z_displacement``,
  used to cut the tails) and per episode (``episode_speed``, ``episode_z_displacement``, used
  to evaluate rollouts);
* :mod:`.synthetic` - :func:`make_synthetic`, inputs with known structure.

Imports nothing of ours but :mod:`steermap_export.errors`.
"""

from .dataset import StepData, load_input, save_input
from .features import (
    EPISODE_FEATURES,
    FEATURES,
    Feature,
    episode_speed,
    episode_z_displacement,
    register_feature,
    resolve_feature,
)
from .synthetic import make_synthetic

__all__ = [
    "EPISODE_FEATURES",
    "FEATURES",
    "Feature",
    "StepData",
    "episode_speed",
    "episode_z_displacement",
    "load_input",
    "make_synthetic",
    "register_feature",
    "resolve_feature",
    "save_input",
]

"""Fitting: from recorded activations to a steering artifact.

The stages, one module each:

* :mod:`.config` - :class:`FitConfig` and its sections (target binding, storage, tails, gate,
  solver, ridge, split): every option, checked before the data is touched;
* :mod:`.splits` - which rows train and which are held out (the paper's settings 1-4);
* :mod:`.tails` - the feature's low and high tails (thresholds from the training rows);
* :mod:`.gate` - the per-step linear gate, SVC + Platt calibration (``fit_gate``);
* :mod:`.transport` - optimal transport between the tails (POT low-rank, exact EMD, Sinkhorn);
* :mod:`.baselines` - the paper's mean-difference and ridge-regression baselines;
* :mod:`.methods` - one step fitter per method (``STEP_FITTERS``);
* :mod:`.step_tensors` - a fitted step as spec §4.1 tensors;
* :mod:`.fitter` - the driver, :func:`fit_artifact`;
* :mod:`.provenance`, :mod:`.finalize` - the manifest's provenance; the checked artifact and
  :func:`write_artifact`;
* :mod:`.legacy` - :func:`convert_legacy`, the authors' ``FM_steering_vecs_OT_*.pt`` files.

Imports :mod:`steermap_export.reference` and :mod:`steermap_export.data` (and the ground floor).
"""

from .config import (
    DEFAULT_ALPHA,
    DIRECTIONS,
    METHODS,
    FitConfig,
    GateConfig,
    RidgeConfig,
    SolverConfig,
    SplitConfig,
    StorageConfig,
    TailConfig,
    TargetBinding,
)
from .finalize import write_artifact
from .fitter import fit_artifact, parse_steps
from .legacy import convert_legacy
from .step_tensors import dimas_step_tensors, plan_tensors

__all__ = [
    "DEFAULT_ALPHA",
    "DIRECTIONS",
    "METHODS",
    "FitConfig",
    "GateConfig",
    "RidgeConfig",
    "SolverConfig",
    "SplitConfig",
    "StorageConfig",
    "TailConfig",
    "TargetBinding",
    "convert_legacy",
    "dimas_step_tensors",
    "fit_artifact",
    "parse_steps",
    "plan_tensors",
    "write_artifact",
]

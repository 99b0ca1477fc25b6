"""``provenance`` of a fitted artifact: what was fitted, on which rows, with which solver and gate."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._version import __version__
from .config import FitConfig
from .methods import STEP_FITTERS

if TYPE_CHECKING:
    from .fitter import Prepared, StepsResult

__all__ = ["EXPORTER", "fit_provenance"]

EXPORTER = "steermap-export"


def _gate_accuracy_kind(cfg: FitConfig, has_test: bool) -> str | None:
    if has_test:
        return "held-out split rows"
    return f"out-of-fold ({cfg.gate.cv}-fold CV of the training tails)" if cfg.gate.oof_accuracy else None


def fit_provenance(cfg: FitConfig, prep: Prepared, res: StepsResult) -> dict:
    tails, sp, g = prep.tails, prep.split, cfg.gate
    samples = {
        "source": res.n_source,
        "target": res.n_target,
        "train_rows": int(len(prep.train_rows)),
        "train_tail_low": int(len(tails.low)),
        "train_tail_high": int(len(tails.high)),
        "held_out_source": int(len(prep.test_src)),
        "held_out_target": int(len(prep.test_tgt)),
    }
    calibration = (
        f"CalibratedClassifierCV(method='sigmoid', ensemble=False, "
        f"cv=StratifiedKFold({g.cv}, shuffle=True, random_state={cfg.seed}))"
    )
    description = cfg.data_description if cfg.data_description is not None else prep.data.meta.get("description")
    prov = {
        "exporter": EXPORTER,
        "exporter_version": __version__,
        "solver": STEP_FITTERS[cfg.method].provenance(cfg, res.per_step),
        "samples": samples,
        "gate_accuracy": [x.accuracy for x in res.gates],
        "gate_accuracy_kind": _gate_accuracy_kind(cfg, sp.has_test),
        "gate_train_accuracy": [x.train_accuracy for x in res.gates],
        "gate": {
            "model": f"SVC(kernel='linear', C={g.C})",
            "calibration": calibration,
            "labels": "1 = source tail",
            "backend": g.backend,
            "iterations": [x.iterations for x in res.gates],
            "converged": all(x.converged is not False for x in res.gates),
        },
        "tails": {
            "rule": ("phi <= q_low" if cfg.tails.low_rule == "le" else "phi < q_low") + " | phi > q_high",
            "quantiles": "numpy.quantile (linear) on the training rows",
        },
        "data": {"split": sp.info, "description": description, "num_rows": prep.data.num_rows},
        "fitted_steps": prep.steps,
        "disabled_steps": res.disabled,
        "seed": cfg.seed,
    }
    if cfg.tails.max_samples is not None:
        samples["max_tail_samples"] = int(cfg.tails.max_samples)
    return prov

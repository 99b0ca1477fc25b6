"""Type stubs of the compiled module ``steermap._native`` (re-exported by ``steermap``)."""

import os
from collections.abc import Buffer
from typing import Any, final

import numpy as np
import numpy.typing as npt

__version__: str

#: A block: a C-contiguous, writeable numpy array or torch CPU tensor of float32 (float16 and
#: bfloat16 are converted), steered in place.
Block = npt.NDArray[np.float32] | npt.NDArray[np.float16] | Any

def load(data: Buffer) -> Artifact:
    """Reads and fully validates an artifact from bytes (spec §2–§4.3, limits §7)."""

def read_file(path: str | os.PathLike[str]) -> Artifact:
    """Reads and fully validates an artifact file; an unreadable file is code ``io``."""

def error_codes() -> list[str]:
    """The spec §8 error codes, in the spec's order."""

@final
class Artifact:
    """A fully validated steering artifact."""

    @property
    def manifest(self) -> dict[str, Any]:
        """The manifest (spec §3) as a dict (a fresh copy on each access)."""
    @property
    def hidden_size(self) -> int: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def tokens(self) -> list[int]: ...
    @property
    def method(self) -> str: ...
    @property
    def default_alpha(self) -> float: ...
    def manifest_json(self) -> str:
        """The canonical manifest JSON (§9)."""
    def validate(self, deep: bool = False) -> None:
        """``deep=True`` runs §4.4 (``image_mismatch``); loading already checked the rest."""
    def to_bytes(self) -> bytes:
        """The artifact written deterministically (§9)."""
    def prepare(self) -> Steerer:
        """The prepared runtime."""

@final
class Steerer:
    """The prepared runtime of one artifact; safe to share between threads."""

    def __init__(self, artifact: Artifact) -> None: ...
    @property
    def hidden_size(self) -> int: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def tokens(self) -> list[int]: ...
    @property
    def default_alpha(self) -> float: ...
    @property
    def artifact(self) -> Artifact: ...
    @property
    def manifest(self) -> dict[str, Any]: ...
    def apply(self, step: int, hidden: Block, n_tokens: int, alpha: float | None = None) -> list[int] | list[list[int]]:
        """Steers ``hidden`` ((n_tokens, d), (batch, n_tokens, d) or flat) in place; returns the
        steered token positions (one list per batch element for a 3-D block)."""
    def apply_tokens(
        self, step: int, rows: Block, n_tokens: int, alpha: float | None = None
    ) -> list[int] | list[list[int]]:
        """``apply`` on the selected rows only ((len(T), d) or (batch, len(T), d)), in place."""

# Exact median (steermap_ot::stats); public API: steermap.ot.median.
def ot_median(values: npt.NDArray[np.float64], threads: int) -> float:
    """``numpy.median`` of a 1-D C-contiguous float64 array, by a parallel selection."""

# Low-rank Sinkhorn (steermap_ot::lowrank); public API: steermap.ot.lowrank_sinkhorn.
def ot_lowrank_sinkhorn(
    x_s: npt.NDArray[np.float64],
    x_t: npt.NDArray[np.float64],
    a: npt.NDArray[np.float64] | None = None,
    b: npt.NDArray[np.float64] | None = None,
    *,
    reg: float,
    rank: int | None = None,
    alpha: float = 1e-10,
    rescale_cost: bool = True,
    init: str = "random",
    seed: int = 49,
    q0: npt.NDArray[np.float64] | None = None,
    r0: npt.NDArray[np.float64] | None = None,
    g0: npt.NDArray[np.float64] | None = None,
    gamma_init: str = "rescale",
    num_iter_max: int = 2000,
    stop_thr: float = 1e-7,
    threads: int = 0,
    products: str = "float64",
) -> dict[str, Any]:
    """POT's low-rank Sinkhorn natively; ``init`` "random" (native SplitMix64 generator),
    "deterministic" or "given" (``q0``, ``r0``, ``g0``). Returns ``Q``, ``R``, ``g``, ``rank``,
    ``inner_iterations``, ``converged``, ``dykstra_error``, ``marginal_error``, ``value``,
    ``value_linear``."""

def ot_lowrank_barycentric(
    q: npt.NDArray[np.float64],
    r: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64],
    x_t: npt.NDArray[np.float64],
    *,
    threads: int = 0,
) -> npt.NDArray[np.float64]:
    """Barycentric images under ``Q diag(1/g) R^T`` without forming the plan."""

# Linear-SVM gate (steermap_ot::gate); public API: steermap.ot.fit_linear_svm_gate.
def ot_fit_linear_svm_gate(
    x: npt.NDArray[np.float64],
    labels: npt.NDArray[np.bool_],
    folds: npt.NDArray[np.int64],
    c: float,
    eps: float,
    shrinking: bool,
    max_iter: int,
    require_convergence: bool,
    threads: int,
) -> dict[str, Any]:
    """The gate (SVM per fold and on all rows, Platt on the out-of-fold values). Returns
    ``weight``, ``bias``, ``A``, ``B``, ``train_decision``, ``oof_decision``, ``converged``,
    ``platt_iterations``, ``platt_gradient`` and ``fits`` (per fit: ``rows``, ``dual_coef``,
    ``intercept``, ``iterations``, ``gap``, ``objective``, ``n_support``, ``converged``)."""

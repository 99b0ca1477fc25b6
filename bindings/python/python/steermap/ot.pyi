from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "EmdResult",
    "LinearSvmGate",
    "SinkhornResult",
    "barycentric_images",
    "emd",
    "emd_with_cost",
    "fit_linear_svm_gate",
    "median",
    "sinkhorn",
    "sinkhorn_with_cost",
    "sqeuclidean_cost",
]

class EmdResult(NamedTuple):
    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray
    shape: tuple[int, int]
    cost: float
    info: dict[str, Any]

class SinkhornResult(NamedTuple):
    plan: np.ndarray
    info: dict[str, Any]

def sqeuclidean_cost(xs: ArrayLike, xt: ArrayLike, *, threads: int = 0) -> np.ndarray: ...
def median(x: ArrayLike, *, threads: int = 0) -> float: ...
def emd_with_cost(
    M: ArrayLike,
    a: ArrayLike | None = None,
    b: ArrayLike | None = None,
    *,
    algorithm: str = "auto",
    max_iter: int = 100_000_000,
) -> EmdResult: ...
def emd(
    xs: ArrayLike,
    xt: ArrayLike,
    a: ArrayLike | None = None,
    b: ArrayLike | None = None,
    *,
    algorithm: str = "auto",
    max_iter: int = 100_000_000,
    threads: int = 0,
) -> EmdResult: ...
def sinkhorn_with_cost(
    M: ArrayLike,
    reg: float,
    a: ArrayLike | None = None,
    b: ArrayLike | None = None,
    *,
    stop_thr: float = 1e-9,
    max_iter: int = 10_000,
    eps_scaling: int = 0,
    eps_scaling_factor: float = 4.0,
    threads: int = 0,
) -> SinkhornResult: ...
def sinkhorn(
    xs: ArrayLike,
    xt: ArrayLike,
    reg: float,
    a: ArrayLike | None = None,
    b: ArrayLike | None = None,
    *,
    stop_thr: float = 1e-9,
    max_iter: int = 10_000,
    eps_scaling: int = 0,
    eps_scaling_factor: float = 4.0,
    threads: int = 0,
) -> SinkhornResult: ...
def barycentric_images(
    plan: EmdResult | SinkhornResult | ArrayLike, targets: ArrayLike, *, threads: int = 0
) -> np.ndarray: ...

class LinearSvmGate(NamedTuple):
    weight: np.ndarray
    bias: float
    A: float
    B: float
    train_decision: np.ndarray
    oof_decision: np.ndarray
    converged: bool
    fits: list[dict[str, Any]]
    platt_iterations: int
    @property
    def iterations(self) -> list[int]: ...
    def decision_function(self, X: ArrayLike) -> np.ndarray: ...
    def predict_proba(self, X: ArrayLike) -> np.ndarray: ...

def fit_linear_svm_gate(
    X: ArrayLike,
    y: ArrayLike,
    folds: Any,
    *,
    C: float = 0.1,
    tol: float = 1e-3,
    shrinking: bool = True,
    max_iter: int = 100_000_000,
    require_convergence: bool = True,
    threads: int = 0,
) -> LinearSvmGate: ...

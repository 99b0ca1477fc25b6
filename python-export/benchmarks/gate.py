"""Gate benchmark: the scikit-learn gate (eleven and six SVM fits) and the native gate, same data,
one run, per n:

    nice -n 10 python python-export/benchmarks/gate.py --n 1000 --n 3500 --d 720

Data: two tails of ``n`` rows each in R^d. ``--data overlap`` (default) draws N(0, I) with the
source tail shifted by ``--shift`` along a random unit direction (Bayes accuracy Phi(shift/2), about
0.84 at 2: tails that overlap like real activations, where the SVM keeps many support vectors);
``--data synthetic`` takes the high and low speed tails of ``steermap_export.data.make_synthetic``
(well separated clusters).

Timed per n, in this order (``--skip`` leaves any out): ``sklearn-11`` -- the gate as it was
(CalibratedClassifierCV on the Gram-matrix SVC, then ``cross_val_predict`` again for the
out-of-fold accuracy: 11 SVM fits); ``sklearn-6`` -- ``fit_gate(backend="sklearn")`` (the
calibration's out-of-fold values reused: 6 fits, same numbers); ``native`` --
``fit_gate(backend="native")``. Optional: ``cached`` (libsvm with a 4 GB kernel cache),
``liblinear`` (LinearSVC hinge, a different problem), ``reference`` (``SVC(kernel="linear")``,
the gate before the Gram matrix), and ``--solver NAME`` (``transport.solve`` at the same n, d).
Each row: wall and CPU seconds (CPU of this process, all threads: wall time lies on a loaded
machine), SVM iterations, ``max |p - p_sklearn-11|`` over held-out rows; the load average
(``uptime``) is printed before every row. Ratios against ``sklearn-11`` close each n.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
from sklearn.calibration import CalibratedClassifierCV
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.svm import SVC, LinearSVC

from steermap_export.data import make_synthetic, resolve_feature
from steermap_export.fit import transport
from steermap_export.fit.gate import fit_gate
from steermap_export.fit.tails import compute_tails


def overlap_tails(n: int, d: int, shift: float, seed: int):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=d)
    u /= np.linalg.norm(u)
    src = rng.normal(size=(2 * n, d)) + shift * u
    tgt = rng.normal(size=(2 * n, d))
    return src[:n], tgt[:n], src[n:], tgt[n:]  # train source/target, held-out source/target


def synthetic_tails(n: int, d: int, seed: int):
    frames = 40
    episodes = int(np.ceil(8.8 * n / frames)) + 1
    data = make_synthetic(
        d=d, num_steps=1, n_suites=1, tasks_per_suite=1, episodes_per_task=episodes, frames=frames, seed=seed
    )
    t = compute_tails(resolve_feature("speed")(data.action), 0.25)
    X = np.asarray(data.hidden[0], dtype=np.float64)
    if len(t.high) < 2 * n or len(t.low) < 2 * n:
        raise SystemExit(f"not enough tail rows ({len(t.high)}, {len(t.low)}) for n={n}")
    return X[t.high[:n]], X[t.low[:n]], X[t.high[n : 2 * n]], X[t.low[n : 2 * n]]


def _cv(cv, seed):
    return StratifiedKFold(n_splits=cv, shuffle=True, random_state=seed)


def _calibrated(est, X, y, cv, seed):
    model = CalibratedClassifierCV(est, method="sigmoid", ensemble=False, cv=_cv(cv, seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(X, y)
    return model


def variant_cached(X, y, Xte, C, cv, seed):
    """The gate with libsvm's kernel cache large enough for every row (calibration + OOF)."""
    m = _calibrated(SVC(kernel="linear", C=C, cache_size=4000), X, y, cv, seed)
    cross_val_predict(SVC(kernel="linear", C=C, cache_size=4000), X, y, cv=_cv(cv, seed), method="decision_function")
    return m.predict_proba(Xte)[:, 1]


def linear_kernel_gate(Xs, Xt, C, cv, seed):
    """The gate before the Gram matrix (fit/gate.py up to issue 13): SVC(kernel="linear") in
    CalibratedClassifierCV, and the out-of-fold decision values for the accuracy. Returns
    (w, b, A, B, n_support)."""
    X = np.concatenate([Xs, Xt])
    y = np.r_[np.ones(len(Xs), np.int64), np.zeros(len(Xt), np.int64)]
    m = _calibrated(SVC(kernel="linear", C=C), X, y, cv, seed)
    cross_val_predict(SVC(kernel="linear", C=C), X, y, cv=_cv(cv, seed), method="decision_function")
    cc = m.calibrated_classifiers_[0]
    svc, cal = cc.estimator, cc.calibrators[0]
    return svc.coef_.ravel(), float(svc.intercept_[0]), float(cal.a_), float(cal.b_), int(svc.support_.size)


def variant_liblinear(X, y, Xte, C, cv, seed):
    """liblinear's hinge-loss SVM (its intercept is regularised: not the same problem)."""
    est = LinearSVC(loss="hinge", C=C, dual=True, intercept_scaling=100.0, tol=1e-6, max_iter=200_000)
    m = _calibrated(est, X, y, cv, seed)
    return m.predict_proba(Xte)[:, 1]


def sklearn_eleven_fits(X, y, C, cv, seed):
    """fit_gate before issue 13's six-fit change: CalibratedClassifierCV (6 fits) + cross_val_predict
    (5 more) on the Gram-matrix SVC. Returns (calibrated model, out-of-fold decision values)."""
    from steermap_export.fit.gate import _svc

    m = _calibrated(_svc(C), X, y, cv, seed)
    s_oof = cross_val_predict(_svc(C), X, y, cv=_cv(cv, seed), method="decision_function")
    return m, s_oof


def load() -> str:
    import os

    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


CPU = {}  # what -> CPU seconds of this process (all its threads): wall time lies on a loaded machine


def timed(fn, *a, **kw):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*a, **kw)
    CPU["last"] = time.process_time() - c0
    return time.perf_counter() - t0, out


def run_n(a, n: int) -> list[dict]:
    if a.data == "overlap":
        Xs, Xt, Hs, Ht = overlap_tails(n, a.d, a.shift, a.seed)
    else:
        Xs, Xt, Hs, Ht = synthetic_tails(n, a.d, a.seed)
    X = np.concatenate([Xs, Xt])
    y = np.r_[np.ones(len(Xs), np.int64), np.zeros(len(Xt), np.int64)]
    Xte = np.concatenate([Hs, Ht])
    rows: list[dict] = []
    ref = {}

    def row(key, name, sec, proba=None, iterations=None, extra=""):
        diff = None if proba is None or "p" not in ref else float(np.max(np.abs(proba - ref["p"])))
        cpu = CPU.get("last")
        rows.append(
            {
                "n": n,
                "key": key,
                "what": name,
                "seconds": round(sec, 3),
                "cpu_seconds": None if cpu is None else round(cpu, 3),
                "iterations": iterations,
                "max_abs_dp": diff,
                "note": extra,
                "load": load(),
            }
        )
        d = "" if diff is None else f"  max|dp| = {diff:.2e}"
        print(f"  {name:<52} {sec:9.2f} s wall {cpu:9.2f} s CPU{d}  {extra}", flush=True)

    print(f"n = {n} per tail, d = {a.d}, data = {a.data}, C = {a.C}, cv = {a.cv}", flush=True)
    if "sklearn-11" not in a.skip:
        print(f"  [{load()}]", flush=True)
        sec, (m, s_oof) = timed(sklearn_eleven_fits, X, y, a.C, a.cv, a.seed)
        ref["p"] = m.predict_proba(Xte)[:, 1]
        it = int(m.calibrated_classifiers_[0].estimator.named_steps["svm"].n_iter_[0])
        row("sklearn-11", "sklearn gate, 11 fits (calibration + OOF again)", sec, None, [it], "all-rows fit")
    for key, backend, name in (
        ("sklearn-6", "sklearn", "sklearn gate, 6 fits (fit_gate backend=sklearn)"),
        ("native", "native", "native gate (fit_gate backend=native)"),
    ):
        if key in a.skip:
            continue
        print(f"  [{load()}]", flush=True)
        sec, gate = timed(fit_gate, Xs, Xt, C=a.C, cv=a.cv, seed=a.seed, oof_accuracy=True, backend=backend)
        row(key, name, sec, gate.proba(Xte), gate.iterations, f"oof acc {gate.oof_accuracy:.3f}")
    variants = {
        "cached": ("linear-kernel gate, cache_size=4000 MB (calib. + OOF)", variant_cached),
        "liblinear": ("LinearSVC hinge, liblinear (calibration only)", variant_liblinear),
    }
    for key, (name, fn) in variants.items():
        if key not in a.include:
            continue
        print(f"  [{load()}]", flush=True)
        sec, p = timed(fn, X, y, Xte, a.C, a.cv, a.seed)
        row(key, name, sec, p)
    for name in a.solver or []:
        if name not in transport.SOLVERS:
            print(f"{name}: not a solver here (known: {', '.join(transport.SOLVERS)})")
            continue
        print(f"  [{load()}]", flush=True)
        sec, res = timed(transport.solve, name, Xs, Xt)
        row(f"solve:{name}", f"transport.solve({name!r})", sec, None, None, f"converged={res.info.get('converged')}")
    if "reference" in a.include:
        print(f"  [{load()}]", flush=True)
        sec, (w, b, A, B, n_sv) = timed(linear_kernel_gate, Xs, Xt, a.C, a.cv, a.seed)
        p = 1.0 / (1.0 + np.exp(A * (Xte @ w + b) + B))
        row("reference", "linear-kernel gate (before the Gram matrix)", sec, p, None, f"{n_sv} SVs")
    base = next((r for r in rows if r["key"] == "sklearn-11"), None)
    if base is not None:
        for r in rows:
            if r is not base and r["cpu_seconds"]:
                print(
                    f"  ratio {base['key']} / {r['key']}: wall {base['seconds'] / r['seconds']:.1f}x, "
                    f"CPU {base['cpu_seconds'] / r['cpu_seconds']:.1f}x",
                    flush=True,
                )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, action="append", help="rows per tail (repeatable; default 1000 and 3500)")
    ap.add_argument("--d", type=int, default=720)
    ap.add_argument("--data", choices=("overlap", "synthetic"), default="overlap")
    ap.add_argument("--shift", type=float, default=2.0)
    ap.add_argument("--C", type=float, default=0.1)
    ap.add_argument("--cv", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", action="append", help="transport.solve names to time too (e.g. emd)")
    ap.add_argument("--skip", action="append", default=[], help="leave out: sklearn-11, sklearn-6, native")
    ap.add_argument("--include", action="append", default=[], help="add: cached, liblinear, reference")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    rows = []
    for n in a.n or [1000, 3500]:
        rows += run_n(a, n)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

//! Python functions of the native low-rank Sinkhorn (`steermap_ot::lowrank`):
//! `steermap._native.ot_lowrank_sinkhorn` and `ot_lowrank_barycentric`, wrapped by
//! `steermap.ot.lowrank_sinkhorn` (`python/steermap/_ot_lowrank.py`, POT's argument spelling and
//! POT's numpy-drawn random initialisation).
//!
//! Arrays are float64 (any layout; copied once so that the GIL can be released while solving).
//! Wrong types raise `TypeError`; bad values raise `SteermapError` with the solver's code
//! (`invalid_argument`, `solver_failed`).

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use steermap_ot::OtError;
use steermap_ot::lowrank::{
    GammaInit, Init, LowRankParams, Products, barycentric_images, lowrank_sinkhorn,
};

fn ot_err(py: Python<'_>, e: &OtError) -> PyErr {
    crate::steermap_error(py, e.code(), &e.to_string())
}

/// A 2-D float64 array as (row-major values, rows, cols).
fn matrix(a: &PyReadonlyArray2<'_, f64>) -> (Vec<f64>, usize, usize) {
    let shape = a.shape();
    let values = match a.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => a.as_array().iter().copied().collect(),
    };
    (values, shape[0], shape[1])
}

fn vector(a: &PyReadonlyArray1<'_, f64>) -> Vec<f64> {
    a.as_array().iter().copied().collect()
}

fn to_matrix<'py>(
    py: Python<'py>,
    values: Vec<f64>,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let arr = Array2::from_shape_vec((rows, cols), values)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py).into_any())
}

/// The native low-rank Sinkhorn; see `steermap.ot.lowrank_sinkhorn` for the meaning of the
/// parameters. `init` is "random" (native generator, seeded by `seed`), "deterministic", or
/// "given" with `q0`, `r0`, `g0`; `products` "float64" or "float32" (the factor products).
/// Returns a dict: `Q`, `R`, `g`, `rank`, `inner_iterations`
/// (per outer step), `converged`, `dykstra_error`, `marginal_error`, `value`, `value_linear`.
#[pyfunction]
#[pyo3(signature = (
    x_s, x_t, a=None, b=None, *, reg, rank=None, alpha=1e-10, rescale_cost=true, init="random",
    seed=49, q0=None, r0=None, g0=None, gamma_init="rescale", num_iter_max=2000, stop_thr=1e-7,
    threads=0, products="float64"
))]
#[allow(clippy::too_many_arguments)]
fn ot_lowrank_sinkhorn<'py>(
    py: Python<'py>,
    x_s: PyReadonlyArray2<'py, f64>,
    x_t: PyReadonlyArray2<'py, f64>,
    a: Option<PyReadonlyArray1<'py, f64>>,
    b: Option<PyReadonlyArray1<'py, f64>>,
    reg: f64,
    rank: Option<usize>,
    alpha: f64,
    rescale_cost: bool,
    init: &str,
    seed: u64,
    q0: Option<PyReadonlyArray2<'py, f64>>,
    r0: Option<PyReadonlyArray2<'py, f64>>,
    g0: Option<PyReadonlyArray1<'py, f64>>,
    gamma_init: &str,
    num_iter_max: usize,
    stop_thr: f64,
    threads: usize,
    products: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let (xs, n, d) = matrix(&x_s);
    let (xt, m, dt) = matrix(&x_t);
    if d != dt {
        return Err(crate::steermap_error(
            py,
            "invalid_argument",
            &format!("X_s has {d} columns and X_t {dt}"),
        ));
    }
    let a = a.as_ref().map(vector);
    let b = b.as_ref().map(vector);
    let init = match (init, q0, r0, g0) {
        ("random", None, None, None) => Init::Random { seed },
        ("deterministic", None, None, None) => Init::Deterministic,
        ("given", Some(q), Some(r), Some(g)) => Init::Given {
            q: matrix(&q).0,
            r: matrix(&r).0,
            g: vector(&g),
        },
        ("given", ..) => return Err(PyValueError::new_err("init='given' needs q0, r0 and g0")),
        ("random" | "deterministic", ..) => {
            return Err(PyValueError::new_err(
                "q0, r0, g0 are only used with init='given'",
            ));
        }
        (other, ..) => {
            return Err(PyValueError::new_err(format!(
                "init must be 'random', 'deterministic' or 'given', got {other:?}"
            )));
        }
    };
    let gamma_init = match gamma_init {
        "rescale" => GammaInit::Rescale,
        "theory" => GammaInit::Theory,
        other => {
            return Err(PyValueError::new_err(format!(
                "gamma_init must be 'rescale' or 'theory', got {other:?}"
            )));
        }
    };
    let products = match products {
        "float64" => Products::F64,
        "float32" => Products::F32,
        other => {
            return Err(PyValueError::new_err(format!(
                "products must be 'float64' or 'float32', got {other:?}"
            )));
        }
    };
    let params = LowRankParams {
        reg,
        rank,
        alpha,
        rescale_cost,
        init,
        gamma_init,
        num_iter_max,
        stop_thr,
        threads,
        products,
    };
    let res = py
        .detach(|| lowrank_sinkhorn(&xs, n, &xt, m, d, a.as_deref(), b.as_deref(), &params))
        .map_err(|e| ot_err(py, &e))?;
    let out = PyDict::new(py);
    let r = res.rank;
    out.set_item("Q", to_matrix(py, res.q, res.n, r)?)?;
    out.set_item("R", to_matrix(py, res.r, res.m, r)?)?;
    out.set_item("g", Array1::from(res.g).into_pyarray(py))?;
    out.set_item("rank", r)?;
    let inner: Vec<i64> = res.inner_iterations.iter().map(|&k| k as i64).collect();
    out.set_item("inner_iterations", Array1::from(inner).into_pyarray(py))?;
    out.set_item("converged", res.converged)?;
    out.set_item("dykstra_error", res.dykstra_error)?;
    out.set_item("marginal_error", res.marginal_error)?;
    out.set_item("value", res.value)?;
    out.set_item("value_linear", res.value_linear)?;
    Ok(out)
}

/// Barycentric images `(P X_t) / (P 1)` of the source points under `P = Q diag(1/g) R^T`,
/// without forming P.
#[pyfunction]
#[pyo3(signature = (q, r, g, x_t, *, threads=0))]
fn ot_lowrank_barycentric<'py>(
    py: Python<'py>,
    q: PyReadonlyArray2<'py, f64>,
    r: PyReadonlyArray2<'py, f64>,
    g: PyReadonlyArray1<'py, f64>,
    x_t: PyReadonlyArray2<'py, f64>,
    threads: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let (qv, n, rq) = matrix(&q);
    let (rv, _, rr) = matrix(&r);
    let gv = vector(&g);
    let (tv, _, d) = matrix(&x_t);
    if rq != gv.len() || rr != gv.len() {
        return Err(crate::steermap_error(
            py,
            "invalid_argument",
            &format!("Q has {rq} columns, R {rr} and g {} entries", gv.len()),
        ));
    }
    let y = py
        .detach(|| barycentric_images(&qv, &rv, &gv, &tv, d, threads))
        .map_err(|e| ot_err(py, &e))?;
    to_matrix(py, y, n, d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ot_lowrank_sinkhorn, m)?)?;
    m.add_function(wrap_pyfunction!(ot_lowrank_barycentric, m)?)?;
    Ok(())
}

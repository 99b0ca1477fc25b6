//! Python functions of the native OT solvers (`steermap-ot`): cost, exact OT, Sinkhorn,
//! barycentric images. Registered on `steermap._native` with an `ot_` prefix; `steermap.ot`
//! (python/steermap/ot.py) is the public module, which converts inputs to C-contiguous float64.
//! The GIL is released while a solver runs.

use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use steermap_ot::{
    Algorithm, ExactOptions, Mat, OtError, SinkhornOptions, SparsePlan, barycentric_dense,
    barycentric_sparse, emd, median, sinkhorn, sqeuclidean_cost,
};

use super::steermap_error;

fn ot_err(py: Python<'_>, e: &OtError) -> PyErr {
    steermap_error(py, e.code(), &e.to_string())
}

fn slice2<'a>(name: &str, a: &'a PyReadonlyArray2<'_, f64>) -> PyResult<(&'a [f64], usize, usize)> {
    let shape = a.shape();
    let (r, c) = (shape[0], shape[1]);
    let s = a
        .as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous float64")))?;
    Ok((s, r, c))
}

fn slice1<'a>(name: &str, a: &'a Option<PyReadonlyArray1<'_, f64>>) -> PyResult<Option<&'a [f64]>> {
    match a {
        None => Ok(None),
        Some(a) => a
            .as_slice()
            .map(Some)
            .map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous float64"))),
    }
}

fn to_2d<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    r: usize,
    c: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    PyArray1::from_vec(py, v).reshape([r, c])
}

/// `ot_sqeuclidean_cost(xs, xt, threads)`: the (n, m) squared-Euclidean cost.
#[pyfunction]
fn ot_sqeuclidean_cost<'py>(
    py: Python<'py>,
    xs: PyReadonlyArray2<'py, f64>,
    xt: PyReadonlyArray2<'py, f64>,
    threads: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (s, n, d) = slice2("xs", &xs)?;
    let (t, m, dt) = slice2("xt", &xt)?;
    let cost = py
        .detach(|| sqeuclidean_cost(Mat::new(s, n, d)?, Mat::new(t, m, dt)?, threads))
        .map_err(|e| ot_err(py, &e))?;
    to_2d(py, cost, n, m)
}

/// `ot_median(values, threads)`: `numpy.median` of a 1-D float64 array, by selection.
#[pyfunction]
fn ot_median(py: Python<'_>, values: PyReadonlyArray1<'_, f64>, threads: usize) -> PyResult<f64> {
    let v = values
        .as_slice()
        .map_err(|_| PyValueError::new_err("values must be C-contiguous float64"))?;
    py.detach(|| median(v, threads)).map_err(|e| ot_err(py, &e))
}

/// `ot_emd(cost, a, b, algorithm, max_iter)` -> (rows, cols, values, info).
#[pyfunction]
#[pyo3(signature = (cost, a, b, algorithm, max_iter))]
fn ot_emd<'py>(
    py: Python<'py>,
    cost: PyReadonlyArray2<'py, f64>,
    a: Option<PyReadonlyArray1<'py, f64>>,
    b: Option<PyReadonlyArray1<'py, f64>>,
    algorithm: &str,
    max_iter: u64,
) -> PyResult<Bound<'py, PyAny>> {
    let (c, n, m) = slice2("cost", &cost)?;
    let (a, b) = (slice1("a", &a)?, slice1("b", &b)?);
    let algorithm = match algorithm {
        "auto" => Algorithm::Auto,
        "assignment" => Algorithm::Assignment,
        "network_simplex" => Algorithm::NetworkSimplex,
        other => {
            return Err(PyValueError::new_err(format!(
                "algorithm must be 'auto', 'assignment' or 'network_simplex', got {other:?}"
            )));
        }
    };
    let options = ExactOptions {
        algorithm,
        max_iter,
    };
    let sol = py
        .detach(|| emd(c, n, m, a, b, &options))
        .map_err(|e| ot_err(py, &e))?;
    let idx = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<i64>>();
    let info = PyDict::new(py);
    info.set_item("cost", sol.cost)?;
    info.set_item("dual_value", sol.dual_value)?;
    info.set_item("max_dual_violation", sol.max_dual_violation)?;
    info.set_item("algorithm", sol.algorithm)?;
    info.set_item("iterations", sol.iterations)?;
    info.set_item("converged", sol.converged)?;
    info.set_item("b_rescaled_by", sol.b_rescaled_by)?;
    info.set_item("u", PyArray1::from_vec(py, sol.u))?;
    info.set_item("v", PyArray1::from_vec(py, sol.v))?;
    let out = (
        PyArray1::from_vec(py, idx(&sol.plan.rows)),
        PyArray1::from_vec(py, idx(&sol.plan.cols)),
        PyArray1::from_vec(py, sol.plan.values),
        info,
    );
    out.into_pyobject(py).map(|t| t.into_any())
}

/// `ot_sinkhorn(cost, a, b, reg, stop_thr, max_iter, eps_scaling, eps_scaling_factor, threads)`
/// -> (plan, info).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (cost, a, b, reg, stop_thr, max_iter, eps_scaling, eps_scaling_factor, threads))]
fn ot_sinkhorn<'py>(
    py: Python<'py>,
    cost: PyReadonlyArray2<'py, f64>,
    a: Option<PyReadonlyArray1<'py, f64>>,
    b: Option<PyReadonlyArray1<'py, f64>>,
    reg: f64,
    stop_thr: f64,
    max_iter: usize,
    eps_scaling: usize,
    eps_scaling_factor: f64,
    threads: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let (c, n, m) = slice2("cost", &cost)?;
    let (a, b) = (slice1("a", &a)?, slice1("b", &b)?);
    let options = SinkhornOptions {
        stop_thr,
        max_iter,
        eps_scaling,
        eps_scaling_factor,
        threads,
    };
    let sol = py
        .detach(|| sinkhorn(c, n, m, a, b, reg, &options))
        .map_err(|e| ot_err(py, &e))?;
    let info = PyDict::new(py);
    info.set_item("iterations", sol.iterations)?;
    info.set_item("final_iterations", sol.final_iterations)?;
    info.set_item("converged", sol.converged)?;
    info.set_item("marginal_error", sol.marginal_error)?;
    info.set_item("rescued_passes", sol.rescued_passes)?;
    info.set_item("absorptions", sol.absorptions)?;
    info.set_item("reg", reg)?;
    info.set_item("f", PyArray1::from_vec(py, sol.f))?;
    info.set_item("g", PyArray1::from_vec(py, sol.g))?;
    let plan = to_2d(py, sol.plan, n, m)?;
    (plan, info).into_pyobject(py).map(|t| t.into_any())
}

/// `ot_barycentric_sparse(rows, cols, values, shape, targets)` -> (n, d) images.
#[pyfunction]
fn ot_barycentric_sparse<'py>(
    py: Python<'py>,
    rows: PyReadonlyArray1<'py, i64>,
    cols: PyReadonlyArray1<'py, i64>,
    values: PyReadonlyArray1<'py, f64>,
    shape: (usize, usize),
    targets: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let idx = |name: &str, a: &PyReadonlyArray1<'py, i64>| -> PyResult<Vec<usize>> {
        let s = a
            .as_slice()
            .map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous int64")))?;
        s.iter()
            .map(|&x| {
                usize::try_from(x).map_err(|_| {
                    steermap_error(
                        py,
                        "invalid_argument",
                        &format!("{name} has a negative index {x}"),
                    )
                })
            })
            .collect()
    };
    let plan = SparsePlan {
        n: shape.0,
        m: shape.1,
        rows: idx("rows", &rows)?,
        cols: idx("cols", &cols)?,
        values: values
            .as_slice()
            .map_err(|_| PyValueError::new_err("values must be C-contiguous float64"))?
            .to_vec(),
    };
    let (t, m, d) = slice2("targets", &targets)?;
    let out = py
        .detach(|| barycentric_sparse(&plan, Mat::new(t, m, d)?))
        .map_err(|e| ot_err(py, &e))?;
    to_2d(py, out, shape.0, d)
}

/// `ot_barycentric_dense(plan, targets, threads)` -> (n, d) images.
#[pyfunction]
fn ot_barycentric_dense<'py>(
    py: Python<'py>,
    plan: PyReadonlyArray2<'py, f64>,
    targets: PyReadonlyArray2<'py, f64>,
    threads: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (p, n, m) = slice2("plan", &plan)?;
    let (t, mt, d) = slice2("targets", &targets)?;
    let out = py
        .detach(|| barycentric_dense(Mat::new(p, n, m)?, Mat::new(t, mt, d)?, threads))
        .map_err(|e| ot_err(py, &e))?;
    to_2d(py, out, n, d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ot_sqeuclidean_cost, m)?)?;
    m.add_function(wrap_pyfunction!(ot_median, m)?)?;
    m.add_function(wrap_pyfunction!(ot_emd, m)?)?;
    m.add_function(wrap_pyfunction!(ot_sinkhorn, m)?)?;
    m.add_function(wrap_pyfunction!(ot_barycentric_sparse, m)?)?;
    m.add_function(wrap_pyfunction!(ot_barycentric_dense, m)?)?;
    Ok(())
}

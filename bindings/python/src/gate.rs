//! Python function of the native gate (`steermap_ot::gate`): `ot_fit_linear_svm_gate`,
//! registered on `steermap._native`; `steermap.ot.fit_linear_svm_gate` (python/steermap/
//! _ot_gate.py) is the public wrapper. The GIL is released while the gate is fitted.

use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use steermap_ot::Mat;
use steermap_ot::gate::{GateError, GateOptions, fit_linear_svm_gate};

use super::steermap_error;

fn gate_err(py: Python<'_>, e: &GateError) -> PyErr {
    steermap_error(py, e.code(), &e.to_string())
}

/// `ot_fit_linear_svm_gate(x, labels, folds, c, eps, shrinking, max_iter, require_convergence,
/// threads)` -> dict.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (x, labels, folds, c, eps, shrinking, max_iter, require_convergence, threads))]
fn ot_fit_linear_svm_gate<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    labels: PyReadonlyArray1<'py, bool>,
    folds: PyReadonlyArray1<'py, i64>,
    c: f64,
    eps: f64,
    shrinking: bool,
    max_iter: u64,
    require_convergence: bool,
    threads: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = x.shape();
    let (n, d) = (shape[0], shape[1]);
    let xs = x
        .as_slice()
        .map_err(|_| PyValueError::new_err("x must be C-contiguous float64"))?;
    let labels = labels
        .as_slice()
        .map_err(|_| PyValueError::new_err("labels must be C-contiguous bool"))?;
    let folds: Vec<usize> = folds
        .as_slice()
        .map_err(|_| PyValueError::new_err("folds must be C-contiguous int64"))?
        .iter()
        .map(|&f| {
            usize::try_from(f).map_err(|_| {
                steermap_error(
                    py,
                    "invalid_argument",
                    &format!("fold number {f} is negative"),
                )
            })
        })
        .collect::<PyResult<_>>()?;
    let options = GateOptions {
        c,
        eps,
        shrinking,
        max_iter,
        require_convergence,
        threads,
    };
    let fit = py
        .detach(|| {
            let m = Mat::new(xs, n, d).map_err(|e| GateError::InvalidArgument(e.to_string()))?;
            fit_linear_svm_gate(m, labels, &folds, &options)
        })
        .map_err(|e| gate_err(py, &e))?;
    let out = PyDict::new(py);
    out.set_item("converged", fit.converged())?;
    out.set_item("weight", PyArray1::from_vec(py, fit.weight))?;
    out.set_item("bias", fit.bias)?;
    out.set_item("A", fit.a)?;
    out.set_item("B", fit.b)?;
    out.set_item("train_decision", PyArray1::from_vec(py, fit.train_decision))?;
    out.set_item("oof_decision", PyArray1::from_vec(py, fit.oof_decision))?;
    out.set_item("platt_iterations", fit.platt_iterations)?;
    out.set_item("platt_gradient", fit.platt_gradient)?;
    let fits = PyList::empty(py);
    for f in fit.fits {
        let row = PyDict::new(py);
        let idx: Vec<i64> = f.rows.iter().map(|&r| r as i64).collect();
        row.set_item("rows", PyArray1::from_vec(py, idx))?;
        row.set_item("dual_coef", PyArray1::from_vec(py, f.coef))?;
        row.set_item("intercept", f.bias)?;
        row.set_item("iterations", f.iterations)?;
        row.set_item("gap", f.gap)?;
        row.set_item("objective", f.objective)?;
        row.set_item("n_support", f.n_support)?;
        row.set_item("converged", f.converged)?;
        fits.append(row)?;
    }
    out.set_item("fits", fits)?;
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ot_fit_linear_svm_gate, m)?)?;
    Ok(())
}

//! `steermap._native`: the Python binding of the steermap runtime (PyO3).
//!
//! The public Python API is the `steermap` package (`python/steermap/__init__.py`), which
//! re-exports what is defined here. See `bindings/python/README.md`.
//!
//! * [`PyArtifact`] wraps a validated [`steermap::Artifact`].
//! * [`PySteerer`] shares one immutable [`Prepared`] runtime between every caller; each
//!   concurrent `apply` takes a [`Scratch`] from a small pool (made on first need, reused
//!   afterwards), so one steerer serves any number of threads. The GIL is released while the
//!   core runs.
//! * `apply` steers the caller's buffer in place: float32 directly (no copy); float16 and
//!   bfloat16 are converted to f32, steered, and the steered rows written back.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use half::{bf16, f16};
use numpy::{
    PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods,
    dtype as np_dtype,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyBool, PyBytes, PyInt, PyList};

use steermap::{Artifact, Error, ErrorCode, Prepared, Scratch};

mod gate;
mod ot;
mod ot_lowrank;

// ------------------------------------------------------------------ errors

static ERROR_TYPE: PyOnceLock<Py<PyAny>> = PyOnceLock::new();

/// `steermap.SteermapError(code, message)`, defined in Python (`steermap/_errors.py`).
fn steermap_error(py: Python<'_>, code: &str, message: &str) -> PyErr {
    let made = ERROR_TYPE
        .get_or_try_init(py, || -> PyResult<Py<PyAny>> {
            Ok(py
                .import("steermap._errors")?
                .getattr("SteermapError")?
                .unbind())
        })
        .and_then(|ty| ty.bind(py).call1((code, message)));
    match made {
        Ok(exc) => PyErr::from_value(exc),
        Err(e) => e,
    }
}

fn to_py(py: Python<'_>, e: &Error) -> PyErr {
    steermap_error(py, e.code().as_str(), e.message())
}

trait IntoPy<T> {
    fn py_err(self, py: Python<'_>) -> PyResult<T>;
}

impl<T> IntoPy<T> for Result<T, Error> {
    fn py_err(self, py: Python<'_>) -> PyResult<T> {
        self.map_err(|e| to_py(py, &e))
    }
}

// ---------------------------------------------------------------- artifact

/// A fully validated steering artifact (spec §2–§4.3).
#[pyclass(name = "Artifact", module = "steermap", frozen)]
#[derive(Debug)]
struct PyArtifact {
    inner: Arc<Artifact>,
}

fn json_loads<'py>(py: Python<'py>, s: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (s,))
}

#[pymethods]
impl PyArtifact {
    /// The manifest (spec §3) as a dict (a fresh copy on every access).
    #[getter]
    fn manifest<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_loads(py, &self.inner.manifest_json())
    }

    /// The canonical manifest JSON (§9): compact, sorted keys.
    fn manifest_json(&self) -> String {
        self.inner.manifest_json()
    }

    /// d.
    #[getter]
    fn hidden_size(&self) -> usize {
        self.inner.hidden_size()
    }

    /// M.
    #[getter]
    fn num_steps(&self) -> usize {
        self.inner.num_steps()
    }

    /// The selected tokens T.
    #[getter]
    fn tokens(&self) -> Vec<usize> {
        self.inner.tokens().to_vec()
    }

    /// The manifest's method (`dimas`, `mean-difference`, `regression`).
    #[getter]
    fn method(&self, py: Python<'_>) -> PyResult<String> {
        let m = self.manifest(py)?;
        m.get_item("method")?.extract()
    }

    /// The manifest's default α.
    #[getter]
    fn default_alpha(&self) -> f64 {
        self.inner.manifest().alpha
    }

    /// Validates the artifact. Loading already checked §2–§4.3; ``deep=True`` adds the §4.4
    /// check (images equal the barycentric projection of a stored plan). Raises
    /// ``SteermapError`` (``image_mismatch``).
    #[pyo3(signature = (deep = false))]
    fn validate(&self, py: Python<'_>, deep: bool) -> PyResult<()> {
        if !deep {
            return Ok(());
        }
        let art = Arc::clone(&self.inner);
        py.detach(move || art.validate_deep()).py_err(py)
    }

    /// The artifact written deterministically (§9).
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let art = Arc::clone(&self.inner);
        let bytes = py.detach(move || art.to_bytes()).py_err(py)?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Prepares the runtime (nearest-neighbour indexes, gate constants): a ``Steerer``.
    fn prepare(&self, py: Python<'_>) -> PySteerer {
        PySteerer::from_artifact(py, Arc::clone(&self.inner))
    }

    fn __repr__(&self) -> String {
        format!(
            "steermap.Artifact(method={:?}, d={}, steps={}, tokens={:?})",
            self.inner.manifest().method.as_str(),
            self.inner.hidden_size(),
            self.inner.num_steps(),
            self.inner.tokens()
        )
    }
}

/// Reads and fully validates an artifact from bytes (``bytes``, ``bytearray``, ``memoryview``).
#[pyfunction]
fn load(py: Python<'_>, data: &Bound<'_, PyAny>) -> PyResult<PyArtifact> {
    let parsed = if let Ok(b) = data.cast::<PyBytes>() {
        let slice = b.as_bytes();
        py.detach(|| Artifact::from_bytes(slice))
    } else {
        // Any buffer (bytearray, memoryview, ...): one copy, through memoryview (which, unlike
        // bytes(), refuses an int).
        let view = py.import("builtins")?.getattr("memoryview")?.call1((data,));
        let owned: Vec<u8> = match view.and_then(|v| v.call_method0("tobytes")) {
            Ok(b) => b.cast::<PyBytes>()?.as_bytes().to_vec(),
            Err(_) => {
                return Err(PyTypeError::new_err(format!(
                    "load() expects bytes, bytearray or memoryview, got {}",
                    data.get_type().name()?
                )));
            }
        };
        py.detach(move || Artifact::from_bytes(&owned))
    };
    Ok(PyArtifact {
        inner: Arc::new(parsed.py_err(py)?),
    })
}

/// Reads and fully validates an artifact file (``str`` or ``os.PathLike``). An unreadable file
/// is ``SteermapError`` with code ``io``.
#[pyfunction]
fn read_file(py: Python<'_>, path: PathBuf) -> PyResult<PyArtifact> {
    let parsed = py.detach(|| {
        let bytes = std::fs::read(&path)
            .map_err(|e| Error::io(format!("cannot read {}: {e}", path.display())))?;
        Artifact::from_bytes(&bytes)
    });
    Ok(PyArtifact {
        inner: Arc::new(parsed.py_err(py)?),
    })
}

// ----------------------------------------------------------------- steerer

/// What a call needs besides the prepared runtime: a scratch and, for converted dtypes and
/// token-only blocks, f32 staging buffers.
#[derive(Debug, Default)]
struct Work {
    scratch: Scratch,
    /// The block widened to f32 (float16/bfloat16 input).
    wide: Vec<f32>,
    /// The max(T) + 1 token block of `apply_tokens`.
    span: Vec<f32>,
}

/// The applied runtime for one artifact; safe to share between threads (see the module doc).
#[pyclass(name = "Steerer", module = "steermap", frozen)]
#[derive(Debug)]
struct PySteerer {
    artifact: Arc<Artifact>,
    prepared: Arc<Prepared>,
    pool: Mutex<Vec<Work>>,
}

/// A pooled [`Work`], returned to the pool when dropped.
struct Lease<'a> {
    pool: &'a Mutex<Vec<Work>>,
    work: Work,
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        if let Ok(mut pool) = self.pool.lock() {
            pool.push(std::mem::take(&mut self.work));
        }
    }
}

/// The element types a block may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    F32,
    F16,
    /// bfloat16, as its bits (an int16 view of a torch tensor, or an ml_dtypes array).
    Bf16,
}

/// A caller's block, checked: C-contiguous, aligned, writeable, one of [`Kind`].
struct Block<'py> {
    array: Bound<'py, PyUntypedArray>,
    kind: Kind,
    shape: Vec<usize>,
}

/// An integer argument: it fits `usize`, or it is out of range (negative, huge) and fails the
/// spec check it belongs to.
enum Index {
    Fits(usize),
    OutOfRange(String),
}

fn index_arg(value: &Bound<'_, PyAny>, what: &str) -> PyResult<Index> {
    if value.is_instance_of::<PyBool>() || !value.hasattr("__index__")? {
        return Err(PyTypeError::new_err(format!(
            "{what} must be an int, got {}",
            value.get_type().name()?
        )));
    }
    let int = value.call_method0("__index__")?;
    let int = int.cast::<PyInt>()?;
    Ok(match int.extract::<usize>() {
        Ok(v) => Index::Fits(v),
        Err(_) => Index::OutOfRange(int.str()?.to_string()),
    })
}

/// The result of one call: steered positions per batch element, or the failing element (when
/// batched) and the error.
type BatchResult = Result<(), (Option<usize>, Error)>;

const DTYPES: &str = "float32 (float16 and bfloat16 are converted: steered in f32 and the \
                      steered rows written back)";

fn writeable(array: &Bound<'_, PyUntypedArray>) -> PyResult<bool> {
    array.getattr("flags")?.getattr("writeable")?.extract()
}

fn is_torch_tensor(obj: &Bound<'_, PyAny>) -> PyResult<bool> {
    let module: String = obj
        .get_type()
        .getattr("__module__")?
        .extract()
        .unwrap_or_default();
    Ok(module == "torch" || module.starts_with("torch."))
}

/// The zero-copy numpy view of a torch CPU tensor (bfloat16 as its int16 bits).
fn torch_view<'py>(
    py: Python<'py>,
    t: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyUntypedArray>, Kind)> {
    let device: String = t.getattr("device")?.getattr("type")?.extract()?;
    if device != "cpu" {
        return Err(PyValueError::new_err(format!(
            "hidden is a torch tensor on {device}; apply needs a CPU tensor (to move only the \
             selected tokens, use Steerer.apply_tokens, as the LeRobot native backend does)"
        )));
    }
    if t.getattr("requires_grad")?.extract::<bool>()? {
        return Err(PyValueError::new_err(
            "hidden is a torch tensor that requires grad; steer tensor.detach() (it shares the \
             storage) under torch.no_grad()",
        ));
    }
    let dtype = t.getattr("dtype")?.str()?.to_string();
    let (view, kind) = match dtype.as_str() {
        "torch.float32" => (t.call_method0("numpy")?, Kind::F32),
        "torch.float16" => (t.call_method0("numpy")?, Kind::F16),
        "torch.bfloat16" => {
            let int16 = py.import("torch")?.getattr("int16")?;
            let bits = t.call_method1("view", (int16,))?;
            (bits.call_method0("numpy")?, Kind::Bf16)
        }
        other => {
            return Err(PyTypeError::new_err(format!(
                "hidden must be {DTYPES}, got a tensor of {other}"
            )));
        }
    };
    Ok((view.cast_into::<PyUntypedArray>()?, kind))
}

/// The checked block behind `hidden`: a numpy array or a torch CPU tensor (through its
/// zero-copy numpy view); anything else is rejected with a message saying what is expected.
fn block<'py>(py: Python<'py>, hidden: &Bound<'py, PyAny>, what: &str) -> PyResult<Block<'py>> {
    let (array, kind) = if let Ok(a) = hidden.cast::<PyUntypedArray>() {
        let dt = a.dtype();
        let kind = if dt.is_equiv_to(&np_dtype::<f32>(py)) {
            Kind::F32
        } else if dt.is_equiv_to(&np_dtype::<f16>(py)) {
            Kind::F16
        } else if dt.itemsize() == 2 && dt.getattr("name")?.extract::<String>()? == "bfloat16" {
            Kind::Bf16
        } else {
            return Err(PyTypeError::new_err(format!(
                "{what} must be {DTYPES}, got an array of dtype {}",
                dt.str()?
            )));
        };
        (a.clone(), kind)
    } else if is_torch_tensor(hidden)? {
        torch_view(py, hidden)?
    } else {
        return Err(PyTypeError::new_err(format!(
            "{what} must be a numpy.ndarray or a torch CPU tensor of {DTYPES}, got {}; it is \
             steered in place, so a converted copy (of a list, say) would leave the data \
             unsteered",
            hidden.get_type().name()?
        )));
    };
    if !array.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{what} must be C-contiguous (it is steered in place), got shape {:?} with strides \
             {:?}; steer a contiguous copy (np.ascontiguousarray(x), tensor.contiguous()) and \
             use that copy",
            array.shape(),
            array.strides()
        )));
    }
    if !array.is_aligned() {
        return Err(PyValueError::new_err(format!(
            "{what} must be aligned for its dtype (it is steered in place)"
        )));
    }
    if !writeable(&array)? {
        return Err(PyValueError::new_err(format!(
            "{what} is read-only; it is steered in place and must be writeable (steer a copy, \
             np.array(x), and use that copy)"
        )));
    }
    let shape = array.shape().to_vec();
    Ok(Block { array, kind, shape })
}

/// Runs `f` on a mutable view of the block's memory as `T` (of the block's item size),
/// borrowed through rust-numpy's borrow checker (a block being steered by another call is an
/// error, not a data race).
fn with_slice<T: numpy::Element, R>(
    py: Python<'_>,
    array: &Bound<'_, PyUntypedArray>,
    f: impl FnOnce(&mut [T]) -> PyResult<R>,
) -> PyResult<R> {
    let want = np_dtype::<T>(py);
    // numpy's own zero-copy reinterpretation for the 16-bit kinds.
    let typed = if array.dtype().is_equiv_to(&want) {
        array.clone().into_any()
    } else {
        array.call_method1("view", (want,))?
    };
    let typed = typed.cast_into::<PyArrayDyn<T>>()?;
    let mut rw = typed.try_readwrite().map_err(|e| {
        PyValueError::new_err(format!(
            "hidden cannot be borrowed for writing ({e}); is another call steering it right now?"
        ))
    })?;
    let slice = rw
        .as_slice_mut()
        .map_err(|e| PyValueError::new_err(format!("hidden is not contiguous: {e}")))?;
    f(slice)
}

fn widen(kind: Kind, src: &[u16], dst: &mut Vec<f32>) {
    dst.clear();
    match kind {
        Kind::F16 => dst.extend(src.iter().map(|&s| f16::from_bits(s).to_f32())),
        _ => dst.extend(src.iter().map(|&s| bf16::from_bits(s).to_f32())),
    }
}

/// Writes row `r` (`d` values) of `src` back into `dst` in `kind` (round to nearest even, as
/// torch's and numpy's casts).
fn narrow_row(kind: Kind, src: &[f32], dst: &mut [u16], d: usize, r: usize) {
    let (Some(s), Some(t)) = (src.get(r * d..(r + 1) * d), dst.get_mut(r * d..(r + 1) * d)) else {
        return;
    };
    match kind {
        Kind::F16 => t
            .iter_mut()
            .zip(s)
            .for_each(|(t, &v)| *t = f16::from_f32(v).to_bits()),
        _ => t
            .iter_mut()
            .zip(s)
            .for_each(|(t, &v)| *t = bf16::from_f32(v).to_bits()),
    }
}

/// Applies the core to `batch` consecutive `n_tokens × d` blocks of `data`. A batch is checked
/// whole before anything is steered, so a failing call leaves every element unchanged.
#[allow(clippy::too_many_arguments)]
fn run_blocks(
    prepared: &Prepared,
    scratch: &mut Scratch,
    step: usize,
    data: &mut [f32],
    batch: Option<usize>,
    n_tokens: usize,
    alpha: f32,
    out: &mut Vec<Vec<usize>>,
) -> BatchResult {
    let Some(batch) = batch else {
        let steered = prepared
            .apply(scratch, step, data, n_tokens, alpha)
            .map_err(|e| (None, e))?;
        out.push(steered.to_vec());
        return Ok(());
    };
    let per = n_tokens * prepared.hidden_size();
    // The checks that do not look at the values are the same for every element: if they fail,
    // the core reports them on (a copy of) element 0. Then a non-finite value anywhere fails
    // the batch, reported by the core on (a copy of) its element.
    let shape_fails = per == 0 || prepared.tokens().iter().any(|&t| t >= n_tokens);
    let bad = if shape_fails {
        Some(0)
    } else {
        data.iter().position(|v| !v.is_finite()).map(|i| i / per)
    };
    if let Some(b) = bad {
        let mut copy = data.get(b * per..(b + 1) * per).unwrap_or(&[]).to_vec();
        let e = match prepared.apply(scratch, step, &mut copy, n_tokens, alpha) {
            Err(e) => e,
            Ok(_) => Error::non_finite_input("a non-finite value in the block"),
        };
        return Err((Some(b), e));
    }
    for (b, chunk) in data.chunks_exact_mut(per).enumerate().take(batch) {
        let steered = prepared
            .apply(scratch, step, chunk, n_tokens, alpha)
            .map_err(|e| (Some(b), e))?;
        out.push(steered.to_vec());
    }
    Ok(())
}

/// `apply_tokens`: `rows` holds `batch` blocks of the |T| selected rows. Each is placed at its
/// token position in a block of max(T) + 1 tokens (zeros elsewhere: finite, never read or
/// written by §6), steered by the core, and the steered rows copied back. `changed` gets the
/// row index (into `rows`) of every row written.
#[allow(clippy::too_many_arguments)]
fn run_tokens(
    prepared: &Prepared,
    scratch: &mut Scratch,
    span: &mut Vec<f32>,
    step: usize,
    rows: &mut [f32],
    batch: Option<usize>,
    alpha: f32,
    out: &mut Vec<Vec<usize>>,
    changed: &mut Vec<usize>,
) -> BatchResult {
    let tokens = prepared.tokens();
    let (k, d) = (tokens.len(), prepared.hidden_size());
    let per = k * d;
    if let Some(i) = rows.iter().position(|v| !v.is_finite()) {
        let (b, j) = (i / per.max(1), i % per.max(1));
        let token = tokens.get(j / d.max(1)).copied().unwrap_or(0);
        let e = Error::non_finite_input(format!(
            "block value at token {token}, dim {} is {}",
            j % d.max(1),
            rows.get(i).copied().unwrap_or(f32::NAN)
        ));
        return Err((batch.map(|_| b), e));
    }
    let n_span = tokens.iter().copied().max().map_or(0, |t| t + 1);
    span.clear();
    span.resize(n_span * d, 0.0);
    for b in 0..batch.unwrap_or(1) {
        for (i, &t) in tokens.iter().enumerate() {
            let r = b * k + i;
            span[t * d..(t + 1) * d].copy_from_slice(&rows[r * d..(r + 1) * d]);
        }
        let steered = prepared
            .apply(scratch, step, span, n_span, alpha)
            .map_err(|e| (batch.map(|_| b), e))?;
        if alpha != 0.0 {
            for (i, &t) in tokens.iter().enumerate() {
                if steered.binary_search(&t).is_ok() {
                    let r = b * k + i;
                    rows[r * d..(r + 1) * d].copy_from_slice(&span[t * d..(t + 1) * d]);
                    changed.push(r);
                }
            }
        }
        out.push(steered.to_vec());
    }
    Ok(())
}

fn batch_err(py: Python<'_>, (b, e): (Option<usize>, Error)) -> PyErr {
    match b {
        Some(b) => steermap_error(
            py,
            e.code().as_str(),
            &format!("batch element {b}: {}", e.message()),
        ),
        None => to_py(py, &e),
    }
}

fn steered_list(py: Python<'_>, out: Vec<Vec<usize>>, batched: bool) -> PyResult<Bound<'_, PyAny>> {
    if batched {
        Ok(PyList::new(py, out)?.into_any())
    } else {
        let first = out.into_iter().next().unwrap_or_default();
        Ok(PyList::new(py, first)?.into_any())
    }
}

impl PySteerer {
    fn from_artifact(py: Python<'_>, artifact: Arc<Artifact>) -> PySteerer {
        let art = Arc::clone(&artifact);
        let prepared = py.detach(move || Prepared::new(&art));
        let first = Work {
            scratch: prepared.scratch(),
            ..Work::default()
        };
        PySteerer {
            artifact,
            prepared: Arc::new(prepared),
            pool: Mutex::new(vec![first]),
        }
    }

    fn lease(&self) -> Lease<'_> {
        let pooled = self.pool.lock().ok().and_then(|mut p| p.pop());
        let work = pooled.unwrap_or_else(|| Work {
            scratch: self.prepared.scratch(),
            ..Work::default()
        });
        Lease {
            pool: &self.pool,
            work,
        }
    }

    /// §6.1's α check, made here so that the caller's value appears in the message.
    fn alpha(&self, py: Python<'_>, alpha: Option<f64>) -> PyResult<f32> {
        let a = alpha.unwrap_or(f64::from(self.prepared.default_alpha()));
        if !(a.is_finite() && (0.0..=1.0).contains(&a)) {
            return Err(steermap_error(
                py,
                ErrorCode::InvalidAlpha.as_str(),
                &format!("alpha = {a} is not a finite number in [0, 1]"),
            ));
        }
        Ok(a as f32)
    }

    fn step(&self, py: Python<'_>, step: &Bound<'_, PyAny>) -> PyResult<usize> {
        let shown = match index_arg(step, "step")? {
            Index::Fits(s) if s < self.prepared.num_steps() => return Ok(s),
            Index::Fits(s) => s.to_string(),
            Index::OutOfRange(s) => s,
        };
        Err(steermap_error(
            py,
            ErrorCode::StepOutOfRange.as_str(),
            &format!(
                "step {shown} is out of range: the artifact has {} steps",
                self.prepared.num_steps()
            ),
        ))
    }

    /// `Some(batch)` for a 3-D block, `None` for a flat or 2-D one, after checking the shape
    /// against `rows` rows of `d` (a flat block's length is checked by the core).
    fn layout(
        &self,
        py: Python<'_>,
        shape: &[usize],
        rows: usize,
        what: &str,
    ) -> PyResult<Option<usize>> {
        let d = self.prepared.hidden_size();
        let mismatch = |expected: String| {
            steermap_error(
                py,
                ErrorCode::HiddenSizeMismatch.as_str(),
                &format!("block has shape {shape:?}, expected {expected}"),
            )
        };
        match *shape {
            [_] => Ok(None),
            [r, c] if r == rows && c == d => Ok(None),
            [b, r, c] if r == rows && c == d => Ok(Some(b)),
            [_, _] => Err(mismatch(format!(
                "({what}, d) = ({rows}, {d}), or (batch, {rows}, {d}), or flat"
            ))),
            [_, _, _] => Err(mismatch(format!(
                "(batch, {what}, d) = (batch, {rows}, {d})"
            ))),
            // A rank above 3 fails the §6.1 size check, as in the CLI and the reference
            // (binding behaviour, docs/python-binding.md "Argument types").
            _ => Err(mismatch(format!(
                "1 (flat), 2 ({what}, d) = ({rows}, {d}) or 3 (batch, {rows}, {d}) dimensions"
            ))),
        }
    }
}

#[pymethods]
impl PySteerer {
    #[new]
    fn py_new(py: Python<'_>, artifact: &Bound<'_, PyArtifact>) -> PySteerer {
        PySteerer::from_artifact(py, Arc::clone(&artifact.get().inner))
    }

    /// d.
    #[getter]
    fn hidden_size(&self) -> usize {
        self.prepared.hidden_size()
    }

    /// M.
    #[getter]
    fn num_steps(&self) -> usize {
        self.prepared.num_steps()
    }

    /// The selected tokens T (strictly increasing).
    #[getter]
    fn tokens(&self) -> Vec<usize> {
        self.prepared.tokens().to_vec()
    }

    /// The manifest's default α.
    #[getter]
    fn default_alpha(&self) -> f64 {
        self.artifact.manifest().alpha
    }

    /// The artifact this steerer was prepared from.
    #[getter]
    fn artifact(&self) -> PyArtifact {
        PyArtifact {
            inner: Arc::clone(&self.artifact),
        }
    }

    /// The manifest as a dict.
    #[getter]
    fn manifest<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_loads(py, &self.artifact.manifest_json())
    }

    /// Steers ``hidden`` in place (spec §6) at flow-matching step ``step``; returns the steered
    /// token positions (one list per batch element for a ``(batch, n_tokens, d)`` block).
    #[pyo3(signature = (step, hidden, n_tokens, alpha = None))]
    fn apply<'py>(
        &self,
        py: Python<'py>,
        step: &Bound<'py, PyAny>,
        hidden: &Bound<'py, PyAny>,
        n_tokens: &Bound<'py, PyAny>,
        alpha: Option<f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let block = block(py, hidden, "hidden")?;
        let alpha = self.alpha(py, alpha)?;
        let step = self.step(py, step)?;
        let n_tokens = match index_arg(n_tokens, "n_tokens")? {
            Index::Fits(n) => n,
            Index::OutOfRange(s) => {
                return Err(steermap_error(
                    py,
                    ErrorCode::HiddenSizeMismatch.as_str(),
                    &format!("n_tokens = {s} is not a token count"),
                ));
            }
        };
        let batch = self.layout(py, &block.shape, n_tokens, "n_tokens")?;
        let prepared = &*self.prepared;
        let mut lease = self.lease();
        let work = &mut lease.work;
        let mut out = Vec::with_capacity(batch.unwrap_or(1));
        let result = match block.kind {
            Kind::F32 => with_slice::<f32, _>(py, &block.array, |data| {
                Ok(py.detach(|| {
                    run_blocks(
                        prepared,
                        &mut work.scratch,
                        step,
                        data,
                        batch,
                        n_tokens,
                        alpha,
                        &mut out,
                    )
                }))
            })?,
            kind => with_slice::<u16, _>(py, &block.array, |bits| {
                Ok(py.detach(|| {
                    widen(kind, bits, &mut work.wide);
                    let wide = &mut work.wide;
                    run_blocks(
                        prepared,
                        &mut work.scratch,
                        step,
                        wide,
                        batch,
                        n_tokens,
                        alpha,
                        &mut out,
                    )?;
                    if alpha != 0.0 {
                        let d = prepared.hidden_size();
                        for (b, steered) in out.iter().enumerate() {
                            for &p in steered {
                                narrow_row(kind, wide, bits, d, b * n_tokens + p);
                            }
                        }
                    }
                    Ok(())
                }))
            })?,
        };
        result.map_err(|e| batch_err(py, e))?;
        steered_list(py, out, batch.is_some())
    }

    /// Steers only the selected tokens, in place: ``rows`` holds the rows of T, in T's order,
    /// of a block of ``n_tokens`` tokens: shape ``(len(T), d)``, ``(batch, len(T), d)`` or
    /// flat. Returns the steered token positions (in the full block) as ``apply`` does.
    #[pyo3(signature = (step, rows, n_tokens, alpha = None))]
    fn apply_tokens<'py>(
        &self,
        py: Python<'py>,
        step: &Bound<'py, PyAny>,
        rows: &Bound<'py, PyAny>,
        n_tokens: &Bound<'py, PyAny>,
        alpha: Option<f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let block = block(py, rows, "rows")?;
        let alpha = self.alpha(py, alpha)?;
        let step = self.step(py, step)?;
        let (k, d) = (self.prepared.tokens().len(), self.prepared.hidden_size());
        let batch = self.layout(py, &block.shape, k, "len(T)")?;
        if let [len] = block.shape[..] {
            if len != k * d {
                return Err(steermap_error(
                    py,
                    ErrorCode::HiddenSizeMismatch.as_str(),
                    &format!(
                        "rows has {len} values, expected len(T) × d = {k} × {d} = {}",
                        k * d
                    ),
                ));
            }
        }
        let max_token = self.prepared.tokens().iter().copied().max().unwrap_or(0);
        let shown = match index_arg(n_tokens, "n_tokens")? {
            Index::Fits(n) if n > max_token => None,
            Index::Fits(n) => Some(n.to_string()),
            Index::OutOfRange(s) => Some(s),
        };
        if let Some(n) = shown {
            return Err(steermap_error(
                py,
                ErrorCode::TokenOutOfRange.as_str(),
                &format!("selected token {max_token} is out of range for a block of {n} tokens"),
            ));
        }
        let prepared = &*self.prepared;
        let mut lease = self.lease();
        let work = &mut lease.work;
        let mut out = Vec::with_capacity(batch.unwrap_or(1));
        let mut changed = Vec::new();
        let result = match block.kind {
            Kind::F32 => with_slice::<f32, _>(py, &block.array, |data| {
                Ok(py.detach(|| {
                    let (scratch, span) = (&mut work.scratch, &mut work.span);
                    run_tokens(
                        prepared,
                        scratch,
                        span,
                        step,
                        data,
                        batch,
                        alpha,
                        &mut out,
                        &mut changed,
                    )
                }))
            })?,
            kind => with_slice::<u16, _>(py, &block.array, |bits| {
                Ok(py.detach(|| {
                    widen(kind, bits, &mut work.wide);
                    let (scratch, span, wide) = (&mut work.scratch, &mut work.span, &mut work.wide);
                    run_tokens(
                        prepared,
                        scratch,
                        span,
                        step,
                        wide,
                        batch,
                        alpha,
                        &mut out,
                        &mut changed,
                    )?;
                    for &r in &changed {
                        narrow_row(kind, wide, bits, d, r);
                    }
                    Ok(())
                }))
            })?,
        };
        result.map_err(|e| batch_err(py, e))?;
        steered_list(py, out, batch.is_some())
    }

    fn __repr__(&self) -> String {
        format!(
            "steermap.Steerer(d={}, steps={}, tokens={:?})",
            self.prepared.hidden_size(),
            self.prepared.num_steps(),
            self.prepared.tokens()
        )
    }
}

/// The §8 error codes, in the spec's order.
#[pyfunction]
fn error_codes() -> Vec<&'static str> {
    ErrorCode::ALL.iter().map(|c| c.as_str()).collect()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyArtifact>()?;
    m.add_class::<PySteerer>()?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    m.add_function(wrap_pyfunction!(read_file, m)?)?;
    m.add_function(wrap_pyfunction!(error_codes, m)?)?;
    ot::register(m)?;
    ot_lowrank::register(m)?;
    gate::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

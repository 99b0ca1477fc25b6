//! Tensor checks of spec §4.3: structure, finiteness, values — each pass over all steps in the
//! §4.1 table order, so the first failure in spec order decides the error. The passes turn the
//! container's entries into typed [`Step`]s; deep validation (§4.4) is [`crate::deep`].

use std::sync::Arc;

use crate::container::{Container, TensorEntry};
use crate::error::Error;
use crate::layout::{Role, tensor_name};
use crate::limits::Limits;
use crate::manifest::{Calibration, Manifest, Method, Plan};
use crate::step::{LinearGate, Platt, Step, StepMap, StoredPlan, TargetSamples};
use crate::tensor::{Dtype, Matrix, decode_floats};

/// Dimensions fixed by earlier tensors of the same step (n by `source`, k by `target`, r by
/// `plan.q`, z by `plan.rows`).
#[derive(Default, Clone, Copy)]
struct Dims {
    n: Option<u64>,
    k: Option<u64>,
    r: Option<u64>,
    z: Option<u64>,
}

/// A header entry that passed the structure checks for its role.
struct Entry<'c> {
    name: String,
    tensor: &'c TensorEntry,
}

/// The entries of one step, shaped like [`Step`].
struct StepEntries<'c> {
    gate_weight: Entry<'c>,
    gate_bias: Entry<'c>,
    gate_platt: Option<Entry<'c>>,
    map: MapEntries<'c>,
}

enum MapEntries<'c> {
    Dimas {
        source: Entry<'c>,
        image: Entry<'c>,
        target: Option<(Entry<'c>, Option<PlanEntries<'c>>)>,
    },
    Shift(Entry<'c>),
    Regression {
        weight: Entry<'c>,
        bias: Entry<'c>,
        target: Entry<'c>,
    },
}

enum PlanEntries<'c> {
    Dense(Entry<'c>),
    LowRank {
        q: Entry<'c>,
        r: Entry<'c>,
        g: Entry<'c>,
    },
    Sparse {
        rows: Entry<'c>,
        cols: Entry<'c>,
        values: Entry<'c>,
    },
}

/// Runs §4.3 on a container whose manifest passed §3 and returns the decoded steps.
/// Unknown tensors are ignored (§3.5) and dropped.
pub(crate) fn check(
    manifest: &Manifest,
    container: &Container<'_>,
    limits: &Limits,
) -> Result<Vec<Step>, Error> {
    let steps = usize::try_from(manifest.target.num_steps)
        .map_err(|_| Error::limit_exceeded("target.num_steps does not fit in memory"))?;
    // §4.3.1 structure.
    let entries = (0..steps)
        .map(|m| structure(m, manifest, container, limits))
        .collect::<Result<Vec<_>, _>>()?;
    // §4.3.2 finiteness (decoding as we go; §2.2 guarantees every range lies in the file).
    let steps = entries
        .into_iter()
        .map(|e| decode(e, container))
        .collect::<Result<Vec<_>, _>>()?;
    // §4.3.3 values.
    for (m, step) in steps.iter().enumerate() {
        check_values(m, step)?;
    }
    Ok(steps)
}

/// Looks up and checks (dtype, shape, limits) the entries of one step, in table order.
struct Structure<'c, 'a> {
    m: usize,
    container: &'c Container<'a>,
    d: u64,
    half: bool,
    limits: &'c Limits,
    dims: Dims,
}

impl<'c> Structure<'c, '_> {
    fn entry(&mut self, role: Role) -> Result<Entry<'c>, Error> {
        let name = tensor_name(self.m, role);
        let tensor = self
            .container
            .tensors
            .get(&name)
            .ok_or_else(|| Error::missing_tensor(format!("tensor {name:?} is missing")))?;
        check_dtype(&name, role, tensor.dtype, self.half)?;
        check_shape(
            &name,
            role,
            &tensor.shape,
            self.d,
            &mut self.dims,
            self.limits,
        )?;
        Ok(Entry { name, tensor })
    }
}

fn structure<'c>(
    m: usize,
    manifest: &Manifest,
    container: &'c Container<'_>,
    limits: &'c Limits,
) -> Result<StepEntries<'c>, Error> {
    let mut s = Structure {
        m,
        container,
        d: manifest.target.hidden_size,
        half: manifest.allows_half_precision(),
        limits,
        dims: Dims::default(),
    };
    let gate_weight = s.entry(Role::GateWeight)?;
    let gate_bias = s.entry(Role::GateBias)?;
    let gate_platt = match manifest.gate.calibration {
        Calibration::Platt => Some(s.entry(Role::GatePlatt)?),
        Calibration::None => None,
    };
    let map = match manifest.method {
        Method::Dimas => {
            let source = s.entry(Role::Source)?;
            let image = s.entry(Role::Image)?;
            // The manifest's value rules guarantee a plan only comes with target samples.
            let (target_samples, plan) = manifest
                .map
                .as_ref()
                .map_or((false, Plan::None), |c| (c.target_samples, c.plan));
            let target = if target_samples {
                let samples = s.entry(Role::Target)?;
                let plan = match plan {
                    Plan::None => None,
                    Plan::Dense => Some(PlanEntries::Dense(s.entry(Role::PlanDense)?)),
                    Plan::LowRank => Some(PlanEntries::LowRank {
                        q: s.entry(Role::PlanQ)?,
                        r: s.entry(Role::PlanR)?,
                        g: s.entry(Role::PlanG)?,
                    }),
                    Plan::Sparse => Some(PlanEntries::Sparse {
                        rows: s.entry(Role::PlanRows)?,
                        cols: s.entry(Role::PlanCols)?,
                        values: s.entry(Role::PlanValues)?,
                    }),
                };
                Some((samples, plan))
            } else {
                None
            };
            MapEntries::Dimas {
                source,
                image,
                target,
            }
        }
        Method::MeanDifference => MapEntries::Shift(s.entry(Role::Shift)?),
        Method::Regression => MapEntries::Regression {
            weight: s.entry(Role::RegressionWeight)?,
            bias: s.entry(Role::RegressionBias)?,
            target: s.entry(Role::RegressionTarget)?,
        },
    };
    Ok(StepEntries {
        gate_weight,
        gate_bias,
        gate_platt,
        map,
    })
}

/// Decodes one step's entries in table order, rejecting NaN/±Inf (§4.3.2).
fn decode(e: StepEntries<'_>, c: &Container<'_>) -> Result<Step, Error> {
    let gate = LinearGate {
        weight: floats(c, &e.gate_weight)?.to_vec(),
        bias: scalars::<1>(c, &e.gate_bias)?[0],
        platt: match &e.gate_platt {
            Some(p) => {
                let [a, b] = scalars::<2>(c, p)?;
                Some(Platt { a, b })
            }
            None => None,
        },
    };
    let map = match e.map {
        MapEntries::Dimas {
            source,
            image,
            target,
        } => StepMap::Dimas {
            source: matrix(c, &source)?,
            image: matrix(c, &image)?,
            target: match target {
                None => None,
                Some((samples, plan)) => Some(TargetSamples {
                    samples: matrix(c, &samples)?,
                    plan: match plan {
                        None => None,
                        Some(PlanEntries::Dense(p)) => Some(StoredPlan::Dense(matrix(c, &p)?)),
                        Some(PlanEntries::LowRank { q, r, g }) => Some(StoredPlan::LowRank {
                            q: matrix(c, &q)?,
                            r: matrix(c, &r)?,
                            g: floats(c, &g)?.to_vec(),
                        }),
                        Some(PlanEntries::Sparse { rows, cols, values }) => {
                            Some(StoredPlan::Sparse {
                                rows: ints(c, &rows)?,
                                cols: ints(c, &cols)?,
                                values: floats(c, &values)?.to_vec(),
                            })
                        }
                    },
                }),
            },
        },
        MapEntries::Shift(shift) => StepMap::MeanDifference {
            shift: floats(c, &shift)?.to_vec(),
        },
        MapEntries::Regression {
            weight,
            bias,
            target,
        } => StepMap::Regression {
            weight: floats(c, &weight)?.to_vec(),
            bias: scalars::<1>(c, &bias)?[0],
            target: scalars::<1>(c, &target)?[0],
        },
    };
    Ok(Step { gate, map })
}

/// The f32 values of a float entry; `non_finite` on the first NaN/±Inf.
fn floats(c: &Container<'_>, e: &Entry<'_>) -> Result<Arc<[f32]>, Error> {
    let t = e.tensor;
    let values = decode_floats(t.dtype, c.bytes_of(t)?).ok_or_else(|| {
        Error::dtype_mismatch(format!(
            "tensor {:?}: dtype {} is not floating point",
            e.name, t.dtype
        ))
    })?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(Error::non_finite(format!(
            "tensor {:?}: element {} is {}",
            e.name,
            describe_index(&t.shape, i),
            values[i]
        )));
    }
    Ok(values)
}

/// A float entry of shape `[N]` as an array (the shape was checked by `check_shape`).
fn scalars<const N: usize>(c: &Container<'_>, e: &Entry<'_>) -> Result<[f32; N], Error> {
    let values = floats(c, e)?;
    <[f32; N]>::try_from(&values[..])
        .map_err(|_| Error::shape_mismatch(format!("tensor {:?}: expected {N} values", e.name)))
}

/// A float entry of shape `[rows, cols]`.
fn matrix(c: &Container<'_>, e: &Entry<'_>) -> Result<Matrix, Error> {
    let values = floats(c, e)?;
    let too_big =
        || Error::limit_exceeded(format!("tensor {:?}: shape does not fit in memory", e.name));
    let [rows, cols] = e.tensor.shape[..] else {
        return Err(Error::shape_mismatch(format!(
            "tensor {:?}: expected a matrix",
            e.name
        )));
    };
    let rows = usize::try_from(rows).map_err(|_| too_big())?;
    let cols = usize::try_from(cols).map_err(|_| too_big())?;
    Ok(Matrix::new(e.tensor.dtype, rows, cols, values))
}

/// The values of an I64 entry.
fn ints(c: &Container<'_>, e: &Entry<'_>) -> Result<Vec<i64>, Error> {
    let t = e.tensor;
    if t.dtype != Dtype::I64 {
        return Err(Error::dtype_mismatch(format!(
            "tensor {:?}: dtype {} is not I64",
            e.name, t.dtype
        )));
    }
    Ok(c.bytes_of(t)?
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
        .collect())
}

fn check_dtype(name: &str, role: Role, dtype: Dtype, half: bool) -> Result<(), Error> {
    let ok = match role {
        Role::PlanRows | Role::PlanCols => dtype == Dtype::I64,
        r if r.is_sample_matrix() => {
            dtype == Dtype::F32 || (half && matches!(dtype, Dtype::F16 | Dtype::BF16))
        }
        _ => dtype == Dtype::F32,
    };
    if ok {
        return Ok(());
    }
    let allowed = match role {
        Role::PlanRows | Role::PlanCols => "I64",
        r if r.is_sample_matrix() && half => "F32, F16 or BF16",
        r if r.is_sample_matrix() => "F32 (F16/BF16 need requires: [\"half-precision\"])",
        _ => "F32",
    };
    Err(Error::dtype_mismatch(format!(
        "tensor {name:?}: dtype {dtype}, expected {allowed}"
    )))
}

fn check_shape(
    name: &str,
    role: Role,
    shape: &[u64],
    d: u64,
    dims: &mut Dims,
    limits: &Limits,
) -> Result<(), Error> {
    let mismatch = |expected: String| {
        Err(Error::shape_mismatch(format!(
            "tensor {name:?}: shape {shape:?}, expected {expected}"
        )))
    };
    let fmt_dim = |v: Option<u64>, sym: &str| v.map_or_else(|| sym.to_owned(), |v| v.to_string());
    match role {
        Role::GateWeight | Role::Shift | Role::RegressionWeight => {
            if shape != [d] {
                return mismatch(format!("[{d}] (d)"));
            }
        }
        Role::GateBias | Role::RegressionBias | Role::RegressionTarget => {
            if shape != [1] {
                return mismatch("[1]".to_owned());
            }
        }
        Role::GatePlatt => {
            if shape != [2] {
                return mismatch("[2] (A, B)".to_owned());
            }
        }
        Role::Source => match shape {
            [n, dd] if *dd == d && *n >= 1 => {
                dims.n = Some(*n);
                if *n > limits.max_samples {
                    return Err(Error::limit_exceeded(format!(
                        "tensor {name:?}: n = {n} source rows exceed max_samples {}",
                        limits.max_samples
                    )));
                }
            }
            _ => return mismatch(format!("[n, {d}] with n ≥ 1")),
        },
        Role::Image => {
            let n = dims.n.unwrap_or(0);
            if shape != [n, d] {
                return mismatch(format!("[{n}, {d}] (source rows, d)"));
            }
        }
        Role::Target => match shape {
            [k, dd] if *dd == d && *k >= 1 => {
                dims.k = Some(*k);
                if *k > limits.max_samples {
                    return Err(Error::limit_exceeded(format!(
                        "tensor {name:?}: k = {k} target rows exceed max_samples {}",
                        limits.max_samples
                    )));
                }
            }
            _ => return mismatch(format!("[k, {d}] with k ≥ 1")),
        },
        Role::PlanDense => {
            let (n, k) = (dims.n.unwrap_or(0), dims.k.unwrap_or(0));
            if shape != [n, k] {
                return mismatch(format!("[{n}, {k}] (n, k)"));
            }
        }
        Role::PlanQ => match shape {
            [n, r] if Some(*n) == dims.n && *r >= 1 => {
                dims.r = Some(*r);
                if *r > limits.max_rank {
                    return Err(Error::limit_exceeded(format!(
                        "tensor {name:?}: rank r = {r} exceeds max_rank {}",
                        limits.max_rank
                    )));
                }
            }
            _ => return mismatch(format!("[{}, r] with r ≥ 1", fmt_dim(dims.n, "n"))),
        },
        Role::PlanR => {
            let (k, r) = (dims.k.unwrap_or(0), dims.r.unwrap_or(0));
            if shape != [k, r] {
                return mismatch(format!("[{k}, {r}] (k, r)"));
            }
        }
        Role::PlanG => {
            let r = dims.r.unwrap_or(0);
            if shape != [r] {
                return mismatch(format!("[{r}] (r)"));
            }
        }
        Role::PlanRows => match shape {
            [z] => {
                dims.z = Some(*z);
                if *z > limits.max_samples {
                    return Err(Error::limit_exceeded(format!(
                        "tensor {name:?}: z = {z} plan entries exceed max_samples {}",
                        limits.max_samples
                    )));
                }
            }
            _ => return mismatch("[z]".to_owned()),
        },
        Role::PlanCols | Role::PlanValues => {
            let z = dims.z.unwrap_or(0);
            if shape != [z] {
                return mismatch(format!("[{z}] (same length as plan.rows)"));
            }
        }
    }
    Ok(())
}

fn describe_index(shape: &[u64], flat: usize) -> String {
    match shape {
        [_, cols] if *cols > 0 => {
            let flat = flat as u64;
            format!("[{}, {}]", flat / cols, flat % cols)
        }
        _ => format!("[{flat}]"),
    }
}

/// §4.3.3 on one decoded step.
fn check_values(m: usize, step: &Step) -> Result<(), Error> {
    match &step.map {
        StepMap::Regression { weight, .. } => {
            let norm2: f64 = weight.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            if norm2 == 0.0 {
                return Err(Error::invalid_value(format!(
                    "tensor {:?}: ‖w‖² = 0 (the regression direction is undefined)",
                    tensor_name(m, Role::RegressionWeight)
                )));
            }
        }
        StepMap::Dimas {
            source,
            target:
                Some(TargetSamples {
                    samples,
                    plan: Some(plan),
                }),
            ..
        } => check_plan(m, plan, source.rows(), samples.rows())?,
        _ => {}
    }
    Ok(())
}

fn no_negative(m: usize, role: Role, values: &[f32], shape: &[u64]) -> Result<(), Error> {
    match values.iter().position(|&x| x < 0.0) {
        Some(i) => Err(Error::invalid_value(format!(
            "tensor {:?}: plan entry {} is negative ({})",
            tensor_name(m, role),
            describe_index(shape, i),
            values[i]
        ))),
        None => Ok(()),
    }
}

fn matrix_shape(x: &Matrix) -> [u64; 2] {
    [x.rows() as u64, x.cols() as u64]
}

fn indices_below(m: usize, role: Role, indices: &[i64], bound: usize) -> Result<(), Error> {
    match indices
        .iter()
        .position(|&x| usize::try_from(x).map_or(true, |x| x >= bound))
    {
        Some(i) => Err(Error::invalid_value(format!(
            "tensor {:?}: index [{i}] = {} is outside [0, {bound})",
            tensor_name(m, role),
            indices[i]
        ))),
        None => Ok(()),
    }
}

/// The plan rules of §4.3.3 in table order, then the row mass.
fn check_plan(m: usize, plan: &StoredPlan, n: usize, k: usize) -> Result<(), Error> {
    match plan {
        StoredPlan::Dense(p) => no_negative(m, Role::PlanDense, p.values(), &matrix_shape(p))?,
        StoredPlan::LowRank { q, r, g } => {
            no_negative(m, Role::PlanQ, q.values(), &matrix_shape(q))?;
            no_negative(m, Role::PlanR, r.values(), &matrix_shape(r))?;
            if let Some(i) = g.iter().position(|&x| x <= 0.0) {
                return Err(Error::invalid_value(format!(
                    "tensor {:?}: entry [{i}] is {} (must be > 0)",
                    tensor_name(m, Role::PlanG),
                    g[i]
                )));
            }
        }
        StoredPlan::Sparse { rows, cols, values } => {
            indices_below(m, Role::PlanRows, rows, n)?;
            indices_below(m, Role::PlanCols, cols, k)?;
            no_negative(m, Role::PlanValues, values, &[values.len() as u64])?;
        }
    }
    if let Some(i) = row_mass(plan, n).iter().position(|&s| s == 0.0) {
        return Err(Error::invalid_value(format!(
            "step {m}: source row {i} has plan mass Σ_j P_ij = 0"
        )));
    }
    Ok(())
}

/// Σ_j P_ij for each of the `n` source rows, in f64.
pub(crate) fn row_mass(plan: &StoredPlan, n: usize) -> Vec<f64> {
    let mut mass = vec![0.0f64; n];
    match plan {
        StoredPlan::Dense(p) => {
            if p.cols() > 0 {
                for (s, row) in mass.iter_mut().zip(p.values().chunks_exact(p.cols())) {
                    *s = row.iter().map(|&v| f64::from(v)).sum();
                }
            }
        }
        StoredPlan::LowRank { q, r, g } => {
            let rank = g.len();
            let mut col = vec![0.0f64; rank];
            if rank > 0 {
                for row in r.values().chunks_exact(rank) {
                    for (c, &v) in col.iter_mut().zip(row) {
                        *c += f64::from(v);
                    }
                }
                for (c, &gl) in col.iter_mut().zip(g) {
                    *c /= f64::from(gl);
                }
                for (s, row) in mass.iter_mut().zip(q.values().chunks_exact(rank)) {
                    *s = row.iter().zip(&col).map(|(&a, &b)| f64::from(a) * b).sum();
                }
            }
        }
        StoredPlan::Sparse { rows, values, .. } => {
            for (&i, &v) in rows.iter().zip(values) {
                if let Some(s) = usize::try_from(i).ok().and_then(|i| mass.get_mut(i)) {
                    *s += f64::from(v);
                }
            }
        }
    }
    mass
}

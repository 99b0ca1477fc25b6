//! Tensor checks of spec §4.3 (structure, finiteness, values — each pass over all steps in the
//! §4.1 table order) and deep validation of §4.4.

use std::collections::BTreeMap;

use faer::{Accum, MatMut, MatRef, Par};

use crate::container::Container;
use crate::error::Error;
use crate::limits::Limits;
use crate::manifest::{Calibration, Manifest, Method, Plan};
use crate::tensor::{Dtype, Tensor};

/// A tensor role of the §4.1 table, in table order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// `gate.weight` `[d]`
    GateWeight,
    /// `gate.bias` `[1]`
    GateBias,
    /// `gate.platt` `[2]`
    GatePlatt,
    /// `source` `[n, d]`
    Source,
    /// `image` `[n, d]`
    Image,
    /// `target` `[k, d]`
    Target,
    /// `plan.dense` `[n, k]`
    PlanDense,
    /// `plan.q` `[n, r]`
    PlanQ,
    /// `plan.r` `[k, r]`
    PlanR,
    /// `plan.g` `[r]`
    PlanG,
    /// `plan.rows` `[z]`
    PlanRows,
    /// `plan.cols` `[z]`
    PlanCols,
    /// `plan.values` `[z]`
    PlanValues,
    /// `shift` `[d]`
    Shift,
    /// `regression.weight` `[d]`
    RegressionWeight,
    /// `regression.bias` `[1]`
    RegressionBias,
    /// `regression.target` `[1]`
    RegressionTarget,
}

impl Role {
    /// The name suffix after `steps.{m}.`.
    pub const fn suffix(self) -> &'static str {
        match self {
            Role::GateWeight => "gate.weight",
            Role::GateBias => "gate.bias",
            Role::GatePlatt => "gate.platt",
            Role::Source => "source",
            Role::Image => "image",
            Role::Target => "target",
            Role::PlanDense => "plan.dense",
            Role::PlanQ => "plan.q",
            Role::PlanR => "plan.r",
            Role::PlanG => "plan.g",
            Role::PlanRows => "plan.rows",
            Role::PlanCols => "plan.cols",
            Role::PlanValues => "plan.values",
            Role::Shift => "shift",
            Role::RegressionWeight => "regression.weight",
            Role::RegressionBias => "regression.bias",
            Role::RegressionTarget => "regression.target",
        }
    }

    fn is_sample_matrix(self) -> bool {
        matches!(self, Role::Source | Role::Image | Role::Target)
    }
}

/// The full tensor name `steps.{m}.{suffix}`.
pub fn tensor_name(step: usize, role: Role) -> String {
    format!("steps.{step}.{}", role.suffix())
}

/// The roles present at every step for this manifest, in §4.1 table order.
pub fn roles(manifest: &Manifest) -> Vec<Role> {
    let mut out = vec![Role::GateWeight, Role::GateBias];
    if manifest.gate.calibration == Calibration::Platt {
        out.push(Role::GatePlatt);
    }
    match manifest.method {
        Method::Dimas => {
            out.push(Role::Source);
            out.push(Role::Image);
            if let Some(map) = &manifest.map {
                if map.target_samples {
                    out.push(Role::Target);
                }
                match map.plan {
                    Plan::None => {}
                    Plan::Dense => out.push(Role::PlanDense),
                    Plan::LowRank => out.extend([Role::PlanQ, Role::PlanR, Role::PlanG]),
                    Plan::Sparse => out.extend([Role::PlanRows, Role::PlanCols, Role::PlanValues]),
                }
            }
        }
        Method::MeanDifference => out.push(Role::Shift),
        Method::Regression => out.extend([
            Role::RegressionWeight,
            Role::RegressionBias,
            Role::RegressionTarget,
        ]),
    }
    out
}

#[derive(Default, Clone, Copy)]
struct Dims {
    n: Option<u64>,
    k: Option<u64>,
    r: Option<u64>,
    z: Option<u64>,
}

/// Runs §4.3 on a container whose manifest passed §3, and decodes the §4.1 tensors.
/// Unknown tensors are ignored (§3.5) and dropped.
pub fn check_tensors(
    manifest: &Manifest,
    container: &Container<'_>,
    limits: &Limits,
) -> Result<BTreeMap<String, Tensor>, Error> {
    let d = manifest.target.hidden_size;
    let steps = usize::try_from(manifest.target.num_steps)
        .map_err(|_| Error::limit_exceeded("target.num_steps does not fit in memory"))?;
    let roles = roles(manifest);
    let half = manifest.allows_half_precision();

    // §4.3.1 structure.
    for m in 0..steps {
        let mut dims = Dims::default();
        for &role in &roles {
            let name = tensor_name(m, role);
            let entry = container
                .tensors
                .get(&name)
                .ok_or_else(|| Error::missing_tensor(format!("tensor {name:?} is missing")))?;
            check_dtype(&name, role, entry.dtype, half)?;
            check_shape(&name, role, &entry.shape, d, &mut dims, limits)?;
        }
    }

    // §4.3.2 finiteness (decoding as we go; §2.2 guarantees every range lies in the file).
    let mut tensors = BTreeMap::new();
    for m in 0..steps {
        for &role in &roles {
            let name = tensor_name(m, role);
            let entry = container
                .tensors
                .get(&name)
                .ok_or_else(|| Error::missing_tensor(format!("tensor {name:?} is missing")))?;
            let shape = entry
                .shape
                .iter()
                .map(|&s| usize::try_from(s))
                .collect::<Result<Vec<usize>, _>>()
                .map_err(|_| {
                    Error::limit_exceeded(format!("tensor {name:?}: shape does not fit in memory"))
                })?;
            let tensor = Tensor::decode(entry.dtype, shape, container.bytes_of(entry)?)?;
            if let Some(values) = tensor.as_f32() {
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    return Err(Error::non_finite(format!(
                        "tensor {name:?}: element {} is {}",
                        describe_index(tensor.shape(), i),
                        values[i]
                    )));
                }
            }
            tensors.insert(name, tensor);
        }
    }

    // §4.3.3 values.
    for m in 0..steps {
        check_step_values(m, &roles, &tensors)?;
    }
    Ok(tensors)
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

fn describe_index(shape: &[usize], flat: usize) -> String {
    match shape {
        [_, cols] if *cols > 0 => format!("[{}, {}]", flat / cols, flat % cols),
        _ => format!("[{flat}]"),
    }
}

fn get(tensors: &BTreeMap<String, Tensor>, m: usize, role: Role) -> Result<&Tensor, Error> {
    let name = tensor_name(m, role);
    tensors
        .get(&name)
        .ok_or_else(|| Error::missing_tensor(format!("tensor {name:?} is missing")))
}

fn f32s(tensors: &BTreeMap<String, Tensor>, m: usize, role: Role) -> Result<&[f32], Error> {
    get(tensors, m, role)?.as_f32().ok_or_else(|| {
        Error::dtype_mismatch(format!(
            "tensor {:?} is not floating point",
            tensor_name(m, role)
        ))
    })
}

fn i64s(tensors: &BTreeMap<String, Tensor>, m: usize, role: Role) -> Result<&[i64], Error> {
    get(tensors, m, role)?.as_i64().ok_or_else(|| {
        Error::dtype_mismatch(format!("tensor {:?} is not I64", tensor_name(m, role)))
    })
}

fn rows_of(tensors: &BTreeMap<String, Tensor>, m: usize, role: Role) -> Result<usize, Error> {
    get(tensors, m, role)?
        .shape()
        .first()
        .copied()
        .ok_or_else(|| {
            Error::shape_mismatch(format!("tensor {:?} has rank 0", tensor_name(m, role)))
        })
}

fn check_step_values(
    m: usize,
    roles: &[Role],
    tensors: &BTreeMap<String, Tensor>,
) -> Result<(), Error> {
    for &role in roles {
        match role {
            Role::RegressionWeight => {
                let w = f32s(tensors, m, role)?;
                let norm2: f64 = w.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
                if norm2 == 0.0 {
                    return Err(Error::invalid_value(format!(
                        "tensor {:?}: ‖w‖² = 0 (the regression direction is undefined)",
                        tensor_name(m, role)
                    )));
                }
            }
            Role::PlanDense | Role::PlanQ | Role::PlanR | Role::PlanValues => {
                let v = f32s(tensors, m, role)?;
                if let Some(i) = v.iter().position(|&x| x < 0.0) {
                    return Err(Error::invalid_value(format!(
                        "tensor {:?}: plan entry {} is negative ({})",
                        tensor_name(m, role),
                        describe_index(get(tensors, m, role)?.shape(), i),
                        v[i]
                    )));
                }
            }
            Role::PlanG => {
                let v = f32s(tensors, m, role)?;
                if let Some(i) = v.iter().position(|&x| x <= 0.0) {
                    return Err(Error::invalid_value(format!(
                        "tensor {:?}: entry [{i}] is {} (must be > 0)",
                        tensor_name(m, role),
                        v[i]
                    )));
                }
            }
            Role::PlanRows | Role::PlanCols => {
                let bound = if role == Role::PlanRows {
                    rows_of(tensors, m, Role::Source)?
                } else {
                    rows_of(tensors, m, Role::Target)?
                };
                let v = i64s(tensors, m, role)?;
                if let Some(i) = v
                    .iter()
                    .position(|&x| usize::try_from(x).map_or(true, |x| x >= bound))
                {
                    return Err(Error::invalid_value(format!(
                        "tensor {:?}: index [{i}] = {} is outside [0, {bound})",
                        tensor_name(m, role),
                        v[i]
                    )));
                }
            }
            _ => {}
        }
        // Row mass, once the last plan tensor of the step has passed.
        if matches!(role, Role::PlanDense | Role::PlanG | Role::PlanValues) {
            let mass = row_mass(m, role, tensors)?;
            if let Some(i) = mass.iter().position(|&s| s == 0.0) {
                return Err(Error::invalid_value(format!(
                    "step {m}: source row {i} has plan mass Σ_j P_ij = 0"
                )));
            }
        }
    }
    Ok(())
}

/// Σ_j P_ij for every source row, in f64.
fn row_mass(m: usize, last: Role, tensors: &BTreeMap<String, Tensor>) -> Result<Vec<f64>, Error> {
    let n = rows_of(tensors, m, Role::Source)?;
    let k = rows_of(tensors, m, Role::Target)?;
    let mut mass = vec![0.0f64; n];
    match last {
        Role::PlanDense => {
            let p = f32s(tensors, m, Role::PlanDense)?;
            if k > 0 {
                for (s, row) in mass.iter_mut().zip(p.chunks_exact(k)) {
                    *s = row.iter().map(|&v| f64::from(v)).sum();
                }
            }
        }
        Role::PlanG => {
            let (q, r, g) = (
                f32s(tensors, m, Role::PlanQ)?,
                f32s(tensors, m, Role::PlanR)?,
                f32s(tensors, m, Role::PlanG)?,
            );
            let rank = g.len();
            let mut col = vec![0.0f64; rank];
            if rank > 0 {
                for row in r.chunks_exact(rank) {
                    for (c, &v) in col.iter_mut().zip(row) {
                        *c += f64::from(v);
                    }
                }
                for (c, &gl) in col.iter_mut().zip(g) {
                    *c /= f64::from(gl);
                }
                for (s, row) in mass.iter_mut().zip(q.chunks_exact(rank)) {
                    *s = row.iter().zip(&col).map(|(&a, &b)| f64::from(a) * b).sum();
                }
            }
        }
        _ => {
            let (rows, vals) = (
                i64s(tensors, m, Role::PlanRows)?,
                f32s(tensors, m, Role::PlanValues)?,
            );
            for (&i, &v) in rows.iter().zip(vals) {
                if let Some(s) = usize::try_from(i).ok().and_then(|i| mass.get_mut(i)) {
                    *s += f64::from(v);
                }
            }
        }
    }
    Ok(mass)
}

/// Deep validation (§4.4): when a plan and target samples are stored, the images must equal
/// the barycentric projection B_i = Σ_j P_ij t_j / Σ_j P_ij (computed in f64) within
/// |Y_ij − B_ij| ≤ ε(1 + |B_ij|), ε = 1e-4 (F32 images), 1e-3 (F16), 8e-3 (BF16).
pub fn check_deep(manifest: &Manifest, tensors: &BTreeMap<String, Tensor>) -> Result<(), Error> {
    let Some(map) = manifest
        .map
        .as_ref()
        .filter(|_| manifest.method == Method::Dimas)
    else {
        return Ok(());
    };
    if map.plan == Plan::None || !map.target_samples {
        return Ok(());
    }
    let d = usize::try_from(manifest.target.hidden_size)
        .map_err(|_| Error::limit_exceeded("hidden size does not fit in memory"))?;
    let steps = usize::try_from(manifest.target.num_steps)
        .map_err(|_| Error::limit_exceeded("num_steps does not fit in memory"))?;
    for m in 0..steps {
        let image_t = get(tensors, m, Role::Image)?;
        let eps = match image_t.dtype() {
            Dtype::F16 => 1e-3,
            Dtype::BF16 => 8e-3,
            _ => 1e-4,
        };
        let image = f32s(tensors, m, Role::Image)?;
        let target = f32s(tensors, m, Role::Target)?;
        let n = rows_of(tensors, m, Role::Source)?;
        let k = rows_of(tensors, m, Role::Target)?;
        let last = match map.plan {
            Plan::Dense => Role::PlanDense,
            Plan::LowRank => Role::PlanG,
            _ => Role::PlanValues,
        };
        let mass = row_mass(m, last, tensors)?;
        let target64: Vec<f64> = target.iter().map(|&v| f64::from(v)).collect();
        let t_mat = MatRef::from_row_major_slice(&target64, k, d);
        // Process source rows in blocks to bound memory: B_block = P_block · T.
        const BLOCK: usize = 256;
        let mut bary = vec![0.0f64; BLOCK.min(n) * d];
        match map.plan {
            Plan::Dense | Plan::LowRank => {
                // For low-rank, P = Q diag(1/g) Rᵀ: precompute W = diag(1/g) Rᵀ T (r × d).
                let low_rank = if map.plan == Plan::LowRank {
                    let (q, r, g) = (
                        f32s(tensors, m, Role::PlanQ)?,
                        f32s(tensors, m, Role::PlanR)?,
                        f32s(tensors, m, Role::PlanG)?,
                    );
                    let rank = g.len();
                    let r64: Vec<f64> = r.iter().map(|&v| f64::from(v)).collect();
                    let mut w = vec![0.0f64; rank * d];
                    faer::linalg::matmul::matmul(
                        MatMut::from_row_major_slice_mut(&mut w, rank, d),
                        Accum::Replace,
                        MatRef::from_row_major_slice(&r64, k, rank).transpose(),
                        t_mat,
                        1.0,
                        Par::Seq,
                    );
                    for (row, &gl) in w.chunks_exact_mut(d.max(1)).zip(g) {
                        let inv = 1.0 / f64::from(gl);
                        row.iter_mut().for_each(|v| *v *= inv);
                    }
                    Some((q, rank, w))
                } else {
                    None
                };
                let dense = if low_rank.is_none() {
                    Some(f32s(tensors, m, Role::PlanDense)?)
                } else {
                    None
                };
                let mut start = 0;
                while start < n {
                    let rows = BLOCK.min(n - start);
                    let bad =
                        || Error::shape_mismatch(format!("step {m}: plan shape inconsistent"));
                    let out_slice = bary.get_mut(..rows * d).ok_or_else(bad)?;
                    let out = MatMut::from_row_major_slice_mut(out_slice, rows, d);
                    if let Some((q, rank, w)) = &low_rank {
                        let qb: Vec<f64> = q
                            .get(start * rank..(start + rows) * rank)
                            .ok_or_else(bad)?
                            .iter()
                            .map(|&v| f64::from(v))
                            .collect();
                        faer::linalg::matmul::matmul(
                            out,
                            Accum::Replace,
                            MatRef::from_row_major_slice(&qb, rows, *rank),
                            MatRef::from_row_major_slice(w, *rank, d),
                            1.0,
                            Par::Seq,
                        );
                    } else if let Some(p) = dense {
                        let pb: Vec<f64> = p
                            .get(start * k..(start + rows) * k)
                            .ok_or_else(bad)?
                            .iter()
                            .map(|&v| f64::from(v))
                            .collect();
                        faer::linalg::matmul::matmul(
                            out,
                            Accum::Replace,
                            MatRef::from_row_major_slice(&pb, rows, k),
                            t_mat,
                            1.0,
                            Par::Seq,
                        );
                    }
                    compare_block(m, start, rows, d, eps, &bary, image, &mass)?;
                    start += rows;
                }
            }
            _ => {
                let rows_idx = i64s(tensors, m, Role::PlanRows)?;
                let cols_idx = i64s(tensors, m, Role::PlanCols)?;
                let vals = f32s(tensors, m, Role::PlanValues)?;
                let mut full = vec![0.0f64; n * d];
                for ((&i, &j), &v) in rows_idx.iter().zip(cols_idx).zip(vals) {
                    let (Ok(i), Ok(j)) = (usize::try_from(i), usize::try_from(j)) else {
                        continue;
                    };
                    let (Some(dst), Some(src)) = (
                        full.get_mut(i * d..(i + 1) * d),
                        target64.get(j * d..(j + 1) * d),
                    ) else {
                        continue;
                    };
                    let v = f64::from(v);
                    for (a, &b) in dst.iter_mut().zip(src) {
                        *a += v * b;
                    }
                }
                compare_block(m, 0, n, d, eps, &full, image, &mass)?;
            }
        }
    }
    Ok(())
}

// The negated comparison is deliberate: NaN must fail.
#[allow(clippy::too_many_arguments, clippy::neg_cmp_op_on_partial_ord)]
fn compare_block(
    m: usize,
    start: usize,
    rows: usize,
    d: usize,
    eps: f64,
    weighted: &[f64],
    image: &[f32],
    mass: &[f64],
) -> Result<(), Error> {
    for r in 0..rows {
        let i = start + r;
        let s = mass.get(i).copied().unwrap_or(0.0);
        let (Some(b_row), Some(y_row)) = (
            weighted.get(r * d..(r + 1) * d),
            image.get(i * d..(i + 1) * d),
        ) else {
            return Err(Error::image_mismatch(format!(
                "step {m}: row {i} out of range"
            )));
        };
        for (j, (&w, &y)) in b_row.iter().zip(y_row).enumerate() {
            let b = w / s;
            let y = f64::from(y);
            if !((y - b).abs() <= eps * (1.0 + b.abs())) {
                return Err(Error::image_mismatch(format!(
                    "tensor \"steps.{m}.image\": element [{i}, {j}] is {y}, the barycentric projection of the plan gives {b} (tolerance {eps}·(1 + |B|))"
                )));
            }
        }
    }
    Ok(())
}

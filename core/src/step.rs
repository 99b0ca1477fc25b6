//! The typed steps of a validated artifact: the §4.1 table as Rust types.
//!
//! After [`crate::Artifact::from_bytes`] has run §4.3, every step is one of these values, so
//! code that reads an artifact (the runtime, deep validation, tools) never looks a tensor up by
//! name and never handles a tensor that validation has already ruled out.

use crate::layout::{Role, tensor_name};
use crate::tensor::{Matrix, Tensor};

/// One flow-matching step m: its gate (§6.2) and its map (§6.4).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// `gate.weight`, `gate.bias`, `gate.platt`.
    pub gate: LinearGate,
    /// The method's tensors.
    pub map: StepMap,
}

/// The linear gate of a step (`gate.kind = linear`). Named apart from [`crate::manifest::Gate`],
/// which holds the manifest's gate settings (threshold, calibration, aggregation).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGate {
    /// `gate.weight` `[d]`.
    pub weight: Vec<f32>,
    /// `gate.bias` `[1]`.
    pub bias: f32,
    /// `gate.platt` `[2]`, iff `gate.calibration = platt`.
    pub platt: Option<Platt>,
}

/// Platt scaling σ(A·s + B) of the gate score s (§6.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Platt {
    /// A.
    pub a: f32,
    /// B.
    pub b: f32,
}

/// The map of a step, by `method`.
#[derive(Debug, Clone, PartialEq)]
// One value per step, built once and never moved on the apply path; boxing would only add an
// indirection to every DiMaS access.
#[allow(clippy::large_enum_variant)]
pub enum StepMap {
    /// `dimas`: nearest source row → its image (§6.4).
    Dimas {
        /// `source` `[n, d]`.
        source: Matrix,
        /// `image` `[n, d]`.
        image: Matrix,
        /// `target` `[k, d]` and the plan, iff `map.target_samples` (a plan needs targets, §4.1).
        target: Option<TargetSamples>,
    },
    /// `mean-difference`: h + α·δ.
    MeanDifference {
        /// `shift` `[d]`.
        shift: Vec<f32>,
    },
    /// `regression`: moves the predicted feature towards s*.
    Regression {
        /// `regression.weight` `[d]` (‖w‖² > 0).
        weight: Vec<f32>,
        /// `regression.bias`.
        bias: f32,
        /// `regression.target` s*.
        target: f32,
    },
}

/// Stored target samples of a DiMaS step and, when `map.plan ≠ none`, the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSamples {
    /// `target` `[k, d]`.
    pub samples: Matrix,
    /// The stored plan (source rows × target columns).
    pub plan: Option<StoredPlan>,
}

/// A stored transport plan P `[n, k]` (§4.1).
#[derive(Debug, Clone, PartialEq)]
pub enum StoredPlan {
    /// `plan.dense` `[n, k]`.
    Dense(Matrix),
    /// P = Q diag(1/g) Rᵀ.
    LowRank {
        /// `plan.q` `[n, r]`.
        q: Matrix,
        /// `plan.r` `[k, r]`.
        r: Matrix,
        /// `plan.g` `[r]` (entries > 0).
        g: Vec<f32>,
    },
    /// Triples (i, j, P_ij); duplicates sum.
    Sparse {
        /// `plan.rows` `[z]`, in [0, n).
        rows: Vec<i64>,
        /// `plan.cols` `[z]`, in [0, k).
        cols: Vec<i64>,
        /// `plan.values` `[z]`.
        values: Vec<f32>,
    },
}

fn vector(values: &[f32]) -> Tensor {
    Tensor::f32_vector(values)
}

impl Step {
    /// The step's tensors in §4.1 table order, with their name suffix (`gate.weight`, …). The
    /// sample matrices are shared, not copied.
    pub fn tensors(&self) -> Vec<(&'static str, Tensor)> {
        self.roles()
            .into_iter()
            .map(|(role, t)| (role.suffix(), t))
            .collect()
    }

    /// The step's tensors under their full names `steps.{m}.…`, in table order.
    pub(crate) fn named_tensors(&self, m: usize) -> impl Iterator<Item = (String, Tensor)> + '_ {
        self.roles()
            .into_iter()
            .map(move |(role, t)| (tensor_name(m, role), t))
    }

    fn roles(&self) -> Vec<(Role, Tensor)> {
        let g = &self.gate;
        let mut out = vec![
            (Role::GateWeight, vector(&g.weight)),
            (Role::GateBias, vector(&[g.bias])),
        ];
        if let Some(p) = g.platt {
            out.push((Role::GatePlatt, vector(&[p.a, p.b])));
        }
        match &self.map {
            StepMap::Dimas {
                source,
                image,
                target,
            } => {
                out.push((Role::Source, source.to_tensor()));
                out.push((Role::Image, image.to_tensor()));
                if let Some(t) = target {
                    out.push((Role::Target, t.samples.to_tensor()));
                    match &t.plan {
                        None => {}
                        Some(StoredPlan::Dense(p)) => out.push((Role::PlanDense, p.to_tensor())),
                        Some(StoredPlan::LowRank { q, r, g }) => out.extend([
                            (Role::PlanQ, q.to_tensor()),
                            (Role::PlanR, r.to_tensor()),
                            (Role::PlanG, vector(g)),
                        ]),
                        Some(StoredPlan::Sparse { rows, cols, values }) => out.extend([
                            (Role::PlanRows, Tensor::i64_vector(rows)),
                            (Role::PlanCols, Tensor::i64_vector(cols)),
                            (Role::PlanValues, vector(values)),
                        ]),
                    }
                }
            }
            StepMap::MeanDifference { shift } => out.push((Role::Shift, vector(shift))),
            StepMap::Regression {
                weight,
                bias,
                target,
            } => out.extend([
                (Role::RegressionWeight, vector(weight)),
                (Role::RegressionBias, vector(&[*bias])),
                (Role::RegressionTarget, vector(&[*target])),
            ]),
        }
        out
    }

    /// n, the number of source rows (DiMaS only).
    pub fn source_rows(&self) -> Option<usize> {
        match &self.map {
            StepMap::Dimas { source, .. } => Some(source.rows()),
            _ => None,
        }
    }
}

//! The tensor layout of spec §4.1: which tensor roles a step has and how they are named.
//!
//! [`crate::validate`] reads this table (in its order) and [`crate::step::Step::tensors`] and
//! [`crate::builder`] write it.

/// A tensor role of the §4.1 table, in table order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Role {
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
    pub(crate) const fn suffix(self) -> &'static str {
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

    /// `source`, `image` or `target`: the tensors that may be F16/BF16 (§4.2).
    pub(crate) const fn is_sample_matrix(self) -> bool {
        matches!(self, Role::Source | Role::Image | Role::Target)
    }
}

/// The full tensor name `steps.{m}.{suffix}`.
pub(crate) fn tensor_name(step: usize, role: Role) -> String {
    format!("steps.{step}.{}", role.suffix())
}

//! Native optimal-transport solvers for fitting steermap artifacts (exporter side).
//!
//! The runtime (`steermap`) only applies stored transport; this crate computes it. Every solver
//! takes the two sample clouds (rows = source, cols = target), squared-Euclidean cost, and
//! returns the plan in the form the format stores (spec §4.1): sparse for exact OT, dense for
//! Sinkhorn, factored (Q, R, g) for low-rank Sinkhorn.

pub mod barycentric;
pub mod cost;
mod error;
pub mod exact;
mod fastmath;
pub mod gate;
pub mod lowrank;
mod par;
pub mod prof;
pub mod sinkhorn;
pub mod stats;

pub use barycentric::{barycentric_dense, barycentric_sparse};
pub use cost::{Mat, sqeuclidean_cost};
pub use error::{OtError, Result};
pub use exact::{Algorithm, ExactOptions, ExactSolution, SparsePlan, emd};
pub use sinkhorn::{SinkhornOptions, SinkhornSolution, sinkhorn};
pub use stats::median;

//! Errors of the solvers, each with a stable code (the exporter's `ExportError` codes).

/// A solver failure. `code()` is the exporter's stable error code.
#[derive(Debug, thiserror::Error)]
pub enum OtError {
    /// Shapes, weights or parameters a solver cannot accept (empty clouds, mismatched `d`,
    /// negative or non-finite weights, `reg <= 0`, ...).
    #[error("{0}")]
    InvalidArgument(String),
    /// The solver ran but produced no usable plan (numerical breakdown, infeasible problem).
    #[error("{0}")]
    SolverFailed(String),
}

impl OtError {
    /// The stable code, as the exporter reports it.
    pub fn code(&self) -> &'static str {
        match self {
            OtError::InvalidArgument(_) => "invalid_argument",
            OtError::SolverFailed(_) => "solver_failed",
        }
    }
}

/// Result of a solver.
pub type Result<T> = std::result::Result<T, OtError>;

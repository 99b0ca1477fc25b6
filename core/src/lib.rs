#![doc = include_str!("../README.md")]
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::panic))]

// Public: the artifact model, the runtime and their vocabulary.
pub mod artifact;
pub mod builder;
pub mod error;
pub mod limits;
pub mod manifest;
pub mod runtime;
pub mod step;
pub mod tensor;

// Conformance runner (§10): a test harness, so only for those who ask for it.
#[cfg(feature = "conformance")]
pub mod conformance;

// Seeded synthetic artifacts for benchmarks and tests.
#[cfg(feature = "synth")]
pub mod synth;

// The nearest-neighbour index is an implementation detail of the runtime; public only so the
// benchmark and the exactness tests can drive each strategy.
#[doc(hidden)]
pub mod nn;

// Internals: the container (§2), the §4.1 layout, the §4.3 checks and §4.4 deep validation.
mod container;
mod deep;
mod json;
mod layout;
mod validate;

pub use artifact::Artifact;
pub use builder::ArtifactBuilder;
pub use container::write_safetensors;
pub use error::{Error, ErrorCode};
pub use limits::Limits;
pub use manifest::Manifest;
pub use runtime::{GateScore, Prepared, Scratch, Steerer};
pub use step::{LinearGate, Platt, Step, StepMap, StoredPlan, TargetSamples};
pub use tensor::{Dtype, Matrix, Tensor, TensorData, f32s_from_le};

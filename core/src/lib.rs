#![doc = include_str!("../README.md")]
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::panic))]

pub mod artifact;
pub mod builder;
pub mod conformance;
pub mod container;
pub mod error;
pub mod limits;
pub mod manifest;
pub mod nn;
pub mod runtime;
pub mod tensor;
pub mod validate;

pub use artifact::{Artifact, StepRef};
pub use builder::ArtifactBuilder;
pub use error::{Error, ErrorCode};
pub use limits::Limits;
pub use manifest::Manifest;
pub use runtime::Steerer;
pub use tensor::{Dtype, Tensor, TensorData};

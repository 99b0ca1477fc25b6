//! [`Artifact`]: a validated manifest plus the decoded tensors of every step.

use std::collections::BTreeMap;

use crate::container::{self, Container};
use crate::error::Error;
use crate::limits::Limits;
use crate::manifest::Manifest;
use crate::tensor::Tensor;
use crate::validate::{self, Role};

/// A fully validated steering artifact (spec §2–§4.3): its manifest and the decoded tensors of
/// §4.1 (F16/BF16 converted exactly to f32; unknown tensors dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct Artifact {
    manifest: Manifest,
    tensors: BTreeMap<String, Tensor>,
    tokens: Vec<usize>,
    hidden_size: usize,
    num_steps: usize,
}

/// Borrowed view of one step's tensors.
#[derive(Debug, Clone, Copy)]
pub struct StepRef<'a> {
    /// `gate.weight` `[d]`.
    pub gate_weight: &'a [f32],
    /// `gate.bias`.
    pub gate_bias: f32,
    /// `gate.platt` (A, B), when calibrated.
    pub gate_platt: Option<(f32, f32)>,
    /// `source` `[n, d]` (DiMaS).
    pub source: Option<&'a Tensor>,
    /// `image` `[n, d]` (DiMaS).
    pub image: Option<&'a Tensor>,
    /// `target` `[k, d]` (DiMaS with target samples).
    pub target: Option<&'a Tensor>,
    /// `shift` `[d]` (mean-difference).
    pub shift: Option<&'a [f32]>,
    /// `regression.weight` `[d]`, `regression.bias`, `regression.target` (regression).
    pub regression: Option<(&'a [f32], f32, f32)>,
}

impl Artifact {
    /// Reads and fully validates (§2, §3, §4.3) an artifact with the default limits of §7.
    pub fn from_bytes(bytes: &[u8]) -> Result<Artifact, Error> {
        Artifact::from_bytes_with_limits(bytes, &Limits::default())
    }

    /// Reads and fully validates an artifact with the given limits.
    pub fn from_bytes_with_limits(bytes: &[u8], limits: &Limits) -> Result<Artifact, Error> {
        let container = Container::parse(bytes, limits)?;
        let manifest = Manifest::parse(container.manifest_str()?, limits)?;
        let tensors = validate::check_tensors(&manifest, &container, limits)?;
        Artifact::assemble(manifest, tensors)
    }

    /// Builds an artifact from a manifest and tensors (names as in §4.1), validating it exactly
    /// as a reader would (the parts are written and read back with default limits).
    pub fn from_parts(
        manifest: Manifest,
        tensors: impl IntoIterator<Item = (String, Tensor)>,
    ) -> Result<Artifact, Error> {
        let tensors: BTreeMap<String, Tensor> = tensors.into_iter().collect();
        let json = manifest.to_canonical_json()?;
        let bytes = container::write(&json, tensors.iter().map(|(k, v)| (k.as_str(), v)))?;
        Artifact::from_bytes(&bytes)
    }

    fn assemble(manifest: Manifest, tensors: BTreeMap<String, Tensor>) -> Result<Artifact, Error> {
        let too_big = |what: &str| Error::limit_exceeded(format!("{what} does not fit in memory"));
        let tokens = manifest
            .target
            .tokens
            .iter()
            .map(|&t| usize::try_from(t).map_err(|_| too_big("a token index")))
            .collect::<Result<Vec<_>, _>>()?;
        let hidden_size =
            usize::try_from(manifest.target.hidden_size).map_err(|_| too_big("hidden_size"))?;
        let num_steps =
            usize::try_from(manifest.target.num_steps).map_err(|_| too_big("num_steps"))?;
        Ok(Artifact {
            manifest,
            tensors,
            tokens,
            hidden_size,
            num_steps,
        })
    }

    /// Deep validation (§4.4): stored images equal the barycentric projection of the stored
    /// plan; `image_mismatch` otherwise. A no-op without plan or target samples.
    pub fn validate_deep(&self) -> Result<(), Error> {
        validate::check_deep(&self.manifest, &self.tensors)
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The canonical manifest JSON (§9): compact, sorted keys.
    pub fn manifest_json(&self) -> String {
        // A parsed manifest only holds finite numbers, so this cannot fail.
        self.manifest.to_canonical_json().unwrap_or_default()
    }

    /// Writes the artifact deterministically (§9): the same artifact always gives the same bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, Error> {
        let json = self.manifest.to_canonical_json()?;
        container::write(&json, self.tensors.iter().map(|(k, v)| (k.as_str(), v)))
    }

    /// d.
    pub fn hidden_size(&self) -> usize {
        self.hidden_size
    }

    /// M.
    pub fn num_steps(&self) -> usize {
        self.num_steps
    }

    /// The selected tokens T.
    pub fn tokens(&self) -> &[usize] {
        &self.tokens
    }

    /// Every stored (§4.1) tensor, by name.
    pub fn tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.tensors
    }

    /// One tensor by full name, e.g. `steps.0.source`.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    fn role(&self, step: usize, role: Role) -> Option<&Tensor> {
        self.tensors.get(&validate::tensor_name(step, role))
    }

    fn scalar(&self, step: usize, role: Role, i: usize) -> Option<f32> {
        self.role(step, role)?.as_f32()?.get(i).copied()
    }

    /// The tensors of step `m` (`None` when m ≥ M).
    pub fn step(&self, m: usize) -> Option<StepRef<'_>> {
        if m >= self.num_steps {
            return None;
        }
        let gate_weight = self.role(m, Role::GateWeight)?.as_f32()?;
        let gate_bias = self.scalar(m, Role::GateBias, 0)?;
        let gate_platt = match (
            self.scalar(m, Role::GatePlatt, 0),
            self.scalar(m, Role::GatePlatt, 1),
        ) {
            (Some(a), Some(b)) => Some((a, b)),
            _ => None,
        };
        let regression = match (
            self.role(m, Role::RegressionWeight)
                .and_then(Tensor::as_f32),
            self.scalar(m, Role::RegressionBias, 0),
            self.scalar(m, Role::RegressionTarget, 0),
        ) {
            (Some(w), Some(b), Some(t)) => Some((w, b, t)),
            _ => None,
        };
        Some(StepRef {
            gate_weight,
            gate_bias,
            gate_platt,
            source: self.role(m, Role::Source),
            image: self.role(m, Role::Image),
            target: self.role(m, Role::Target),
            shift: self.role(m, Role::Shift).and_then(Tensor::as_f32),
            regression,
        })
    }
}

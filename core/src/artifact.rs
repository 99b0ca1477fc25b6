//! [`Artifact`]: a validated manifest plus the typed steps.

use crate::container::{self, Container};
use crate::error::Error;
use crate::limits::Limits;
use crate::manifest::Manifest;
use crate::step::Step;
use crate::tensor::Tensor;
use crate::{deep, validate};

/// A fully validated steering artifact (spec §2–§4.3): its manifest and one typed [`Step`] per
/// flow-matching step (F16/BF16 converted exactly to f32; unknown tensors dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct Artifact {
    manifest: Manifest,
    steps: Vec<Step>,
    tokens: Vec<usize>,
    hidden_size: usize,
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
        let steps = validate::check(&manifest, &container, limits)?;
        let too_big = |what: &str| Error::limit_exceeded(format!("{what} does not fit in memory"));
        let tokens = manifest
            .target
            .tokens
            .iter()
            .map(|&t| usize::try_from(t).map_err(|_| too_big("a token index")))
            .collect::<Result<Vec<_>, _>>()?;
        let hidden_size =
            usize::try_from(manifest.target.hidden_size).map_err(|_| too_big("hidden_size"))?;
        Ok(Artifact {
            manifest,
            steps,
            tokens,
            hidden_size,
        })
    }

    /// Builds an artifact from a manifest and tensors (names as in §4.1), validating it exactly
    /// as a reader would (the parts are written and read back with default limits).
    pub fn from_parts(
        manifest: Manifest,
        tensors: impl IntoIterator<Item = (String, Tensor)>,
    ) -> Result<Artifact, Error> {
        let json = manifest.to_canonical_json()?;
        let bytes = container::write(&json, tensors)?;
        Artifact::from_bytes(&bytes)
    }

    /// Deep validation (§4.4): stored images equal the barycentric projection of the stored
    /// plan; `image_mismatch` otherwise. A no-op without plan or target samples.
    pub fn validate_deep(&self) -> Result<(), Error> {
        deep::check_deep(&self.steps)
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
        container::write(&json, self.named_tensors())
    }

    /// d.
    pub fn hidden_size(&self) -> usize {
        self.hidden_size
    }

    /// M.
    pub fn num_steps(&self) -> usize {
        self.steps.len()
    }

    /// The selected tokens T.
    pub fn tokens(&self) -> &[usize] {
        &self.tokens
    }

    /// The steps, m = 0..M−1.
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }

    /// Every stored (§4.1) tensor under its full name (`steps.{m}.source`, …), step by step in
    /// table order. Sample matrices are shared with the artifact, not copied.
    pub fn named_tensors(&self) -> impl Iterator<Item = (String, Tensor)> + '_ {
        self.steps
            .iter()
            .enumerate()
            .flat_map(|(m, step)| step.named_tensors(m))
    }
}

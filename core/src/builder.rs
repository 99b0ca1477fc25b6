//! [`ArtifactBuilder`]: construct artifacts in Rust (tests, benchmarks, converters).

use std::collections::BTreeMap;

use serde_json::{Map, Value};

use crate::artifact::Artifact;
use crate::container;
use crate::error::Error;
use crate::layout::{Role, tensor_name};
use crate::manifest::{
    ActivationDtype, Aggregation, Calibration, Direction, FORMAT, FORMAT_VERSION, Feature, Gate,
    GateKind, Manifest, MapConfig, Method, Plan, Target,
};
use crate::tensor::{Dtype, Tensor};

/// Builds an artifact step by step. [`ArtifactBuilder::build`] validates it exactly as a reader
/// would; [`ArtifactBuilder::to_bytes_unchecked`] writes whatever was put in (for producing
/// invalid files in tests).
#[derive(Debug, Clone)]
pub struct ArtifactBuilder {
    manifest: Manifest,
    tensors: BTreeMap<String, Tensor>,
    errors: Vec<Error>,
}

impl ArtifactBuilder {
    /// A builder with a complete default manifest: feature `speed` (τ = 0.2, `decrease`),
    /// α = 0.5, gate `linear`/`none`/0.5/`per-token`, for DiMaS `map.plan = none` without target
    /// samples, provenance `{"exporter": "steermap-rs"}`.
    pub fn new(method: Method, hidden_size: usize, num_steps: usize, tokens: &[usize]) -> Self {
        let mut provenance = Map::new();
        provenance.insert("exporter".into(), Value::String("steermap-rs".into()));
        let manifest = Manifest {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION.into(),
            requires: Vec::new(),
            target: Target {
                policy_id: "test/policy".into(),
                policy_type: "smolvla".into(),
                hook: "model.vlm_with_expert.lm_expert.layers.14".into(),
                layer: Some(14),
                hidden_size: hidden_size as u64,
                num_steps: num_steps as u64,
                tokens: tokens.iter().map(|&t| t as u64).collect(),
                activation_dtype: ActivationDtype::F32,
            },
            feature: Feature {
                name: "speed".into(),
                definition: None,
                tau: 0.2,
                q_low: 0.1,
                q_high: 0.9,
                direction: Direction::Decrease,
            },
            method,
            alpha: 0.5,
            gate: Gate {
                kind: GateKind::Linear,
                calibration: Calibration::None,
                threshold: 0.5,
                aggregation: Aggregation::PerToken,
            },
            map: (method == Method::Dimas).then_some(MapConfig {
                plan: Plan::None,
                target_samples: false,
            }),
            provenance,
        };
        ArtifactBuilder {
            manifest,
            tensors: BTreeMap::new(),
            errors: Vec::new(),
        }
    }

    /// Mutable access to the manifest.
    pub fn manifest_mut(&mut self) -> &mut Manifest {
        &mut self.manifest
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    fn put(&mut self, step: usize, role: Role, t: Result<Tensor, Error>) -> &mut Self {
        match t {
            Ok(t) => {
                self.tensors.insert(tensor_name(step, role), t);
            }
            Err(e) => self.errors.push(e),
        }
        self
    }

    /// Adds any tensor by full name.
    pub fn tensor(&mut self, name: impl Into<String>, t: Tensor) -> &mut Self {
        self.tensors.insert(name.into(), t);
        self
    }

    /// Removes a tensor by full name.
    pub fn remove(&mut self, name: &str) -> Option<Tensor> {
        self.tensors.remove(name)
    }

    /// `gate.weight` and `gate.bias` of a step.
    pub fn gate(&mut self, step: usize, weight: Vec<f32>, bias: f32) -> &mut Self {
        let d = weight.len();
        self.put(step, Role::GateWeight, Tensor::f32(vec![d], weight));
        self.put(step, Role::GateBias, Tensor::f32(vec![1], vec![bias]))
    }

    /// `gate.platt` (A, B) of a step (set `gate.calibration = platt` in the manifest).
    pub fn platt(&mut self, step: usize, a: f32, b: f32) -> &mut Self {
        self.put(step, Role::GatePlatt, Tensor::f32(vec![2], vec![a, b]))
    }

    /// DiMaS `source` and `image` (`[n, d]` row-major, F32).
    pub fn dimas(&mut self, step: usize, source: Vec<f32>, image: Vec<f32>) -> &mut Self {
        self.dimas_dtype(step, Dtype::F32, source, image)
    }

    /// DiMaS `source` and `image` stored as `dtype` (F16/BF16 need `half-precision`).
    pub fn dimas_dtype(
        &mut self,
        step: usize,
        dtype: Dtype,
        source: Vec<f32>,
        image: Vec<f32>,
    ) -> &mut Self {
        let d = self.d();
        let n = source.len().checked_div(d).unwrap_or(0);
        let ni = image.len().checked_div(d).unwrap_or(0);
        self.put(step, Role::Source, Tensor::float(dtype, vec![n, d], source));
        self.put(step, Role::Image, Tensor::float(dtype, vec![ni, d], image))
    }

    /// DiMaS `target` (`[k, d]` row-major).
    pub fn target_samples(&mut self, step: usize, dtype: Dtype, target: Vec<f32>) -> &mut Self {
        let d = self.d();
        let k = target.len().checked_div(d).unwrap_or(0);
        self.put(step, Role::Target, Tensor::float(dtype, vec![k, d], target))
    }

    /// Dense plan `[n, k]`.
    pub fn plan_dense(&mut self, step: usize, n: usize, k: usize, p: Vec<f32>) -> &mut Self {
        self.put(step, Role::PlanDense, Tensor::f32(vec![n, k], p))
    }

    /// Low-rank plan P = Q diag(1/g) Rᵀ.
    pub fn plan_low_rank(
        &mut self,
        step: usize,
        n: usize,
        k: usize,
        q: Vec<f32>,
        r: Vec<f32>,
        g: Vec<f32>,
    ) -> &mut Self {
        let rank = g.len();
        self.put(step, Role::PlanQ, Tensor::f32(vec![n, rank], q));
        self.put(step, Role::PlanR, Tensor::f32(vec![k, rank], r));
        self.put(step, Role::PlanG, Tensor::f32(vec![rank], g))
    }

    /// Sparse plan triples.
    pub fn plan_sparse(
        &mut self,
        step: usize,
        rows: Vec<i64>,
        cols: Vec<i64>,
        values: Vec<f32>,
    ) -> &mut Self {
        let (zr, zc, zv) = (rows.len(), cols.len(), values.len());
        self.put(step, Role::PlanRows, Tensor::i64(vec![zr], rows));
        self.put(step, Role::PlanCols, Tensor::i64(vec![zc], cols));
        self.put(step, Role::PlanValues, Tensor::f32(vec![zv], values))
    }

    /// Mean-difference `shift` `[d]`.
    pub fn shift(&mut self, step: usize, delta: Vec<f32>) -> &mut Self {
        let d = delta.len();
        self.put(step, Role::Shift, Tensor::f32(vec![d], delta))
    }

    /// Regression `weight` `[d]`, `bias`, `target` s*.
    pub fn regression(
        &mut self,
        step: usize,
        weight: Vec<f32>,
        bias: f32,
        s_star: f32,
    ) -> &mut Self {
        let d = weight.len();
        self.put(step, Role::RegressionWeight, Tensor::f32(vec![d], weight));
        self.put(step, Role::RegressionBias, Tensor::f32(vec![1], vec![bias]));
        self.put(
            step,
            Role::RegressionTarget,
            Tensor::f32(vec![1], vec![s_star]),
        )
    }

    fn d(&self) -> usize {
        usize::try_from(self.manifest.target.hidden_size).unwrap_or(0)
    }

    fn first_error(&self) -> Result<(), Error> {
        match self.errors.first() {
            Some(e) => Err(e.clone()),
            None => Ok(()),
        }
    }

    /// Writes the manifest and tensors as they are, without validation.
    pub fn to_bytes_unchecked(&self) -> Result<Vec<u8>, Error> {
        self.first_error()?;
        let json = self.manifest.to_canonical_json()?;
        container::write(&json, self.tensors.iter().map(|(k, v)| (k.as_str(), v)))
    }

    /// Validates and returns the artifact (as [`Artifact::from_parts`]).
    pub fn build(&self) -> Result<Artifact, Error> {
        self.first_error()?;
        Artifact::from_parts(self.manifest.clone(), self.tensors.clone())
    }
}

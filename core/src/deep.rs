//! Deep validation (spec §4.4): stored images equal the barycentric projection of the stored
//! plan. Linear algebra in f64 with faer; a no-op for steps without plan and target samples.

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::Error;
use crate::step::{Step, StepMap, StoredPlan, TargetSamples};
use crate::tensor::{Dtype, Matrix};
use crate::validate::row_mass;

/// Source rows per GEMM block, to bound memory: B_block = P_block · T.
const BLOCK: usize = 256;

/// When a plan and target samples are stored, the images must equal the barycentric projection
/// B_i = Σ_j P_ij t_j / Σ_j P_ij (computed in f64) within |Y_ij − B_ij| ≤ ε(1 + |B_ij|),
/// ε = 1e-4 (F32 images), 1e-3 (F16), 8e-3 (BF16); `image_mismatch` otherwise.
pub(crate) fn check_deep(steps: &[Step]) -> Result<(), Error> {
    for (m, step) in steps.iter().enumerate() {
        if let StepMap::Dimas {
            source,
            image,
            target:
                Some(TargetSamples {
                    samples,
                    plan: Some(plan),
                }),
        } = &step.map
        {
            check_step(m, source.rows(), image, samples, plan)?;
        }
    }
    Ok(())
}

fn check_step(
    m: usize,
    n: usize,
    image: &Matrix,
    target: &Matrix,
    plan: &StoredPlan,
) -> Result<(), Error> {
    let d = image.cols();
    let k = target.rows();
    let eps = match image.dtype() {
        Dtype::F16 => 1e-3,
        Dtype::BF16 => 8e-3,
        _ => 1e-4,
    };
    let cmp = Compare {
        m,
        d,
        eps,
        image: image.values(),
        mass: row_mass(plan, n),
    };
    let target64: Vec<f64> = target.values().iter().map(|&v| f64::from(v)).collect();
    let t_mat = MatRef::from_row_major_slice(&target64, k, d);
    match plan {
        StoredPlan::Dense(p) => cmp.blocked_product(p.values(), k, t_mat)?,
        StoredPlan::LowRank { q, r, g } => {
            // P = Q diag(1/g) Rᵀ: precompute W = diag(1/g) Rᵀ T (r × d).
            let rank = g.len();
            let r64: Vec<f64> = r.values().iter().map(|&v| f64::from(v)).collect();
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
            cmp.blocked_product(q.values(), rank, MatRef::from_row_major_slice(&w, rank, d))?;
        }
        StoredPlan::Sparse { rows, cols, values } => {
            let mut full = vec![0.0f64; n * d];
            for ((&i, &j), &v) in rows.iter().zip(cols).zip(values) {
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
            cmp.block(0, n, &full)?;
        }
    }
    Ok(())
}

/// Compares weighted sums Σ_j P_ij t_j (divided by the row mass) with the stored images.
struct Compare<'a> {
    m: usize,
    d: usize,
    eps: f64,
    image: &'a [f32],
    mass: Vec<f64>,
}

impl Compare<'_> {
    /// Compares `left · right` with the images, `BLOCK` rows of `left` (row-major, `inner`
    /// columns, widened to f64) at a time, so memory stays bounded for any n.
    fn blocked_product(
        &self,
        left: &[f32],
        inner: usize,
        right: MatRef<'_, f64>,
    ) -> Result<(), Error> {
        let (n, d) = (self.mass.len(), self.d);
        let inconsistent =
            || Error::shape_mismatch(format!("step {}: plan shape inconsistent", self.m));
        let mut product = vec![0.0f64; BLOCK.min(n) * d];
        for start in (0..n).step_by(BLOCK) {
            let rows = BLOCK.min(n - start);
            let block: Vec<f64> = left
                .get(start * inner..(start + rows) * inner)
                .ok_or_else(inconsistent)?
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let out = product.get_mut(..rows * d).ok_or_else(inconsistent)?;
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(out, rows, d),
                Accum::Replace,
                MatRef::from_row_major_slice(&block, rows, inner),
                right,
                1.0,
                Par::Seq,
            );
            self.block(start, rows, &product)?;
        }
        Ok(())
    }

    // The negated comparison is deliberate: NaN must fail.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    fn block(&self, start: usize, rows: usize, weighted: &[f64]) -> Result<(), Error> {
        let (m, d, eps) = (self.m, self.d, self.eps);
        for r in 0..rows {
            let i = start + r;
            let s = self.mass.get(i).copied().unwrap_or(0.0);
            let (Some(b_row), Some(y_row)) = (
                weighted.get(r * d..(r + 1) * d),
                self.image.get(i * d..(i + 1) * d),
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
}

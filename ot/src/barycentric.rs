//! Barycentric images `Y_i = sum_j P_ij t_j / sum_j P_ij` of sparse and dense plans.

use faer::{Accum, MatMut, Par};

use crate::cost::{Mat, check_finite, dense_len};
use crate::error::{OtError, Result};
use crate::exact::SparsePlan;
use crate::par;

const ROW_BLOCK: usize = 128;

fn check_targets(targets: Mat<'_>, m: usize) -> Result<()> {
    if targets.rows != m {
        return Err(OtError::InvalidArgument(format!(
            "plan has {m} columns but {} targets are given",
            targets.rows
        )));
    }
    check_finite("targets", targets.data)
}

fn empty_row(i: usize) -> OtError {
    OtError::SolverFailed(format!(
        "transport plan row {i} has no mass; cannot form its image"
    ))
}

/// Images of a sparse plan (`n x d`, row-major).
pub fn barycentric_sparse(plan: &SparsePlan, targets: Mat<'_>) -> Result<Vec<f64>> {
    check_targets(targets, plan.m)?;
    let (n, d) = (plan.n, targets.cols);
    if plan.rows.len() != plan.cols.len() || plan.rows.len() != plan.values.len() {
        return Err(OtError::InvalidArgument(
            "sparse plan rows, cols, values differ in length".into(),
        ));
    }
    check_finite("plan values", &plan.values)?;
    let len = dense_len(n, d)?;
    let mut out = vec![0.0f64; len];
    let mut mass = vec![0.0f64; n];
    for ((&i, &j), &v) in plan.rows.iter().zip(&plan.cols).zip(&plan.values) {
        if i >= n || j >= plan.m {
            return Err(OtError::InvalidArgument(format!(
                "sparse plan entry ({i}, {j}) is outside {n} x {}",
                plan.m
            )));
        }
        if v < 0.0 {
            return Err(OtError::InvalidArgument(format!(
                "sparse plan entry ({i}, {j}) is negative"
            )));
        }
        mass[i] += v;
        let dst = out.get_mut(i * d..(i + 1) * d).unwrap_or(&mut []);
        dst.iter_mut()
            .zip(targets.row(j))
            .for_each(|(o, &t)| *o += v * t);
    }
    for (i, (row, &w)) in out.chunks_exact_mut(d.max(1)).zip(&mass).enumerate() {
        if w.is_nan() || w <= 0.0 {
            return Err(empty_row(i));
        }
        row.iter_mut().for_each(|x| *x /= w);
    }
    Ok(out)
}

/// Images of a dense row-major `n x m` plan, by GEMM over fixed row blocks.
pub fn barycentric_dense(plan: Mat<'_>, targets: Mat<'_>, threads: usize) -> Result<Vec<f64>> {
    check_targets(targets, plan.cols)?;
    check_finite("plan", plan.data)?;
    if let Some(i) = plan.data.iter().position(|&p| p < 0.0) {
        return Err(OtError::InvalidArgument(format!(
            "plan entry {i} is negative"
        )));
    }
    let (n, d) = (plan.rows, targets.cols);
    if d == 0 {
        return Err(OtError::InvalidArgument("targets have no features".into()));
    }
    let len = dense_len(n, d)?;
    let mass: Vec<f64> = (0..n).map(|i| plan.row(i).iter().sum()).collect();
    if let Some(i) = mass.iter().position(|&w| w.is_nan() || w <= 0.0) {
        return Err(empty_row(i));
    }
    let mut out = vec![0.0f64; len];
    par::for_each_chunk_off_thread(
        &mut out,
        ROW_BLOCK * d,
        par::thread_count(threads),
        |blk, chunk| {
            let r0 = blk * ROW_BLOCK;
            let rows = chunk.len() / d;
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(chunk, rows, d),
                Accum::Replace,
                plan.faer().subrows(r0, rows),
                targets.faer(),
                1.0,
                Par::Seq,
            );
            for (r, row) in chunk.chunks_exact_mut(d).enumerate() {
                let w = mass.get(r0 + r).copied().unwrap_or(1.0);
                row.iter_mut().for_each(|x| *x /= w);
            }
        },
    );
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_and_dense_agree() -> Result<()> {
        let t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let targets = Mat::new(&t, 3, 2)?;
        let dense = [0.1, 0.0, 0.3, 0.0, 0.2, 0.0];
        let sp = SparsePlan {
            n: 2,
            m: 3,
            rows: vec![0, 0, 1],
            cols: vec![0, 2, 1],
            values: vec![0.1, 0.3, 0.2],
        };
        let a = barycentric_sparse(&sp, targets)?;
        let b = barycentric_dense(Mat::new(&dense, 2, 3)?, targets, 2)?;
        let want = [3.0, 4.0, 2.0, 3.0];
        for ((x, y), w) in a.iter().zip(&b).zip(&want) {
            assert!((x - w).abs() < 1e-12 && (y - w).abs() < 1e-12);
        }
        let empty = [0.0; 6];
        assert_eq!(
            barycentric_dense(Mat::new(&empty, 2, 3)?, targets, 1)
                .err()
                .map(|e| e.code()),
            Some("solver_failed")
        );
        let bad = SparsePlan {
            n: 2,
            m: 3,
            rows: vec![5],
            cols: vec![0],
            values: vec![1.0],
        };
        assert!(barycentric_sparse(&bad, targets).is_err());
        Ok(())
    }
}

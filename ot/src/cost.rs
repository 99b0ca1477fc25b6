//! Squared-Euclidean cost by GEMM: `C_ij = |x_i|^2 + |y_j|^2 - 2 x_i . y_j`, clamped at 0.

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{OtError, Result};
use crate::par;

/// Largest number of entries of a dense `n x m` matrix any solver allocates (2^31, 16 GiB of
/// f64): checked before allocating.
pub const MAX_DENSE_ENTRIES: usize = 1 << 31;

/// Rows of the cost matrix per GEMM block: fixed, so the result is the same for any thread count.
const ROW_BLOCK: usize = 128;

/// A row-major `rows x cols` matrix borrowed from a slice.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    /// Row-major entries, `rows * cols` of them.
    pub data: &'a [f64],
    /// Number of rows (samples).
    pub rows: usize,
    /// Number of columns (features).
    pub cols: usize,
}

impl<'a> Mat<'a> {
    /// Wraps `data` as `rows x cols`; fails when the length does not match.
    pub fn new(data: &'a [f64], rows: usize, cols: usize) -> Result<Self> {
        let len = rows.checked_mul(cols).ok_or_else(|| {
            OtError::InvalidArgument(format!("matrix {rows} x {cols} is too large"))
        })?;
        if data.len() != len {
            return Err(OtError::InvalidArgument(format!(
                "matrix {rows} x {cols} needs {len} values, got {}",
                data.len()
            )));
        }
        Ok(Mat { data, rows, cols })
    }

    pub(crate) fn faer(&self) -> MatRef<'a, f64> {
        MatRef::from_row_major_slice(self.data, self.rows, self.cols)
    }

    pub(crate) fn row(&self, i: usize) -> &'a [f64] {
        self.data
            .get(i * self.cols..(i + 1) * self.cols)
            .unwrap_or(&[])
    }
}

/// Checks `n * m` against [`MAX_DENSE_ENTRIES`] and returns it.
pub(crate) fn dense_len(n: usize, m: usize) -> Result<usize> {
    match n.checked_mul(m) {
        Some(len) if len <= MAX_DENSE_ENTRIES => Ok(len),
        _ => Err(OtError::InvalidArgument(format!(
            "a dense {n} x {m} matrix exceeds the limit of {MAX_DENSE_ENTRIES} entries"
        ))),
    }
}

pub(crate) fn check_finite(name: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(OtError::InvalidArgument(format!(
            "{name} has a non-finite value at flat index {i}"
        ))),
    }
}

/// The `n x m` squared-Euclidean cost between the rows of `xs` (n x d) and `xt` (m x d),
/// row-major, computed by GEMM over fixed row blocks spread on `threads` threads (0 = all cores).
pub fn sqeuclidean_cost(xs: Mat<'_>, xt: Mat<'_>, threads: usize) -> Result<Vec<f64>> {
    if xs.rows == 0 || xt.rows == 0 {
        return Err(OtError::InvalidArgument(
            "cost needs non-empty sample sets".into(),
        ));
    }
    if xs.cols != xt.cols {
        return Err(OtError::InvalidArgument(format!(
            "source samples have d = {}, target samples d = {}",
            xs.cols, xt.cols
        )));
    }
    check_finite("source samples", xs.data)?;
    check_finite("target samples", xt.data)?;
    let _span = crate::prof::span("cost matrix");
    let (n, m) = (xs.rows, xt.rows);
    let len = dense_len(n, m)?;
    let sq = |x: Mat<'_>| -> Vec<f64> {
        (0..x.rows)
            .map(|i| x.row(i).iter().map(|v| v * v).sum::<f64>())
            .collect()
    };
    let (ns, nt) = (sq(xs), sq(xt));
    let mut cost = vec![0.0f64; len];
    let xt_t = xt.faer().transpose();
    par::for_each_chunk_off_thread(
        &mut cost,
        ROW_BLOCK * m,
        par::thread_count(threads),
        |b, chunk| {
            let r0 = b * ROW_BLOCK;
            let rows = chunk.len() / m;
            let xb = xs.faer().subrows(r0, rows);
            faer::linalg::matmul::matmul(
                MatMut::from_row_major_slice_mut(chunk, rows, m),
                Accum::Replace,
                xb,
                xt_t,
                -2.0,
                Par::Seq,
            );
            for (r, row) in chunk.chunks_exact_mut(m).enumerate() {
                let ni = ns.get(r0 + r).copied().unwrap_or(0.0);
                for (c, &nj) in row.iter_mut().zip(&nt) {
                    *c = (*c + ni + nj).max(0.0);
                }
            }
        },
    );
    Ok(cost)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_direct_sum() -> Result<()> {
        let xs: Vec<f64> = (0..300 * 7)
            .map(|i| ((i * 37 % 101) as f64) / 10.0 - 5.0)
            .collect();
        let xt: Vec<f64> = (0..170 * 7)
            .map(|i| ((i * 53 % 97) as f64) / 9.0 - 4.0)
            .collect();
        let (a, b) = (Mat::new(&xs, 300, 7)?, Mat::new(&xt, 170, 7)?);
        let c1 = sqeuclidean_cost(a, b, 1)?;
        let c3 = sqeuclidean_cost(a, b, 3)?;
        assert_eq!(c1, c3, "thread count changed the result");
        for i in 0..300 {
            for j in 0..170 {
                let direct: f64 = a
                    .row(i)
                    .iter()
                    .zip(b.row(j))
                    .map(|(p, q)| (p - q) * (p - q))
                    .sum();
                let got = c1[i * 170 + j];
                assert!(
                    (got - direct).abs() <= 1e-10 * (1.0 + direct),
                    "{i},{j}: {got} vs {direct}"
                );
                assert!(got >= 0.0);
            }
        }
        Ok(())
    }

    #[test]
    fn rejects_bad_input() {
        let x = [1.0, 2.0, f64::NAN, 0.0];
        assert!(Mat::new(&x, 3, 2).is_err());
        let (Ok(a), Ok(b)) = (Mat::new(&x, 2, 2), Mat::new(&x[..2], 1, 2)) else {
            unreachable!()
        };
        assert_eq!(
            sqeuclidean_cost(a, b, 1).map_err(|e| e.code()).err(),
            Some("invalid_argument")
        );
        let (Ok(a), Ok(b)) = (Mat::new(&x[..2], 1, 2), Mat::new(&x[..1], 1, 1)) else {
            unreachable!()
        };
        assert!(sqeuclidean_cost(a, b, 1).is_err());
    }
}

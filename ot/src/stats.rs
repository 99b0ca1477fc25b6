//! Exact median of a large array, equal to `numpy.median` (the exporter's Sinkhorn
//! `ε = eps_rel · median(C)` over the n·m cost entries).
//!
//! numpy copies the array and partitions the copy (introselect). Here one parallel pass over
//! the data counts the entries below a lower bracket `lo` and collects those in `[lo, hi]`,
//! where `lo`, `hi` are order statistics of a fixed strided sample placed ±6 standard
//! deviations of the sample rank around the median; the median is then selected among the
//! collected entries (a few % of the data). When the bracket misses (adversarial orderings), a
//! full copy and selection runs instead, so the value is always the exact order statistic: the
//! middle entry for an odd count, `(a + b) / 2` of the two middle entries for an even one (as
//! `numpy.mean` of the two). Any NaN gives NaN, as numpy's.

use crate::error::{OtError, Result};
use crate::par;

/// Entries per block of the counting pass (the unit of parallel work).
const BLOCK: usize = 1 << 18;
/// Below this many entries the copy-and-select path is as fast.
const SMALL: usize = 1 << 16;
/// Sample size for the bracket.
const SAMPLE: usize = 1 << 14;
/// Most bracketed entries kept per block (the bracket holds ~4.7 % of the data when the sample
/// is representative; a block with more gives up, and the full selection runs).
const CAPACITY: usize = BLOCK / 4;

/// The median of `values`, bit for bit `numpy.median(values)` (any NaN: NaN). `threads` as
/// everywhere (0: all cores); the value does not depend on it.
pub fn median(values: &[f64], threads: usize) -> Result<f64> {
    let len = values.len();
    if len == 0 {
        return Err(OtError::InvalidArgument("median of an empty array".into()));
    }
    let (k_lo, k_hi) = ((len - 1) / 2, len / 2);
    if len < SMALL {
        return Ok(full_selection(values, k_lo, k_hi));
    }
    // Bracket from a strided sample: its order statistics around the median's rank.
    let mut sample: Vec<f64> = (0..SAMPLE).map(|s| values[s * len / SAMPLE]).collect();
    if sample.iter().any(|v| v.is_nan()) {
        return Ok(f64::NAN);
    }
    sample.sort_unstable_by(f64::total_cmp);
    let centre = k_lo * SAMPLE / len;
    // The sample rank of the median has standard deviation ~ sqrt(SAMPLE) / 2 = 64.
    let margin = 384;
    let lo = centre.checked_sub(margin).map(|i| sample[i]);
    let hi = sample.get(centre + margin).copied();
    // Plain comparisons (NaN is counted apart); infinite bounds when the bracket reaches the
    // sample's ends.
    let lo = lo.unwrap_or(f64::NEG_INFINITY);
    let hi = hi.unwrap_or(f64::INFINITY);

    let blocks = len.div_ceil(BLOCK);
    // Per block: entries below `lo`, NaN count, the entries in [lo, hi] (None: more than
    // CAPACITY of them, then the full selection runs).
    let mut results: Vec<(usize, usize, Option<Vec<f64>>)> = vec![(0, 0, None); blocks];
    let items: Vec<_> = results.iter_mut().enumerate().collect();
    par::for_each_item(items, par::thread_count(threads), |(b, out)| {
        let chunk = &values[b * BLOCK..((b + 1) * BLOCK).min(len)];
        let (mut n_below, mut n_nan) = (0usize, 0usize);
        // Branch-free compaction: every entry is written at `k`, `k` advances when it is inside.
        let mut mid = vec![0.0f64; CAPACITY + 1];
        let mut k = 0usize;
        for &x in chunk {
            n_below += usize::from(x < lo);
            n_nan += usize::from(x.is_nan());
            mid[k] = x;
            k += usize::from((x >= lo) & (x <= hi));
            if k == CAPACITY {
                *out = (0, 0, None);
                return;
            }
        }
        mid.truncate(k);
        *out = (n_below, n_nan, Some(mid));
    });
    if results.iter().any(|r| r.1 > 0) {
        return Ok(f64::NAN);
    }
    let overflow = results.iter().any(|r| r.2.is_none());
    let n_below: usize = results.iter().map(|r| r.0).sum();
    let n_mid: usize = results
        .iter()
        .filter_map(|r| r.2.as_ref().map(Vec::len))
        .sum();
    if !overflow && n_below <= k_lo && k_hi < n_below + n_mid {
        let mut mid = Vec::with_capacity(n_mid);
        for r in &results {
            mid.extend_from_slice(r.2.as_deref().unwrap_or(&[]));
        }
        return Ok(middle(&mut mid, k_lo - n_below, k_hi - n_below));
    }
    drop(results);
    Ok(full_selection(values, k_lo, k_hi))
}

/// numpy's way: NaN check, then selection in a full copy.
fn full_selection(values: &[f64], k_lo: usize, k_hi: usize) -> f64 {
    if values.iter().any(|v| v.is_nan()) {
        return f64::NAN;
    }
    let mut copy = values.to_vec();
    middle(&mut copy, k_lo, k_hi)
}

/// The mean of the order statistics `k_lo` and `k_hi` (`k_hi` is `k_lo` or `k_lo + 1`) of
/// NaN-free `v` (reordered).
fn middle(v: &mut [f64], k_lo: usize, k_hi: usize) -> f64 {
    let (left, &mut upper, _) = v.select_nth_unstable_by(k_hi, f64::total_cmp);
    if k_lo == k_hi {
        return upper;
    }
    // The k_lo-th entry is the largest of those left of the k_hi-th.
    let lower = left.iter().copied().max_by(f64::total_cmp).unwrap_or(upper);
    // numpy.mean of the two: (0 + lower) + upper, then / 2.
    (lower + upper) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(values: &[f64]) -> f64 {
        let mut s = values.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        if n % 2 == 1 {
            s[n / 2]
        } else {
            (s[n / 2 - 1] + s[n / 2]) / 2.0
        }
    }

    fn lcg(len: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect()
    }

    #[test]
    fn equals_sorted_reference() -> Result<()> {
        for len in [1usize, 2, 3, 10, 1001, SMALL - 1, SMALL, 300_001, 300_002] {
            let v = lcg(len, len as u64);
            for threads in [1, 3] {
                assert_eq!(median(&v, threads)?, reference(&v), "len {len}");
            }
        }
        Ok(())
    }

    #[test]
    fn ties_sorted_and_adversarial_orders() -> Result<()> {
        let len = 200_000;
        // Few distinct values (ties across the middle), sorted, reversed, and a sample-fooling
        // order (every sampled index holds a huge value): all exact.
        let ties: Vec<f64> = lcg(len, 3).iter().map(|x| (x * 5.0).floor()).collect();
        let mut sorted = lcg(len, 4);
        sorted.sort_by(f64::total_cmp);
        let reversed: Vec<f64> = sorted.iter().rev().copied().collect();
        let mut fool = lcg(len, 5);
        for s in 0..SAMPLE {
            fool[s * len / SAMPLE] = 1e6 + s as f64;
        }
        let constant = vec![2.5; len + 1];
        for v in [&ties, &sorted, &reversed, &fool, &constant] {
            assert_eq!(median(v, 2)?, reference(v));
        }
        Ok(())
    }

    #[test]
    fn nan_and_empty() {
        let mut v = lcg(100_000, 9);
        v[77_777] = f64::NAN;
        assert!(median(&v, 2).is_ok_and(|m| m.is_nan()));
        assert!(median(&v[..10], 1).is_ok_and(|m| !m.is_nan()));
        assert!(median(&[f64::NAN, 1.0], 1).is_ok_and(|m| m.is_nan()));
        // A NaN in a block whose bracket overflows (all equal): found by the full path.
        let mut constant = vec![1.0; 300_000];
        constant[5] = f64::NAN;
        assert!(median(&constant, 2).is_ok_and(|m| m.is_nan()));
        assert!(median(&[], 1).is_err());
    }
}

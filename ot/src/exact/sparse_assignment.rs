//! Assignment on a candidate subgraph, certified on the full matrix (a speed-up of
//! [`assignment`](super::assignment) for large dense problems).
//!
//! Jonker–Volgenant's start-up runs on the full matrix; then each row keeps its `k` columns of smallest reduced cost `c_ij - v_j` (`v` = column minima),
//! each column its `k` rows of smallest `c_ij - r_i` (`r` = row minima);
//! shortest augmenting paths from the rows still free (Dijkstra with a binary heap,
//! Jonker–Volgenant's dual update) finish the assignment on that subgraph. The result is optimal for the full matrix iff every reduced
//! cost `c_ij - u_i - v_j` with `u_i = c_{i,x_i} - v_{x_i}` is `>= 0` (LP duality), which is
//! checked over all n² entries; entries that violate it join the candidates and the subgraph is
//! solved again. `None` (the caller then runs the dense solver) when the subgraph has no perfect
//! matching or the repairs do not converge in a few rounds.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::assignment::{Assignment, Start, flip_path, start};

const NONE: usize = usize::MAX;
/// Candidates per row at first.
const K: usize = 24;
/// Solve–certify rounds before giving up.
const ROUNDS: usize = 4;

/// A heap entry: tentative distance of a column (min-heap by distance, then column).
#[derive(Clone, Copy, PartialEq)]
struct Entry(f64, usize);

impl Eq for Entry {}

impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
    }
}

impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Augments the free rows of `start` (Jonker–Volgenant's start-up on the full matrix, whose
/// duals are feasible on every entry, hence on the subgraph) by shortest paths on the subgraph
/// `cand` (per row, candidate columns, containing the row's assigned column): `(col_of_row, v)`,
/// or `None` when some row cannot be matched.
fn solve_subgraph(
    n: usize,
    cand: &[Vec<(usize, f64)>],
    start: Start,
) -> Option<(Vec<usize>, Vec<f64>)> {
    let Start {
        mut x,
        mut y,
        mut v,
        free,
    } = start;
    let mut dist = vec![f64::INFINITY; n];
    let mut pred = vec![NONE; n];
    let mut finished = vec![false; n];
    let mut touched: Vec<usize> = Vec::new();
    let mut done: Vec<usize> = Vec::new();
    let mut heap = BinaryHeap::new();
    for &f in &free {
        heap.clear();
        for &j in &touched {
            dist[j] = f64::INFINITY;
            pred[j] = NONE;
            finished[j] = false;
        }
        touched.clear();
        done.clear();
        for &(j, cfj) in &cand[f] {
            let d = cfj - v[j];
            if d < dist[j] {
                if dist[j] == f64::INFINITY {
                    touched.push(j);
                }
                dist[j] = d;
                pred[j] = f;
                heap.push(Entry(d, j));
            }
        }
        let (end, mind) = loop {
            let Entry(d, j1) = heap.pop()?;
            if finished[j1] || d > dist[j1] {
                continue; // stale entry
            }
            finished[j1] = true;
            done.push(j1);
            if y[j1] == NONE {
                break (j1, d);
            }
            let i = y[j1];
            let ci = x[i];
            let cij1 = cand[i]
                .iter()
                .find(|e| e.0 == ci)
                .map_or(f64::INFINITY, |e| e.1);
            let h = cij1 - v[j1] - d;
            for &(j, cij) in &cand[i] {
                if finished[j] {
                    continue;
                }
                let red = cij - v[j] - h;
                if red < dist[j] {
                    if dist[j] == f64::INFINITY {
                        touched.push(j);
                    }
                    dist[j] = red;
                    pred[j] = i;
                    heap.push(Entry(red, j));
                }
            }
        };
        for &j in &done {
            v[j] += dist[j] - mind;
        }
        flip_path(&pred, &mut x, &mut y, end, f);
    }
    Some((x, v))
}

/// The candidate-subgraph assignment with its full-matrix certificate, or `None`.
pub(crate) fn solve(cost: &[f64], n: usize) -> Option<Assignment> {
    if n < 4 * K || cost.len() != n * n {
        return None;
    }
    let span = crate::prof::span("jv-sparse: candidates");
    // Column minima for the reduced costs that pick the candidates.
    let mut v0 = vec![f64::INFINITY; n];
    for row in cost.chunks_exact(n) {
        for (vj, &c) in v0.iter_mut().zip(row) {
            *vj = vj.min(c);
        }
    }
    let mut scratch: Vec<(f64, usize)> = Vec::with_capacity(n);
    let mut cand: Vec<Vec<(usize, f64)>> = cost
        .chunks_exact(n)
        .map(|row| {
            scratch.clear();
            scratch.extend(
                row.iter()
                    .zip(&v0)
                    .enumerate()
                    .map(|(j, (c, v))| (c - v, j)),
            );
            scratch.select_nth_unstable_by(K, |a, b| a.0.total_cmp(&b.0));
            scratch[..K].iter().map(|e| (e.1, row[e.1])).collect()
        })
        .collect();
    // And every column's K rows of smallest `c_ij - r_i` (`r` = row minima), so that no column
    // is left without candidates.
    let r0: Vec<f64> = cost
        .chunks_exact(n)
        .map(|row| row.iter().fold(f64::INFINITY, |m, &c| m.min(c)))
        .collect();
    for j in 0..n {
        scratch.clear();
        scratch.extend((0..n).map(|i| (cost[i * n + j] - r0[i], i)));
        scratch.select_nth_unstable_by(K, |a, b| a.0.total_cmp(&b.0));
        for e in &scratch[..K] {
            cand[e.1].push((j, cost[e.1 * n + j]));
        }
    }
    drop(span);
    let init = start(cost, n);
    for (i, &j) in init.x.iter().enumerate() {
        if j != NONE {
            cand[i].push((j, cost[i * n + j]));
        }
    }
    for cols in &mut cand {
        cols.sort_unstable_by_key(|e| e.0);
        cols.dedup_by_key(|e| e.0);
    }
    let scale = cost.iter().fold(0.0f64, |m, c| m.max(c.abs())) + 1.0;
    let tol = 1e-13 * scale;
    for _ in 0..ROUNDS {
        let span = crate::prof::span("jv-sparse: solve subgraph");
        let (x, v) = solve_subgraph(
            n,
            &cand,
            Start {
                x: init.x.clone(),
                y: init.y.clone(),
                v: init.v.clone(),
                free: init.free.clone(),
            },
        )?;
        drop(span);
        let _span = crate::prof::span("jv-sparse: certify");
        let u: Vec<f64> = (0..n).map(|i| cost[i * n + x[i]] - v[x[i]]).collect();
        // Violations beyond rounding join the candidates.
        let mut added = 0usize;
        for (i, (row, &ui)) in cost.chunks_exact(n).zip(&u).enumerate() {
            let before = cand[i].len();
            for (j, (&c, &vj)) in row.iter().zip(&v).enumerate() {
                if c - ui - vj < -tol {
                    cand[i].push((j, c));
                }
            }
            if cand[i].len() != before {
                cand[i].sort_unstable_by_key(|e| e.0);
                cand[i].dedup_by_key(|e| e.0);
                added += 1;
            }
        }
        if added == 0 {
            return Some(Assignment {
                col_of_row: x,
                u,
                v,
            });
        }
    }
    None
}

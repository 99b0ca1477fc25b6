//! The C-SVC dual solved by SMO with second-order working-set selection (Fan, Chen & Lin 2005),
//! following the algorithm libsvm implements (and scikit-learn's `SVC` runs): the same working-set
//! rule and tie-breaking, the same stopping rule `m(α) − M(α) < eps`, the same shrinking schedule
//! and gradient reconstruction, `Q` held in float32 (libsvm's `Qfloat`) with its diagonal in f64,
//! and the same bias (`rho`: the mean of `y_i ∇f_i` over free variables, else the midpoint of the
//! feasible interval). Every operation is carried out in the same order and precision as libsvm's,
//! so on the same kernel values both solvers take the same path and stop at the same iterate.
//!
//! Solved problem (libsvm's form): `min ½ αᵀQα − eᵀα` s.t. `yᵀα = 0`, `0 ≤ α_i ≤ C`, with
//! `Q_ij = y_i y_j K_ij`. Decision value `Σ_i α_i y_i K(x_i, x) − ρ`.
//!
//! Unlike libsvm's kernel cache, the whole `Q` of a problem is materialised once (float32,
//! `l × l`) in the solver's internal order; shrinking swaps rows (by an index) and columns (in
//! place), as libsvm's cache does for the columns it holds. Values are identical; only the
//! memory layout differs.

use crate::fastmath::{arch, simd};

const TAU: f64 = 1e-12;

const LOWER: u8 = 0;
const UPPER: u8 = 1;
const FREE: u8 = 2;

/// Per-variable flags of the hot loops: the label and membership of I_up / I_low.
const Y_POS: u8 = 1;
const IN_UP: u8 = 2;
const IN_LOW: u8 = 4;

fn flags_of(y: f64, st: u8) -> u8 {
    let pos = y > 0.0;
    let up = if pos { st != UPPER } else { st != LOWER };
    let low = if pos { st != LOWER } else { st != UPPER };
    (u8::from(pos) * Y_POS) | (u8::from(up) * IN_UP) | (u8::from(low) * IN_LOW)
}

const LANES: usize = 8;

/// `−y_t G_t` on I_up, −inf elsewhere.
#[inline(always)]
fn up_value(f: u8, gt: f64) -> f64 {
    let v = if f & Y_POS != 0 { -gt } else { gt };
    if f & IN_UP != 0 { v } else { f64::NEG_INFINITY }
}

/// libsvm's `obj_diff` for j (+inf off I_low or where `grad_diff <= 0`) and `y_j G_j` on I_low
/// (−inf elsewhere), with libsvm's arithmetic.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn low_value(f: u8, gj: f64, qdj: f64, q: f32, gmax: f64, qdi: f64, yi2: f64) -> (f64, f64) {
    let low = f & IN_LOW != 0;
    let pos = f & Y_POS != 0;
    let yg = if pos { gj } else { -gj };
    let grad_diff = gmax + yg;
    // QD_i + QD_j − 2 y_i Q_ij for y_j = +1, + 2 y_i Q_ij for y_j = −1
    let t = yi2 * f64::from(q);
    let sum = qdi + qdj;
    let quad = if pos { sum - t } else { sum + t };
    let den = if quad > 0.0 { quad } else { TAU };
    let obj = -(grad_diff * grad_diff) / den;
    let o = if low & (grad_diff > 0.0) {
        obj
    } else {
        f64::INFINITY
    };
    (o, if low { yg } else { f64::NEG_INFINITY })
}

/// `argmax_{t ∈ I_up} −y_t G_t`, the last index among equal maxima (libsvm's `>=` scan).
#[inline(never)]
fn select_i(fl: &[u8], g: &[f64]) -> Option<(usize, f64)> {
    simd(
        #[inline(always)]
        || {
            let mut best = [f64::NEG_INFINITY; LANES];
            let mut idx = [0usize; LANES];
            let (fc, gc) = (fl.chunks_exact(LANES), g.chunks_exact(LANES));
            let (fr, gr) = (fc.remainder(), gc.remainder());
            for (c, (f8, g8)) in fc.zip(gc).enumerate() {
                let base = c * LANES;
                for k in 0..LANES {
                    let v = up_value(f8[k], g8[k]);
                    let take = v >= best[k];
                    best[k] = if take { v } else { best[k] };
                    idx[k] = if take { base + k } else { idx[k] };
                }
            }
            let base = g.len() - gr.len();
            for (t, (&f, &gt)) in fr.iter().zip(gr).enumerate() {
                let v = up_value(f, gt);
                if v >= best[0] {
                    best[0] = v;
                    idx[0] = base + t;
                }
            }
            reduce_last(&best, &idx, |a, b| a > b, f64::NEG_INFINITY)
        },
    )
}

/// The lane results combined: the best value (by `better`), ties to the largest index;
/// `None` when every value is `none` (no candidate).
fn reduce_last(
    best: &[f64; LANES],
    idx: &[usize; LANES],
    better: impl Fn(f64, f64) -> bool,
    none: f64,
) -> Option<(usize, f64)> {
    let mut out: Option<(usize, f64)> = None;
    for (&v, &i) in best.iter().zip(idx) {
        if v == none {
            continue;
        }
        out = match out {
            None => Some((i, v)),
            Some((oi, ov)) if better(v, ov) || (v == ov && i > oi) => Some((i, v)),
            keep => keep,
        };
    }
    out
}

/// libsvm's choice of j for a given i: over I_low, `obj_diff = −(grad_diff²)/quad` where
/// `grad_diff = Gmax + y_j G_j > 0`, minimal, the last index among equal minima (its `<=`
/// scan); also `Gmax2 = max_{I_low} y_j G_j`. Per element the arithmetic is libsvm's. One
/// vectorised pass writes every `obj_diff` to `buf` and reduces min and max; the index is then
/// the last position holding the minimum.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn select_j(
    buf: &mut [f64],
    fl: &[u8],
    g: &[f64],
    qd: &[f64],
    qi: &[f32],
    gmax: f64,
    qdi: f64,
    yi2: f64,
) -> (Option<(usize, f64)>, f64) {
    struct Pass<'a> {
        buf: &'a mut [f64],
        fl: &'a [u8],
        g: &'a [f64],
        qd: &'a [f64],
        qi: &'a [f32],
        gmax: f64,
        qdi: f64,
        yi2: f64,
    }
    impl pulp::WithSimd for Pass<'_> {
        type Output = (f64, f64);
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _simd: S) -> (f64, f64) {
            let Pass {
                buf,
                fl,
                g,
                qd,
                qi,
                gmax,
                qdi,
                yi2,
            } = self;
            let mut best = [f64::INFINITY; LANES];
            let mut gmax2 = [f64::NEG_INFINITY; LANES];
            let (bc, fc, gc) = (
                buf.chunks_exact_mut(LANES),
                fl.chunks_exact(LANES),
                g.chunks_exact(LANES),
            );
            let (dc, qc) = (qd.chunks_exact(LANES), qi.chunks_exact(LANES));
            for ((((b8, f8), g8), d8), q8) in bc.zip(fc).zip(gc).zip(dc).zip(qc) {
                for k in 0..LANES {
                    let (o, m) = low_value(f8[k], g8[k], d8[k], q8[k], gmax, qdi, yi2);
                    b8[k] = o;
                    best[k] = if o < best[k] { o } else { best[k] };
                    gmax2[k] = if m > gmax2[k] { m } else { gmax2[k] };
                }
            }
            let full = g.len() / LANES * LANES;
            for j in full..g.len() {
                let (o, m) = low_value(fl[j], g[j], qd[j], qi[j], gmax, qdi, yi2);
                buf[j] = o;
                best[0] = if o < best[0] { o } else { best[0] };
                gmax2[0] = if m > gmax2[0] { m } else { gmax2[0] };
            }
            (
                best.iter().fold(f64::INFINITY, |a, &b| a.min(b)),
                gmax2.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b)),
            )
        }
    }
    let (mn, g2) = arch().dispatch(Pass {
        buf: &mut *buf,
        fl,
        g,
        qd,
        qi,
        gmax,
        qdi,
        yi2,
    });
    if mn == f64::INFINITY {
        return (None, g2);
    }
    (buf.iter().rposition(|&v| v == mn).map(|j| (j, mn)), g2)
}

/// `G_k += Q_ik Δα_i + Q_jk Δα_j` (libsvm's update, elementwise).
#[inline(never)]
fn update_gradient(g: &mut [f64], qi: &[f32], qj: &[f32], dai: f64, daj: f64) {
    struct Update<'a> {
        g: &'a mut [f64],
        qi: &'a [f32],
        qj: &'a [f32],
        dai: f64,
        daj: f64,
    }
    impl pulp::WithSimd for Update<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _simd: S) {
            let Update {
                g,
                qi,
                qj,
                dai,
                daj,
            } = self;
            for ((gk, &a), &b) in g.iter_mut().zip(qi).zip(qj) {
                *gk += f64::from(a) * dai + f64::from(b) * daj;
            }
        }
    }
    arch().dispatch(Update {
        g,
        qi,
        qj,
        dai,
        daj,
    })
}

/// Result of one SVM fit, in the problem's row order.
#[derive(Debug, Clone)]
pub(crate) struct Solved {
    /// α_i in [0, C].
    pub alpha: Vec<f64>,
    /// libsvm's ρ (decision value = Σ α_i y_i K_i − ρ).
    pub rho: f64,
    /// SMO iterations (pair updates), as libsvm counts them (`n_iter_`).
    pub iterations: u64,
    /// `m(α) − M(α)` over all variables at the returned point (< eps when converged).
    pub gap: f64,
    /// Dual objective ½ αᵀQα − eᵀα.
    pub objective: f64,
    /// Stopped by `max_iter` before the stopping rule held.
    pub hit_max_iter: bool,
}

/// The solver state, in internal (shrinking) order.
struct Smo {
    l: usize,
    active: usize,
    /// Q entries (f32), physical row `row[t]` holds internal row t; columns are internal order.
    q: Vec<f32>,
    row: Vec<usize>,
    qd: Vec<f64>,
    y: Vec<f64>,
    status: Vec<u8>,
    /// [`flags_of`] per variable.
    flags: Vec<u8>,
    alpha: Vec<f64>,
    g: Vec<f64>,
    g_bar: Vec<f64>,
    /// Original problem index of internal position t (libsvm's `active_set`).
    orig: Vec<usize>,
    c: f64,
    eps: f64,
    unshrink: bool,
    /// Scratch of the working-set selection.
    buf: Vec<f64>,
}

impl Smo {
    #[inline]
    fn update_status(&mut self, i: usize) {
        self.status[i] = if self.alpha[i] >= self.c {
            UPPER
        } else if self.alpha[i] <= 0.0 {
            LOWER
        } else {
            FREE
        };
        self.flags[i] = flags_of(self.y[i], self.status[i]);
    }

    #[inline(never)]
    fn swap_index(&mut self, i: usize, j: usize) {
        if i == j {
            return;
        }
        self.row.swap(i, j);
        let l = self.l;
        for r in self.q.chunks_exact_mut(l) {
            r.swap(i, j);
        }
        self.y.swap(i, j);
        self.g.swap(i, j);
        self.status.swap(i, j);
        self.flags.swap(i, j);
        self.alpha.swap(i, j);
        self.orig.swap(i, j);
        self.g_bar.swap(i, j);
        self.qd.swap(i, j);
    }

    #[inline(never)]
    fn reconstruct_gradient(&mut self) {
        let (l, active) = (self.l, self.active);
        if active == l {
            return;
        }
        // p_j = -1 for every j (C-SVC)
        for j in active..l {
            self.g[j] = self.g_bar[j] + -1.0;
        }
        let nr_free = self.status[..active].iter().filter(|&&s| s == FREE).count();
        if nr_free * l > 2 * active * (l - active) {
            for i in active..l {
                let qi = {
                    let r = self.row[i];
                    &self.q[r * l..r * l + active]
                };
                let mut gi = self.g[i];
                for ((&st, &a), &q) in self.status[..active].iter().zip(&self.alpha).zip(qi) {
                    if st == FREE {
                        gi += a * f64::from(q);
                    }
                }
                self.g[i] = gi;
            }
        } else {
            for i in 0..active {
                if self.status[i] == FREE {
                    let r = self.row[i];
                    let qi = &self.q[r * l..(r + 1) * l];
                    let ai = self.alpha[i];
                    for (g, &q) in self.g[active..].iter_mut().zip(&qi[active..]) {
                        *g += ai * f64::from(q);
                    }
                }
            }
        }
    }

    /// libsvm's WSS 3: `None` when already optimal (`m − M < eps` or no j). Same pair as
    /// libsvm's scans (its arithmetic per element, its tie rule), computed in SIMD lanes.
    fn select_working_set(&mut self) -> Option<(usize, usize)> {
        let active = self.active;
        let (fl, g) = (&self.flags[..active], &self.g[..active]);
        let (i, gmax) = select_i(fl, g)?; // I_up empty: libsvm's Gmax + Gmax2 = −inf < eps
        let r = self.row[i];
        let qi = &self.q[r * self.l..r * self.l + active];
        let (qdi, yi2) = (self.qd[i], 2.0 * self.y[i]);
        let buf = &mut self.buf[..active];
        let (j, gmax2) = select_j(buf, fl, g, &self.qd[..active], qi, gmax, qdi, yi2);
        if gmax + gmax2 < self.eps {
            return None;
        }
        j.map(|(j, _)| (i, j))
    }

    fn be_shrunk(&self, i: usize, gmax1: f64, gmax2: f64) -> bool {
        let (yi, gi) = (self.y[i], self.g[i]);
        match self.status[i] {
            UPPER => {
                if yi > 0.0 {
                    -gi > gmax1
                } else {
                    -gi > gmax2
                }
            }
            LOWER => {
                if yi > 0.0 {
                    gi > gmax2
                } else {
                    gi > gmax1
                }
            }
            _ => false,
        }
    }

    /// `(max_{I_up} −y∇f, max_{I_low} y∇f)` over the active set.
    fn violations(&self) -> (f64, f64) {
        let mut gmax1 = f64::NEG_INFINITY;
        let mut gmax2 = f64::NEG_INFINITY;
        for t in 0..self.active {
            let (yt, st, gt) = (self.y[t], self.status[t], self.g[t]);
            if yt > 0.0 {
                if st != UPPER && -gt >= gmax1 {
                    gmax1 = -gt;
                }
                if st != LOWER && gt >= gmax2 {
                    gmax2 = gt;
                }
            } else {
                if st != UPPER && -gt >= gmax2 {
                    gmax2 = -gt;
                }
                if st != LOWER && gt >= gmax1 {
                    gmax1 = gt;
                }
            }
        }
        (gmax1, gmax2)
    }

    #[inline(never)]
    fn do_shrinking(&mut self) {
        let (gmax1, gmax2) = self.violations();
        if !self.unshrink && gmax1 + gmax2 <= self.eps * 10.0 {
            self.unshrink = true;
            self.reconstruct_gradient();
            self.active = self.l;
        }
        let mut i = 0;
        while i < self.active {
            if self.be_shrunk(i, gmax1, gmax2) {
                self.active -= 1;
                while self.active > i {
                    if !self.be_shrunk(self.active, gmax1, gmax2) {
                        self.swap_index(i, self.active);
                        break;
                    }
                    self.active -= 1;
                }
            }
            i += 1;
        }
    }

    fn calculate_rho(&self) -> f64 {
        let mut nr_free = 0usize;
        let (mut ub, mut lb, mut sum_free) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for i in 0..self.active {
            let yg = self.y[i] * self.g[i];
            match self.status[i] {
                UPPER => {
                    if self.y[i] < 0.0 {
                        ub = ub.min(yg);
                    } else {
                        lb = lb.max(yg);
                    }
                }
                LOWER => {
                    if self.y[i] > 0.0 {
                        ub = ub.min(yg);
                    } else {
                        lb = lb.max(yg);
                    }
                }
                _ => {
                    nr_free += 1;
                    sum_free += yg;
                }
            }
        }
        if nr_free > 0 {
            sum_free / nr_free as f64
        } else {
            (ub + lb) / 2.0
        }
    }

    /// One SMO pair update on (i, j), then G, status and G_bar.
    fn update_pair(&mut self, i: usize, j: usize) {
        let (l, active, c) = (self.l, self.active, self.c);
        let (ri, rj) = (self.row[i], self.row[j]);
        let qij = f64::from(self.q[ri * l + j]);
        let (old_ai, old_aj) = (self.alpha[i], self.alpha[j]);
        let (mut ai, mut aj) = (old_ai, old_aj);
        if self.y[i] != self.y[j] {
            let mut quad = self.qd[i] + self.qd[j] + 2.0 * qij;
            if quad <= 0.0 {
                quad = TAU;
            }
            let delta = (-self.g[i] - self.g[j]) / quad;
            let diff = ai - aj;
            ai += delta;
            aj += delta;
            if diff > 0.0 {
                if aj < 0.0 {
                    aj = 0.0;
                    ai = diff;
                }
            } else if ai < 0.0 {
                ai = 0.0;
                aj = -diff;
            }
            // C_i == C_j here, so libsvm's `diff > C_i - C_j` is `diff > 0`
            if diff > 0.0 {
                if ai > c {
                    ai = c;
                    aj = c - diff;
                }
            } else if aj > c {
                aj = c;
                ai = c + diff;
            }
        } else {
            let mut quad = self.qd[i] + self.qd[j] - 2.0 * qij;
            if quad <= 0.0 {
                quad = TAU;
            }
            let delta = (self.g[i] - self.g[j]) / quad;
            let sum = ai + aj;
            ai -= delta;
            aj += delta;
            if sum > c {
                if ai > c {
                    ai = c;
                    aj = sum - c;
                }
            } else if aj < 0.0 {
                aj = 0.0;
                ai = sum;
            }
            if sum > c {
                if aj > c {
                    aj = c;
                    ai = sum - c;
                }
            } else if ai < 0.0 {
                ai = 0.0;
                aj = sum;
            }
        }
        self.alpha[i] = ai;
        self.alpha[j] = aj;
        let (dai, daj) = (ai - old_ai, aj - old_aj);
        {
            let qi = &self.q[ri * l..ri * l + active];
            let qj = &self.q[rj * l..rj * l + active];
            update_gradient(&mut self.g[..active], qi, qj, dai, daj);
        }
        let (ui, uj) = (self.status[i] == UPPER, self.status[j] == UPPER);
        self.update_status(i);
        self.update_status(j);
        for (t, r, was_upper) in [(i, ri, ui), (j, rj, uj)] {
            if was_upper != (self.status[t] == UPPER) {
                let qt = &self.q[r * l..(r + 1) * l];
                if was_upper {
                    for (gb, &v) in self.g_bar.iter_mut().zip(qt) {
                        *gb -= c * f64::from(v);
                    }
                } else {
                    for (gb, &v) in self.g_bar.iter_mut().zip(qt) {
                        *gb += c * f64::from(v);
                    }
                }
            }
        }
    }
}

/// Solves the C-SVC dual for `l` rows: `q` is `Q` (f32, row-major `l × l`, `Q_ij = y_i y_j K_ij`),
/// `qd` the kernel diagonal in f64, `y` the ±1 labels (libsvm's: +1 for the first class).
pub(crate) fn solve(
    q: Vec<f32>,
    qd: Vec<f64>,
    y: Vec<f64>,
    c: f64,
    eps: f64,
    shrinking: bool,
    max_iter: u64,
) -> Solved {
    let l = y.len();
    let flags = y.iter().map(|&v| flags_of(v, LOWER)).collect();
    let mut s = Smo {
        l,
        active: l,
        q,
        row: (0..l).collect(),
        qd,
        y,
        status: vec![LOWER; l],
        flags,
        alpha: vec![0.0; l],
        g: vec![-1.0; l],
        g_bar: vec![0.0; l],
        orig: (0..l).collect(),
        c,
        eps,
        unshrink: false,
        buf: vec![0.0; l],
    };
    // α = 0: every status is LOWER, G = p = −1 and G_bar = 0 (libsvm's initial gradient loop
    // adds nothing for variables at the lower bound).
    let mut iter: u64 = 0;
    let mut counter = l.min(1000) + 1;
    let mut hit_max_iter = false;
    loop {
        if iter >= max_iter {
            hit_max_iter = true;
            break;
        }
        counter -= 1;
        if counter == 0 {
            counter = l.min(1000);
            if shrinking {
                s.do_shrinking();
            }
        }
        let (i, j) = match s.select_working_set() {
            Some(p) => p,
            None => {
                s.reconstruct_gradient();
                s.active = l;
                match s.select_working_set() {
                    None => break,
                    Some(p) => {
                        counter = 1;
                        p
                    }
                }
            }
        };
        iter += 1;
        s.update_pair(i, j);
    }
    let rho = s.calculate_rho();
    let objective = s
        .alpha
        .iter()
        .zip(&s.g)
        .map(|(&a, &g)| a * (g + -1.0))
        .sum::<f64>()
        / 2.0;
    // the gap over every variable (after a max_iter stop the inactive gradient is stale)
    s.reconstruct_gradient();
    s.active = l;
    let (g1, g2) = s.violations();
    let mut alpha = vec![0.0; l];
    for (t, &o) in s.orig.iter().enumerate() {
        alpha[o] = s.alpha[t];
    }
    Solved {
        alpha,
        rho,
        iterations: iter,
        gap: g1 + g2,
        objective,
        hit_max_iter,
    }
}

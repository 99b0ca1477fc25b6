//! Platt's sigmoid `p = 1 / (1 + exp(A·f + B))` fitted to decision values, with scikit-learn's
//! `_SigmoidCalibration` objective: Platt's smoothed targets `(N₊ + 1)/(N₊ + 2)` and
//! `1/(N₋ + 2)`, the summed binomial log-loss, the start `A = 0, B = log((N₋ + 1)/(N₊ + 1))`,
//! and the decision values divided by `max |f|` when that is ≥ 30 (then `A` is scaled back).
//! Minimised by Newton's method with a backtracking line search (Lin, Lin & Weng 2007, the
//! algorithm of libsvm's `sigmoid_train`), run until the gradient vanishes to rounding: the
//! objective is strictly convex, so this is the optimum scikit-learn's L-BFGS-B approaches
//! (to its `gtol = 1e-6`).

/// A fitted sigmoid.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sigmoid {
    pub a: f64,
    pub b: f64,
    pub iterations: usize,
    /// max |∂loss/∂(A, B)| at the returned point (on the scaled decision values).
    pub gradient: f64,
}

/// `log(1 + exp(z))` without overflow.
fn log1pexp(z: f64) -> f64 {
    if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z.exp().ln_1p()
    }
}

/// `1 / (1 + exp(z))` without overflow.
fn sigmoid_neg(z: f64) -> f64 {
    if z >= 0.0 {
        let e = (-z).exp();
        e / (1.0 + e)
    } else {
        1.0 / (1.0 + z.exp())
    }
}

fn loss(f: &[f64], t: &[f64], a: f64, b: f64) -> f64 {
    // −[t log p + (1 − t) log(1 − p)] with p = 1/(1 + e^z), z = A f + B:
    // = log(1 + e^z) − (1 − t) z
    f.iter()
        .zip(t)
        .map(|(&fi, &ti)| {
            let z = a * fi + b;
            log1pexp(z) - (1.0 - ti) * z
        })
        .sum()
}

const MAX_ITER: usize = 100;

/// Fits (A, B) on decision values `dec` with labels (`true` = positive class, the one whose
/// probability `p` is).
pub(crate) fn fit(dec: &[f64], positive: &[bool]) -> Sigmoid {
    let n_pos = positive.iter().filter(|&&p| p).count() as f64;
    let n_neg = positive.len() as f64 - n_pos;
    let max_abs = dec.iter().fold(0.0f64, |m, &v| m.max(v.abs()));
    let scale = if max_abs >= 30.0 { max_abs } else { 1.0 };
    let f: Vec<f64> = dec.iter().map(|&v| v / scale).collect();
    let hi = (n_pos + 1.0) / (n_pos + 2.0);
    let lo = 1.0 / (n_neg + 2.0);
    let t: Vec<f64> = positive.iter().map(|&p| if p { hi } else { lo }).collect();
    let (mut a, mut b) = (0.0f64, ((n_neg + 1.0) / (n_pos + 1.0)).ln());
    let mut fval = loss(&f, &t, a, b);
    let mut iterations = 0;
    let mut gradient;
    loop {
        // gradient and Hessian of the loss in (A, B); H + σI keeps it strictly positive definite
        let (mut h11, mut h22, mut h21, mut g1, mut g2) = (1e-12, 1e-12, 0.0, 0.0, 0.0);
        for (&fi, &ti) in f.iter().zip(&t) {
            let p = sigmoid_neg(a * fi + b);
            let d2 = p * (1.0 - p);
            h11 += fi * fi * d2;
            h22 += d2;
            h21 += fi * d2;
            let d1 = ti - p;
            g1 += fi * d1;
            g2 += d1;
        }
        gradient = g1.abs().max(g2.abs());
        if gradient == 0.0 || iterations >= MAX_ITER {
            break;
        }
        let det = h11 * h22 - h21 * h21;
        let da = -(h22 * g1 - h21 * g2) / det;
        let db = -(-h21 * g1 + h11 * g2) / det;
        let gd = g1 * da + g2 * db;
        if gd.is_nan() || gd >= 0.0 {
            break; // no descent direction left: at the optimum to rounding
        }
        let mut step = 1.0;
        let mut moved = false;
        while step >= 1e-10 {
            let (na, nb) = (a + step * da, b + step * db);
            let nf = loss(&f, &t, na, nb);
            if nf < fval + 1e-4 * step * gd {
                (a, b, fval) = (na, nb, nf);
                moved = true;
                break;
            }
            step /= 2.0;
        }
        iterations += 1;
        if !moved {
            break; // no decrease representable: stationary to rounding
        }
    }
    Sigmoid {
        a: a / scale,
        b,
        iterations,
        gradient,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_vanishes_at_the_fit() {
        let dec: Vec<f64> = (0..200)
            .map(|i| ((i * 37 % 101) as f64) / 25.0 - 2.0)
            .collect();
        let pos: Vec<bool> = dec
            .iter()
            .enumerate()
            .map(|(i, &d)| d + ((i * 13 % 7) as f64 - 3.0) * 0.4 > 0.0)
            .collect();
        let s = fit(&dec, &pos);
        assert!(s.gradient < 1e-9, "gradient {}", s.gradient);
        assert!(
            s.a < 0.0,
            "positives have larger decision values: A < 0, got {}",
            s.a
        );
        // scaled input: the same sigmoid
        let big: Vec<f64> = dec.iter().map(|v| v * 100.0).collect();
        let s2 = fit(&big, &pos);
        assert!((s2.a * 100.0 - s.a).abs() < 1e-8 * s.a.abs());
        assert!((s2.b - s.b).abs() < 1e-8);
    }
}

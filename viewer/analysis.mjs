// Numerical helpers of the viewer that are display only: PCA of the stored samples, norms,
// projections. Steering itself (the gate decision and the map) is always the wasm runtime's
// `Steerer.apply`; nothing here decides what is steered.

/** Euclidean norm of a vector. */
export function norm(v) {
  let s = 0;
  for (let i = 0; i < v.length; i++) s += v[i] * v[i];
  return Math.sqrt(s);
}

export function dot(a, b) {
  let s = 0;
  for (let i = 0; i < a.length; i++) s += a[i] * b[i];
  return s;
}

/** Mean of ‖y_i − x_i‖ over the rows of two `rows × d` row-major matrices. */
export function meanDisplacement(x, y, d) {
  const n = x.length / d;
  if (!n) return NaN;
  let total = 0;
  for (let i = 0; i < n; i++) {
    let s = 0;
    for (let j = i * d; j < (i + 1) * d; j++) s += (y[j] - x[j]) ** 2;
    total += Math.sqrt(s);
  }
  return total / n;
}

/** Up to `cap` row indices out of `n`, evenly spaced (all rows when n ≤ cap). */
export function subsample(n, cap) {
  if (n <= cap) return Array.from({ length: n }, (_, i) => i);
  return Array.from({ length: cap }, (_, i) => Math.floor((i * n) / cap));
}

/**
 * Top-2 principal axes of the rows `rows` (arrays of [matrix, rowIndex]) of `d` columns, by
 * subspace iteration on the covariance (deterministic start). Returns {mean, axes: [e1, e2],
 * variance: [λ1, λ2]}.
 */
export function pca2(rows, d, iterations = 40) {
  const mean = new Float64Array(d);
  for (const [m, i] of rows) for (let j = 0; j < d; j++) mean[j] += m[i * d + j];
  for (let j = 0; j < d; j++) mean[j] /= Math.max(rows.length, 1);
  let q = [new Float64Array(d), new Float64Array(d)];
  for (let j = 0; j < d; j++) { q[0][j] = Math.cos(j * 1.7 + 0.3); q[1][j] = Math.sin(j * 2.3 + 0.7); }
  orthonormalise(q);
  let lambda = [0, 0];
  const c = new Float64Array(2);
  for (let it = 0; it < iterations; it++) {
    const next = [new Float64Array(d), new Float64Array(d)];
    for (const [m, i] of rows) {
      const o = i * d;
      c[0] = 0; c[1] = 0;
      for (let j = 0; j < d; j++) { const x = m[o + j] - mean[j]; c[0] += x * q[0][j]; c[1] += x * q[1][j]; }
      for (let j = 0; j < d; j++) { const x = m[o + j] - mean[j]; next[0][j] += c[0] * x; next[1][j] += c[1] * x; }
    }
    lambda = [dot(next[0], q[0]) / Math.max(rows.length, 1), dot(next[1], q[1]) / Math.max(rows.length, 1)];
    orthonormalise(next);
    q = next;
  }
  return { mean, axes: q, variance: lambda };
}

function orthonormalise(q) {
  let n0 = norm(q[0]) || 1;
  for (let j = 0; j < q[0].length; j++) q[0][j] /= n0;
  const p = dot(q[0], q[1]);
  for (let j = 0; j < q[1].length; j++) q[1][j] -= p * q[0][j];
  const n1 = norm(q[1]);
  if (n1 < 1e-12) {
    // Rank 1: any unit vector orthogonal to q[0].
    q[1].fill(0);
    const k = Math.abs(q[0][0]) < 0.9 ? 0 : 1;
    q[1][k] = 1;
    const p2 = q[0][k];
    for (let j = 0; j < q[1].length; j++) q[1][j] -= p2 * q[0][j];
    n0 = norm(q[1]) || 1;
    for (let j = 0; j < q[1].length; j++) q[1][j] /= n0;
  } else {
    for (let j = 0; j < q[1].length; j++) q[1][j] /= n1;
  }
}

/** Projects row `i` of matrix `m` (or a vector when i is undefined) onto the PCA plane. */
export function project(pca, m, i = 0, d = pca.mean.length) {
  const o = i * d;
  let a = 0, b = 0;
  for (let j = 0; j < d; j++) { const x = m[o + j] - pca.mean[j]; a += x * pca.axes[0][j]; b += x * pca.axes[1][j]; }
  return [a, b];
}

/**
 * The linear gate restricted to the PCA plane through the mean: the score there is
 * s(z) = s0 + g1·z1 + g2·z2. `sStar` is the score at the firing threshold (§6.2): 0 for
 * calibration none, (ln(1/t − 1) − B)/A for Platt. `firesAbove`: whether s > s* fires.
 * `inPlane` = ‖(g1, g2)‖ / ‖w‖, how much of the gate direction the plane holds.
 */
export function gateInPlane(pca, weight, bias, gate, platt) {
  const g1 = dot(weight, pca.axes[0]), g2 = dot(weight, pca.axes[1]);
  const s0 = dot(weight, pca.mean) + bias;
  const wn = norm(weight);
  let sStar = 0, firesAbove = true;
  if (gate.calibration === 'platt' && platt) {
    const [a, b] = platt;
    const l = Math.log(1 / gate.threshold - 1);
    if (a === 0) return { g1, g2, s0, sStar: NaN, firesAbove, inPlane: 0 };
    sStar = (l - b) / a;
    firesAbove = a < 0;
  }
  return { g1, g2, s0, sStar, firesAbove, inPlane: wn > 0 ? Math.hypot(g1, g2) / wn : 0 };
}

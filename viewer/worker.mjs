// The viewer's Web Worker: one per artifact. It owns the wasm Artifact and Steerer, so parsing,
// validation, the per-step statistics and the PCA of a large (paper-sized, ~200 MB) artifact
// never block the page. Messages: {seq, op, ...} in, {seq, ok, result | error} out, plus
// {progress} messages while loading. Steering is `Steerer.apply` only; gate scores are
// `Steerer.gateScores` (the core's own arithmetic).
import init, * as steermap from './steermap_wasm.js';
import { gateInPlane, meanDisplacement, norm, pca2, project, subsample } from './analysis.mjs';
import { wasmSource } from './wasm-source.mjs';

const SAMPLE_CAP = 2000; // rows per role used for the PCA plot and the firing rates
let ctx = null;
const ready = init({ module_or_path: wasmSource }); // a URL, or the inlined bytes in the single-file page
const progress = (text) => postMessage({ progress: text });
const errorOf = (e) => ({ code: e?.code ?? null, name: e?.name ?? 'Error', message: String(e?.message ?? e) });

/** A block with `sample` at every selected token position (other rows 0), nTokens = max(T) + 1. */
function applySample(step, sample, alpha) {
  const { d, tokens, steerer } = ctx;
  const nTokens = Math.max(...tokens) + 1;
  const block = new Float32Array(nTokens * d);
  for (const p of tokens) block.set(sample, p * d);
  const { hidden, steered } = steerer.apply(step, block, nTokens, alpha);
  return { row: hidden.slice(tokens[0] * d, (tokens[0] + 1) * d), fires: steered.length > 0, block, nTokens };
}

/** The gate's score and probability of `block` as the wasm core computes them (every gated input
 * holds the same sample, so the first one speaks for all). */
function gateOf(step, block, nTokens) {
  const [g] = ctx.steerer.gateScores(step, block, nTokens);
  return { score: g.score, probability: g.probability };
}

function firingRate(step, m) {
  if (!m) return null;
  const idx = subsample(m.length / ctx.d, SAMPLE_CAP);
  let fired = 0;
  for (const i of idx) if (applySample(step, m.subarray(i * ctx.d, (i + 1) * ctx.d), 1).fires) fired++;
  return idx.length ? { rate: fired / idx.length, of: idx.length } : null;
}

function stepStats(m) {
  const t = (role) => ctx.artifact.stepTensor(m, role);
  const s = {
    m, weight: t('gate.weight'), bias: t('gate.bias')?.[0] ?? 0, platt: t('gate.platt') ?? null,
    source: t('source'), image: t('image'), target: t('target'), shift: t('shift'),
  };
  if (s.platt) s.platt = [s.platt[0], s.platt[1]];
  ctx.tensors[m] = s;
  return {
    m, n: s.source ? s.source.length / ctx.d : null, k: s.target ? s.target.length / ctx.d : null,
    wNorm: norm(s.weight), bias: s.bias, platt: s.platt,
    fireSource: firingRate(m, s.source), fireTarget: firingRate(m, s.target),
    displacement: s.source && s.image ? meanDisplacement(s.source, s.image, ctx.d) : null,
    shiftNorm: s.shift ? norm(s.shift) : null,
  };
}

async function load({ file, bytes, url }) {
  await ready;
  if (url) {
    progress('downloading…');
    const res = await fetch(url);
    if (!res.ok) throw new Error(`${url}: HTTP ${res.status}`);
    bytes = new Uint8Array(await res.arrayBuffer());
  } else if (file) {
    progress(`reading ${(file.size / 1e6).toFixed(1)} MB…`);
    bytes = new Uint8Array(await file.arrayBuffer());
  }
  progress(`parsing and validating ${(bytes.length / 1e6).toFixed(1)} MB…`);
  let artifact;
  try { artifact = steermap.loadArtifact(bytes); } catch (e) {
    // A safetensors header is a JSON object right after the 8-byte length (§2): a file whose
    // ninth byte is not "{" is not one, whatever limit its first 8 bytes broke.
    return { size: bytes.length, error: { ...errorOf(e), safetensorsLike: bytes.length > 8 && bytes[8] === 0x7b },
      catalogue: steermap.errorCatalogue() };
  }
  bytes = null;
  progress('deep validation (§4.4)…');
  let deepError = null;
  try { artifact.validate({ deep: true }); } catch (e) { deepError = errorOf(e); }
  const steerer = artifact.prepare();
  ctx = { artifact, steerer, d: steerer.hiddenSize, tokens: Array.from(steerer.tokens), tensors: [], views: [] };
  const steps = [];
  for (let m = 0; m < steerer.numSteps; m++) {
    progress(`per-step statistics: step ${m + 1} of ${steerer.numSteps}…`);
    steps.push(stepStats(m));
  }
  return { manifest: artifact.manifest(), deepError, steps, d: ctx.d, tokens: ctx.tokens, defaultAlpha: steerer.defaultAlpha,
    catalogue: steermap.errorCatalogue() };
}

/** The 2-D PCA view of step m: projected samples, segments, the gate in the plane. */
function view({ step, gate }) {
  if (ctx.views[step]) return ctx.views[step].out;
  progress(`PCA of step ${step}…`);
  const s = ctx.tensors[step], d = ctx.d;
  const idx = subsample(s.source.length / d, SAMPLE_CAP);
  const tIdx = s.target ? subsample(s.target.length / d, SAMPLE_CAP) : [];
  const rows = idx.flatMap((i) => [[s.source, i], [s.image, i]]);
  for (const j of tIdx) rows.push([s.target, j]);
  const pca = pca2(rows, d);
  const out = {
    idx,
    source: idx.map((i) => project(pca, s.source, i)),
    image: idx.map((i) => project(pca, s.image, i)),
    target: tIdx.map((j) => project(pca, s.target, j)),
    variance: pca.variance,
    gate: gateInPlane(pca, s.weight, s.bias, gate, s.platt),
  };
  ctx.views[step] = { pca, out };
  progress('');
  return out;
}

/**
 * wasm apply at α of the point to steer: source sample `sample` of step `step`, or `vector` (a
 * pasted activation, Float32Array of d values); with the projections for the plot.
 */
function apply({ step, sample, vector, alpha, gate }) {
  const s = ctx.tensors[step], d = ctx.d;
  let x;
  if (vector) {
    if (vector.length !== d) throw new Error(`the vector has ${vector.length} values, the artifact's hidden size is ${d}`);
    x = Float32Array.from(vector);
  } else {
    x = s.source.subarray(sample * d, (sample + 1) * d);
  }
  const { row, fires, block, nTokens } = applySample(step, x, alpha);
  if (!ctx.views[step]) view({ step, gate });
  const { pca } = ctx.views[step];
  return { row, fires, ...gateOf(step, block, nTokens), moved: norm(row.map((v, j) => v - x[j])),
    xy: project(pca, x), steeredXY: project(pca, row) };
}

/** The stored source sample `sample` of step `step` (to fill the paste box). */
function sample({ step, sample: i }) {
  const s = ctx.tensors[step], d = ctx.d;
  return s.source.slice(i * d, (i + 1) * d);
}

const ops = { load, view, apply, sample };
onmessage = async ({ data }) => {
  try {
    postMessage({ seq: data.seq, ok: true, result: await ops[data.op](data) });
  } catch (e) {
    postMessage({ seq: data.seq, ok: false, error: errorOf(e) });
  }
};

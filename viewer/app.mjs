// steermap viewer: loads artifacts with the wasm runtime (`--target web` build, copied next to
// this file by scripts/build-viewer.sh) and shows manifest, validation, per-step statistics and
// a 2-D PCA view per step. Every steered point and every gate decision shown comes from
// `Steerer.apply`; analysis.mjs only projects and summarises for display.
import init, * as steermap from './steermap_wasm.js';
import { gateInPlane, gateProbability, meanDisplacement, norm, pca2, project, subsample } from './analysis.mjs';

const $ = (sel, root = document) => root.querySelector(sel);
const statusEl = $('#status');
const panes = $('#panes');
const SAMPLE_CAP = 2000; // rows per role used for PCA and for the firing rate
let catalogue = new Map();
let counter = 0;

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === 'class') e.className = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v === true ? '' : String(v));
  }
  for (const c of children.flat()) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
  return e;
}

const fmt = (x, digits = 4) => (x === null || x === undefined || Number.isNaN(x) ? '—'
  : typeof x === 'number' ? (Number.isInteger(x) ? String(x) : String(Number(x.toPrecision(digits)))) : String(x));
const pct = (x) => (x === null || Number.isNaN(x) ? '—' : `${(100 * x).toFixed(1)} %`);
const yieldToBrowser = () => new Promise((r) => setTimeout(r, 0));

// Codes raised before a steermap manifest is found: the file is not a steermap artifact at all.
const NOT_STEERMAP = new Set(['truncated', 'invalid_header', 'invalid_offsets', 'missing_manifest', 'unsupported_format']);

function validationBlock(err, deepErr) {
  if (!err && !deepErr) {
    return el('div', { class: 'validation valid', 'data-valid': 'true' },
      el('strong', {}, 'Valid.'), ' Loaded and validated (SPEC §2–§4.3) and deep-validated (§4.4) by the steermap runtime.');
  }
  const e = err ?? deepErr;
  const info = catalogue.get(e.code);
  const plain = err && NOT_STEERMAP.has(e.code)
    ? el('p', { class: 'not-steermap' }, el('strong', {}, 'This file is not a steermap artifact'),
      e.code === 'missing_manifest' ? ' (a safetensors file without the steermap manifest).'
        : e.code === 'unsupported_format' ? ' (its manifest names another format).' : ' (not a readable safetensors file).')
    : null;
  return el('div', { class: 'validation invalid', 'data-valid': 'false', 'data-code': e.code ?? '' },
    plain,
    el('p', {}, el('strong', {}, err ? 'Invalid: ' : 'Loads, but deep validation failed: '),
      'error ', el('code', { class: 'error-code' }, e.code ?? e.name),
      info ? ` (raised by ${info.clause}: ${info.meaning})` : ''),
    el('p', { class: 'error-message' }, e.message));
}

function dl(pairs) {
  return el('dl', { class: 'manifest' }, pairs.filter(([, v]) => v !== undefined).flatMap(([k, v]) =>
    [el('dt', {}, k), el('dd', { 'data-field': k }, typeof v === 'object' && v !== null ? JSON.stringify(v) : fmt(v, 6))]));
}

function manifestBlock(m) {
  const { target: t = {}, feature: f = {}, gate: g = {}, map = {} } = m;
  const known = (o, keys) => Object.fromEntries(Object.entries(o).filter(([k]) => !keys.includes(k)));
  return el('div', { class: 'sections' },
    el('section', { 'aria-label': 'target binding' }, el('h4', {}, 'Target binding'), dl([
      ['policy_id', t.policy_id], ['policy_type', t.policy_type], ['hook', t.hook], ['layer', t.layer ?? 'none'],
      ['hidden_size', t.hidden_size], ['num_steps', t.num_steps], ['tokens', (t.tokens ?? []).join(', ')],
      ['activation_dtype', t.activation_dtype]])),
    el('section', { 'aria-label': 'feature' }, el('h4', {}, 'Feature and tails'), dl([
      ['name', f.name], ['definition', f.definition], ['direction', f.direction], ['tau', f.tau],
      ['q_low (source tail)', f.q_low], ['q_high (target tail)', f.q_high]])),
    el('section', { 'aria-label': 'method' }, el('h4', {}, 'Method'), dl([
      ['method', m.method], ['alpha (default)', m.alpha], ['format', `${m.format} ${m.format_version}`],
      ['requires', (m.requires ?? []).join(', ') || 'none'], ['map.plan', map.plan], ['map.target_samples', map.target_samples]])),
    el('section', { 'aria-label': 'gate and calibration' }, el('h4', {}, 'Gate and calibration'), dl([
      ['kind', g.kind], ['calibration', g.calibration], ['threshold', g.threshold], ['aggregation', g.aggregation],
      ...Object.entries(known(g, ['kind', 'calibration', 'threshold', 'aggregation']))])),
    el('section', { 'aria-label': 'provenance' }, el('h4', {}, 'Provenance'), dl(Object.entries(m.provenance ?? {}))));
}

/** One block with `sample` at every selected token position (other rows 0), nTokens = max(T)+1. */
function blockFor(ctx, sample) {
  const { d, tokens } = ctx;
  const nTokens = Math.max(...tokens) + 1;
  const block = new Float32Array(nTokens * d);
  for (const p of tokens) block.set(sample, p * d);
  return { block, nTokens };
}

/** wasm apply of one stored sample: {row (output at the first token), fires}. */
function applySample(ctx, step, sample, alpha) {
  const { block, nTokens } = blockFor(ctx, sample);
  const { hidden, steered } = ctx.steerer.apply(step, block, nTokens, alpha);
  const p = ctx.tokens[0];
  return { row: hidden.slice(p * ctx.d, (p + 1) * ctx.d), fires: steered.length > 0 };
}

function firingRate(ctx, step, m) {
  if (!m) return null;
  const n = m.length / ctx.d;
  const idx = subsample(n, SAMPLE_CAP);
  let fired = 0;
  for (const i of idx) if (applySample(ctx, step, m.subarray(i * ctx.d, (i + 1) * ctx.d), 1).fires) fired++;
  return idx.length ? fired / idx.length : null;
}

function stepStats(ctx, m) {
  const a = ctx.artifact;
  const t = (role) => a.stepTensor(m, role);
  const weight = t('gate.weight'), bias = t('gate.bias'), platt = t('gate.platt');
  const source = t('source'), image = t('image'), target = t('target');
  return {
    m, weight, bias: bias ? bias[0] : 0, platt: platt ? [platt[0], platt[1]] : null, source, image, target,
    n: source ? source.length / ctx.d : null, k: target ? target.length / ctx.d : null,
    wNorm: norm(weight), rateSource: firingRate(ctx, m, source), rateTarget: firingRate(ctx, m, target),
    displacement: source && image ? meanDisplacement(source, image, ctx.d) : null,
    shift: t('shift'),
  };
}

function stepTable(steps) {
  return el('table', { class: 'steps' },
    el('caption', { class: 'sr' }, 'per-step statistics'),
    el('thead', {}, el('tr', {}, ['step', 'source n', 'target k', 'gate ‖w‖', 'gate b', 'Platt A', 'Platt B',
      'fires on source', 'fires on target', 'mean ‖y − x‖'].map((h) => el('th', { scope: 'col' }, h)))),
    el('tbody', {}, steps.map((s) => el('tr', { 'data-step': s.m },
      el('th', { scope: 'row' }, s.m), el('td', {}, fmt(s.n)), el('td', {}, fmt(s.k)), el('td', {}, fmt(s.wNorm)),
      el('td', {}, fmt(s.bias)), el('td', {}, s.platt ? fmt(s.platt[0]) : '—'), el('td', {}, s.platt ? fmt(s.platt[1]) : '—'),
      el('td', {}, pct(s.rateSource)), el('td', {}, pct(s.rateTarget)),
      el('td', {}, s.displacement !== null ? fmt(s.displacement) : s.shift ? `‖δ‖ ${fmt(norm(s.shift))}` : '—')))));
}

const COLORS = { source: '#0b5cad', image: '#c2410c', target: '#6b21a8' };

function plotView(ctx, steps) {
  const dimas = steps.filter((s) => s.source);
  if (!dimas.length) return el('p', {}, `No stored samples to plot (method ${ctx.manifest.method}).`);
  const id = ctx.id;
  const stepSel = el('select', { id: `${id}-step`, class: 'step-select' },
    dimas.map((s) => el('option', { value: s.m }, `step ${s.m}`)));
  const alpha = el('input', { id: `${id}-alpha`, class: 'alpha', type: 'range', min: 0, max: 1, step: 0.01,
    value: ctx.steerer.defaultAlpha.toFixed(2), 'aria-describedby': `${id}-alpha-value` });
  const alphaOut = el('output', { id: `${id}-alpha-value`, for: `${id}-alpha` }, alpha.value);
  const sampleIn = el('input', { id: `${id}-sample`, class: 'sample', type: 'number', min: 0, value: 0, step: 1 });
  const canvas = el('canvas', { class: 'pca', width: 640, height: 640, tabindex: 0, role: 'img',
    'aria-label': 'PCA view of the step: source, image and target samples; click to pick a source sample' });
  const readout = el('div', { class: 'readout', 'aria-live': 'polite' });
  const legend = el('p', { class: 'legend' },
    el('span', {}, el('i', { style: `background:${COLORS.source}` }), 'source x'),
    el('span', {}, el('i', { style: `background:${COLORS.image}` }), 'image y (segments x → y)'),
    el('span', {}, el('i', { style: `background:${COLORS.target}` }), 'target samples'),
    el('span', {}, el('i', { style: 'background:#111' }), 'steered point (wasm apply)'),
    el('span', {}, el('i', { style: 'background:#16a34a' }), 'gate boundary in the plane'));
  const state = { view: null };

  function prepare() {
    const s = dimas.find((x) => x.m === Number(stepSel.value));
    const d = ctx.d;
    const idx = subsample(s.n, SAMPLE_CAP);
    const rows = idx.flatMap((i) => [[s.source, i], [s.image, i]]);
    if (s.target) for (const j of subsample(s.k, SAMPLE_CAP)) rows.push([s.target, j]);
    const pca = pca2(rows, d);
    const pts = {
      idx,
      source: idx.map((i) => project(pca, s.source, i)),
      image: idx.map((i) => project(pca, s.image, i)),
      target: s.target ? subsample(s.k, SAMPLE_CAP).map((j) => project(pca, s.target, j)) : [],
    };
    const all = [...pts.source, ...pts.image, ...pts.target];
    const xs = all.map((p) => p[0]), ys = all.map((p) => p[1]);
    let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const pad = 0.08 * Math.max(x1 - x0, y1 - y0, 1e-9);
    x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
    const span = Math.max(x1 - x0, y1 - y0);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    state.view = { s, pca, pts, box: [cx - span / 2, cy - span / 2, span],
      gate: gateInPlane(pca, s.weight, s.bias, ctx.manifest.gate, s.platt) };
    sampleIn.max = s.n - 1;
    if (Number(sampleIn.value) > s.n - 1) sampleIn.value = 0;
  }

  const toPx = ([x, y]) => {
    const [bx, by, span] = state.view.box;
    return [((x - bx) / span) * canvas.width, canvas.height - ((y - by) / span) * canvas.height];
  };

  function draw(selected, steeredPt) {
    const g = canvas.getContext('2d');
    const { pts, gate, box } = state.view;
    g.clearRect(0, 0, canvas.width, canvas.height);
    // Gate boundary s0 + g1 z1 + g2 z2 = s*, where the plane holds enough of w.
    if (gate.inPlane > 0.05 && Number.isFinite(gate.sStar)) {
      const [bx, by, span] = box;
      const c = gate.sStar - gate.s0;
      const seg = [];
      if (Math.abs(gate.g2) > Math.abs(gate.g1)) {
        for (const x of [bx, bx + span]) seg.push([x, (c - gate.g1 * x) / gate.g2]);
      } else {
        for (const y of [by, by + span]) seg.push([(c - gate.g2 * y) / gate.g1, y]);
      }
      const [a, b] = seg.map(toPx);
      g.strokeStyle = '#16a34a'; g.lineWidth = 2.5; g.setLineDash([8, 5]);
      g.beginPath(); g.moveTo(...a); g.lineTo(...b); g.stroke(); g.setLineDash([]);
    }
    g.lineWidth = 1; g.strokeStyle = 'rgba(90,90,90,0.25)';
    g.beginPath();
    pts.source.forEach((p, i) => { g.moveTo(...toPx(p)); g.lineTo(...toPx(pts.image[i])); });
    g.stroke();
    const dots = (list, color, r) => {
      g.fillStyle = color;
      for (const p of list) { const [x, y] = toPx(p); g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill(); }
    };
    dots(pts.target, COLORS.target, 2);
    dots(pts.image, COLORS.image, 2.5);
    dots(pts.source, COLORS.source, 2.5);
    if (selected) {
      const a = toPx(selected), b = toPx(steeredPt);
      g.strokeStyle = '#111'; g.lineWidth = 2;
      g.beginPath(); g.moveTo(...a); g.lineTo(...b); g.stroke();
      g.beginPath(); g.arc(...a, 7, 0, 2 * Math.PI); g.stroke();
      g.fillStyle = '#111'; g.beginPath(); g.moveTo(b[0], b[1] - 7); g.lineTo(b[0] + 7, b[1]); g.lineTo(b[0], b[1] + 7);
      g.lineTo(b[0] - 7, b[1]); g.closePath(); g.fill();
    }
  }

  function update() {
    alphaOut.textContent = Number(alpha.value).toFixed(2);
    const { s, pca, gate } = state.view;
    const i = Math.min(Math.max(0, Math.floor(Number(sampleIn.value) || 0)), s.n - 1);
    const x = s.source.subarray(i * ctx.d, (i + 1) * ctx.d);
    const a = Number(alpha.value);
    const { row, fires } = applySample(ctx, s.m, x, a);
    const gp = gateProbability(s.weight, s.bias, x, s.platt);
    const moved = norm(row.map((v, j) => v - x[j]));
    readout.dataset.step = s.m; readout.dataset.sample = i; readout.dataset.alpha = String(a);
    readout.dataset.fires = String(fires);
    readout.dataset.steered = JSON.stringify(Array.from(row));
    readout.replaceChildren(
      el('div', {}, `step ${s.m}, source sample ${i} of ${s.n}, α = ${a.toFixed(2)}`),
      el('div', {}, 'gate score s = w·x + b = ', fmt(gp.score),
        gp.probability !== null ? `, probability p = ${fmt(gp.probability)} (threshold ${ctx.manifest.gate.threshold})` : ' (calibration none: fires iff s > 0)'),
      el('div', {}, 'gate (wasm apply): ', el('span', { class: fires ? 'fires' : 'nofire' }, fires ? 'fires — steered' : 'does not fire — unchanged')),
      el('div', {}, '‖steered − x‖ = ', el('span', { class: 'moved' }, fmt(moved))),
      el('div', { class: 'progress' }, `PCA plane holds ${pct(gate.inPlane)} of the gate direction; ` +
        `explained variance ${fmt(state.view.pca.variance[0], 3)}, ${fmt(state.view.pca.variance[1], 3)}`));
    draw(project(pca, x), project(pca, row));
  }

  canvas.addEventListener('click', (ev) => {
    const r = canvas.getBoundingClientRect();
    const px = ((ev.clientX - r.left) / r.width) * canvas.width, py = ((ev.clientY - r.top) / r.height) * canvas.height;
    let best = 0, bestD = Infinity;
    state.view.pts.source.forEach((p, k) => {
      const [x, y] = toPx(p); const dd = (x - px) ** 2 + (y - py) ** 2;
      if (dd < bestD) { bestD = dd; best = k; }
    });
    sampleIn.value = state.view.pts.idx[best];
    update();
  });
  canvas.addEventListener('keydown', (ev) => {
    const delta = { ArrowRight: 1, ArrowUp: 1, ArrowLeft: -1, ArrowDown: -1 }[ev.key];
    if (delta === undefined) return;
    ev.preventDefault();
    sampleIn.value = Math.min(Math.max(0, Number(sampleIn.value) + delta), state.view.s.n - 1);
    update();
  });
  stepSel.addEventListener('change', () => { prepare(); update(); });
  alpha.addEventListener('input', update);
  sampleIn.addEventListener('input', update);
  prepare();
  const wrap = el('div', { class: 'plot' },
    el('div', { class: 'plot-controls' },
      el('label', { for: stepSel.id }, 'Step '), stepSel,
      el('label', { for: sampleIn.id }, 'Source sample '), sampleIn,
      el('label', { for: alpha.id }, 'α '), alpha, alphaOut),
    legend, canvas, readout);
  queueMicrotask(update);
  return wrap;
}

/** Loads one artifact (bytes) into a new pane. Never throws: failures are shown in the pane. */
export async function loadBytes(name, bytes) {
  const id = `a${counter++}`;
  const pane = el('section', { class: 'artifact', id, 'data-file': name, 'aria-label': `artifact ${name}` });
  const close = el('button', { type: 'button', onclick: () => pane.remove(), 'aria-label': `close ${name}` }, 'Close');
  pane.append(el('h2', {}, el('span', {}, name), close));
  const progress = el('p', { class: 'progress', role: 'status' }, `parsing ${(bytes.length / 1e6).toFixed(2)} MB…`);
  pane.append(progress);
  panes.append(pane);
  await yieldToBrowser();
  let artifact;
  try {
    artifact = steermap.loadArtifact(bytes);
  } catch (e) {
    progress.remove();
    pane.append(el('h3', {}, 'Validation'), validationBlock(e, null));
    pane.dataset.state = 'invalid';
    return pane;
  }
  let deepErr = null;
  try { artifact.validate({ deep: true }); } catch (e) { deepErr = e; }
  const manifest = artifact.manifest();
  const steerer = artifact.prepare();
  const ctx = { id, artifact, steerer, manifest, d: steerer.hiddenSize, tokens: Array.from(steerer.tokens) };
  pane.append(el('h3', {}, 'Validation'), validationBlock(null, deepErr), el('h3', {}, 'Manifest'), manifestBlock(manifest));
  progress.textContent = 'computing per-step statistics…';
  pane.append(progress);
  await yieldToBrowser();
  const steps = [];
  for (let m = 0; m < steerer.numSteps; m++) {
    steps.push(stepStats(ctx, m));
    progress.textContent = `computing per-step statistics… ${m + 1}/${steerer.numSteps}`;
    await yieldToBrowser();
  }
  progress.remove();
  pane.append(el('h3', {}, 'Steps'), stepTable(steps), el('h3', {}, 'Step view (2-D PCA)'), plotView(ctx, steps),
    el('details', {}, el('summary', {}, 'Manifest JSON'), el('pre', {}, JSON.stringify(manifest, null, 2))));
  pane.dataset.state = deepErr ? 'deep-invalid' : 'valid';
  return pane;
}

async function loadFiles(files) {
  for (const f of files) {
    statusEl.textContent = `reading ${f.name}…`;
    await loadBytes(f.name, new Uint8Array(await f.arrayBuffer()));
  }
  statusEl.textContent = `${panes.children.length} file(s) shown.`;
}

export async function loadUrl(url) {
  const name = decodeURIComponent(url.split('/').pop());
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: HTTP ${res.status}`);
  return loadBytes(name, new Uint8Array(await res.arrayBuffer()));
}

async function main() {
  await init({ module_or_path: new URL('./steermap_wasm_bg.wasm', import.meta.url) });
  catalogue = new Map(steermap.errorCatalogue().map((e) => [e.code, e]));
  const picker = $('#picker');
  picker.addEventListener('change', () => loadFiles([...picker.files]));
  const drop = $('#drop');
  drop.addEventListener('keydown', (ev) => { if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); picker.click(); } });
  for (const target of [drop, document.body]) {
    target.addEventListener('dragover', (ev) => { ev.preventDefault(); drop.classList.add('over'); });
    target.addEventListener('dragleave', () => drop.classList.remove('over'));
    target.addEventListener('drop', (ev) => { ev.preventDefault(); drop.classList.remove('over'); loadFiles([...ev.dataTransfer.files]); });
  }
  const urls = new URL(location.href).searchParams.getAll('load');
  if (!urls.length && location.protocol.startsWith('http')) {
    // `steermap view FILE...` serves the list of preloaded files here.
    try { const r = await fetch('preload.json'); if (r.ok) urls.push(...(await r.json())); } catch { /* none */ }
  }
  statusEl.textContent = urls.length ? `loading ${urls.length} file(s)…` : 'Ready: open or drop artifact files.';
  for (const u of urls) {
    try { await loadUrl(u); } catch (e) { statusEl.textContent = `could not fetch ${u}: ${e.message}`; }
  }
  if (urls.length) statusEl.textContent = `${panes.children.length} file(s) shown.`;
  document.body.dataset.ready = 'true';
}

window.steermapViewer = { loadBytes, loadUrl, ready: main().catch((e) => {
  statusEl.textContent = `The viewer could not start: ${e.message}`;
  throw e;
}) };

// steermap viewer: loads artifacts with the wasm runtime (`--target web` build, copied next to
// this file by scripts/build-viewer.sh), one Web Worker (worker.mjs) per artifact, and shows
// manifest, validation, per-step statistics and a 2-D PCA view per step. Every steered point
// and every gate decision shown comes from `Steerer.apply`; analysis.mjs only projects and
// summarises for display.

import { formatVector, parseVector } from './vector.mjs';

const $ = (sel, root = document) => root.querySelector(sel);
const statusEl = $('#status');
const panes = $('#panes');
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

// Codes raised before a steermap manifest is found: the file is not a steermap artifact at all.
const NOT_STEERMAP = new Set(['truncated', 'invalid_header', 'invalid_offsets', 'missing_manifest', 'unsupported_format']);

function validationBlock(err, deepErr) {
  if (!err && !deepErr) {
    return el('div', { class: 'validation valid', 'data-valid': 'true' },
      el('strong', {}, 'Valid.'), ' Loaded and validated (SPEC §2–§4.3) and deep-validated (§4.4) by the steermap runtime.');
  }
  const e = err ?? deepErr;
  const info = catalogue.get(e.code);
  // A limit broken by the first 8 bytes of a file that is not safetensors (a text file, an image,
  // an archive: their first bytes read as an absurd header length) also means "not an artifact".
  const notSteermap = err && (NOT_STEERMAP.has(e.code) || (e.code === 'limit_exceeded' && e.safetensorsLike === false));
  const plain = notSteermap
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
    provenanceBlock(m.provenance ?? {}));
}

/** Provenance (free-form, SPEC §3.4) as a short reading of the keys steermap-export writes
 * (writer, data and split, solver, gate fit), like `steermap inspect`; every key under a
 * disclosure. Unknown layouts are listed key by key. */
function provenanceBlock(p) {
  const text = (v) => (v === undefined || v === null ? undefined : typeof v === 'object' ? JSON.stringify(v) : String(v));
  const join = (parts, sep = ', ') => (parts.filter((x) => x !== undefined && x !== '').join(sep) || undefined);
  const summary = [];
  if (p.exporter !== undefined) {
    summary.push(['written by', join([text(p.exporter), text(p.exporter_version),
      p.created_at !== undefined ? `created ${p.created_at}` : undefined, p.seed !== undefined ? `seed ${p.seed}` : undefined])]);
  }
  const data = p.data;
  if (data && typeof data === 'object') {
    const sp = data.split;
    summary.push(['data', join([text(data.description), sp && typeof sp === 'object'
      ? `split ${sp.setting ?? '?'} (train ${sp.train_episodes ?? '?'} episodes / ${sp.train_rows ?? '?'} rows, held out ${sp.test_episodes ?? '?'} / ${sp.test_rows ?? '?'})`
      : undefined], '; ')]);
  } else if (data !== undefined) summary.push(['data', text(data)]);
  const sv = p.solver;
  if (sv && typeof sv === 'object') {
    const params = sv.params && typeof sv.params === 'object' ? `(${Object.entries(sv.params).map(([k, v]) => `${k}=${v}`).join(', ')})` : undefined;
    summary.push(['solver', join([text(sv.name), params, sv.converged === true ? 'converged' : sv.converged === false ? 'NOT converged' : undefined,
      typeof sv.marginal_error === 'number' ? `marginal error ${sv.marginal_error.toExponential(2)}` : undefined], ' ')]);
  }
  if (p.gate && typeof p.gate === 'object') summary.push(['gate fit', join([text(p.gate.model), text(p.gate.calibration)], ' + ')]);
  if (p.gate_accuracy_kind !== undefined) summary.push(['gate accuracy', `${p.gate_accuracy_kind} (per step in the table)`]);
  const entries = Object.entries(p);
  const body = summary.length ? dl(summary.filter(([, v]) => v !== undefined))
    : entries.length ? dl(entries) : el('p', {}, 'none');
  return el('section', { 'aria-label': 'provenance', class: 'provenance' }, el('h4', {}, 'Provenance'), body,
    summary.length ? el('details', {}, el('summary', {}, `all ${entries.length} provenance keys`),
      el('dl', { class: 'manifest' }, entries.flatMap(([k, v]) => [el('dt', {}, k), el('dd', { 'data-raw': k }, typeof v === 'object' && v !== null ? JSON.stringify(v) : fmt(v, 6))]))) : null);
}

/** A Web Worker (worker.mjs) holding one artifact; `call(op, args)` → Promise of its result. */
function spawnWorker(onProgress) {
  // The single-file build (bundle.mjs) defines STEERMAP_WORKER_URL: a classic worker from a blob
  // URL, the only kind Chromium starts on a file:// page.
  const w = globalThis.STEERMAP_WORKER_URL ? new Worker(globalThis.STEERMAP_WORKER_URL)
    : new Worker(new URL('./worker.mjs', import.meta.url), { type: 'module' });
  const pending = new Map();
  let seq = 0;
  w.onmessage = ({ data }) => {
    if ('progress' in data) return onProgress(data.progress);
    const p = pending.get(data.seq);
    pending.delete(data.seq);
    if (data.ok) p.resolve(data.result);
    else p.reject(Object.assign(new Error(data.error.message), data.error));
  };
  w.onerror = (ev) => { for (const p of pending.values()) p.reject(new Error(ev.message || 'worker failed')); pending.clear(); };
  return {
    call(op, args = {}, transfer = []) {
      const id = ++seq;
      return new Promise((resolve, reject) => { pending.set(id, { resolve, reject }); w.postMessage({ seq: id, op, ...args }, transfer); });
    },
    terminate: () => w.terminate(),
  };
}

function stepTable(steps, provenance = {}) {
  const rate = (r) => (r ? `${pct(r.rate)}` : '—');
  // The exporter's gate accuracy per step (provenance, when recorded), next to apply's firing rates.
  const acc = Array.isArray(provenance.gate_accuracy) ? provenance.gate_accuracy : null;
  return el('table', { class: 'steps' },
    el('caption', { class: 'sr' }, 'per-step statistics'),
    el('thead', {}, el('tr', {}, ['step', 'source n', 'target k', 'gate ‖w‖', 'gate b', 'Platt A', 'Platt B',
      'fires on source', 'fires on target', 'mean ‖y − x‖', ...(acc ? ['gate accuracy (fit)'] : [])].map((h) => el('th', { scope: 'col' }, h)))),
    el('tbody', {}, steps.map((s) => el('tr', { 'data-step': s.m },
      el('th', { scope: 'row' }, s.m), el('td', {}, fmt(s.n)), el('td', {}, fmt(s.k)), el('td', {}, fmt(s.wNorm)),
      el('td', {}, fmt(s.bias)), el('td', {}, s.platt ? fmt(s.platt[0]) : '—'), el('td', {}, s.platt ? fmt(s.platt[1]) : '—'),
      el('td', { title: s.fireSource ? `on ${s.fireSource.of} samples` : '' }, rate(s.fireSource)),
      el('td', { title: s.fireTarget ? `on ${s.fireTarget.of} samples` : '' }, rate(s.fireTarget)),
      el('td', {}, s.displacement !== null ? fmt(s.displacement) : s.shiftNorm !== null ? `‖δ‖ ${fmt(s.shiftNorm)}` : '—'),
      acc ? el('td', { title: provenance.gate_accuracy_kind ?? '' }, typeof acc[s.m] === 'number' ? acc[s.m].toFixed(3) : '—') : null))));
}

const COLORS = { source: '#0b5cad', image: '#c2410c', target: '#6b21a8' };
const SEGMENTS = 400; // transport segments drawn per step at most

function plotView(ctx, steps) {
  const dimas = steps.filter((s) => s.n !== null);
  if (!dimas.length) return el('p', {}, `No stored samples to plot (method ${ctx.manifest.method}).`);
  const id = ctx.id;
  const gate = ctx.manifest.gate;
  const stepSel = el('select', { id: `${id}-step`, class: 'step-select' },
    dimas.map((s) => el('option', { value: s.m }, `step ${s.m}`)));
  const alpha = el('input', { id: `${id}-alpha`, class: 'alpha', type: 'range', min: 0, max: 1, step: 0.01,
    value: ctx.defaultAlpha.toFixed(2), 'aria-describedby': `${id}-alpha-value` });
  const alphaOut = el('output', { id: `${id}-alpha-value`, for: `${id}-alpha` }, alpha.value);
  const sampleIn = el('input', { id: `${id}-sample`, class: 'sample', type: 'number', min: 0, value: 0, step: 1 });
  const canvas = el('canvas', { class: 'pca', width: 640, height: 640, tabindex: 0, role: 'img',
    'aria-label': 'PCA view of the step: source, image and target samples; click or use the arrow keys to pick a source sample' });
  const readout = el('div', { class: 'readout', 'aria-live': 'polite' });
  // Paste an activation vector as the point to steer (instead of a stored sample).
  const vecIn = el('textarea', { id: `${id}-vector`, class: 'vector', rows: 3, spellcheck: 'false',
    placeholder: `${ctx.d} numbers: 0.12, -0.5, … or [0.12, -0.5, …]`, 'aria-describedby': `${id}-vector-help ${id}-vector-error` });
  const vecErr = el('p', { id: `${id}-vector-error`, class: 'vector-error', role: 'alert' });
  const vecUse = el('button', { type: 'button', class: 'use-vector' }, 'Steer this vector');
  const vecFill = el('button', { type: 'button', class: 'fill-vector' }, 'Copy the current sample here');
  const pointBox = el('fieldset', { class: 'point' },
    el('legend', {}, 'Or paste an activation vector'),
    el('label', { for: vecIn.id, id: `${id}-vector-help` },
      `d = ${ctx.d} numbers, comma or space separated, or a JSON array (Ctrl+Enter steers it). Picking a sample switches back.`),
    vecIn, el('div', { class: 'vector-buttons' }, vecUse, vecFill), vecErr);
  const segNote = el('em', { class: 'seg-note' });
  const legend = el('p', { class: 'legend' },
    el('span', {}, el('i', { style: `background:${COLORS.source}` }), 'source x'),
    el('span', {}, el('i', { style: `background:${COLORS.image}` }), 'image y (segments x → y', segNote, ')'),
    el('span', {}, el('i', { style: `background:${COLORS.target}` }), 'target samples'),
    el('span', {}, el('i', { style: 'background:#111' }), 'steered point (wasm apply)'),
    el('span', {}, el('i', { style: 'background:#16a34a' }), 'gate boundary in the plane'));
  // point: {kind: 'sample'} (the number field) or {kind: 'vector', values, n} (the n-th paste).
  const state = { view: null, s: null, seq: 0, point: { kind: 'sample' }, pastes: 0 };

  async function prepare() {
    const s = dimas.find((x) => x.m === Number(stepSel.value));
    const v = await ctx.worker.call('view', { step: s.m, gate });
    const all = [...v.source, ...v.image, ...v.target];
    const xs = all.map((p) => p[0]), ys = all.map((p) => p[1]);
    let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const pad = 0.08 * Math.max(x1 - x0, y1 - y0, 1e-9);
    x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
    const span = Math.max(x1 - x0, y1 - y0);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    state.s = s;
    state.view = { ...v, box: [cx - span / 2, cy - span / 2, span] };
    const every = Math.ceil(v.source.length / SEGMENTS);
    segNote.textContent = every > 1 ? `; drawn for every ${every}th sample` : '';
    sampleIn.max = s.n - 1;
    if (Number(sampleIn.value) > s.n - 1) sampleIn.value = 0;
  }

  const toPx = ([x, y]) => {
    const [bx, by, span] = state.view.box;
    return [((x - bx) / span) * canvas.width, canvas.height - ((y - by) / span) * canvas.height];
  };

  function draw(selected, steeredPt) {
    const g = canvas.getContext('2d');
    const { gate: gp, box } = state.view;
    const pts = state.view;
    g.clearRect(0, 0, canvas.width, canvas.height);
    // Gate boundary s0 + g1 z1 + g2 z2 = s*, where the plane holds enough of w.
    if (gp.inPlane > 0.05 && Number.isFinite(gp.sStar)) {
      const [bx, by, span] = box;
      const c = gp.sStar - gp.s0;
      const seg = Math.abs(gp.g2) > Math.abs(gp.g1)
        ? [bx, bx + span].map((x) => [x, (c - gp.g1 * x) / gp.g2])
        : [by, by + span].map((y) => [(c - gp.g2 * y) / gp.g1, y]);
      const [a, b] = seg.map(toPx);
      g.strokeStyle = '#16a34a'; g.lineWidth = 2.5; g.setLineDash([8, 5]);
      g.beginPath(); g.moveTo(...a); g.lineTo(...b); g.stroke(); g.setLineDash([]);
    }
    // Transport segments x → y: a readable subset (every k-th plotted sample, at most SEGMENTS).
    const every = Math.max(1, Math.ceil(pts.source.length / SEGMENTS));
    g.lineWidth = 1; g.strokeStyle = 'rgba(90,90,90,0.35)';
    g.beginPath();
    for (let i = 0; i < pts.source.length; i += every) { g.moveTo(...toPx(pts.source[i])); g.lineTo(...toPx(pts.image[i])); }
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

  async function update() {
    alphaOut.textContent = Number(alpha.value).toFixed(2);
    const seq = ++state.seq;
    const s = state.s;
    const i = Math.min(Math.max(0, Math.floor(Number(sampleIn.value) || 0)), s.n - 1);
    const a = Number(alpha.value);
    const point = state.point;
    const args = point.kind === 'vector' ? { vector: point.values } : { sample: i };
    const r = await ctx.worker.call('apply', { step: s.m, alpha: a, gate, ...args });
    if (seq !== state.seq) return; // a newer request is on its way
    const pointKey = point.kind === 'vector' ? `v${point.n}` : String(i);
    Object.assign(readout.dataset, { step: s.m, point: point.kind, sample: point.kind === 'vector' ? '' : i, alpha: String(a),
      key: `${s.m}/${pointKey}/${a}`, fires: String(r.fires), score: String(r.score), probability: String(r.probability),
      steered: JSON.stringify(Array.from(r.row)) });
    const what = point.kind === 'vector' ? `the pasted vector (${ctx.d} values)` : `source sample ${i} of ${s.n}`;
    readout.replaceChildren(
      el('div', {}, `step ${s.m}, ${what}, α = ${a.toFixed(2)}`),
      el('div', {}, 'gate score s = w·x + b = ', fmt(r.score),
        r.probability !== null ? `, probability p = ${fmt(r.probability)} (fires when p > ${gate.threshold})` : ' (calibration none: fires when s > 0)'),
      el('div', {}, 'gate decision (wasm apply): ', el('span', { class: r.fires ? 'fires' : 'nofire' }, r.fires ? 'fires — steered' : 'does not fire — unchanged')),
      el('div', {}, '‖steered − x‖ = ', el('span', { class: 'moved' }, fmt(r.moved))),
      el('div', { class: 'progress' }, `PCA plane holds ${pct(state.view.gate.inPlane)} of the gate direction; ` +
        `explained variance ${fmt(state.view.variance[0], 3)}, ${fmt(state.view.variance[1], 3)}`));
    draw(r.xy, r.steeredXY);
  }

  const toSample = () => { state.point = { kind: 'sample' }; pointBox.classList.remove('active'); };
  function useVector() {
    const parsed = parseVector(vecIn.value, ctx.d);
    if (parsed.error) {
      vecErr.textContent = parsed.error;
      vecIn.setAttribute('aria-invalid', 'true');
      return;
    }
    vecErr.textContent = '';
    vecIn.removeAttribute('aria-invalid');
    state.point = { kind: 'vector', values: parsed.values, n: ++state.pastes };
    pointBox.classList.add('active');
    update();
  }
  vecUse.addEventListener('click', useVector);
  vecIn.addEventListener('keydown', (ev) => { if (ev.key === 'Enter' && (ev.ctrlKey || ev.metaKey)) { ev.preventDefault(); useVector(); } });
  vecFill.addEventListener('click', async () => {
    const i = Math.min(Math.max(0, Math.floor(Number(sampleIn.value) || 0)), state.s.n - 1);
    vecIn.value = formatVector(await ctx.worker.call('sample', { step: state.s.m, sample: i }));
    vecIn.focus();
  });

  canvas.addEventListener('click', (ev) => {
    const r = canvas.getBoundingClientRect();
    const px = ((ev.clientX - r.left) / r.width) * canvas.width, py = ((ev.clientY - r.top) / r.height) * canvas.height;
    let best = 0, bestD = Infinity;
    state.view.source.forEach((p, k) => {
      const [x, y] = toPx(p); const dd = (x - px) ** 2 + (y - py) ** 2;
      if (dd < bestD) { bestD = dd; best = k; }
    });
    sampleIn.value = state.view.idx[best];
    toSample();
    update();
  });
  canvas.addEventListener('keydown', (ev) => {
    const delta = { ArrowRight: 1, ArrowUp: 1, ArrowLeft: -1, ArrowDown: -1 }[ev.key];
    if (delta === undefined) return;
    ev.preventDefault();
    sampleIn.value = Math.min(Math.max(0, Number(sampleIn.value) + delta), state.s.n - 1);
    toSample();
    update();
  });
  stepSel.addEventListener('change', async () => { await prepare(); await update(); });
  alpha.addEventListener('input', update);
  sampleIn.addEventListener('input', () => { toSample(); update(); });
  const wrap = el('div', { class: 'plot' },
    el('div', { class: 'plot-controls' },
      el('label', { for: stepSel.id }, 'Step '), stepSel,
      el('label', { for: sampleIn.id }, 'Source sample '), sampleIn,
      el('label', { for: alpha.id }, 'α '), alpha, alphaOut),
    legend, canvas, readout, pointBox);
  wrap.ready = prepare().then(update);
  return wrap;
}

/**
 * Loads one artifact into a new pane, in its own Web Worker. `source` is {file}, {bytes} or
 * {url}. Never throws: failures are shown in the pane.
 */
async function loadInto(name, source) {
  const id = `a${counter++}`;
  const pane = el('section', { class: 'artifact', id, 'data-file': name, 'aria-label': `artifact ${name}` });
  const progress = el('p', { class: 'progress', role: 'status' }, 'starting…');
  const worker = spawnWorker((text) => { progress.textContent = text; });
  const close = el('button', { type: 'button', onclick: () => { worker.terminate(); pane.remove(); }, 'aria-label': `close ${name}` }, 'Close');
  pane.append(el('h2', {}, el('span', {}, name), close), progress);
  panes.append(pane);
  let info;
  try {
    info = await worker.call('load', source, source.bytes ? [source.bytes.buffer] : []);
  } catch (e) {
    info = { error: { code: e.code ?? null, name: e.name, message: e.message } };
  }
  if (info.catalogue) catalogue = new Map(info.catalogue.map((e) => [e.code, e]));
  if (info.error) {
    worker.terminate();
    progress.remove();
    pane.append(el('h3', {}, 'Validation'), validationBlock(info.error, null));
    pane.dataset.state = 'invalid';
    return pane;
  }
  const ctx = { id, worker, manifest: info.manifest, d: info.d, tokens: info.tokens, defaultAlpha: info.defaultAlpha };
  const plot = plotView(ctx, info.steps);
  pane.append(el('h3', {}, 'Validation'), validationBlock(null, info.deepError), el('h3', {}, 'Manifest'), manifestBlock(info.manifest),
    el('h3', {}, 'Steps'), el('div', { class: 'table-wrap', tabindex: 0, role: 'region', 'aria-label': 'per-step statistics' },
      stepTable(info.steps, info.manifest.provenance ?? {})), el('h3', {}, 'Step view (2-D PCA)'), plot,
    el('details', {}, el('summary', {}, 'Manifest JSON'), el('pre', {}, JSON.stringify(info.manifest, null, 2))));
  pane.append(progress);
  try { await plot.ready; } catch (e) { progress.textContent = `plot failed: ${e.message}`; }
  if (!progress.textContent) progress.remove();
  pane.dataset.state = info.deepError ? 'deep-invalid' : 'valid';
  return pane;
}

/** Loads one artifact from bytes (a Uint8Array, transferred to the worker). */
export const loadBytes = (name, bytes) => loadInto(name, { bytes });

async function loadFiles(files) {
  for (const f of files) {
    statusEl.textContent = `reading ${f.name}…`;
    await loadInto(f.name, { file: f });
  }
  statusEl.textContent = `${panes.children.length} file(s) shown.`;
}

export function loadUrl(url) {
  return loadInto(decodeURIComponent(url.split('/').pop()), { url: new URL(url, location.href).href });
}

async function main() {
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

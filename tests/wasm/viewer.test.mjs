// The browser viewer (viewer/, built into target/viewer by scripts/build-viewer.sh) in headless
// Chromium. A driver script injected into the page opens files through the real file picker
// (input.files + change): a conformance vector, a generated artifact, a paper-demo artifact
// (tests/wasm/viewer-fixtures/, see its README) and files that are malformed or not artifacts at
// all; it moves the α slider, picks samples, pastes activation vectors (valid and wrong ones),
// and POSTs what the DOM shows. Node checks it against the manifest and against `Steerer.apply`
// of the Node build of the same wasm module (bit-identical). A copy of the single-file page is
// opened from file://. Then, over the DevTools protocol, real key presses drive the controls and a
// screenshot of two artifacts side by side is taken into target/viewer-shots/viewer.png
// (docs/viewer.png is a copy). Chromium lookup and STEERMAP_SKIP_BROWSER=1 as in
// browser.test.mjs.
import assert from 'node:assert/strict';
import { spawn, spawnSync } from 'node:child_process';
import { existsSync, mkdirSync, mkdtempSync, readFileSync, rmSync, statSync, writeFileSync } from 'node:fs';
import http from 'node:http';
import os from 'node:os';
import path from 'node:path';
import { test } from 'node:test';

import { here, loadNodeModule, nativeExample, readVectorManifest, repoRoot, requireFile, runChromium, targetDir, vectorsDir } from './helpers.mjs';

const TIMEOUT_MS = Number(process.env.STEERMAP_BROWSER_TIMEOUT_MS ?? 120_000);
const skip = process.env.STEERMAP_SKIP_BROWSER === '1';
const viewerDir = process.env.STEERMAP_VIEWER_DIR ?? path.join(targetDir, 'viewer');
const shotsDir = path.join(targetDir, 'viewer-shots');

const VALID = 'cases/dimas-platt-threshold-0.3.steer.safetensors';
const MALFORMED = ['cases/bad-manifest-not-json.steer.safetensors', 'cases/bad-empty-file.steer.safetensors',
  'cases/bad-header-array.steer.safetensors', 'cases/bad-header-length-over-limit.steer.safetensors'];
// A DiMaS artifact written by the paper demo (examples/paper_demo, see viewer-fixtures/README.md).
const fixturesDir = path.join(here, 'viewer-fixtures');
const PAPER = 'z-displacement-dimas-increase.steer.safetensors';
const SIDE_BY_SIDE = ['z-displacement-dimas-decrease.steer.safetensors', PAPER]; // the screenshot

function findChromium() {
  const env = process.env.STEERMAP_CHROMIUM;
  if (env) return existsSync(env) ? env : null;
  for (const c of ['/usr/bin/chromium', '/usr/bin/chromium-browser']) if (existsSync(c)) return c;
  const w = spawnSync('sh', ['-c', 'command -v chromium || command -v chromium-browser'], { encoding: 'utf8' });
  return w.status === 0 ? w.stdout.trim() : null;
}

// Runs inside the page (served as /driver.mjs). `pastes`: [{text, step, alpha}] typed into the
// synthetic demo pane's paste box (Node computes them from the artifact).
const driver = (pastes) => `
const post = (o) => fetch('/results', { method: 'POST', body: JSON.stringify(o) });
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
async function waitFor(f, what) {
  for (let i = 0; i < 600; i++) { const v = f(); if (v) return v; await sleep(50); }
  throw new Error('timed out waiting for ' + what);
}
async function open(files) {
  const dt = new DataTransfer();
  for (const f of files) {
    if (typeof f === 'string') dt.items.add(new File([await (await fetch(f)).arrayBuffer()], f.split('/').pop()));
    else dt.items.add(new File([f.text], f.name));
  }
  const before = document.querySelectorAll('#panes .artifact[data-state]').length;
  const picker = document.getElementById('picker');
  picker.files = dt.files;
  picker.dispatchEvent(new Event('change'));
  await waitFor(() => document.querySelectorAll('#panes .artifact[data-state]').length === before + files.length, 'panes');
}
function describe(pane) {
  const v = pane.querySelector('.validation');
  return {
    file: pane.dataset.file, state: pane.dataset.state, valid: v?.dataset.valid, code: v?.dataset.code ?? null,
    validationText: v?.textContent ?? '', notSteermap: pane.querySelector('.not-steermap')?.textContent ?? null,
    fields: Object.fromEntries([...pane.querySelectorAll('dd[data-field]')].map((d) => [d.closest('section').getAttribute('aria-label') + '/' + d.dataset.field, d.textContent])),
    raw: Object.fromEntries([...pane.querySelectorAll('dd[data-raw]')].map((d) => [d.dataset.raw, d.textContent])),
    rows: [...pane.querySelectorAll('table.steps tbody tr')].map((tr) => [...tr.children].map((c) => c.textContent)),
    headers: [...pane.querySelectorAll('table.steps thead th')].map((c) => c.textContent),
  };
}
const readout = (pane) => {
  const r = pane.querySelector('.readout');
  return { step: Number(r.dataset.step), point: r.dataset.point, sample: r.dataset.sample === '' ? null : Number(r.dataset.sample),
    alpha: Number(r.dataset.alpha), fires: r.dataset.fires === 'true', score: Number(r.dataset.score),
    probability: r.dataset.probability === 'null' ? null : Number(r.dataset.probability),
    steered: JSON.parse(r.dataset.steered), text: r.textContent, alphaShown: pane.querySelector('output[for]').textContent };
};
function setStep(pane, step) {
  const sel = pane.querySelector('.step-select');
  if (String(step) !== sel.value) { sel.value = String(step); sel.dispatchEvent(new Event('change')); }
}
function setAlpha(pane, alpha) {
  const a = pane.querySelector('input.alpha'); a.value = String(alpha); a.dispatchEvent(new Event('input'));
  return Number(a.value);
}
async function slide(pane, settings) {
  const out = [];
  for (const { step, sample, alpha } of settings) {
    setStep(pane, step);
    const s = pane.querySelector('input.sample'); s.value = String(sample); s.dispatchEvent(new Event('input'));
    const a = setAlpha(pane, alpha);
    const r = pane.querySelector('.readout');
    await waitFor(() => r.dataset.key === step + '/' + sample + '/' + a, 'readout ' + step + '/' + sample + '/' + alpha);
    out.push(readout(pane));
  }
  return out;
}
async function paste(pane, cases) {
  const out = [];
  const box = pane.querySelector('textarea.vector'), err = pane.querySelector('.vector-error'), r = pane.querySelector('.readout');
  let n = 0;
  for (const { text, step, alpha } of cases) {
    setStep(pane, step);
    const a = setAlpha(pane, alpha);
    await waitFor(() => r.dataset.key?.startsWith(step + '/') && r.dataset.key.endsWith('/' + a), 'slider');
    const keyBefore = r.dataset.key;
    box.value = text;
    pane.querySelector('button.use-vector').click();
    await sleep(0);
    if (err.textContent) { out.push({ error: err.textContent, invalid: box.getAttribute('aria-invalid'), keyBefore, keyAfter: r.dataset.key }); continue; }
    n++;
    await waitFor(() => r.dataset.key === step + '/v' + n + '/' + a, 'pasted vector ' + n);
    out.push({ ...readout(pane), invalid: box.getAttribute('aria-invalid') });
  }
  // "Copy the current sample here", then a sample picked again leaves vector mode.
  const s = pane.querySelector('input.sample'); s.value = '3'; s.dispatchEvent(new Event('input'));
  await waitFor(() => r.dataset.point === 'sample' && r.dataset.sample === '3', 'back to sample 3');
  box.value = '';
  pane.querySelector('button.fill-vector').click();
  const filled = await waitFor(() => box.value.length && box.value, 'fill');
  return { cases: out, filled, filledStep: Number(r.dataset.step) };
}
try {
  await window.steermapViewer.ready;
  await open(['/vectors/${VALID}', '/demo/demo.steer.safetensors']);
  await open(['/fixtures/${PAPER}']);
  await open([...${JSON.stringify(MALFORMED.map((m) => '/vectors/' + m))}, { name: 'notes.txt', text: 'just some notes, not an artifact' }]);
  const panes = [...document.querySelectorAll('#panes .artifact')];
  const result = { panes: panes.map(describe) };
  result.slides = {
    valid: await slide(panes[0], [{ step: 0, sample: 0, alpha: 0.37 }, { step: 0, sample: 1, alpha: 1 }, { step: 0, sample: 0, alpha: 0 }]),
    demo: await slide(panes[1], [{ step: 1, sample: 5, alpha: 0.25 }, { step: 2, sample: 17, alpha: 0.8 }, { step: 2, sample: 17, alpha: 0.81 }]),
    paper: await slide(panes[2], [{ step: 0, sample: 0, alpha: 0.5 }, { step: 4, sample: 11, alpha: 0.2 }, { step: 4, sample: 11, alpha: 0.9 },
      { step: 9, sample: 2, alpha: 1 }]),
  };
  result.paste = await paste(panes[1], ${JSON.stringify(pastes)});
  result.status = document.getElementById('status').textContent;
  await post(result);
} catch (e) { await post({ fatal: String(e?.stack ?? e) }); }
`;

const MIME = { '.html': 'text/html', '.mjs': 'text/javascript', '.js': 'text/javascript', '.wasm': 'application/wasm',
  '.css': 'text/css', '.json': 'application/json', '.png': 'image/png' };

function serve(demoDir, onResults, driverText) {
  const roots = [['/vectors/', vectorsDir], ['/demo/', demoDir], ['/fixtures/', fixturesDir], ['/', viewerDir]];
  const server = http.createServer((req, res) => {
    const url = new URL(req.url, 'http://127.0.0.1');
    if (req.method === 'POST' && url.pathname === '/results') {
      const chunks = [];
      req.on('data', (c) => chunks.push(c));
      req.on('end', () => { res.writeHead(204).end(); onResults(JSON.parse(Buffer.concat(chunks).toString('utf8'))); });
      return;
    }
    const send = (type, body) => res.writeHead(200, { 'content-type': type, 'cache-control': 'no-store' }).end(body);
    if (url.pathname === '/driver.mjs') return send('text/javascript', driverText);
    if (url.pathname === '/test.html') {
      const html = readFileSync(path.join(viewerDir, 'index.html'), 'utf8')
        .replace('</body>', '<script type="module" src="/driver.mjs"></script>\n</body>');
      return send('text/html', html);
    }
    const [prefix, root] = roots.find(([p]) => url.pathname.startsWith(p));
    let rel = decodeURIComponent(url.pathname.slice(prefix.length)) || 'index.html';
    const f = path.resolve(root, rel);
    if (!f.startsWith(path.resolve(root) + path.sep) || !existsSync(f) || !statSync(f).isFile()) {
      return res.writeHead(404, { 'content-type': 'text/plain' }).end('not found');
    }
    send(MIME[path.extname(f)] ?? 'application/octet-stream', readFileSync(f));
  });
  return new Promise((resolve) => server.listen(0, '127.0.0.1', () => resolve(server)));
}

function chromiumArgs(profile) {
  return ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic', '--disable-dev-shm-usage',
    '--no-default-browser-check', `--user-data-dir=${profile}`];
}

/** Opens `url` (helpers.runChromium) and returns the page's report, failing with Chromium's stderr. */
async function runPage(chromium, url, results) {
  const { report, stderr } = await runChromium(chromium, url, results, TIMEOUT_MS);
  assert.equal(typeof report, 'object', `${report}\nchromium stderr (tail):\n${stderr}`);
  return report;
}

// Chromium's --screenshot does not wait for workers, so the shot is taken over the DevTools
// protocol on a pipe (--remote-debugging-pipe: NUL-separated JSON on fds 3/4; no WebSocket or
// puppeteer), once every pane is loaded and every readout shows a steered point. Async: the page
// is served by this process. Then `after({ evaluate, key, insertText })` runs on the same page
// (real key events through Input.dispatchKeyEvent) and its result is returned.
async function screenshot(chromium, url, out, panes, after = async () => null) {
  const profile = mkdtempSync(path.join(os.tmpdir(), 'steermap-viewer-shot-'));
  const child = spawn(chromium, [...chromiumArgs(profile), '--hide-scrollbars', '--window-size=1500,2300',
    '--remote-debugging-pipe', 'about:blank'], { stdio: ['ignore', 'ignore', 'pipe', 'pipe', 'pipe'], detached: true });
  let stderr = '';
  child.stderr.on('data', (d) => { stderr = (stderr + d).slice(-2000); });
  const waiting = new Map();
  let buf = '', next = 0;
  child.stdio[4].on('data', (d) => {
    buf += d;
    for (let i; (i = buf.indexOf('\0')) >= 0; buf = buf.slice(i + 1)) {
      const msg = JSON.parse(buf.slice(0, i));
      if (msg.id && waiting.has(msg.id)) { waiting.get(msg.id)(msg); waiting.delete(msg.id); }
    }
  });
  const send = (method, params = {}, sessionId = undefined) => new Promise((resolve, reject) => {
    const id = ++next;
    waiting.set(id, (m) => (m.error ? reject(new Error(`${method}: ${JSON.stringify(m.error)}`)) : resolve(m.result)));
    child.stdio[3].write(JSON.stringify({ id, method, params, sessionId }) + '\0');
  });
  try {
    const { targetId } = await send('Target.createTarget', { url });
    const { sessionId } = await send('Target.attachToTarget', { targetId, flatten: true });
    const probe = `document.querySelectorAll('.artifact[data-state]').length + '/' + document.querySelectorAll('.readout[data-steered]').length`;
    let state = '';
    for (let i = 0; i < 600 && state !== `${panes}/${panes}`; i++) {
      state = (await send('Runtime.evaluate', { expression: probe, returnByValue: true }, sessionId)).result.value;
      await new Promise((r) => setTimeout(r, 50));
    }
    assert.equal(state, `${panes}/${panes}`, 'panes loaded / readouts shown before the screenshot');
    const { data } = await send('Page.captureScreenshot', { format: 'png', captureBeyondViewport: true }, sessionId);
    writeFileSync(out, Buffer.from(data, 'base64'));
    const evaluate = async (expression) => {
      const r = await send('Runtime.evaluate', { expression, returnByValue: true, awaitPromise: true }, sessionId);
      if (r.exceptionDetails) throw new Error(`${expression}: ${JSON.stringify(r.exceptionDetails)}`);
      return r.result.value;
    };
    const key = async (name, { code = name, vk = 0, modifiers = 0 } = {}) => {
      for (const type of ['rawKeyDown', 'keyUp']) {
        await send('Input.dispatchKeyEvent', { type, key: name, code, windowsVirtualKeyCode: vk, nativeVirtualKeyCode: vk, modifiers }, sessionId);
      }
    };
    const insertText = (text) => send('Input.insertText', { text }, sessionId);
    return await after({ evaluate, key, insertText });
  } catch (e) {
    throw new Error(`${e.message}\nchromium stderr (tail):\n${stderr}`);
  } finally {
    try { process.kill(-child.pid, 'SIGKILL'); } catch { /* gone */ }
    rmSync(profile, { recursive: true, force: true });
  }
}

const sameF32 = (a, b) => a.length === b.length && a.every((v, i) => Object.is(Math.fround(v), b[i]));

/** What the page must show for point `x` at (step, α): `Steerer.apply` of the Node build on the
 * viewer's block (x at every selected token, other rows 0), output row at the first token. */
const steerers = new Map();
function nodeApply(artifact, step, x, alpha) {
  if (!steerers.has(artifact)) steerers.set(artifact, artifact.prepare());
  const st = steerers.get(artifact);
  const d = st.hiddenSize, tokens = Array.from(st.tokens), nTokens = Math.max(...tokens) + 1;
  const block = new Float32Array(nTokens * d);
  for (const p of tokens) block.set(x, p * d);
  const { hidden, steered } = st.apply(step, block, nTokens, alpha);
  return { row: hidden.slice(tokens[0] * d, (tokens[0] + 1) * d), fires: steered.length > 0 };
}

/** The shown gate figure agrees with apply's decision (§6.2: Platt fires iff p > t, none iff s > 0). */
function assertGateReadout(manifest, r, where) {
  if (manifest.gate.kind !== 'linear') return;
  const fires = manifest.gate.calibration === 'platt' ? r.probability > manifest.gate.threshold : r.score > 0;
  assert.equal(fires, r.fires, `${where}: gate figure (s = ${r.score}, p = ${r.probability}) vs apply's decision`);
}

const row = (m, i, d) => m.subarray(i * d, (i + 1) * d);

test('viewer in headless Chromium: manifest, steps, α slider and pasted vectors = wasm apply, malformed and non-artifact files, keyboard, screenshot',
  { skip: skip && 'STEERMAP_SKIP_BROWSER=1: browser test skipped' }, async (t) => {
    const chromium = findChromium();
    assert.ok(chromium, 'Chromium not found (apt-get install -y chromium, or STEERMAP_CHROMIUM); STEERMAP_SKIP_BROWSER=1 skips');
    requireFile(path.join(viewerDir, 'index.html'), 'viewer (run scripts/build-viewer.sh)');
    assert.ok(readVectorManifest(), 'no conformance vectors');
    const sm = loadNodeModule();
    const demoDir = mkdtempSync(path.join(os.tmpdir(), 'steermap-viewer-demo-'));
    const demo = path.join(demoDir, 'demo.steer.safetensors');
    const gen = spawnSync(requireFile(nativeExample('gen_artifact'), 'gen_artifact example'),
      [demo, '--n', '300', '--d', '32', '--steps', '3', '--gate', 'mixed'], { encoding: 'utf8' });
    assert.equal(gen.status, 0, gen.stderr);
    const artifacts = {
      valid: sm.loadArtifact(new Uint8Array(readFileSync(path.join(vectorsDir, VALID)))),
      demo: sm.loadArtifact(new Uint8Array(readFileSync(demo))),
      paper: sm.loadArtifact(new Uint8Array(readFileSync(path.join(fixturesDir, PAPER)))),
    };
    // Pasted into the demo pane: two wrong pastes, then points that are not stored samples.
    const d = artifacts.demo.manifest().target.hidden_size;
    const src1 = artifacts.demo.stepTensor(1, 'source'), src2 = artifacts.demo.stepTensor(2, 'source');
    const mid = Float32Array.from(row(src1, 3, d), (v, j) => (v + row(src1, 7, d)[j]) / 2);
    const far = Float32Array.from(row(src2, 10, d), (v, j) => 2 * v - row(src2, 11, d)[j]);
    const flipped = Float32Array.from(row(src2, 4, d), (v) => -v);
    const pasted = [mid, far, flipped];
    const pastes = [
      { text: Array.from(mid.subarray(1)).join(', '), step: 1, alpha: 0.6 },
      { text: ['1', '2', 'abc', ...Array(d - 3).fill('0')].join(' '), step: 1, alpha: 0.6 },
      { text: JSON.stringify(Array.from(mid)), step: 1, alpha: 0.6 },
      { text: Array.from(far, (v, j) => (j % 8 === 7 ? `${v}\n` : `${v} `)).join(''), step: 2, alpha: 0.3 },
      { text: Array.from(flipped).join(','), step: 2, alpha: 1 },
    ];
    let resolve;
    const results = new Promise((r) => { resolve = r; });
    const server = await serve(demoDir, (r) => resolve(r), driver(pastes));
    const base = `http://127.0.0.1:${server.address().port}`;
    try {
      const report = await runPage(chromium, `${base}/test.html`, results);
      assert.ok(!report.fatal, `page error: ${report.fatal}`);
      const [validPane, demoPane, paperPane, notJson, empty, headerArray, overLimit, notes] = report.panes;

      await t.test('valid vector: validation, manifest fields, one row per step', () => {
        const m = artifacts.valid.manifest();
        assert.equal(validPane.state, 'valid');
        assert.equal(validPane.valid, 'true');
        assert.equal(validPane.notSteermap, null);
        assert.equal(validPane.fields['target binding/policy_id'], m.target.policy_id);
        assert.equal(validPane.fields['target binding/hidden_size'], String(m.target.hidden_size));
        assert.equal(validPane.fields['target binding/tokens'], m.target.tokens.join(', '));
        assert.equal(validPane.fields['method/method'], m.method);
        assert.equal(validPane.fields['gate and calibration/calibration'], m.gate.calibration);
        assert.equal(validPane.fields['feature/name'], m.feature.name);
        assert.equal(validPane.rows.length, m.target.num_steps);
        const platt = artifacts.valid.stepTensor(0, 'gate.platt');
        assert.equal(Number(validPane.rows[0][5]), Number(platt[0].toPrecision(4)), 'Platt A in the table');
      });

      await t.test('generated artifact: manifest, per-step rows (n, ‖w‖, firing rates)', () => {
        const m = artifacts.demo.manifest();
        assert.equal(demoPane.state, 'valid');
        assert.equal(demoPane.raw.exporter, m.provenance.exporter);
        assert.ok(demoPane.fields['provenance/written by'].startsWith(m.provenance.exporter));
        assert.equal(demoPane.rows.length, 3);
        for (const [i, r] of demoPane.rows.entries()) {
          assert.equal(r[0], String(i));
          assert.equal(r[1], '300');
          const w = artifacts.demo.stepTensor(i, 'gate.weight');
          assert.equal(Number(r[3]), Number(Math.hypot(...w).toPrecision(4)));
          assert.match(r[7], /^\d+\.\d %$/);
        }
      });

      await t.test('paper-demo artifact: binding, feature, method, provenance, one row per step with its statistics', () => {
        const a = artifacts.paper, m = a.manifest();
        assert.equal(paperPane.state, 'valid', paperPane.validationText);
        assert.equal(paperPane.valid, 'true');
        const f = paperPane.fields;
        assert.equal(f['target binding/policy_id'], m.target.policy_id);
        assert.equal(f['target binding/policy_type'], m.target.policy_type);
        assert.equal(f['target binding/hook'], m.target.hook);
        assert.equal(f['target binding/layer'], String(m.target.layer));
        assert.equal(f['target binding/num_steps'], String(m.target.num_steps));
        assert.equal(f['feature/name'], m.feature.name);
        assert.equal(f['feature/direction'], m.feature.direction);
        assert.equal(Number(f['feature/tau']), Number(m.feature.tau.toPrecision(6)));
        assert.equal(f['method/method'], 'dimas');
        assert.equal(f['gate and calibration/calibration'], m.gate.calibration);
        // The provenance as a short reading (like `steermap inspect`), every key under a disclosure.
        const p = m.provenance;
        assert.equal(f['provenance/written by'], `${p.exporter}, ${p.exporter_version}, seed ${p.seed}`);
        assert.ok(f['provenance/data'].startsWith(`${p.data.description}; split ${p.data.split.setting} (train ${p.data.split.train_episodes} episodes`), f['provenance/data']);
        assert.ok(f['provenance/solver'].startsWith(`${p.solver.name} (`) && f['provenance/solver'].includes(' converged'), f['provenance/solver']);
        assert.equal(f['provenance/gate fit'], `${p.gate.model} + ${p.gate.calibration}`);
        assert.ok(f['provenance/gate accuracy'].startsWith(p.gate_accuracy_kind));
        assert.deepEqual(Object.keys(paperPane.raw).sort(), Object.keys(p).sort());
        for (const [k, v] of Object.entries(p)) {
          const shown = paperPane.raw[k];
          if (typeof v === 'string') assert.equal(shown, v, `provenance/${k}`);
          else if (typeof v === 'object' && v !== null) assert.deepEqual(JSON.parse(shown), v, `provenance/${k}`);
        }
        assert.deepEqual(paperPane.headers, ['step', 'source n', 'target k', 'gate ‖w‖', 'gate b', 'Platt A', 'Platt B',
          'fires on source', 'fires on target', 'mean ‖y − x‖', 'gate accuracy (fit)']);
        assert.equal(paperPane.rows.length, m.target.num_steps);
        const dd = m.target.hidden_size;
        for (const [i, r] of paperPane.rows.entries()) {
          const source = a.stepTensor(i, 'source'), image = a.stepTensor(i, 'image'), target = a.stepTensor(i, 'target');
          assert.equal(r[0], String(i));
          assert.equal(r[1], String(source.length / dd), `step ${i} source n`);
          assert.equal(r[2], target ? String(target.length / dd) : '—', `step ${i} target k`);
          assert.equal(Number(r[3]), Number(Math.hypot(...a.stepTensor(i, 'gate.weight')).toPrecision(4)), `step ${i} ‖w‖`);
          assert.equal(Number(r[4]), Number(a.stepTensor(i, 'gate.bias')[0].toPrecision(4)), `step ${i} b`);
          const platt = a.stepTensor(i, 'gate.platt');
          assert.deepEqual([Number(r[5]), Number(r[6])], [Number(platt[0].toPrecision(4)), Number(platt[1].toPrecision(4))], `step ${i} Platt`);
          assert.equal(r[10], p.gate_accuracy[i].toFixed(3), `step ${i} gate accuracy`);
          let disp = 0;
          for (let k = 0; k < source.length / dd; k++) {
            let s2 = 0;
            for (let j = k * dd; j < (k + 1) * dd; j++) s2 += (image[j] - source[j]) ** 2;
            disp += Math.sqrt(s2);
          }
          assert.ok(Math.abs(Number(r[9]) - disp / (source.length / dd)) <= 1e-3 * Math.abs(Number(r[9])), `step ${i} mean ‖y − x‖ ${r[9]}`);
          // The firing rate on the source samples is apply's: recount it here (all rows when n ≤ 2000).
          if (source.length / dd <= 2000) {
            let fired = 0;
            for (let k = 0; k < source.length / dd; k++) fired += nodeApply(a, i, row(source, k, dd), 1).fires;
            assert.equal(r[7], `${(100 * fired / (source.length / dd)).toFixed(1)} %`, `step ${i} firing rate on source`);
          }
        }
      });

      await t.test('α slider: the steered output is Steerer.apply of the Node build', () => {
        for (const [key, slides] of Object.entries(report.slides)) {
          const a = artifacts[key], m = a.manifest(), dd = m.target.hidden_size;
          for (const s of slides) {
            const x = row(a.stepTensor(s.step, 'source'), s.sample, dd);
            const want = nodeApply(a, s.step, x, s.alpha);
            assert.equal(s.point, 'sample');
            assert.ok(sameF32(s.steered, want.row), `${key} ${JSON.stringify({ ...s, steered: undefined })}: page ${s.steered} vs apply ${Array.from(want.row)}`);
            assert.equal(s.fires, want.fires);
            assertGateReadout(m, s, `${key} step ${s.step} sample ${s.sample}`);
            assert.equal(s.alphaShown, s.alpha.toFixed(2));
            if (s.alpha === 0) assert.ok(sameF32(s.steered, x), 'α = 0 leaves the sample unchanged');
          }
        }
        const [a, b] = report.slides.demo.slice(1);
        assert.ok(!(a.fires && sameF32(a.steered, b.steered)), 'the steered point moves with α when the gate fires');
        const [p, q] = report.slides.paper.slice(1);
        assert.ok(p.fires === q.fires && (!p.fires || !sameF32(p.steered, q.steered)), 'paper demo: the steered point moves with α');
        assert.ok(report.slides.paper.some((s) => s.fires), 'paper demo: some picked sample fires');
      });

      await t.test('pasted vectors: clear errors for a wrong count or value; accepted ones steered by wasm apply', () => {
        const [wrongCount, wrongValue, ...ok] = report.paste.cases;
        assert.equal(wrongCount.error, `Expected ${d} numbers (the hidden size d), got ${d - 1}.`);
        assert.equal(wrongCount.invalid, 'true');
        assert.equal(wrongCount.keyAfter, wrongCount.keyBefore, 'a wrong paste does not change the point');
        assert.equal(wrongValue.error, 'Value 3 is not a number: "abc".');
        assert.equal(ok.length, 3);
        const m = artifacts.demo.manifest();
        for (const [k, r] of ok.entries()) {
          const { step, alpha } = pastes[k + 2];
          assert.equal(r.point, 'vector');
          assert.equal(r.invalid, null, 'the error is cleared');
          assert.equal(r.step, step);
          assert.equal(r.alpha, alpha);
          assert.match(r.text, new RegExp(`the pasted vector \\(${d} values\\)`));
          const want = nodeApply(artifacts.demo, step, pasted[k], alpha);
          assert.ok(sameF32(r.steered, want.row), `paste ${k}: page ${r.steered} vs apply ${Array.from(want.row)}`);
          assert.equal(r.fires, want.fires, `paste ${k}`);
          assertGateReadout(m, r, `paste ${k}`);
        }
        assert.ok(ok.some((r) => r.fires) && ok.some((r) => !r.fires), 'the pasted points include one that fires and one that does not');
        // "Copy the current sample here" writes sample 3 of the current step, exactly.
        const x = row(artifacts.demo.stepTensor(report.paste.filledStep, 'source'), 3, d);
        assert.deepEqual(report.paste.filled.split(', ').map(Number), Array.from(x));
      });

      await t.test('malformed and non-artifact files: error code, clause, and "not a steermap artifact" said plainly', () => {
        assert.equal(notJson.state, 'invalid');
        assert.equal(notJson.code, 'invalid_manifest');
        assert.match(notJson.validationText, /§3\.1/);
        assert.equal(notJson.notSteermap, null, 'a steermap file with a broken manifest is not called "not an artifact"');
        assert.equal(empty.code, 'truncated');
        assert.match(empty.notSteermap, /^This file is not a steermap artifact/);
        assert.deepEqual(empty.rows, []);
        assert.equal(headerArray.code, 'invalid_header');
        assert.match(headerArray.notSteermap, /not a steermap artifact \(not a readable safetensors file\)/);
        assert.equal(overLimit.code, 'limit_exceeded');
        assert.equal(overLimit.notSteermap, null, 'a safetensors-shaped file over a limit is invalid, not "not an artifact"');
        assert.equal(notes.file, 'notes.txt');
        assert.equal(notes.state, 'invalid');
        assert.match(notes.notSteermap, /^This file is not a steermap artifact/);
        assert.equal(notes.code, 'limit_exceeded', 'its first 8 bytes read as an absurd header length');
        assert.match(notes.notSteermap, /\(not a readable safetensors file\)/);
      });

      await t.test('file://: the single-file index.html works without a server', async () => {
        // The page is opened from disk; a driver appended to a copy opens a vector through the
        // file picker and reports to this process's server (a no-cors POST from the null origin).
        const bytes = readFileSync(path.join(vectorsDir, VALID)).toString('base64');
        const fileDriver = `<script type="module">
const post = (o) => fetch('${base}/results', { method: 'POST', mode: 'no-cors', body: JSON.stringify(o) });
try {
  await window.steermapViewer.ready;
  const dt = new DataTransfer();
  dt.items.add(new File([Uint8Array.from(atob('${bytes}'), (c) => c.charCodeAt(0))], 'from-disk.steer.safetensors'));
  const picker = document.getElementById('picker');
  picker.files = dt.files;
  picker.dispatchEvent(new Event('change'));
  let pane;
  for (let i = 0; i < 400 && !(pane = document.querySelector('.artifact[data-state]')); i++) await new Promise((r) => setTimeout(r, 50));
  const r = pane?.querySelector('.readout');
  for (let i = 0; i < 200 && r && !r.dataset.steered; i++) await new Promise((x) => setTimeout(x, 50));
  await post({ protocol: location.protocol, state: pane?.dataset.state, rows: pane?.querySelectorAll('table.steps tbody tr').length,
    steered: r?.dataset.steered ?? null, text: document.body.textContent.slice(0, 300) });
} catch (e) { await post({ fatal: String(e?.stack ?? e) }); }
</script>`;
        const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-viewer-file-'));
        try {
          const html = readFileSync(path.join(viewerDir, 'index.html'), 'utf8').replace('</body>', () => `${fileDriver}\n</body>`);
          const page = path.join(dir, 'viewer.html');
          writeFileSync(page, html);
          let resolveFile;
          const fileResults = new Promise((r) => { resolveFile = r; });
          resolve = resolveFile;
          const r = await runPage(chromium, `file://${page}`, fileResults);
          assert.ok(!r.fatal, r.fatal);
          assert.equal(r.protocol, 'file:');
          assert.equal(r.state, 'valid', r.text);
          assert.equal(r.rows, 1);
          assert.ok(JSON.parse(r.steered).length > 0, 'a steered point from the worker');
        } finally { rmSync(dir, { recursive: true, force: true }); }
      });

      await t.test('screenshot; keyboard: Tab reaches every control, arrow keys move α and the sample, Ctrl+Enter pastes; contrast', async () => {
        mkdirSync(shotsDir, { recursive: true });
        const out = path.join(shotsDir, 'viewer.png');
        rmSync(out, { force: true });
        const pair = SIDE_BY_SIDE.map((f) => `load=/fixtures/${f}`).join('&');
        const checks = await screenshot(chromium, `${base}/index.html?${pair}`, out, 2, async ({ evaluate, key, insertText }) => {
          const waitFor = async (expr, what) => {
            for (let i = 0; i < 200; i++) { const v = await evaluate(expr); if (v) return v; await new Promise((r) => setTimeout(r, 50)); }
            throw new Error(`timed out waiting for ${what}`);
          };
          const focused = `(() => { const e = document.activeElement; return e ? e.tagName.toLowerCase() + (e.className ? '.' + e.className : '') + (e.type ? '[' + e.type + ']' : '') : null; })()`;
          await evaluate('document.activeElement.blur()');
          const tabOrder = [];
          for (let i = 0; i < 40; i++) { await key('Tab', { vk: 9 }); tabOrder.push(await evaluate(focused)); }
          const readoutKey = `document.querySelector('.artifact .readout').dataset.key`;
          await evaluate(`document.querySelector('.artifact input.alpha').focus()`);
          const alpha0 = Number(await evaluate(`document.querySelector('.artifact input.alpha').value`));
          const key0 = await evaluate(readoutKey);
          await key('ArrowRight', { vk: 39 }); await key('ArrowRight', { vk: 39 });
          const alpha1 = Number(await evaluate(`document.querySelector('.artifact input.alpha').value`));
          const keyAlpha = await waitFor(`${readoutKey} !== ${JSON.stringify(key0)} && ${readoutKey}.endsWith('/' + ${alpha1}) && ${readoutKey}`, 'α readout');
          await evaluate(`document.querySelector('.artifact canvas.pca').focus()`);
          await key('ArrowRight', { vk: 39 });
          const keySample = await waitFor(`${readoutKey} !== ${JSON.stringify(keyAlpha)} && ${readoutKey}`, 'sample readout');
          await evaluate(`document.querySelector('.artifact textarea.vector').focus()`);
          await insertText('1, 2');
          await key('Enter', { vk: 13, modifiers: 2 });
          const pasteError = await waitFor(`document.querySelector('.artifact .vector-error').textContent`, 'paste error');
          // WCAG contrast of every text element's colour on its effective background.
          const contrast = await evaluate(`(() => {
            const rgb = (c) => c.match(/[\\d.]+/g).map(Number);
            const lum = ([r, g, b]) => [r, g, b].map((v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; })
              .reduce((s, v, i) => s + v * [0.2126, 0.7152, 0.0722][i], 0);
            const bg = (e) => { for (; e; e = e.parentElement) { const c = rgb(getComputedStyle(e).backgroundColor); if (c.length < 4 || c[3] > 0) return c; } return [255, 255, 255]; };
            let worst = { ratio: Infinity };
            for (const e of document.querySelectorAll('body *')) {
              if (!e.offsetParent || ![...e.childNodes].some((n) => n.nodeType === 3 && n.textContent.trim())) continue;
              const a = lum(rgb(getComputedStyle(e).color)), b = lum(bg(e));
              const ratio = (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05);
              if (ratio < worst.ratio) worst = { ratio, element: e.tagName + '.' + e.className, text: e.textContent.slice(0, 40) };
            }
            return worst;
          })()`);
          return { tabOrder, alpha0, alpha1, key0, keyAlpha, keySample, pasteError, contrast };
        });
        assert.ok(statSync(out).size > 10_000, 'screenshot too small');
        t.diagnostic(`screenshot: ${path.relative(repoRoot, out)}`);
        for (const want of ['div.drop', 'input[file]', 'select.step-select[select-one]', 'input.sample[number]', 'input.alpha[range]',
          'canvas.pca', 'textarea.vector[textarea]', 'button.use-vector[button]', 'button.fill-vector[button]']) {
          assert.ok(checks.tabOrder.includes(want), `Tab reaches ${want}: ${checks.tabOrder.join(' → ')}`);
        }
        assert.equal(Math.round(100 * (checks.alpha1 - checks.alpha0)), 2, 'two ArrowRight presses on the slider: α + 0.02');
        const [step, sample] = checks.keyAlpha.split('/');
        assert.equal(checks.keySample, `${step}/${Number(sample) + 1}/${checks.alpha1}`, 'ArrowRight on the canvas: the next sample');
        assert.match(checks.pasteError, /^Expected \d+ numbers \(the hidden size d\), got 2\.$/);
        assert.ok(checks.contrast.ratio >= 4.5, `text contrast ≥ 4.5:1 (WCAG AA); worst: ${JSON.stringify(checks.contrast)}`);
        t.diagnostic(`lowest text contrast on the page: ${checks.contrast.ratio.toFixed(2)}:1 (${checks.contrast.element})`);
      });
    } finally {
      server.close();
      rmSync(demoDir, { recursive: true, force: true });
      for (const st of steerers.values()) st.free();
      steerers.clear();
    }
  });

// The read-only accessors the viewer uses (no browser needed).
test('wasm accessors for the viewer: Artifact.stepTensor, errorCatalogue', () => {
  const sm = loadNodeModule();
  const read = (rel) => new Uint8Array(readFileSync(path.join(vectorsDir, rel)));
  const a = sm.loadArtifact(read('cases/dimas-target-samples-no-plan.steer.safetensors'));
  const d = a.manifest().target.hidden_size;
  const src = a.stepTensor(0, 'source');
  assert.ok(src instanceof Float32Array);
  assert.equal(src.length % d, 0);
  assert.equal(a.stepTensor(0, 'image').length, src.length);
  assert.equal(a.stepTensor(0, 'target').length % d, 0);
  assert.equal(a.stepTensor(0, 'gate.weight').length, d);
  assert.equal(a.stepTensor(0, 'gate.bias').length, 1);
  assert.equal(a.stepTensor(0, 'gate.platt'), undefined);
  assert.equal(a.stepTensor(0, 'no.such.role'), undefined);
  assert.equal(a.stepTensor(99, 'source'), undefined);
  assert.equal(a.stepTensor(-1, 'source'), undefined);
  assert.equal(a.stepTensor(0.5, 'source'), undefined);
  // Sparse plan indices are integers: not returned as floats.
  const sparse = sm.loadArtifact(read('cases/dimas-sparse-plan-deep.steer.safetensors'));
  assert.equal(sparse.stepTensor(0, 'plan.rows'), undefined);
  assert.ok(sparse.stepTensor(0, 'plan.values') instanceof Float32Array);
  // The accessor copies: writing to the result does not change the artifact.
  src[0] += 1;
  assert.notEqual(a.stepTensor(0, 'source')[0], src[0]);
  const cat = sm.errorCatalogue();
  assert.equal(cat.length, 21);
  assert.deepEqual(Object.keys(cat[0]), ['code', 'clause', 'meaning']);
  assert.equal(cat.find((e) => e.code === 'image_mismatch').clause, '§4.4');
  a.free(); sparse.free();
});

// Opt-in (STEERMAP_VIEWER_BIG=1): a paper-sized artifact (~200 MB: n = 3500, d = 720, M = 10)
// loads in the Web Worker without freezing the page: a 20 ms timer on the main thread must
// never stall for more than STEERMAP_VIEWER_MAX_GAP_MS (default 250 ms) while it loads.
const BIG_DRIVER = `
let maxGap = 0, last = performance.now();
const iv = setInterval(() => { const n = performance.now(); maxGap = Math.max(maxGap, n - last); last = n; }, 20);
try {
  await window.steermapViewer.ready;
  const t0 = performance.now();
  const progress = new Set();
  const obs = new MutationObserver(() => document.querySelectorAll('.artifact .progress').forEach((p) => progress.add(p.textContent)));
  obs.observe(document.body, { subtree: true, childList: true, characterData: true });
  const pane = await window.steermapViewer.loadUrl('/demo/big.steer.safetensors');
  clearInterval(iv); obs.disconnect();
  fetch('/results', { method: 'POST', body: JSON.stringify({ ms: performance.now() - t0, maxGap, state: pane.dataset.state,
    rows: pane.querySelectorAll('table.steps tbody tr').length, steered: !!pane.querySelector('.readout')?.dataset.steered,
    progress: [...progress] }) });
} catch (e) { fetch('/results', { method: 'POST', body: JSON.stringify({ fatal: String(e?.stack ?? e) }) }); }`;

test('viewer: a ~200 MB artifact loads in the worker without freezing the page',
  { skip: (skip || process.env.STEERMAP_VIEWER_BIG !== '1') && 'opt-in: STEERMAP_VIEWER_BIG=1' }, async (t) => {
    const chromium = findChromium();
    assert.ok(chromium, 'Chromium not found');
    requireFile(path.join(viewerDir, 'index.html'), 'viewer (run scripts/build-viewer.sh)');
    const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-viewer-big-'));
    try {
      const gen = spawnSync(requireFile(nativeExample('gen_artifact'), 'gen_artifact example'),
        [path.join(dir, 'big.steer.safetensors'), '--n', '3500', '--d', '720', '--steps', '10', '--gate', 'mixed'], { encoding: 'utf8' });
      assert.equal(gen.status, 0, gen.stderr);
      let resolve;
      const results = new Promise((r) => { resolve = r; });
      const server = await serve(dir, (r) => resolve(r), BIG_DRIVER);
      try {
        const r = await runPage(chromium, `http://127.0.0.1:${server.address().port}/test.html`, results);
        assert.ok(!r.fatal, r.fatal);
        t.diagnostic(`201 MB artifact: loaded in ${r.ms.toFixed(0)} ms; longest main-thread stall ${r.maxGap.toFixed(0)} ms; progress: ${r.progress.join(' | ')}`);
        assert.equal(r.state, 'valid');
        assert.equal(r.rows, 10);
        assert.ok(r.steered);
        assert.ok(r.maxGap < Number(process.env.STEERMAP_VIEWER_MAX_GAP_MS ?? 250), `main thread stalled ${r.maxGap} ms`);
        assert.ok(r.progress.some((p) => /step \d+ of 10/.test(p)), 'progress shown');
      } finally { server.close(); }
    } finally { rmSync(dir, { recursive: true, force: true }); }
  });

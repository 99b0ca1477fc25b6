// The browser viewer (viewer/, built into target/viewer by scripts/build-viewer.sh) in headless
// Chromium. A driver script injected into the page opens files through the real file picker
// (input.files + change), moves the α slider and picks samples, and POSTs what the DOM shows;
// Node checks it against the manifest and against `Steerer.apply` of the Node build of the same
// wasm module (bit-identical). A copy of the single-file page is opened from file://. Then a
// screenshot of the viewer with two artifacts is taken into
// target/viewer-shots/viewer.png (docs/viewer.png is a copy). Chromium lookup and
// STEERMAP_SKIP_BROWSER=1 as in browser.test.mjs.
import assert from 'node:assert/strict';
import { spawn, spawnSync } from 'node:child_process';
import { existsSync, mkdirSync, mkdtempSync, readFileSync, rmSync, statSync, writeFileSync } from 'node:fs';
import http from 'node:http';
import os from 'node:os';
import path from 'node:path';
import { test } from 'node:test';

import { loadNodeModule, nativeExample, readVectorManifest, repoRoot, requireFile, targetDir, vectorsDir } from './helpers.mjs';

const TIMEOUT_MS = Number(process.env.STEERMAP_BROWSER_TIMEOUT_MS ?? 120_000);
const skip = process.env.STEERMAP_SKIP_BROWSER === '1';
const viewerDir = process.env.STEERMAP_VIEWER_DIR ?? path.join(targetDir, 'viewer');
const shotsDir = path.join(targetDir, 'viewer-shots');

const VALID = 'cases/dimas-platt-threshold-0.3.steer.safetensors';
const MALFORMED = ['cases/bad-manifest-not-json.steer.safetensors', 'cases/bad-empty-file.steer.safetensors'];

function findChromium() {
  const env = process.env.STEERMAP_CHROMIUM;
  if (env) return existsSync(env) ? env : null;
  for (const c of ['/usr/bin/chromium', '/usr/bin/chromium-browser']) if (existsSync(c)) return c;
  const w = spawnSync('sh', ['-c', 'command -v chromium || command -v chromium-browser'], { encoding: 'utf8' });
  return w.status === 0 ? w.stdout.trim() : null;
}

// Runs inside the page (served as /driver.mjs).
const DRIVER = `
const post = (o) => fetch('/results', { method: 'POST', body: JSON.stringify(o) });
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
async function waitFor(f, what) {
  for (let i = 0; i < 600; i++) { const v = f(); if (v) return v; await sleep(50); }
  throw new Error('timed out waiting for ' + what);
}
async function open(urls) {
  const dt = new DataTransfer();
  for (const u of urls) {
    const r = await fetch(u);
    dt.items.add(new File([await r.arrayBuffer()], u.split('/').pop()));
  }
  const before = document.querySelectorAll('#panes .artifact[data-state]').length;
  const picker = document.getElementById('picker');
  picker.files = dt.files;
  picker.dispatchEvent(new Event('change'));
  await waitFor(() => document.querySelectorAll('#panes .artifact[data-state]').length === before + urls.length, 'panes');
}
function describe(pane) {
  const v = pane.querySelector('.validation');
  return {
    file: pane.dataset.file, state: pane.dataset.state, valid: v?.dataset.valid, code: v?.dataset.code ?? null,
    validationText: v?.textContent ?? '',
    fields: Object.fromEntries([...pane.querySelectorAll('dd[data-field]')].map((d) => [d.closest('section').getAttribute('aria-label') + '/' + d.dataset.field, d.textContent])),
    rows: [...pane.querySelectorAll('table.steps tbody tr')].map((tr) => [...tr.children].map((c) => c.textContent)),
  };
}
async function slide(pane, settings) {
  const out = [];
  for (const { step, sample, alpha } of settings) {
    const sel = pane.querySelector('.step-select');
    if (String(step) !== sel.value) { sel.value = String(step); sel.dispatchEvent(new Event('change')); }
    const s = pane.querySelector('input.sample'); s.value = String(sample); s.dispatchEvent(new Event('input'));
    const a = pane.querySelector('input.alpha'); a.value = String(alpha); a.dispatchEvent(new Event('input'));
    const r = pane.querySelector('.readout');
    await waitFor(() => r.dataset.key === step + '/' + sample + '/' + Number(a.value), 'readout ' + step + '/' + sample + '/' + alpha);
    out.push({ step: Number(r.dataset.step), sample: Number(r.dataset.sample), alpha: Number(r.dataset.alpha),
      fires: r.dataset.fires === 'true', steered: JSON.parse(r.dataset.steered), text: r.textContent,
      alphaShown: pane.querySelector('output[for]').textContent });
  }
  return out;
}
try {
  await window.steermapViewer.ready;
  await open(['/vectors/${VALID}', '/demo/demo.steer.safetensors']);
  await open(${JSON.stringify(MALFORMED.map((m) => '/vectors/' + m))});
  const panes = [...document.querySelectorAll('#panes .artifact')];
  const result = { panes: panes.map(describe) };
  result.slides = {
    valid: await slide(panes[0], [{ step: 0, sample: 0, alpha: 0.37 }, { step: 0, sample: 1, alpha: 1 }, { step: 0, sample: 0, alpha: 0 }]),
    demo: await slide(panes[1], [{ step: 1, sample: 5, alpha: 0.25 }, { step: 2, sample: 17, alpha: 0.8 }, { step: 2, sample: 17, alpha: 0.81 }]),
  };
  result.status = document.getElementById('status').textContent;
  await post(result);
} catch (e) { await post({ fatal: String(e?.stack ?? e) }); }
`;

const MIME = { '.html': 'text/html', '.mjs': 'text/javascript', '.js': 'text/javascript', '.wasm': 'application/wasm',
  '.css': 'text/css', '.json': 'application/json', '.png': 'image/png' };

function serve(demoDir, onResults, driver = DRIVER) {
  const roots = [['/vectors/', vectorsDir], ['/demo/', demoDir], ['/', viewerDir]];
  const server = http.createServer((req, res) => {
    const url = new URL(req.url, 'http://127.0.0.1');
    if (req.method === 'POST' && url.pathname === '/results') {
      const chunks = [];
      req.on('data', (c) => chunks.push(c));
      req.on('end', () => { res.writeHead(204).end(); onResults(JSON.parse(Buffer.concat(chunks).toString('utf8'))); });
      return;
    }
    const send = (type, body) => res.writeHead(200, { 'content-type': type, 'cache-control': 'no-store' }).end(body);
    if (url.pathname === '/driver.mjs') return send('text/javascript', driver);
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

async function runPage(chromium, url, results) {
  const profile = mkdtempSync(path.join(os.tmpdir(), 'steermap-viewer-'));
  const child = spawn(chromium, [...chromiumArgs(profile), url], { stdio: ['ignore', 'ignore', 'pipe'], detached: true });
  let stderr = '';
  child.stderr.on('data', (d) => { stderr = (stderr + d).slice(-4000); });
  const exited = new Promise((r) => child.on('exit', (c, s) => r(`chromium exited (${c ?? s}) before reporting`)));
  let timer;
  const timeout = new Promise((r) => { timer = setTimeout(() => r(`no results within ${TIMEOUT_MS} ms`), TIMEOUT_MS); });
  try {
    const report = await Promise.race([results, exited, timeout]);
    assert.equal(typeof report, 'object', `${report}\nchromium stderr (tail):\n${stderr}`);
    return report;
  } finally {
    clearTimeout(timer);
    try { process.kill(-child.pid, 'SIGKILL'); } catch { /* gone */ }
    rmSync(profile, { recursive: true, force: true });
  }
}

// Chromium's --screenshot does not wait for workers, so the shot is taken over the DevTools
// protocol on a pipe (--remote-debugging-pipe: NUL-separated JSON on fds 3/4; no WebSocket or
// puppeteer), once every pane is loaded and every readout shows a steered point. Async: the page
// is served by this process.
async function screenshot(chromium, url, out, panes) {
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
  } catch (e) {
    throw new Error(`${e.message}\nchromium stderr (tail):\n${stderr}`);
  } finally {
    try { process.kill(-child.pid, 'SIGKILL'); } catch { /* gone */ }
    rmSync(profile, { recursive: true, force: true });
  }
}

const sameF32 = (a, b) => a.length === b.length && a.every((v, i) => Object.is(Math.fround(v), b[i]));

test('viewer in headless Chromium: manifest, steps, α slider = wasm apply, malformed codes, screenshot',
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
    let resolve;
    const results = new Promise((r) => { resolve = r; });
    const server = await serve(demoDir, (r) => resolve(r));
    const base = `http://127.0.0.1:${server.address().port}`;
    try {
      const report = await runPage(chromium, `${base}/test.html`, results);
      assert.ok(!report.fatal, `page error: ${report.fatal}`);
      const [validPane, demoPane, notJson, empty] = report.panes;
      const artifacts = {
        valid: sm.loadArtifact(new Uint8Array(readFileSync(path.join(vectorsDir, VALID)))),
        demo: sm.loadArtifact(new Uint8Array(readFileSync(demo))),
      };

      await t.test('valid vector: validation, manifest fields, one row per step', () => {
        const m = artifacts.valid.manifest();
        assert.equal(validPane.state, 'valid');
        assert.equal(validPane.valid, 'true');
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

      await t.test('demo artifact: manifest, per-step rows (n, ‖w‖, firing rates)', () => {
        const m = artifacts.demo.manifest();
        assert.equal(demoPane.state, 'valid');
        assert.equal(demoPane.fields['provenance/exporter'], m.provenance.exporter);
        assert.equal(demoPane.rows.length, 3);
        for (const [i, row] of demoPane.rows.entries()) {
          assert.equal(row[0], String(i));
          assert.equal(row[1], '300');
          const w = artifacts.demo.stepTensor(i, 'gate.weight');
          assert.equal(Number(row[3]), Number(Math.hypot(...w).toPrecision(4)));
          assert.match(row[7], /^\d+\.\d %$/);
        }
      });

      await t.test('α slider: the steered output is Steerer.apply of the Node build', () => {
        for (const [key, slides] of Object.entries(report.slides)) {
          const a = artifacts[key];
          const st = a.prepare();
          const d = st.hiddenSize, tokens = Array.from(st.tokens), nTokens = Math.max(...tokens) + 1;
          for (const s of slides) {
            const x = a.stepTensor(s.step, 'source').subarray(s.sample * d, (s.sample + 1) * d);
            const block = new Float32Array(nTokens * d);
            for (const p of tokens) block.set(x, p * d);
            const { hidden, steered } = st.apply(s.step, block, nTokens, s.alpha);
            const row = hidden.slice(tokens[0] * d, (tokens[0] + 1) * d);
            assert.ok(sameF32(s.steered, row), `${key} ${JSON.stringify({ ...s, steered: undefined })}: page ${s.steered} vs apply ${Array.from(row)}`);
            assert.equal(s.fires, steered.length > 0);
            assert.equal(s.alphaShown, s.alpha.toFixed(2));
            if (s.alpha === 0) assert.ok(sameF32(s.steered, x), 'α = 0 leaves the sample unchanged');
          }
          st.free();
        }
        const [a, b] = report.slides.demo.slice(1);
        assert.ok(!(a.fires && sameF32(a.steered, b.steered)), 'the steered point moves with α when the gate fires');
      });

      await t.test('malformed files: error code, clause and a plain "not a steermap artifact"', () => {
        assert.equal(notJson.state, 'invalid');
        assert.equal(notJson.code, 'invalid_manifest');
        assert.match(notJson.validationText, /§3\.1/);
        assert.equal(empty.code, 'truncated');
        assert.match(empty.validationText, /not a steermap artifact/);
        assert.deepEqual(empty.rows, []);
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

      await t.test('screenshot', async () => {
        mkdirSync(shotsDir, { recursive: true });
        const out = path.join(shotsDir, 'viewer.png');
        rmSync(out, { force: true });
        await screenshot(chromium, `${base}/index.html?load=/demo/demo.steer.safetensors&load=/vectors/${VALID}`, out, 2);
        assert.ok(statSync(out).size > 10_000, 'screenshot too small');
        t.diagnostic(`screenshot: ${path.relative(repoRoot, out)}`);
      });
    } finally {
      server.close();
      rmSync(demoDir, { recursive: true, force: true });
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

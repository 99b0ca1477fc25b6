// The npm package (wasm/package.json over the builds in wasm/pkg): `npm pack` makes a tarball
// holding only the package files, which installs offline into a fresh project (no registry: it
// has no dependencies) and loads there from Node through `require` (CommonJS) and `import` (ESM),
// and from a page in headless Chromium through the `browser` export (resolved by Node with
// `--conditions=browser`, mapped with an import map). Each load steers the first call of the A.1
// vector and must give the recorded block and steered tokens; a corrupt artifact must fail with
// its spec code. Chromium missing → FAIL, unless STEERMAP_SKIP_BROWSER=1 (then that part is
// skipped), as in browser.test.mjs.
import assert from 'node:assert/strict';
import { execFileSync, spawnSync } from 'node:child_process';
import { existsSync, lstatSync, mkdirSync, mkdtempSync, readFileSync, rmSync, statSync, writeFileSync } from 'node:fs';
import http from 'node:http';
import os from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';
import { fileURLToPath } from 'node:url';

import { decode } from '@msgpack/msgpack';

import { RELAXED_SIMD_FLAG, pkgDir, relaxedModuleBuilt, relaxedSimdHere, repoRoot, requireFile, runChromium, vectorsDir } from './helpers.mjs';

const wasmDir = path.join(repoRoot, 'wasm');
const TIMEOUT_MS = Number(process.env.STEERMAP_BROWSER_TIMEOUT_MS ?? 240_000);
const skipBrowser = process.env.STEERMAP_SKIP_BROWSER === '1';
const ATOL = 1e-5;
const RTOL = 1e-4;

let tmp;
let project;
let tarball;

// The call every loader runs, and the script each loader runs it with (the same code for
// `require`, `import` and the browser: only the way in differs).
const vector = 'cases/appendix-a1-dimas';
const call = decode(readFileSync(path.join(vectorsDir, `${vector}.calls.msgpack`)))[0];
const job = {
  artifact: [...readFileSync(path.join(vectorsDir, `${vector}.steer.safetensors`))],
  step: Number(call.step),
  nTokens: Number(call.n_tokens),
  alpha: call.alpha,
  hidden: [...new Float32Array(new Uint8Array(call.hidden).slice().buffer)],
};
const steerBody = `
function steer(steermap, job) {
  const artifact = steermap.loadArtifact(new Uint8Array(job.artifact));
  artifact.validate({ deep: true });
  const steerer = artifact.prepare();
  const { hidden, steered } = steerer.apply(job.step, new Float32Array(job.hidden), job.nTokens, job.alpha);
  let code = null;
  try { steermap.loadArtifact(new Uint8Array(job.artifact.slice(0, 20))); } catch (e) { code = e.code; }
  return { version: steermap.buildInfo().version, relaxed: steermap.buildInfo().relaxedSimd, policy: artifact.manifest().target.policy_id,
    hidden: [...hidden], steered: [...steered], corruptCode: code };
}`;

function checkResult(r, where) {
  const expected = new Float32Array(new Uint8Array(call.expected).slice().buffer);
  assert.deepEqual(r.steered, (call.steered ?? []).map(Number), `${where}: steered tokens`);
  assert.equal(r.hidden.length, expected.length, `${where}: block length`);
  r.hidden.forEach((g, i) => {
    assert.ok(Math.abs(g - expected[i]) <= ATOL + RTOL * Math.abs(expected[i]), `${where}: value ${i}: ${g} vs ${expected[i]}`);
  });
  assert.equal(r.corruptCode, 'truncated', `${where}: error code of a cut-off artifact`);
  assert.equal(r.version, cargoVersion(), `${where}: buildInfo().version`);
}

function cargoVersion() {
  const toml = readFileSync(path.join(repoRoot, 'Cargo.toml'), 'utf8');
  return /\[workspace\.package\][^[]*?version\s*=\s*"([^"]+)"/.exec(toml)[1];
}

const npm = (args, cwd) => execFileSync('npm', args, { cwd, encoding: 'utf8', stdio: ['ignore', 'pipe', 'pipe'],
  env: { ...process.env, npm_config_cache: path.join(tmp, 'npm-cache'), npm_config_update_notifier: 'false' } });

before(() => {
  requireFile(path.join(pkgDir, 'node', 'steermap_wasm.js'), '--target nodejs module');
  requireFile(path.join(pkgDir, 'web', 'steermap_wasm.js'), '--target web module');
  requireFile(path.join(pkgDir, 'web', 'package.json'), 'pkg/web/package.json (rerun scripts/build-wasm.sh)');
  tmp = mkdtempSync(path.join(os.tmpdir(), 'steermap-npm-'));
  const packed = JSON.parse(npm(['pack', '--json', '--pack-destination', tmp], wasmDir));
  tarball = { file: path.join(tmp, packed[0].filename), files: packed[0].files.map((f) => f.path).sort() };
  project = path.join(tmp, 'project');
  mkdirSync(project);
  writeFileSync(path.join(project, 'package.json'), JSON.stringify({ name: 'steermap-install-check', private: true,
    version: '0.0.0', dependencies: { steermap: `file:${tarball.file}` } }));
  npm(['install', '--offline', '--no-audit', '--no-fund', '--loglevel=error'], project);
  writeFileSync(path.join(project, 'job.json'), JSON.stringify(job));
});

after(() => {
  if (tmp) rmSync(tmp, { recursive: true, force: true });
});

test('npm pack: the tarball holds the package files only, at the workspace version', () => {
  const meta = JSON.parse(readFileSync(path.join(wasmDir, 'package.json'), 'utf8'));
  assert.equal(meta.version, cargoVersion(), 'wasm/package.json version = workspace version');
  const want = ['README.md', 'package.json'];
  for (const dir of ['pkg/node', 'pkg/web']) {
    for (const f of ['index.d.ts', 'index.js', 'package.json', 'steermap_wasm.d.ts', 'steermap_wasm.js', 'steermap_wasm_bg.wasm', 'steermap_wasm_bg.wasm.d.ts']) {
      want.push(`${dir}/${f}`);
    }
  }
  // the relaxed-SIMD build: its own Node glue, and only the module for the web entry
  if (relaxedModuleBuilt()) {
    for (const f of ['package.json', 'steermap_wasm.d.ts', 'steermap_wasm.js', 'steermap_wasm_bg.wasm', 'steermap_wasm_bg.wasm.d.ts']) {
      want.push(`pkg/node-relaxed/${f}`);
    }
    want.push('pkg/web-relaxed/steermap_wasm_bg.wasm');
  }
  assert.deepEqual(tarball.files, want.sort());
  const installed = path.join(project, 'node_modules', 'steermap');
  assert.ok(lstatSync(installed).isDirectory(), 'installed as a copy of the tarball, not a link to the checkout');
  assert.ok(existsSync(path.join(installed, 'pkg', 'web', 'steermap_wasm_bg.wasm')));
});

test('installed package loads from Node through require (CommonJS)', () => {
  writeFileSync(path.join(project, 'cjs.cjs'), `${steerBody}
const steermap = require('steermap');
const job = require('./job.json');
if (require.resolve('steermap') !== require.resolve('steermap/node')) throw new Error('require resolves ' + require.resolve('steermap'));
process.stdout.write(JSON.stringify(steer(steermap, job)));`);
  const out = execFileSync(process.execPath, ['cjs.cjs'], { cwd: project, encoding: 'utf8' });
  const r = JSON.parse(out);
  checkResult(r, 'require');
  assert.equal(r.relaxed, relaxedModuleBuilt() && relaxedSimdHere(), 'require: the build for this engine');
  // with relaxed SIMD on, the same require loads the relaxed-SIMD build, with the same results
  if (relaxedModuleBuilt()) {
    const flagged = JSON.parse(execFileSync(process.execPath, [RELAXED_SIMD_FLAG, 'cjs.cjs'], { cwd: project, encoding: 'utf8' }));
    checkResult(flagged, `require (${RELAXED_SIMD_FLAG})`);
    assert.equal(flagged.relaxed, true, 'require: relaxed-SIMD build');
  }
});

test('installed package loads from Node through import (ESM, named and namespace imports)', () => {
  writeFileSync(path.join(project, 'esm.mjs'), `${steerBody}
import * as steermap from 'steermap';
import { loadArtifact, buildInfo } from 'steermap';
import { readFileSync } from 'node:fs';
if (typeof loadArtifact !== 'function' || typeof buildInfo !== 'function') throw new Error('named imports missing');
const job = JSON.parse(readFileSync(new URL('./job.json', import.meta.url), 'utf8'));
process.stdout.write(JSON.stringify(steer(steermap, job)));`);
  const out = execFileSync(process.execPath, ['esm.mjs'], { cwd: project, encoding: 'utf8' });
  checkResult(JSON.parse(out), 'import');
  if (relaxedModuleBuilt()) {
    const flagged = JSON.parse(execFileSync(process.execPath, [RELAXED_SIMD_FLAG, 'esm.mjs'], { cwd: project, encoding: 'utf8' }));
    checkResult(flagged, `import (${RELAXED_SIMD_FLAG})`);
    assert.equal(flagged.relaxed, true, 'import: relaxed-SIMD build');
  }
});

function findChromium() {
  const env = process.env.STEERMAP_CHROMIUM;
  if (env) return existsSync(env) ? env : null;
  for (const c of ['/usr/bin/chromium', '/usr/bin/chromium-browser']) {
    if (existsSync(c)) return c;
  }
  const w = spawnSync('sh', ['-c', 'command -v chromium || command -v chromium-browser'], { encoding: 'utf8' });
  return w.status === 0 ? w.stdout.trim() : null;
}

const MIME = { '.html': 'text/html', '.mjs': 'text/javascript', '.js': 'text/javascript', '.wasm': 'application/wasm',
  '.json': 'application/json' };

test('installed package loads in headless Chromium through the browser export', { skip: skipBrowser && 'STEERMAP_SKIP_BROWSER=1' }, async () => {
  const chromium = findChromium();
  assert.ok(chromium, 'Chromium not found (apt-get install -y chromium, or set STEERMAP_CHROMIUM); STEERMAP_SKIP_BROWSER=1 skips');
  // What a bundler targeting browsers picks: resolve the package with the `browser` condition.
  const resolved = execFileSync(process.execPath, ['--conditions=browser', '--input-type=module', '-e',
    "process.stdout.write(import.meta.resolve('steermap'))"], { cwd: project, encoding: 'utf8' });
  const entry = fileURLToPath(resolved);
  assert.equal(path.relative(project, entry), path.join('node_modules', 'steermap', 'pkg', 'web', 'index.js'));
  const entryUrl = '/' + path.relative(project, entry).split(path.sep).join('/');
  writeFileSync(path.join(project, 'index.html'), `<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">${JSON.stringify({ imports: { steermap: entryUrl } })}</script></head><body>
<script type="module">${steerBody}
import init, * as steermap from 'steermap';
const post = (o) => fetch('/results', { method: 'POST', body: JSON.stringify(o) });
try {
  await init();  // fetches steermap_wasm_bg.wasm next to the module, inside the installed package
  const job = await (await fetch('/job.json')).json();
  await post(steer(steermap, job));
} catch (e) { await post({ fatal: String(e?.stack ?? e) }); }
</script></body></html>`);

  let resolveResults;
  const results = new Promise((r) => { resolveResults = r; });
  const root = path.resolve(project);
  const server = http.createServer((req, res) => {
    const url = new URL(req.url, 'http://127.0.0.1');
    if (req.method === 'POST' && url.pathname === '/results') {
      const chunks = [];
      req.on('data', (c) => chunks.push(c));
      req.on('end', () => { res.writeHead(204).end(); resolveResults(JSON.parse(Buffer.concat(chunks).toString('utf8'))); });
      return;
    }
    const file = path.resolve(root, '.' + decodeURIComponent(url.pathname === '/' ? '/index.html' : url.pathname));
    if (!file.startsWith(root + path.sep) || !existsSync(file) || !statSync(file).isFile()) {
      res.writeHead(404).end();
      return;
    }
    res.writeHead(200, { 'content-type': MIME[path.extname(file)] ?? 'application/octet-stream', 'cache-control': 'no-store' });
    res.end(readFileSync(file));
  });
  await new Promise((r) => server.listen(0, '127.0.0.1', r));
  const { port } = server.address();
  let report, stderr;
  try {
    ({ report, stderr } = await runChromium(chromium, `http://127.0.0.1:${port}/`, results, TIMEOUT_MS));
  } finally {
    server.close();
  }
  assert.equal(typeof report, 'object', `${report}\nchromium stderr (tail):\n${stderr}`);
  assert.ok(!report.fatal, `page error: ${report.fatal}`);
  checkResult(report, 'browser');
  // Chromium has relaxed SIMD on by default (since 114): the browser entry loads that build
  assert.equal(report.relaxed, relaxedModuleBuilt(), 'browser: the relaxed-SIMD build');
});

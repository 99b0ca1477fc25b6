// Headless Chromium: serves a page on 127.0.0.1 (random port) that loads the `--target web`
// ES module, runs every conformance vector in the browser and POSTs the results back; one Node
// subtest per case. Chromium missing → FAIL, unless STEERMAP_SKIP_BROWSER=1 (then skipped).
// Chromium binary: $STEERMAP_CHROMIUM (must exist when set), else /usr/bin/chromium, else
// `chromium` on PATH.
import assert from 'node:assert/strict';
import { spawnSync } from 'node:child_process';
import { existsSync, readFileSync, statSync } from 'node:fs';
import http from 'node:http';
import path from 'node:path';
import { test } from 'node:test';

import { here, pkgDir, readVectorManifest, relaxedModuleBuilt, requireFile, runChromium, vectorsDir } from './helpers.mjs';

const TIMEOUT_MS = Number(process.env.STEERMAP_BROWSER_TIMEOUT_MS ?? 240_000);
const skip = process.env.STEERMAP_SKIP_BROWSER === '1';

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
  '.json': 'application/json', '.map': 'application/json' };

/** URL prefix → directory. Paths are resolved inside their root only. */
function routes() {
  return [
    ['/pkg/', pkgDir],
    ['/vectors/', vectorsDir],
    ['/msgpack/', path.join(here, 'node_modules', '@msgpack', 'msgpack', 'dist.esm')],
    ['/conformance.mjs', path.join(here, 'conformance.mjs')],
    ['/page.mjs', path.join(here, 'browser', 'page.mjs')],
    ['/', path.join(here, 'browser', 'index.html')],
  ];
}

function serve(onResults) {
  const table = routes();
  const server = http.createServer((req, res) => {
    const url = new URL(req.url, 'http://127.0.0.1');
    if (req.method === 'POST' && url.pathname === '/results') {
      const chunks = [];
      req.on('data', (c) => chunks.push(c));
      req.on('end', () => {
        res.writeHead(204).end();
        onResults(JSON.parse(Buffer.concat(chunks).toString('utf8')));
      });
      return;
    }
    let file = null;
    for (const [prefix, target] of table) {
      if (prefix.endsWith('/') && prefix !== '/' && url.pathname.startsWith(prefix)) {
        const f = path.resolve(target, '.' + decodeURIComponent(url.pathname.slice(prefix.length - 1)));
        if (f.startsWith(path.resolve(target) + path.sep)) file = f;
        break;
      }
      if (url.pathname === prefix || (prefix === '/' && url.pathname === '/index.html')) { file = target; break; }
    }
    if (file === null || !existsSync(file) || !statSync(file).isFile()) {
      res.writeHead(404, { 'content-type': 'text/plain' }).end(`not found: ${url.pathname}`);
      return;
    }
    res.writeHead(200, { 'content-type': MIME[path.extname(file)] ?? 'application/octet-stream', 'cache-control': 'no-store' });
    res.end(readFileSync(file));
  });
  return new Promise((resolve) => server.listen(0, '127.0.0.1', () => resolve(server)));
}

test('conformance vectors in headless Chromium (--target web)', { skip: skip && 'STEERMAP_SKIP_BROWSER=1: browser test skipped' }, async (t) => {
  const chromium = findChromium();
  assert.ok(chromium, 'Chromium not found (install it: `apt-get install -y chromium`, or set STEERMAP_CHROMIUM); ' +
    'set STEERMAP_SKIP_BROWSER=1 to skip this test explicitly');
  requireFile(path.join(pkgDir, 'web', 'steermap_wasm.js'), '--target web module');
  const manifest = readVectorManifest();
  assert.ok(manifest, `no ${vectorsDir}/manifest.json (spec §10): generate the conformance vectors first`);

  let resolveResults;
  const results = new Promise((r) => { resolveResults = r; });
  const server = await serve((r) => resolveResults(r));
  const { port } = server.address();
  let report, stderr;
  try {
    ({ report, stderr } = await runChromium(chromium, `http://127.0.0.1:${port}/`, results, TIMEOUT_MS));
  } finally {
    server.close();
  }
  assert.equal(typeof report, 'object', `${report}\nchromium stderr (tail):\n${stderr}`);
  assert.ok(!report.fatal, `page error: ${report.fatal}`);
  t.diagnostic(`${report.userAgent}; wasm SIMD validates: ${report.simd}; relaxed SIMD validates: ${report.relaxedValidates}; entry chose ${report.chosen}`);
  // The entry loads the relaxed-SIMD build exactly where the browser validates it (Chromium has
  // relaxed SIMD on by default since 114); the second run is the simd128 build.
  assert.equal(report.chosen, relaxedModuleBuilt() && report.relaxedValidates ? 'relaxed' : 'simd128');
  assert.deepEqual(report.runs.map((r) => r.build.relaxedSimd), [report.chosen === 'relaxed', false]);
  for (const run of report.runs) {
    t.diagnostic(`${run.module} (${run.build.relaxedSimd ? 'relaxed' : 'simd128'} build): buildInfo ${JSON.stringify(run.build)}; ${run.results.length} cases in ${run.ms.toFixed(0)} ms`);
    assert.equal(run.results.length, manifest.cases.length);
    const tag = run.module === 'entry' ? '' : ` [${run.module} module]`;
    for (const r of run.results) {
      await t.test(`browser: ${r.id} [§${r.clause}]${tag}`, () => {
        assert.deepEqual(r.failures, [], `${r.id}:\n  ${r.failures.join('\n  ')}`);
      });
    }
  }
});

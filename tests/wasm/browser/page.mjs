// Runs every conformance vector in the browser, through the `--target web` ES module, and POSTs
// the results to the test server (tests/wasm/browser.test.mjs): once through the package's web
// entry (pkg/web/index.js: its default init() loads the relaxed-SIMD build where the browser
// validates relaxed SIMD) and once through a second instance of the glue with the simd128 build.
import init, * as api from '/pkg/web/index.js';
import initPlain, * as plainApi from '/pkg/web/steermap_wasm.js?simd128';
import { decode } from '/msgpack/index.mjs';
import { runAll } from '/conformance.mjs';

const post = (obj) =>
  fetch('/results', { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(obj) });

// Smallest module using a v128 instruction: tells whether this browser validates SIMD.
const simdProbe = new Uint8Array([0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10, 10, 1, 8, 0,
  65, 0, 253, 15, 253, 98, 11]);

try {
  await init();
  await initPlain({ module_or_path: '/pkg/web/steermap_wasm_bg.wasm' });
  const res = await fetch('/vectors/manifest.json');
  if (!res.ok) throw new Error(`vectors/manifest.json: HTTP ${res.status}`);
  const manifest = await res.json();
  const readBytes = async (rel) => {
    const r = await fetch('/vectors/' + rel);
    if (!r.ok) throw new Error(`${rel}: HTTP ${r.status}`);
    return new Uint8Array(await r.arrayBuffer());
  };
  const runs = [];
  for (const [module, a] of [['entry', api], ['simd128', plainApi]]) {
    const t0 = performance.now();
    const results = await runAll(a, manifest, readBytes, decode);
    runs.push({ module, build: a.buildInfo(), ms: performance.now() - t0, results });
  }
  document.getElementById('status').textContent = 'done';
  await post({ userAgent: navigator.userAgent, simd: WebAssembly.validate(simdProbe), relaxedValidates: api.relaxedSimdSupported(),
    chosen: api.chosenModule(), runs });
} catch (e) {
  await post({ fatal: String(e?.stack ?? e) });
}

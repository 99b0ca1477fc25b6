// Runs every conformance vector in the browser, through the `--target web` ES module, and POSTs
// the results to the test server (tests/wasm/browser.test.mjs).
import init, * as api from '/pkg/steermap_wasm.js';
import { decode } from '/msgpack/index.mjs';
import { runAll } from '/conformance.mjs';

const post = (obj) =>
  fetch('/results', { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(obj) });

// Smallest module using a v128 instruction: tells whether this browser validates SIMD.
const simdProbe = new Uint8Array([0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10, 10, 1, 8, 0,
  65, 0, 253, 15, 253, 98, 11]);

try {
  await init({ module_or_path: '/pkg/steermap_wasm_bg.wasm' });
  const res = await fetch('/vectors/manifest.json');
  if (!res.ok) throw new Error(`vectors/manifest.json: HTTP ${res.status}`);
  const manifest = await res.json();
  const readBytes = async (rel) => {
    const r = await fetch('/vectors/' + rel);
    if (!r.ok) throw new Error(`${rel}: HTTP ${r.status}`);
    return new Uint8Array(await r.arrayBuffer());
  };
  const t0 = performance.now();
  const results = await runAll(api, manifest, readBytes, decode);
  document.getElementById('status').textContent = 'done';
  await post({ userAgent: navigator.userAgent, simd: WebAssembly.validate(simdProbe), build: api.buildInfo(), ms: performance.now() - t0, results });
} catch (e) {
  await post({ fatal: String(e?.stack ?? e) });
}

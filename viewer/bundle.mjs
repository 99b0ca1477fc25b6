// Builds the single-file viewer with esbuild (the exact version pinned in viewer/package.json and
// package-lock.json): one HTML page with the CSS, the page script, the worker and the wasm module
// inlined, so it works offline, over HTTP and from file://.
//   - The worker is bundled as a classic script (IIFE): the only kind of worker Chromium starts
//     from a blob URL on a file:// page. Its `./wasm-source.mjs` import is swapped for the wasm
//     module's bytes (esbuild's binary loader), so nothing is fetched.
//   - The page script is bundled as an IIFE too and reads the worker from an inline script tag.
// usage: node viewer/bundle.mjs STAGED_DIR OUT.html
//   STAGED_DIR holds the viewer sources next to steermap_wasm.js and steermap_wasm_bg.wasm (the
//   wasm runtime's `--target web` build), as scripts/build-viewer.sh lays out target/viewer/dev.
import { readFileSync, writeFileSync } from 'node:fs';
import path from 'node:path';
import * as esbuild from 'esbuild';

const [dir, out] = process.argv.slice(2);
const fail = (msg) => { console.error(`[bundle-viewer] error: ${msg}`); process.exit(1); };
if (!dir || !out) fail('usage: node viewer/bundle.mjs STAGED_DIR OUT.html');

// In the bundle, `./wasm-source.mjs` exports the module's bytes instead of its URL.
const inlineWasm = {
  name: 'inline-wasm',
  setup(build) {
    build.onResolve({ filter: /^\.\/wasm-source\.mjs$/ }, () => ({ path: 'wasm-source', namespace: 'inline-wasm' }));
    build.onLoad({ filter: /.*/, namespace: 'inline-wasm' }, () => ({
      contents: "export { default as wasmSource } from './steermap_wasm_bg.wasm';", resolveDir: path.resolve(dir), loader: 'js',
    }));
  },
};

async function bundle(entry, plugins = []) {
  const r = await esbuild.build({
    entryPoints: [entry], absWorkingDir: path.resolve(dir), bundle: true, write: false, format: 'iife', platform: 'browser',
    target: ['es2022'], charset: 'utf8', legalComments: 'none', logLevel: 'warning', plugins,
    loader: { '.wasm': 'binary' },
    // Neither script runs as a module in the bundle; the only use left (wasm-bindgen's default
    // module path, never taken: the bytes are passed in) gets the document's or worker's URL.
    define: { 'import.meta.url': 'self.location.href' },
  });
  if (r.warnings.length) fail(`${entry}: esbuild warnings (see above)`);
  return r.outputFiles[0].text;
}

const workerSrc = await bundle('worker.mjs', [inlineWasm]);
const app = await bundle('app.mjs');
const css = readFileSync(path.join(dir, 'viewer.css'), 'utf8');
for (const [what, text] of [['worker', workerSrc], ['app', app], ['css', css]]) {
  if (/<\/(script|style)/i.test(text)) fail(`${what} contains a closing tag`);
  if (/^\s*(import|export)\b|import\.meta/m.test(text)) fail(`${what}: module syntax left`);
}
const html = readFileSync(path.join(dir, 'index.html'), 'utf8');
const page = html
  .replace('<link rel="stylesheet" href="viewer.css">', () => `<style>\n${css}</style>`)
  .replace('<script type="module" src="app.mjs"></script>', () =>
    `<script type="text/x-steermap-worker" id="steermap-worker">\n${workerSrc}</script>\n` +
    `<script>globalThis.STEERMAP_WORKER_URL = URL.createObjectURL(new Blob([document.getElementById('steermap-worker').textContent], { type: 'text/javascript' }));</script>\n` +
    `<script>\n${app}</script>`);
if (page.includes('href="viewer.css"') || page.includes('src="app.mjs"')) fail('index.html: stylesheet or script tag not found');
writeFileSync(out, page);
console.log(`[bundle-viewer] ${out}: ${(page.length / 1e6).toFixed(2)} MB, self-contained (esbuild ${esbuild.version})`);

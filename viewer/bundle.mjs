// Builds the single-file viewer: one HTML page with the CSS, the page script, the worker (as a
// classic script: the only kind of worker Chromium starts from a file:// page) and the wasm
// module (base64) inlined, so it works offline, over HTTP and from file://. No dependencies.
// usage: node viewer/bundle.mjs VIEWER_SRC_DIR WASM_PKG_WEB_DIR OUT.html
import { readFileSync, writeFileSync } from 'node:fs';
import path from 'node:path';

const [src, pkg, out] = process.argv.slice(2);
const read = (dir, f) => readFileSync(path.join(dir, f), 'utf8');
const fail = (msg) => { console.error(`[bundle-viewer] error: ${msg}`); process.exit(1); };

/** An ES module's text as a function scope returning its exports (only `export function|class|const` and `export {a, b as c}`). */
function scope(name, text) {
  const names = [];
  text = text.replace(/^export (async function|function|class|const|let) ([A-Za-z_$][\w$]*)/gm, (_, kw, id) => { names.push([id, id]); return `${kw} ${id}`; });
  text = text.replace(/^export \{([^}]*)\};?$/gm, (_, list) => {
    for (const part of list.split(',')) {
      const [a, b] = part.trim().split(/\s+as\s+/);
      if (a) names.push([b ?? a, a]);
    }
    return '';
  });
  if (/^\s*(import|export)\b/m.test(text)) fail(`${name}: import/export left that the bundler does not handle`);
  if (/import\.meta/.test(text)) text = text.replace(/import\.meta\.url/g, 'self.location.href');
  return `const ${name} = (() => {\n${text}\nreturn { ${names.map(([k, v]) => (k === v ? k : `${k}: ${v}`)).join(', ')} };\n})();\n`;
}

const glue = scope('steermap', read(pkg, 'steermap_wasm.js'));
const analysis = scope('analysis', read(src, 'analysis.mjs'));
let worker = read(src, 'worker.mjs');
const imports = [
  [/^import init, \* as steermap from '\.\/steermap_wasm\.js';$/m, 'const init = steermap.default;'],
  [/^import \{([^}]*)\} from '\.\/analysis\.mjs';$/m, (_, list) => `const {${list}} = analysis;`],
  [/new URL\('\.\/steermap_wasm_bg\.wasm', import\.meta\.url\)/, 'STEERMAP_WASM'],
];
for (const [re, rep] of imports) {
  if (!re.test(worker)) fail(`worker.mjs: ${re} not found`);
  worker = worker.replace(re, rep);
}
if (/^\s*(import|export)\b|import\.meta/m.test(worker)) fail('worker.mjs: module syntax left');
const wasm = readFileSync(path.join(pkg, 'steermap_wasm_bg.wasm')).toString('base64');
const workerSrc = `'use strict';\nconst STEERMAP_WASM = Uint8Array.from(atob('${wasm}'), (c) => c.charCodeAt(0));\n${glue}${analysis}${worker}`;

let app = read(src, 'app.mjs').replace(/^export /gm, '');
if (/^\s*import\b/m.test(app)) fail('app.mjs: imports left');
const html = read(src, 'index.html');
const css = read(src, 'viewer.css');
for (const [what, text] of [['worker', workerSrc], ['app', app], ['css', css]]) {
  if (/<\/(script|style)/i.test(text)) fail(`${what} contains a closing tag`);
}
let page = html
  .replace('<link rel="stylesheet" href="viewer.css">', () => `<style>\n${css}</style>`)
  .replace('<script type="module" src="app.mjs"></script>', () =>
    `<script type="text/x-steermap-worker" id="steermap-worker">\n${workerSrc}</script>\n` +
    `<script>globalThis.STEERMAP_WORKER_URL = URL.createObjectURL(new Blob([document.getElementById('steermap-worker').textContent], { type: 'text/javascript' }));</script>\n` +
    `<script type="module">\n${app}</script>`);
if (page.includes('href="viewer.css"') || page.includes('src="app.mjs"')) fail('index.html: stylesheet or script tag not found');
writeFileSync(out, page);
console.log(`[bundle-viewer] ${out}: ${(page.length / 1e6).toFixed(2)} MB, self-contained`);

// Load and deep-validate steering artifacts with the wasm build (Node), one JSON line per file.
//   node tests/wasm/validate-files.mjs A.steer.safetensors [B.steer.safetensors ...]
// Exit status 0 when every file loads, deep-validates and prepares; 1 otherwise.
import { readFileSync } from 'node:fs';
import { loadNodeModule } from './helpers.mjs';

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node tests/wasm/validate-files.mjs FILE...');
  process.exit(2);
}
const wasm = loadNodeModule();
let failed = 0;
for (const file of files) {
  try {
    const art = wasm.loadArtifact(new Uint8Array(readFileSync(file)));
    art.validate({ deep: true });
    const m = art.manifest();
    const steerer = art.prepare();
    steerer.free?.();
    art.free?.();
    console.log(JSON.stringify({ file, ok: true, method: m.method, num_steps: m.target?.num_steps,
      hidden_size: m.target?.hidden_size, feature: m.feature?.name, direction: m.feature?.direction }));
  } catch (e) {
    failed += 1;
    console.log(JSON.stringify({ file, ok: false, code: e.code ?? null, message: String(e.message ?? e) }));
  }
}
process.exit(failed ? 1 : 0);

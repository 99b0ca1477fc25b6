// Native vs wasm: the same artifact and inputs through the native core (wasm/examples/
// native_apply, built by scripts/build-wasm.sh) and through the wasm module. Both are the same
// Rust source: the nearest neighbour is exact and the blend is computed in f64 and rounded once,
// so the outputs must be bit-identical (a tolerance would hide a one-ulp systematic error), and
// the steered sets equal.
import assert from 'node:assert/strict';
import { mkdtempSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { test } from 'node:test';

import { compareBlock, sameBits } from './conformance.mjs';
import { loadNodeModule, nearSourceInputs, runNative } from './helpers.mjs';

const ATOL = 1e-5, RTOL = 1e-4; // spec §10.1 defaults

const configs = [
  { name: 'dimas d=96 n=300 M=3 T=[0,2,3] mixed gate, alpha 0.6', gen: ['--n', '300', '--d', '96', '--steps', '3', '--tokens', '0,2,3', '--gate', 'mixed', '--seed', '7'], nTokens: 5, blocks: 12, alpha: 0.6 },
  { name: 'dimas d=720 n=500 M=2 T=[1] gate always, alpha 1', gen: ['--n', '500', '--d', '720', '--steps', '2', '--tokens', '1', '--gate', 'always', '--seed', '3'], nTokens: 2, blocks: 6, alpha: 1 },
];

for (const cfg of configs) {
  test(`native vs wasm: ${cfg.name}`, (t) => {
    const api = loadNodeModule();
    const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-native-wasm-'));
    try {
      const art = path.join(dir, 'a.steer.safetensors');
      runNative('gen_artifact', [art, ...cfg.gen]);
      const bytes = new Uint8Array(readFileSync(art));
      const { all, d } = nearSourceInputs(bytes, { blocks: cfg.blocks, nTokens: cfg.nTokens, seed: 11 });
      writeFileSync(path.join(dir, 'in.f32'), all);
      const stdout = runNative('native_apply', ['apply', art, path.join(dir, 'in.f32'), String(cfg.nTokens), String(cfg.alpha), path.join(dir, 'out.f32')]);
      const nativeSteered = stdout.trim().split('\n').map((l) => JSON.parse(l));
      const nativeOut = new Float32Array(new Uint8Array(readFileSync(path.join(dir, 'out.f32'))).buffer);

      const a = api.loadArtifact(bytes);
      const st = a.prepare();
      const len = cfg.nTokens * d;
      let identical = 0, fired = 0, maxDiff = 0;
      for (let b = 0; b < cfg.blocks; b++) {
        const input = all.slice(b * len, (b + 1) * len);
        const r = st.apply(b % st.numSteps, input, cfg.nTokens, cfg.alpha);
        const want = nativeOut.subarray(b * len, (b + 1) * len);
        const p = compareBlock(r.hidden, want, ATOL, RTOL);
        assert.equal(p, null, `block ${b}: ${p}`);
        assert.ok(sameBits(r.hidden, want), `block ${b}: native and wasm differ in the last bits`);
        assert.deepEqual(Array.from(r.steered), nativeSteered[b], `block ${b}: steered`);
        if (sameBits(r.hidden, want)) identical++;
        fired += r.steered.length;
        for (let i = 0; i < len; i++) maxDiff = Math.max(maxDiff, Math.abs(r.hidden[i] - want[i]));
      }
      st.free();
      a.free();
      assert.ok(fired > 0, 'the gate never fired: the comparison would be vacuous');
      t.diagnostic(`${cfg.blocks} blocks, ${fired} steered tokens, ${identical}/${cfg.blocks} blocks bit-identical, max |native − wasm| = ${maxDiff}`);
    } finally {
      rmSync(dir, { recursive: true, force: true });
    }
  });
}

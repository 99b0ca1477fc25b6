// The wasm integer prefilter (issue 12) against the native core, in both wasm builds: simd128
// (the pass over every row with the fine coding, i32x4.dot_i16x8_s, four queries per row chunk
// and single remainders) and relaxed SIMD (the coarse pass as natively, with
// i32x4.relaxed_dot_i8x16_i7x16_add_s: four queries per row, or four rows per remaining query;
// run in a child Node with --experimental-wasm-relaxed-simd when this one lacks relaxed SIMD).
// Fresh isotropic queries (far from the source rows, so the PCA bound cannot decide and the
// integer pass does) through applyInPlace (one query) and applyBatchInPlace (7 and 20 calls of
// one token: blocks of four and remainders), each output bit-identical to the native apply of the
// same block (the native search takes its own AVX2 coarse path: any wrong nearest row shows).
import assert from 'node:assert/strict';
import { mkdtempSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { test } from 'node:test';
import { fileURLToPath } from 'node:url';

import { sameBits } from './conformance.mjs';
import { loadNodeModule, moduleVariants, relaxedSimdHere, rng, runNative, runRelaxedChild } from './helpers.mjs';

/** len standard normal values (Box–Muller on the helpers' seeded generator, mapped to [0, 1)). */
function normals(len, seed) {
  const r1 = rng(seed);
  const u = () => (r1() + 1) / 2;
  const out = new Float32Array(len);
  for (let i = 0; i < len; i += 2) {
    const r = Math.sqrt(-2 * Math.log(1 - u()));
    const t = 2 * Math.PI * u();
    out[i] = r * Math.cos(t);
    if (i + 1 < len) out[i + 1] = r * Math.sin(t);
  }
  return out;
}

function checkAgainstNative(api) {
  const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-nn-integer-'));
  try {
    const art = path.join(dir, 'a.steer.safetensors');
    runNative('gen_artifact', [art, '--n', '600', '--d', '720', '--steps', '1', '--tokens', '0', '--gate', 'always', '--seed', '5']);
    const bytes = new Uint8Array(readFileSync(art));
    const d = 720;
    const calls = 7 + 20 + 5;
    // Rows scaled like the source set's spread, and a few very large and very small ones.
    const inputs = normals(calls * d, 17);
    const scaleOf = (c) => (c % 9 === 4 ? 1e3 : c % 9 === 7 ? 1e-3 : 1);
    for (let c = 0; c < calls; c++) {
      const scale = scaleOf(c);
      for (let l = 0; l < d; l++) inputs[c * d + l] *= scale;
    }
    writeFileSync(path.join(dir, 'in.f32'), inputs);
    runNative('native_apply', ['apply', art, path.join(dir, 'in.f32'), '1', '0.5', path.join(dir, 'out.f32')]);
    const native = new Float32Array(new Uint8Array(readFileSync(path.join(dir, 'out.f32'))).buffer);

    const st = api.loadArtifact(bytes).prepare();
    const got = inputs.slice();
    let c = 0;
    for (const nCalls of [7, 20]) {
      st.applyBatchInPlace(0, got.subarray(c * d, (c + nCalls) * d), nCalls, 1, 0.5);
      c += nCalls;
    }
    for (; c < calls; c++) st.applyInPlace(0, got.subarray(c * d, (c + 1) * d), 1, 0.5);
    for (let k = 0; k < calls; k++) {
      const a = got.subarray(k * d, (k + 1) * d);
      const b = native.subarray(k * d, (k + 1) * d);
      assert.ok(sameBits(a, b), `call ${k}: wasm and native outputs differ`);
      // (at scale 1 the shift is far above one ulp of the input, so every such call changes)
      if (scaleOf(k) === 1) assert.ok(!sameBits(a, inputs.subarray(k * d, (k + 1) * d)), `call ${k}: not steered`);
    }
  } finally {
    rmSync(dir, { recursive: true, force: true });
  }
}

for (const variant of moduleVariants()) {
  const name = `wasm integer prefilter = native on isotropic queries (single and batched), ${variant} module`;
  if (variant === 'relaxed' && !relaxedSimdHere()) {
    test(`${name} (child Node with relaxed SIMD)`, () => runRelaxedChild(fileURLToPath(import.meta.url)));
    continue;
  }
  test(name, () => {
    const api = loadNodeModule(variant);
    assert.equal(api.buildInfo().relaxedSimd, variant === 'relaxed', 'loaded the other build');
    checkAgainstNative(api);
  });
}

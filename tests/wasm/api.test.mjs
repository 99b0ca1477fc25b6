// The JS API contract of the wasm module (docs/wasm.md): error objects, argument conversion,
// no mutation by apply(), applyInPlace(), default alpha, manifest access, TypeScript typings.
import assert from 'node:assert/strict';
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';

import { sameBits } from './conformance.mjs';
import { loadNodeModule, nearSourceInputs, pkgDir, relaxedModuleBuilt, relaxedSimdHere, runNative } from './helpers.mjs';

let api, bytes, dir;
before(() => {
  api = loadNodeModule();
  dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-api-'));
  const art = path.join(dir, 'a.steer.safetensors');
  runNative('gen_artifact', [art, '--n', '40', '--d', '16', '--steps', '2', '--tokens', '0,2', '--gate', 'mixed', '--seed', '5']);
  bytes = new Uint8Array(readFileSync(art));
});
after(() => rmSync(dir, { recursive: true, force: true }));

function assertSteermapError(fn, code) {
  assert.throws(fn, (e) => {
    assert.ok(e instanceof Error, 'an Error instance');
    assert.equal(e.name, 'SteermapError');
    assert.equal(e.code, code);
    assert.ok(e.message.length > 0);
    return true;
  });
}

test('load errors are Errors with the spec code', () => {
  assertSteermapError(() => api.loadArtifact(new Uint8Array([1, 2, 3])), 'truncated');
  assertSteermapError(() => api.loadArtifact(new Uint8Array(0)), 'truncated');
});

test('manifest, manifestJson, validate, prepare, toBytes', () => {
  const a = api.loadArtifact(bytes);
  const m = a.manifest();
  assert.equal(m.format, 'steermap');
  assert.equal(m.method, 'dimas');
  assert.deepEqual(m.target.tokens, [0, 2]);
  assert.deepEqual(JSON.parse(a.manifestJson()), m);
  a.validate();
  a.validate({});
  a.validate({ deep: true });
  const st = a.prepare();
  assert.equal(st.hiddenSize, 16);
  assert.equal(st.numSteps, 2);
  assert.ok(st.tokens instanceof Uint32Array);
  assert.deepEqual(Array.from(st.tokens), [0, 2]);
  assert.equal(st.defaultAlpha, m.alpha);
  const again = api.loadArtifact(a.toBytes());
  assert.deepEqual(again.manifest(), m);
  again.free();
  st.free();
  a.free();
});

test('apply returns new arrays, leaves the input alone, defaults alpha', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const { all } = nearSourceInputs(bytes, { blocks: 4, nTokens: 3, seed: 2 });
  for (let b = 0; b < 4; b++) {
    const input = all.slice(b * 48, (b + 1) * 48);
    const copy = input.slice();
    const r = st.apply(b % 2, input, 3, 0.5);
    assert.ok(sameBits(input, copy), 'input unchanged');
    assert.ok(r.hidden instanceof Float32Array && r.hidden.length === 48);
    assert.ok(r.steered instanceof Uint32Array);
    assert.notEqual(r.hidden.buffer, input.buffer);
    // alpha omitted / undefined / null → defaultAlpha
    const def = st.apply(b % 2, input, 3, st.defaultAlpha);
    for (const r2 of [st.apply(b % 2, input, 3), st.apply(b % 2, input, 3, undefined), st.apply(b % 2, input, 3, null)]) {
      assert.ok(sameBits(r2.hidden, def.hidden));
      assert.deepEqual(Array.from(r2.steered), Array.from(def.steered));
    }
    // plain arrays are accepted too
    const r3 = st.apply(b % 2, Array.from(input), 3, 0.5);
    assert.ok(sameBits(r3.hidden, r.hidden));
    // alpha = 0: block bit-for-bit unchanged, steered still reported (§6.5)
    const z = st.apply(b % 2, input, 3, 0);
    assert.ok(sameBits(z.hidden, input));
    assert.deepEqual(Array.from(z.steered), Array.from(r.steered));
    // applyInPlace: same result, written into the argument
    const blk = input.slice();
    const s = st.applyInPlace(b % 2, blk, 3, 0.5);
    assert.ok(sameBits(blk, r.hidden));
    assert.deepEqual(Array.from(s), Array.from(r.steered));
  }
  st.free();
  a.free();
});

test('applyBatchInPlace: bit for bit one applyInPlace per block; checks every block first', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const per = 3 * st.hiddenSize;
  for (const [nCalls, seed] of [[1, 3], [5, 4], [8, 6]]) {
    const { all } = nearSourceInputs(bytes, { blocks: nCalls, nTokens: 3, seed });
    for (const step of [0, 1]) {
      const one = all.slice();
      const expected = [];
      for (let c = 0; c < nCalls; c++) {
        const s = st.applyInPlace(step, one.subarray(c * per, (c + 1) * per), 3, 0.5);
        expected.push(...Array.from(s, (t) => c * 3 + t));
      }
      const batch = all.slice();
      const steered = st.applyBatchInPlace(step, batch, nCalls, 3, 0.5);
      assert.ok(steered instanceof Uint32Array);
      assert.ok(sameBits(batch, one), `nCalls ${nCalls}, step ${step}: same values as per-call apply`);
      assert.deepEqual(Array.from(steered), expected);
    }
    // a non-finite value in the last block: an error, and no block is changed
    const bad = all.slice();
    bad[bad.length - 1] = NaN;
    const before = bad.slice();
    assertSteermapError(() => st.applyBatchInPlace(0, bad, nCalls, 3, 0.5), 'non_finite_input');
    assert.ok(sameBits(bad, before), 'batch unchanged on error');
    assertSteermapError(() => st.applyBatchInPlace(0, all, nCalls + 1, 3, 0.5), 'hidden_size_mismatch');
  }
  assert.throws(() => st.applyBatchInPlace(0, new Float64Array(per), 1, 3, 0.5), TypeError);
  st.free();
  a.free();
});

test('gateScores: the gate apply uses, per selected token, with apply\'s checks', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const { aggregation, calibration } = a.manifest().gate;
  const { all } = nearSourceInputs(bytes, { blocks: 6, nTokens: 3, seed: 9 });
  let firedSome = false, quietSome = false;
  for (let b = 0; b < 6; b++) {
    const input = all.slice(b * 48, (b + 1) * 48);
    const g = st.gateScores(b % 2, input, 3);
    const steered = Array.from(st.apply(b % 2, input, 3, 0.5).steered);
    if (aggregation === 'token-mean') {
      assert.equal(g.length, 1);
      assert.equal(g[0].token, null);
      assert.deepEqual(steered, g[0].fires ? Array.from(st.tokens) : []);
    } else {
      assert.deepEqual(g.map((x) => x.token), Array.from(st.tokens));
      const fired = g.filter((x) => x.fires).map((x) => x.token);
      const want = aggregation === 'per-token' ? fired : 2 * fired.length > g.length ? Array.from(st.tokens) : [];
      assert.deepEqual(steered, want);
    }
    for (const x of g) {
      assert.equal(typeof x.score, 'number');
      if (calibration === 'none') {
        assert.equal(x.probability, null);
        assert.equal(x.fires, x.score > 0);
      } else {
        assert.ok(x.probability > 0 && x.probability < 1);
      }
      if (x.fires) firedSome = true; else quietSome = true;
    }
  }
  assert.ok(firedSome && quietSome, 'the inputs exercise both gate outcomes');
  assertSteermapError(() => st.gateScores(7, all.slice(0, 48), 3), 'step_out_of_range');
  assertSteermapError(() => st.gateScores(0, all.slice(0, 47), 3), 'hidden_size_mismatch');
  st.free();
  a.free();
});

test('argument conversion keeps invalid values invalid (spec §6.1 codes)', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const h = new Float32Array(3 * 16).fill(0.25);
  for (const alpha of [NaN, Infinity, -Infinity, -0.1, 1.5, 1 + 1e-12, -1e-50]) {
    assertSteermapError(() => st.apply(0, h, 3, alpha), 'invalid_alpha');
  }
  for (const step of [2, -1, 0.5, NaN, Infinity, 2 ** 40]) {
    assertSteermapError(() => st.apply(step, h, 3, 0.5), 'step_out_of_range');
  }
  for (const n of [-1, 2.5, NaN, 4]) {
    assertSteermapError(() => st.apply(0, h, n, 0.5), 'hidden_size_mismatch');
  }
  assertSteermapError(() => st.apply(0, h.subarray(0, 32), 2, 0.5), 'token_out_of_range');
  const bad = h.slice();
  bad[20] = NaN;
  const before = bad.slice();
  assertSteermapError(() => st.applyInPlace(0, bad, 3, 0.5), 'non_finite_input');
  assert.ok(sameBits(bad, before), 'block unchanged on error');
  st.apply(0, h, 3, -0); // -0 is a valid alpha
  st.free();
  a.free();
});

test('buildInfo: SIMD build, gemm simd128 kernels enabled', () => {
  const info = api.buildInfo();
  assert.equal(typeof info.version, 'string');
  assert.equal(info.simd128, true, 'module not built with +simd128 (scripts/build-wasm.sh does)');
  assert.equal(info.gemmSimd128, true, "gemm's wasm-simd128-enable feature is off");
  // the package entry loads the relaxed-SIMD build exactly where this engine validates it
  assert.equal(info.relaxedSimd, relaxedModuleBuilt() && relaxedSimdHere());
});

test('TypeScript declarations (wasm-bindgen typescript output)', () => {
  for (const target of ['node', 'web']) {
    const dts = readFileSync(path.join(pkgDir, target, 'steermap_wasm.d.ts'), 'utf8');
    for (const decl of [
      'export function loadArtifact(bytes: Uint8Array',
      'manifest(): Manifest;',
      'validate(options?: ValidateOptions): void;',
      'prepare(): Steerer;',
      'apply(step: number, hidden: Float32Array',
      'nTokens: number, alpha?: number | null): ApplyResult;',
      'applyInPlace(step: number, hidden: Float32Array, nTokens: number, alpha?: number | null): Uint32Array;',
      'applyBatchInPlace(step: number, hidden: Float32Array, nCalls: number, nTokens: number, alpha?: number | null): Uint32Array;',
      'readonly hiddenSize: number;',
      'readonly numSteps: number;',
      'readonly tokens: Uint32Array;',
      'readonly defaultAlpha: number;',
      'export interface SteermapError extends Error',
      'code: SteermapErrorCode;',
      'export interface ApplyResult',
      'gateScores(step: number, hidden: Float32Array | number[], nTokens: number): GateScore[];',
      'export interface GateScore',
      'export function buildInfo(): BuildInfo;',
    ]) {
      assert.ok(dts.includes(decl), `${target} d.ts lacks ${JSON.stringify(decl)}`);
    }
  }
});

// Argument types of the JS API (docs/wasm.md "Argument types"; binding behaviour, not format):
// bytes must be a Uint8Array, hidden a Float32Array (apply: or an Array of numbers); anything
// else is a TypeError naming what is expected, thrown before any §6.1 check — never a silent
// conversion (a string used to become zeros and fail as invalid_header, "1" became 1).
import assert from 'node:assert/strict';
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';

import { loadNodeModule, runNative } from './helpers.mjs';

let api, bytes, dir;
before(() => {
  api = loadNodeModule();
  dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-argtypes-'));
  const art = path.join(dir, 'a.steer.safetensors');
  runNative('gen_artifact', [art, '--n', '8', '--d', '4', '--steps', '1', '--tokens', '0', '--gate', 'mixed', '--seed', '1']);
  bytes = new Uint8Array(readFileSync(art));
});
after(() => rmSync(dir, { recursive: true, force: true }));

function assertTypeError(fn, needle) {
  assert.throws(fn, (e) => {
    assert.ok(e instanceof TypeError, `a TypeError, got ${e && e.name}: ${e && e.message}`);
    assert.ok(e.message.includes(needle), e.message);
    return true;
  });
}

test('loadArtifact: anything but a Uint8Array is a TypeError', () => {
  assertTypeError(() => api.loadArtifact('not bytes'), 'bytes must be a Uint8Array, got string');
  assertTypeError(() => api.loadArtifact(Array.from(bytes)), 'got Array');
  assertTypeError(() => api.loadArtifact(bytes.buffer), 'got ArrayBuffer');
  assertTypeError(() => api.loadArtifact(undefined), 'got undefined');
  api.loadArtifact(bytes).free();
});

test('apply: Float32Array or an Array of numbers; other types are TypeErrors', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const d = st.hiddenSize;
  const block = new Float32Array(d).fill(0.25);
  const want = st.apply(0, block, 1, 0.5).hidden;
  assert.deepEqual(st.apply(0, Array.from(block), 1, 0.5).hidden, want);
  assertTypeError(() => st.apply(0, 'abcd', 1, 0.5), 'hidden must be a Float32Array or an Array of numbers, got string');
  assertTypeError(() => st.apply(0, new Float64Array(d), 1, 0.5), 'got Float64Array');
  assertTypeError(() => st.apply(0, new Int32Array(d), 1, 0.5), 'got Int32Array');
  assertTypeError(() => st.apply(0, ['1', 0, 0, 0], 1, 0.5), 'element 0 is a string');
  assertTypeError(() => st.apply(0, [0, 0, null, 0], 1, 0.5), 'element 2 is a object');
  // a type error comes before the §6.1 checks (here: an invalid α and step)
  assertTypeError(() => st.apply(99, 'abcd', 1, 7), 'got string');
  st.free();
  a.free();
});

test('applyInPlace: only a Float32Array; others are TypeErrors, nothing is written', () => {
  const a = api.loadArtifact(bytes);
  const st = a.prepare();
  const d = st.hiddenSize;
  const f64 = new Float64Array(d).fill(0.25);
  assertTypeError(() => st.applyInPlace(0, f64, 1, 0.5), 'hidden must be a Float32Array (it is steered in place), got Float64Array');
  assert.deepEqual(Array.from(f64), new Array(d).fill(0.25));
  assertTypeError(() => st.applyInPlace(0, new Array(d).fill(0.25), 1, 0.5), 'got Array');
  const block = new Float32Array(d).fill(0.25);
  const want = st.apply(0, block, 1, 0.5);
  const steered = st.applyInPlace(0, block, 1, 0.5);
  assert.deepEqual(block, want.hidden);
  assert.deepEqual(Array.from(steered), Array.from(want.steered));
  st.free();
  a.free();
});

// Which build the package's Node entry (pkg/node/index.js, from wasm/loader/node.js) loads:
// relaxed SIMD where the engine validates it (Node 20: only with --experimental-wasm-relaxed-simd),
// else simd128; STEERMAP_WASM_MODULE=simd128|relaxed forces one, anything else is refused with a
// clear error. Each case runs in a fresh child Node (the choice is made once, at require time).
import assert from 'node:assert/strict';
import { spawnSync } from 'node:child_process';
import { test } from 'node:test';

import { RELAXED_SIMD_FLAG, nodeEntry, relaxedModuleBuilt, relaxedSimdHere, requireFile } from './helpers.mjs';

/** { status, info (buildInfo() of the module the entry loaded), stderr } in a child Node. */
function loadEntry(flags, forced) {
  const { NODE_TEST_CONTEXT: _, STEERMAP_WASM_MODULE: __, ...env } = process.env;
  if (forced !== undefined) env.STEERMAP_WASM_MODULE = forced;
  const script = `process.stdout.write(JSON.stringify(require(${JSON.stringify(nodeEntry())}).buildInfo()))`;
  const r = spawnSync(process.execPath, [...flags, '-e', script], { encoding: 'utf8', env });
  return { status: r.status, info: r.status === 0 ? JSON.parse(r.stdout) : null, stderr: r.stderr };
}

const built = relaxedModuleBuilt();

test('the entry loads relaxed SIMD exactly where the engine has it', () => {
  requireFile(nodeEntry(), 'pkg/node/index.js');
  const here = loadEntry([]);
  assert.equal(here.status, 0, here.stderr);
  assert.equal(here.info.relaxedSimd, built && relaxedSimdHere(), 'plain Node');
  const flagged = loadEntry([RELAXED_SIMD_FLAG]);
  assert.equal(flagged.status, 0, flagged.stderr);
  assert.equal(flagged.info.relaxedSimd, built, `Node ${RELAXED_SIMD_FLAG}`);
});

test('STEERMAP_WASM_MODULE forces a build, and bad values are refused', { skip: !built && 'no relaxed module (STEERMAP_WASM_NO_SIMD=1 build)' }, () => {
  const plain = loadEntry([RELAXED_SIMD_FLAG], 'simd128');
  assert.equal(plain.status, 0, plain.stderr);
  assert.equal(plain.info.relaxedSimd, false);
  const relaxed = loadEntry([RELAXED_SIMD_FLAG], 'relaxed');
  assert.equal(relaxed.status, 0, relaxed.stderr);
  assert.equal(relaxed.info.relaxedSimd, true);
  const auto = loadEntry([RELAXED_SIMD_FLAG], 'auto');
  assert.equal(auto.info.relaxedSimd, true);
  if (!relaxedSimdHere()) {
    const refused = loadEntry([], 'relaxed');
    assert.notEqual(refused.status, 0);
    assert.match(refused.stderr, /this engine has no relaxed SIMD/);
  }
  const bad = loadEntry([], 'avx2');
  assert.notEqual(bad.status, 0);
  assert.match(bad.stderr, /STEERMAP_WASM_MODULE must be auto, simd128 or relaxed/);
});

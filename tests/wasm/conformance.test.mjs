// One Node test per conformance case of spec/vectors (spec §10), run through the wasm module
// built for `--target nodejs`: the simd128 build and, when the package has it, the relaxed-SIMD
// build (in a child Node with --experimental-wasm-relaxed-simd when this one lacks relaxed SIMD:
// one test here that passes when every case passed there). Run: node --test tests/wasm/
import assert from 'node:assert/strict';
import { test } from 'node:test';
import { fileURLToPath } from 'node:url';
import { decode } from '@msgpack/msgpack';

import { runCase } from './conformance.mjs';
import { loadNodeModule, moduleVariants, readVector, readVectorManifest, relaxedSimdHere, runRelaxedChild, vectorsDir } from './helpers.mjs';

const manifest = readVectorManifest();

if (manifest === null) {
  test('conformance vectors present', () => {
    assert.fail(`no ${vectorsDir}/manifest.json: generate the vectors with ` +
      '`python -m steermap_export.reference.vectors spec/vectors` (spec §10.5)');
  });
} else {
  test('vector manifest is a steermap-conformance 1.x manifest with cases', () => {
    assert.equal(manifest.format, 'steermap-conformance');
    assert.match(manifest.spec_version, /^1\./);
    assert.ok(manifest.cases.length > 0);
  });
  for (const variant of moduleVariants()) {
    if (variant === 'relaxed' && !relaxedSimdHere()) {
      test(`every case with the relaxed-SIMD module (child Node with relaxed SIMD, ${manifest.cases.length} cases)`,
        () => runRelaxedChild(fileURLToPath(import.meta.url), manifest.cases.length + 1));
      continue;
    }
    const api = loadNodeModule(variant);
    const tag = variant === 'simd128' ? '' : ` [${variant} module]`;
    test(`module is the ${variant} build${tag}`, () => {
      assert.equal(api.buildInfo().relaxedSimd, variant === 'relaxed');
    });
    for (const c of manifest.cases) {
      test(`${c.id} [§${c.clause}] ${c.expect}${c.expect === 'invalid' ? ' ' + c.error : ''}${tag}`, async () => {
        const r = await runCase(api, c, manifest.defaults, readVector, decode);
        assert.deepEqual(r.failures, [], `${c.id}:\n  ${r.failures.join('\n  ')}`);
      });
    }
  }
}

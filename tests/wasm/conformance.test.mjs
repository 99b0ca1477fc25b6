// One Node test per conformance case of spec/vectors (spec §10), run through the wasm module
// built for `--target nodejs`. Run: node --test tests/wasm/
import assert from 'node:assert/strict';
import { test } from 'node:test';
import { decode } from '@msgpack/msgpack';

import { runCase } from './conformance.mjs';
import { loadNodeModule, readVector, readVectorManifest, vectorsDir } from './helpers.mjs';

const manifest = readVectorManifest();

if (manifest === null) {
  test('conformance vectors present', () => {
    assert.fail(`no ${vectorsDir}/manifest.json: generate the vectors with ` +
      '`python -m steermap_export.reference.vectors spec/vectors` (spec §10.5)');
  });
} else {
  const api = loadNodeModule();
  test('vector manifest is a steermap-conformance 1.x manifest with cases', () => {
    assert.equal(manifest.format, 'steermap-conformance');
    assert.match(manifest.spec_version, /^1\./);
    assert.ok(manifest.cases.length > 0);
  });
  for (const c of manifest.cases) {
    test(`${c.id} [§${c.clause}] ${c.expect}${c.expect === 'invalid' ? ' ' + c.error : ''}`, async () => {
      const r = await runCase(api, c, manifest.defaults, readVector, decode);
      assert.deepEqual(r.failures, [], `${c.id}:\n  ${r.failures.join('\n  ')}`);
    });
  }
}

// Issue 10 item 4: wasm32 accepts what the spec accepts. Tensor sizes are computed in u64, not in
// the 32-bit usize of wasm32, so a tensor of 512 MiB or more (here an unknown U8 tensor of
// 512 MiB + 1 byte, which §3.5 ignores) loads, validates and leaves apply working; and a
// zero-size tensor whose dimensions each fit in 32 bits but whose partial product passes 2^32 is
// accepted too.
import assert from 'node:assert/strict';
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';

import { loadNodeModule, runNative } from './helpers.mjs';

let api, small, dir;
before(() => {
  api = loadNodeModule();
  dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-large-'));
  const art = path.join(dir, 'a.steer.safetensors');
  runNative('gen_artifact', [art, '--n', '8', '--d', '4', '--steps', '1', '--tokens', '0', '--gate', 'mixed', '--seed', '3']);
  small = new Uint8Array(readFileSync(art));
});
after(() => rmSync(dir, { recursive: true, force: true }));

/** `bytes` with extra unknown tensors appended after its buffer: entries {name: [dtype, shape, nbytes]}. */
function withTensors(bytes, extra) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const n = Number(view.getBigUint64(0, true));
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(8, 8 + n)));
  const buffer = bytes.subarray(8 + n);
  let end = buffer.length;
  for (const [name, [dtype, shape, nbytes]] of Object.entries(extra)) {
    header[name] = { dtype, shape, data_offsets: [end, end + nbytes] };
    end += nbytes;
  }
  const text = new TextEncoder().encode(JSON.stringify(header));
  const out = new Uint8Array(8 + text.length + end); // the new tensors' bytes stay zero
  new DataView(out.buffer).setBigUint64(0, BigInt(text.length), true);
  out.set(text, 8);
  out.set(buffer, 8 + text.length);
  return out;
}

test('an unknown tensor of 512 MiB + 1 byte is accepted and ignored', () => {
  const big = (512 << 20) + 1;
  const bytes = withTensors(small, { 'x.big': ['U8', [big], big] });
  const a = api.loadArtifact(bytes);
  a.validate({ deep: true });
  const st = a.prepare();
  const block = new Float32Array(4).fill(0.5);
  const r = st.apply(0, block, 1, 0.5);
  const ref = api.loadArtifact(small).prepare().apply(0, block, 1, 0.5);
  assert.deepEqual(Array.from(r.hidden), Array.from(ref.hidden));
  st.free();
  a.free();
});

test('a zero-size tensor whose partial shape product passes 2^32 is accepted', () => {
  const bytes = withTensors(small, { 'x.wide': ['F32', [65536, 65536, 2, 0], 0] });
  const a = api.loadArtifact(bytes);
  a.validate();
  a.free();
});

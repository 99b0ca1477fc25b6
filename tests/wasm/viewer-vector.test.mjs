// The viewer's "paste an activation vector" parser (viewer/vector.mjs), in Node: what it accepts,
// and the message for each way a paste is wrong. The browser test (viewer.test.mjs) checks that
// the page shows these messages and steers an accepted vector with the wasm `apply`.
import assert from 'node:assert/strict';
import { test } from 'node:test';

import { formatVector, parseVector } from '../../viewer/vector.mjs';

const ok = (text, d) => {
  const r = parseVector(text, d);
  assert.ok(!r.error, `${JSON.stringify(text)}: ${r.error}`);
  assert.ok(r.values instanceof Float32Array);
  return Array.from(r.values);
};

test('accepted forms: commas, spaces, newlines, JSON, NumPy print, one-row matrix', () => {
  assert.deepEqual(ok('1, -2.5, 3e-1', 3), [1, -2.5, Math.fround(0.3)]);
  assert.deepEqual(ok('1 -2.5\n\t3e-1 ', 3), [1, -2.5, Math.fround(0.3)]);
  assert.deepEqual(ok('1,,2 , 3,', 3), [1, 2, 3]);
  assert.deepEqual(ok('[1, -2.5, 0.3]', 3), [1, -2.5, Math.fround(0.3)]);
  assert.deepEqual(ok('[[1, 2, 3]]', 3), [1, 2, 3]);
  assert.deepEqual(ok('[ 1.  -2.5  .3 ]', 3), [1, -2.5, Math.fround(0.3)]);
  assert.deepEqual(ok('+4 -0 1E2', 3), [4, -0, 100]);
});

test('wrong count: says d and how many were given', () => {
  assert.equal(parseVector('1, 2', 3).error, 'Expected 3 numbers (the hidden size d), got 2.');
  assert.equal(parseVector('[1, 2, 3, 4]', 3).error, 'Expected 3 numbers (the hidden size d), got 4.');
  assert.equal(parseVector('[[1, 2], [3, 4]]', 4).error, 'Value 1 is not a number: [1,2].');
  assert.match(parseVector('   ', 5).error, /^Paste 5 numbers/);
  assert.match(parseVector('', 5).error, /^Paste 5 numbers/);
});

test('wrong values: position and the text of the bad value', () => {
  for (const [text, pos, shown] of [['1, abc, 3', 2, '"abc"'], ['1 2 NaN', 3, '"NaN"'], ['Infinity 1 2', 1, '"Infinity"'],
    ['0x10 1 2', 1, '"0x10"'], ['1 2 3e', 3, '"3e"'], ['[1, "2", 3]', 2, '"2"'], ['[1, null, 3]', 2, 'null'], ['1;2;3', 1, '"1;2;3"']]) {
    const r = parseVector(text, 3);
    assert.equal(r.position, pos, text);
    assert.equal(r.error, `Value ${pos} is not a number: ${shown}.`, text);
  }
  const big = parseVector('1, 1e39, 3', 3);
  assert.equal(big.position, 2);
  assert.match(big.error, /^Value 2 \(1e39\) is outside the float32 range/);
  assert.match(parseVector('[1, 2, 3', 3).error, /does not end with "\]"/);
  assert.match(parseVector('{"a": 1}', 1).error, /not a number/);
  assert.match(parseVector(`1 ${'x'.repeat(60)}`, 2).error, /"x{21}…"\.$/, 'long values are shortened in the message');
  assert.match(parseVector(`1 ${'9'.repeat(60)}`, 2).error, /\(9{21}…\) is outside/);
});

test('formatVector round-trips every float32 exactly', () => {
  const v = new Float32Array([0.1, -1e-30, 3.4028234663852886e38, 1 / 3, -0, 7]);
  assert.deepEqual(Array.from(parseVector(formatVector(v), v.length).values), Array.from(v));
});

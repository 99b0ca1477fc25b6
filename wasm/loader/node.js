'use strict';
// The package's Node entry (CommonJS): loads the relaxed-SIMD build of steermap when this engine
// validates relaxed SIMD, else the simd128 build. scripts/build-wasm.sh copies this file from
// wasm/loader/node.js to wasm/pkg/node/index.js and fills in RELAXED_BUILT (false when it built
// without SIMD or without the relaxed module). Both builds give bit-identical results; the
// relaxed one runs the integer prefilter of the nearest-neighbour search with
// i32x4.relaxed_dot_i8x16_i7x16_add_s (faster). buildInfo().relaxedSimd says which one loaded.
// STEERMAP_WASM_MODULE=simd128 | relaxed | auto (default) forces a choice.
const RELAXED_BUILT = __RELAXED_BUILT__;

// A module whose only function computes i32x4.relaxed_dot_i8x16_i7x16_add_s of three constants.
const PROBE = new Uint8Array([
  0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10, 61, 1, 59, 0,
  253, 12, ...new Array(16).fill(1), 253, 12, ...new Array(16).fill(2), 253, 12, ...new Array(16).fill(3),
  253, 147, 2, 11,
]);

function relaxedSimdSupported() {
  try {
    return WebAssembly.validate(PROBE);
  } catch {
    return false;
  }
}

function chooseModule() {
  const forced = process.env.STEERMAP_WASM_MODULE ?? 'auto';
  if (forced === 'simd128') return 'simd128';
  if (forced === 'relaxed') {
    if (!RELAXED_BUILT) throw new Error('STEERMAP_WASM_MODULE=relaxed: this package has no relaxed-SIMD module (scripts/build-wasm.sh without STEERMAP_WASM_NO_SIMD builds it)');
    if (!relaxedSimdSupported()) throw new Error('STEERMAP_WASM_MODULE=relaxed: this engine has no relaxed SIMD (Node 20: node --experimental-wasm-relaxed-simd)');
    return 'relaxed';
  }
  if (forced !== 'auto' && forced !== '') throw new Error(`STEERMAP_WASM_MODULE must be auto, simd128 or relaxed, not ${JSON.stringify(forced)}`);
  return RELAXED_BUILT && relaxedSimdSupported() ? 'relaxed' : 'simd128';
}

// Two plain `module.exports = require(...)` statements (not one conditional expression): Node's
// static CommonJS analysis then sees the re-export, so ES-module named imports work.
if (chooseModule() === 'relaxed') {
  module.exports = require('../node-relaxed/steermap_wasm.js');
} else {
  module.exports = require('./steermap_wasm.js');
}

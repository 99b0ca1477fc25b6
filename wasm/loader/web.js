// The package's browser / ES-module entry: the wasm-bindgen API of steermap, whose default
// `init()` instantiates the relaxed-SIMD build when this engine validates relaxed SIMD, else the
// simd128 build. scripts/build-wasm.sh copies this file from wasm/loader/web.js to
// wasm/pkg/web/index.js, fills in RELAXED_BUILT and checks that both builds have the same
// JavaScript glue (so this glue instantiates either module). Both give bit-identical results;
// buildInfo().relaxedSimd says which one loaded. `init({ module_or_path })` with an explicit
// module or URL loads that one; globalThis.STEERMAP_WASM_MODULE = 'simd128' | 'relaxed' | 'auto'
// (set before init) forces a choice.
import initGlue from './steermap_wasm.js';

export * from './steermap_wasm.js';

const RELAXED_BUILT = __RELAXED_BUILT__;

// A module whose only function computes i32x4.relaxed_dot_i8x16_i7x16_add_s of three constants.
const PROBE = new Uint8Array([
  0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10, 61, 1, 59, 0,
  253, 12, ...new Array(16).fill(1), 253, 12, ...new Array(16).fill(2), 253, 12, ...new Array(16).fill(3),
  253, 147, 2, 11,
]);

/** Whether this engine validates relaxed SIMD (`i32x4.relaxed_dot_i8x16_i7x16_add_s`). */
export function relaxedSimdSupported() {
  try {
    return WebAssembly.validate(PROBE);
  } catch {
    return false;
  }
}

/** 'relaxed' or 'simd128': the module a default `init()` loads here. */
export function chosenModule() {
  const forced = globalThis.STEERMAP_WASM_MODULE ?? 'auto';
  if (forced === 'simd128') return 'simd128';
  if (forced === 'relaxed') {
    if (!RELAXED_BUILT) throw new Error('STEERMAP_WASM_MODULE=relaxed: this package has no relaxed-SIMD module');
    if (!relaxedSimdSupported()) throw new Error('STEERMAP_WASM_MODULE=relaxed: this engine has no relaxed SIMD');
    return 'relaxed';
  }
  if (forced !== 'auto') throw new Error(`STEERMAP_WASM_MODULE must be auto, simd128 or relaxed, not ${JSON.stringify(forced)}`);
  return RELAXED_BUILT && relaxedSimdSupported() ? 'relaxed' : 'simd128';
}

/** wasm-bindgen's `init`, with the default module chosen by [`chosenModule`]. */
export default function init(options) {
  const plain = options !== undefined && options !== null && Object.getPrototypeOf(options) === Object.prototype;
  if (options === undefined || (plain && options.module_or_path === undefined)) {
    const file = chosenModule() === 'relaxed' ? '../web-relaxed/steermap_wasm_bg.wasm' : './steermap_wasm_bg.wasm';
    return initGlue({ ...(plain ? options : {}), module_or_path: new URL(file, import.meta.url) });
  }
  return initGlue(options);
}

// Types of the browser / ES-module entry (wasm/pkg/web/index.js, copied from wasm/loader/web.js).
export * from './steermap_wasm';
export { default } from './steermap_wasm';
/** Whether this engine validates relaxed SIMD (`i32x4.relaxed_dot_i8x16_i7x16_add_s`). */
export function relaxedSimdSupported(): boolean;
/** 'relaxed' or 'simd128': the module a default `init()` loads here. */
export function chosenModule(): 'relaxed' | 'simd128';

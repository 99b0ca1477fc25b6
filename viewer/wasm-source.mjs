// Where the worker gets the wasm module from. Served as separate modules (target/viewer/dev),
// it is the file next to this one; viewer/bundle.mjs swaps this module for the module's bytes,
// inlined into the single-file page.
export const wasmSource = new URL('./steermap_wasm_bg.wasm', import.meta.url);

// Types of the Node entry (wasm/pkg/node/index.js, copied from wasm/loader/node.js): the
// wasm-bindgen API of either build (both have the same API).
export * from './steermap_wasm';

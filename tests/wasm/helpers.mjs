// Node-only helpers shared by the tests and bench.mjs.
import { spawn, spawnSync } from 'node:child_process';
import { existsSync, mkdtempSync, readFileSync, rmSync } from 'node:fs';
import { createRequire } from 'node:module';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

export const here = path.dirname(fileURLToPath(import.meta.url));
export const repoRoot = path.resolve(here, '..', '..');
/** wasm-bindgen output (scripts/build-wasm.sh): pkg/node and pkg/web. */
export const pkgDir = process.env.STEERMAP_WASM_PKG ?? path.join(repoRoot, 'wasm', 'pkg');
/** Conformance vectors (spec §10). */
export const vectorsDir = process.env.STEERMAP_VECTORS ?? path.join(repoRoot, 'spec', 'vectors');
/** Native examples built by scripts/build-wasm.sh (cargo build --release -p steermap-wasm --examples). */
export const targetDir = process.env.CARGO_TARGET_DIR ?? path.join(repoRoot, 'target');
export const nativeExample = (name) => path.join(targetDir, 'release', 'examples', name);

const BUILD_HINT = 'build it with scripts/build-wasm.sh';

/** The Node glue of one build: 'simd128' (pkg/node) or 'relaxed' (pkg/node-relaxed). */
export const nodeGlue = (variant) =>
  path.join(pkgDir, variant === 'relaxed' ? 'node-relaxed' : 'node', 'steermap_wasm.js');

/** The package's Node entry (pkg/node/index.js: relaxed SIMD where the engine has it, else simd128). */
export const nodeEntry = () => path.join(pkgDir, 'node', 'index.js');

/**
 * The `--target nodejs` module, or throws with a clear message: with no `variant` through the
 * package entry (the build this engine gets, as for users; STEERMAP_WASM_MODULE forces one; a
 * package from before the entry existed loads its only build), else that build ('simd128' or
 * 'relaxed') directly.
 */
export function loadNodeModule(variant) {
  let js = variant ? nodeGlue(variant) : nodeEntry();
  if (!variant && !existsSync(js)) js = nodeGlue('simd128');
  if (!existsSync(js)) throw new Error(`wasm module not found at ${js}: ${BUILD_HINT}`);
  return createRequire(import.meta.url)(js);
}

/** Whether the package has the relaxed-SIMD build (scripts/build-wasm.sh, unless STEERMAP_WASM_NO_SIMD=1). */
export const relaxedModuleBuilt = () => existsSync(nodeGlue('relaxed'));

/** The V8 flag that turns relaxed SIMD on in Node 20 (on by default from V8 11.4 / Node 22). */
export const RELAXED_SIMD_FLAG = '--experimental-wasm-relaxed-simd';

// The probe of wasm/loader: one function computing i32x4.relaxed_dot_i8x16_i7x16_add_s.
const RELAXED_PROBE = new Uint8Array([
  0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10, 61, 1, 59, 0,
  253, 12, ...new Array(16).fill(1), 253, 12, ...new Array(16).fill(2), 253, 12, ...new Array(16).fill(3),
  253, 147, 2, 11,
]);

/** Whether this process's engine validates relaxed SIMD. */
export const relaxedSimdHere = () => WebAssembly.validate(RELAXED_PROBE);

/**
 * The builds a test that covers both modules runs here: STEERMAP_WASM_TEST_VARIANT (one of
 * simd128, relaxed) when set (the child of {@link runRelaxedChild} gets it), else simd128 and,
 * when the package has it, relaxed.
 */
export function moduleVariants() {
  const only = process.env.STEERMAP_WASM_TEST_VARIANT;
  if (only) return [only];
  return relaxedModuleBuilt() ? ['simd128', 'relaxed'] : ['simd128'];
}

/**
 * Runs the test file `file` again in a child Node with relaxed SIMD on and only the relaxed
 * build (STEERMAP_WASM_TEST_VARIANT=relaxed); throws with its report unless every test passed
 * and at least `minTests` ran.
 */
export function runRelaxedChild(file, minTests = 1) {
  // (without the parent's NODE_TEST_CONTEXT: the child is a test run of its own)
  const { NODE_TEST_CONTEXT: _, ...env } = process.env;
  const r = spawnSync(process.execPath, [RELAXED_SIMD_FLAG, '--test', '--test-reporter=tap', file], {
    encoding: 'utf8', maxBuffer: 1 << 28, env: { ...env, STEERMAP_WASM_TEST_VARIANT: 'relaxed' },
  });
  const out = `${r.stdout}\n${r.stderr}`;
  const count = (k) => Number(new RegExp(`^# ${k} (\\d+)$`, 'm').exec(r.stdout)?.[1] ?? NaN);
  if (r.status !== 0 || count('fail') !== 0 || !(count('pass') >= minTests)) {
    throw new Error(`relaxed-SIMD child run of ${path.basename(file)} failed (exit ${r.status ?? r.signal}, ` +
      `pass ${count('pass')}, fail ${count('fail')}):\n${out.slice(-6000)}`);
  }
  return count('pass');
}

export function requireFile(p, what) {
  if (!existsSync(p)) throw new Error(`${what} not found at ${p}: ${BUILD_HINT}`);
  return p;
}

/** The parsed vector manifest, or null when spec/vectors has none. */
export function readVectorManifest() {
  const p = path.join(vectorsDir, 'manifest.json');
  if (!existsSync(p)) return null;
  return JSON.parse(readFileSync(p, 'utf8'));
}

export const readVector = async (rel) => new Uint8Array(readFileSync(path.join(vectorsDir, rel)));

/** Minimal safetensors reader (F32 tensors only): name → {shape, data: Float32Array}. */
export function readSafetensorsF32(bytes) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const n = Number(view.getBigUint64(0, true));
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(8, 8 + n)));
  const base = 8 + n;
  const out = {};
  for (const [name, t] of Object.entries(header)) {
    if (name === '__metadata__' || t.dtype !== 'F32') continue;
    const [b, e] = t.data_offsets;
    const data = new Float32Array((e - b) / 4);
    for (let i = 0; i < data.length; i++) data[i] = view.getFloat32(base + b + 4 * i, true);
    out[name] = { shape: t.shape, data };
  }
  return out;
}

/** Deterministic PRNG (mulberry32) → uniform in [-1, 1). */
export function rng(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return (((t ^ (t >>> 14)) >>> 0) / 4294967296) * 2 - 1;
  };
}

/** Runs a native example; throws with its stderr on failure. Returns stdout. */
export function runNative(name, args, env = {}) {
  const exe = requireFile(nativeExample(name), `native example ${name}`);
  const r = spawnSync(exe, args, { encoding: 'utf8', maxBuffer: 1 << 28, env: { ...process.env, ...env } });
  if (r.status !== 0) throw new Error(`${name} ${args.join(' ')} failed (${r.status ?? r.signal}):\n${r.stderr}`);
  return r.stdout;
}

/**
 * B blocks of nTokens × d inputs near the source rows of `artifactBytes` (block i uses the
 * source set of step i mod M): every token row is a source row plus noise of amplitude `noise`,
 * so nearest neighbours and the synthetic "mixed" gate (sign of x₀) have wide margins (§10.4).
 */
export function nearSourceInputs(artifactBytes, { blocks, nTokens, noise = 1e-2, seed = 1 }) {
  const t = readSafetensorsF32(artifactBytes);
  const r = rng(seed);
  const first = t['steps.0.source'];
  const d = first.shape[1];
  let m = 0;
  while (t[`steps.${m}.source`]) m++;
  const all = new Float32Array(blocks * nTokens * d);
  for (let b = 0; b < blocks; b++) {
    const src = t[`steps.${b % m}.source`];
    const n = src.shape[0];
    for (let p = 0; p < nTokens; p++) {
      const row = Math.floor(((r() + 1) / 2) * n) % n;
      for (let j = 0; j < d; j++) all[(b * nTokens + p) * d + j] = src.data[row * d + j] + noise * r();
    }
  }
  return { all, d, m };
}

/** Opens `url` in headless Chromium (a fresh profile, no network services) and waits for the page
 * to report: resolves `{ report, stderr }`, where `report` is what the `results` promise gave or,
 * if Chromium exited or `timeoutMs` passed first, a string saying so. Chromium is always killed. */
export async function runChromium(chromium, url, results, timeoutMs) {
  const profile = mkdtempSync(path.join(os.tmpdir(), 'steermap-chromium-'));
  const args = ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic', '--disable-dev-shm-usage',
    '--no-default-browser-check', `--user-data-dir=${profile}`, url];
  const child = spawn(chromium, args, { stdio: ['ignore', 'ignore', 'pipe'], detached: true });
  let stderr = '';
  child.stderr.on('data', (d) => { stderr = (stderr + d).slice(-4000); });
  const exited = new Promise((r) => child.on('exit', (code, sig) => r(`chromium exited (${code ?? sig}) before reporting`)));
  let timer;
  const timeout = new Promise((r) => { timer = setTimeout(() => r(`no results from the page within ${timeoutMs} ms`), timeoutMs); });
  try {
    return { report: await Promise.race([results, exited, timeout]), stderr };
  } finally {
    clearTimeout(timer);
    try { process.kill(-child.pid, 'SIGKILL'); } catch { /* already gone */ }
    rmSync(profile, { recursive: true, force: true });
  }
}

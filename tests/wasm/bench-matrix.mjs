#!/usr/bin/env node
// The wasm rows of the apply benchmark matrix (issue 12), each beside the native row of the same
// artifact and queries, timed in the same run (native first, then wasm, case by case):
//   node tests/wasm/bench-matrix.mjs [--quick] [--budget SECONDS] [--json]
// Cases (core/examples/matrix_data.rs writes them, the same data as core/benches/matrix.rs):
// distribution {near, structured, isotropic} (n = 3500, d = 720) × storage {F32, F16, BF16}
// (--quick: F32 only), plus `real` (the recorded demo-policy activations, F32, when
// core/benches/fixtures/demo-activations.safetensors exists). Shapes, one step, gate always firing:
//   1 tok   one apply with |T| = 1;
//   10 tok  one apply with |T| = 10 (majority): µs per call and per token;
//   8×10    Prepared::apply_batch (native) / Steerer.applyBatchInPlace (wasm) of 8 calls ×
//           10 tokens (µs per token of the 80).
// wasm times applyInPlace (the block copied into the Float32Array first, as the native side
// copies it into its buffer). Medians of single calls over about --budget s (default 1) each
// (minima with STEERMAP_MATRIX_STAT=min, on both sides, as core/benches/matrix.rs).
// Both wasm builds are timed in the same run, each case native, simd128, relaxed: the simd128
// module (pkg/node) and, when the package has it, the relaxed-SIMD module (pkg/node-relaxed;
// this script re-runs itself with --experimental-wasm-relaxed-simd when this Node lacks relaxed
// SIMD, as Node 20 does). `--module simd128` or `--module relaxed` times only that one.
// Needs the wasm package (scripts/build-wasm.sh; STEERMAP_WASM_PKG picks another) and the
// native example (cargo build --release -p steermap --examples, in $CARGO_TARGET_DIR or target/).
import { spawnSync } from 'node:child_process';
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

import { RELAXED_SIMD_FLAG, loadNodeModule, relaxedModuleBuilt, relaxedSimdHere, runNative } from './helpers.mjs';

const args = process.argv.slice(2);
const mi = args.indexOf('--module');
const moduleArg = mi >= 0 ? args[mi + 1] : 'both';
if (!['both', 'simd128', 'relaxed'].includes(moduleArg)) throw new Error('--module takes simd128, relaxed or both');
const variants = moduleArg === 'both' ? (relaxedModuleBuilt() ? ['simd128', 'relaxed'] : ['simd128']) : [moduleArg];
if (variants.includes('relaxed') && !relaxedSimdHere()) {
  if (process.execArgv.includes(RELAXED_SIMD_FLAG)) throw new Error('this Node does not validate relaxed SIMD even with ' + RELAXED_SIMD_FLAG);
  const r = spawnSync(process.execPath, [...process.execArgv, RELAXED_SIMD_FLAG, fileURLToPath(import.meta.url), ...args],
    { stdio: 'inherit' });
  process.exit(r.status ?? 1);
}

const quick = args.includes('--quick');
const asJson = args.includes('--json');
const bi = args.indexOf('--budget');
const budget = bi >= 0 ? Number(args[bi + 1]) : 1;
if (!(budget > 0)) throw new Error('--budget needs a positive number of seconds');

const load = () => os.loadavg()[0].toFixed(2);

const useMin = process.env.STEERMAP_MATRIX_STAT === 'min';
/** Median (or minimum) µs of fn(i) over about budgetS seconds (at least 5 calls, after 3 warm-ups). */
function medianUs(budgetS, fn) {
  for (let i = 0; i < 3; i++) fn(i);
  const t = [];
  const start = process.hrtime.bigint();
  const limit = BigInt(Math.round(budgetS * 1e9));
  for (let i = 0; t.length < 5 || (process.hrtime.bigint() - start < limit && t.length < 20000); i++) {
    const s = process.hrtime.bigint();
    fn(i);
    t.push(Number(process.hrtime.bigint() - s) / 1e3);
  }
  t.sort((a, b) => a - b);
  return useMin ? t[0] : t[t.length >> 1];
}

/** Block b of k query rows, rows b·k, b·k + 1, … (mod q), into out (as matrix_data's `fill`). */
function fill(out, queries, d, b, k) {
  const q = queries.length / d;
  for (let j = 0; j < out.length / d; j++) {
    const r = (b * k + j) % q;
    out.set(queries.subarray(r * d, (r + 1) * d), j * d);
  }
}

const apis = variants.map((v) => {
  const api = loadNodeModule(v);
  if (api.buildInfo().relaxedSimd !== (v === 'relaxed')) throw new Error(`pkg/${v}: loaded the other build`);
  return [v, api];
});
const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-bench-matrix-'));
const rows = [];
try {
  runNative('matrix_data', ['write', dir, ...(quick ? ['--quick'] : [])]);
  const cases = JSON.parse(readFileSync(path.join(dir, 'cases.json'), 'utf8'));
  for (const [ci, c] of cases.entries()) {
    const native = JSON.parse(runNative('matrix_data', ['time', dir, String(ci), '--budget', String(budget)]));
    const bytes = readFileSync(path.join(dir, c.queries));
    const queries = new Float32Array(bytes.buffer, bytes.byteOffset, bytes.byteLength / 4);
    const { d, calls, tokens } = c;
    const wasm = {};
    const loads = {};
    for (const [v, api] of apis) {
      loads[v] = load();
      wasm[v] = timeWasm(api, c, queries, dir);
    }
    rows.push({
      dist: c.dist, storage: c.storage, n: c.n, d,
      native: { t1_us: native.t1_us, t10_us: native.t10_us, batch_us: native.batch_us },
      wasm, load_native: native.load_start, load_wasm: loads, load_end: load(),
    });
    if (!asJson) printRow(rows[rows.length - 1], rows.length === 1, calls, tokens);
  }
} finally {
  rmSync(dir, { recursive: true, force: true });
}
if (asJson) console.log(JSON.stringify({ node: process.version, budget_s: budget, modules: variants, rows }));

/** The wasm times of case c with one module: 1 token, 10 tokens, the 8×10 batch (µs per call). */
function timeWasm(api, c, queries, dir) {
  const prep = (f) => api.loadArtifact(new Uint8Array(readFileSync(path.join(dir, f))));
  const [a1, a10] = [prep(c.t1), prep(c.t10)];
  const [s1, s10] = [a1.prepare(), a10.prepare()];
  const { d, calls, tokens, alpha } = c;
  const b1 = new Float32Array(d);
  const b10 = new Float32Array(tokens * d);
  // the gate always fires: every selected token must be steered
  fill(b10, queries, d, 0, tokens);
  const fired = s10.applyInPlace(0, b10, tokens, alpha).length;
  if (fired !== tokens) throw new Error(`${c.dist}/${c.storage}: ${fired} of ${tokens} tokens steered`);
  const t1 = medianUs(budget, (i) => { fill(b1, queries, d, i, 1); s1.applyInPlace(0, b1, 1, alpha); });
  const t10 = medianUs(budget, (i) => { fill(b10, queries, d, i, tokens); s10.applyInPlace(0, b10, tokens, alpha); });
  const bb = new Float32Array(calls * tokens * d);
  const tb = medianUs(budget, (i) => {
    fill(bb, queries, d, i, calls * tokens); // the rows of batch block i, as the native side
    s10.applyBatchInPlace(0, bb, calls, tokens, alpha);
  });
  for (const x of [s1, s10, a1, a10]) x.free();
  return { t1_us: t1, t10_us: t10, batch_us: tb };
}

function printRow(r, header, calls, tokens) {
  const f = (x) => x.toFixed(1);
  const n = r.native, nb = calls * tokens;
  if (header) {
    console.log(`wasm (Node ${process.version}${process.execArgv.length ? ' ' + process.execArgv.join(' ') : ''}, applyInPlace; modules: ${variants.join(', ')}) vs native (release), one step, µs (${useMin ? 'minimum' : 'median'} per call); ratio = wasm/native`);
    const per = (what) => variants.map((v) => `${what} ${v}`).join(' | ');
    console.log(`| distribution | storage | n × d | 1 tok native | ${per('1 tok')} | 10 tok µs/token native | ${per('10 tok')} | 8×10 µs/token native | ${per('8×10')} | load native / ${variants.join(' / ')} |`);
    console.log(`|---|---|---|${'---:|'.repeat(3 + 3 * variants.length)}---:|`);
  }
  const cell = (w, nat, scale) => `${f(w / scale)} (${(w / nat).toFixed(2)}×)`;
  const cols = (key, scale) => variants.map((v) => cell(r.wasm[v][key], n[key], scale)).join(' | ');
  console.log(
    `| ${r.dist} | ${r.storage} | ${r.n} × ${r.d} | ${f(n.t1_us)} | ${cols('t1_us', 1)} ` +
    `| ${f(n.t10_us / tokens)} | ${cols('t10_us', tokens)} | ${f(n.batch_us / nb)} | ${cols('batch_us', nb)} ` +
    `| ${r.load_native} / ${variants.map((v) => r.load_wasm[v]).join(' / ')} |`,
  );
}

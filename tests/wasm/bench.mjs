#!/usr/bin/env node
// Benchmark: Steerer.apply in wasm (Node) vs the native core, same artifact, same inputs, same
// process run. Usage:
//   node tests/wasm/bench.mjs [ARTIFACT] [--iters N] [--blocks B]
// Without ARTIFACT, the paper-sized DiMaS artifact (n = 3500, d = 720, M = 10, 1 token, gate
// always firing) is generated with wasm/examples/gen_artifact. Inputs are source rows plus
// small noise (the gate fires on the source set). Needs scripts/build-wasm.sh first.
import { spawnSync } from 'node:child_process';
import { existsSync, mkdtempSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import os from 'node:os';
import path from 'node:path';

import { loadNodeModule, nearSourceInputs, rng, runNative, targetDir } from './helpers.mjs';

const args = process.argv.slice(2);
const opt = (name, def) => { const i = args.indexOf(name); return i < 0 ? def : Number(args.splice(i, 2)[1]); };
let iters = opt('--iters', 0);
let blocks = opt('--blocks', 20);
// --fresh: apply each input at the step after the one whose source row it was made from, so the
// query is not near any source sample of the step it is applied at (nearest-neighbour pruning
// cannot help: the memory-bound worst case). Default: near-source queries.
const freshIdx = args.indexOf('--fresh');
const fresh = freshIdx >= 0;
if (fresh) args.splice(freshIdx, 1);
const dir = mkdtempSync(path.join(os.tmpdir(), 'steermap-bench-'));
try {
  let art = args[0];
  if (!art) {
    art = path.join(dir, 'paper.steer.safetensors');
    runNative('gen_artifact', [art, '--n', '3500', '--d', '720', '--steps', '10', '--tokens', '0', '--gate', 'always', '--seed', '1']);
  }
  const bytes = new Uint8Array(readFileSync(art));
  const api = loadNodeModule();
  const a = api.loadArtifact(bytes);
  const m = a.manifest();
  const st = a.prepare();
  const d = st.hiddenSize, M = st.numSteps, nTokens = Math.max(...st.tokens) + 1, alpha = st.defaultAlpha;
  let all;
  try {
    ({ all } = nearSourceInputs(bytes, { blocks, nTokens, seed: 3 }));
  } catch {
    const r = rng(3); // non-F32 source tensors: random inputs
    all = Float32Array.from({ length: blocks * nTokens * d }, () => r());
  }
  blocks = Math.ceil(blocks / M) * M; // block b was made from step b % M's source rows
  const len = nTokens * d;
  const block = (i) => all.subarray((i % blocks) * len, (i % blocks + 1) * len);
  const stepOf = (i) => (fresh ? (i + 1) % M : i % M);
  // warm-up + iteration count for ~2 s
  let t0 = process.hrtime.bigint();
  for (let i = 0; i < M; i++) st.apply(stepOf(i), block(i), nTokens, alpha);
  const warm = Number(process.hrtime.bigint() - t0) / 1e9 / M;
  if (!iters) iters = Math.max(20, Math.min(20000, Math.round(2 / warm)));

  const time = (fn) => {
    let fired = 0;
    const t = process.hrtime.bigint();
    for (let i = 0; i < iters; i++) fired += fn(i);
    return { us: Number(process.hrtime.bigint() - t) / 1e3 / iters, fired };
  };
  const wasm = time((i) => st.apply(stepOf(i), block(i), nTokens, alpha).steered.length);
  const scratch = new Float32Array(len);
  const wasmIP = time((i) => { scratch.set(block(i)); return st.applyInPlace(stepOf(i), scratch, nTokens, alpha).length; });

  const inputs = path.join(dir, 'inputs.f32');
  writeFileSync(inputs, all);
  const native = JSON.parse(runNative('native_apply', ['bench', art, inputs, String(nTokens), String(alpha), String(iters)], { STEERMAP_BENCH_STEP_OFFSET: fresh ? '1' : '0' }));

  console.log(`artifact: ${args[0] ?? 'generated paper-sized (n=3500, d=720, M=10, T=[0], gate always)'}`);
  console.log(`  method ${m.method}, d=${d}, M=${M}, T=[${Array.from(st.tokens)}], alpha=${alpha}, ${iters} applies, ${blocks} input blocks`);
  console.log(`  gate fired: wasm ${wasm.fired}/${iters * st.tokens.length}, native ${native.steered_total}/${iters * st.tokens.length}`);
  console.log(`native (release, ${os.arch()}):     ${native.per_step_us.toFixed(1)} µs/step`);
  console.log(`wasm   apply (Node ${process.version}): ${wasm.us.toFixed(1)} µs/step   ratio wasm/native ${(wasm.us / native.per_step_us).toFixed(2)}×`);
  console.log(`wasm   applyInPlace:            ${wasmIP.us.toFixed(1)} µs/step   ratio wasm/native ${(wasmIP.us / native.per_step_us).toFixed(2)}×`);
  const cli = path.join(targetDir, 'release', 'steermap');
  if (existsSync(cli) && process.env.STEERMAP_BENCH_CLI !== '0') {
    const r = spawnSync(cli, ['bench', art], { encoding: 'utf8', timeout: 300_000 });
    console.log(`native CLI \`steermap bench ${path.basename(art)}\` (exit ${r.status ?? r.signal}):`);
    console.log((r.stdout + r.stderr).trim().split('\n').slice(-12).map((l) => '  ' + l).join('\n'));
  }
  console.log(JSON.stringify({ native_us: native.per_step_us, wasm_apply_us: wasm.us, wasm_apply_in_place_us: wasmIP.us, ratio: wasm.us / native.per_step_us, iters, d, M }));
  st.free();
  a.free();
} finally {
  rmSync(dir, { recursive: true, force: true });
}

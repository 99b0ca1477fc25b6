// Conformance runner for the steermap wasm module (spec §10), shared by the Node tests
// (conformance.test.mjs) and the headless-Chromium page (browser/page.mjs): no Node or DOM
// APIs here. `api` is the wasm-bindgen module (its `loadArtifact` export), `readBytes(relPath)`
// returns the bytes (Uint8Array) of a file relative to the vectors directory, `decode` is
// msgpack's decode.

/** Little-endian f32 decoding (independent of the platform's byte order). */
export function f32FromLE(bytes) {
  if (bytes.byteLength % 4 !== 0) throw new Error(`f32 block of ${bytes.byteLength} bytes`);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const out = new Float32Array(bytes.byteLength / 4);
  for (let i = 0; i < out.length; i++) out[i] = view.getFloat32(4 * i, true);
  return out;
}

/**
 * §10.2: a call's `hidden` blob whose length is not a multiple of 4 counts as a length ≠
 * n_tokens × d. It is handed to the implementation (so the §6.1 checks run in order) as the
 * whole f32s it holds, with one more value if that count happened to equal n_tokens × d.
 */
export function callBlock(bytes, nTokens, d) {
  if (bytes.byteLength % 4 === 0) return f32FromLE(bytes);
  let count = Math.floor(bytes.byteLength / 4);
  if (count === nTokens * d) count += 1;
  const out = new Float32Array(count);
  out.set(f32FromLE(bytes.subarray(0, 4 * Math.floor(bytes.byteLength / 4))));
  return out;
}

/** Bitwise equality of two Float32Arrays (NaN-safe, distinguishes -0). */
export function sameBits(a, b) {
  if (a.length !== b.length) return false;
  const x = new Uint32Array(a.buffer, a.byteOffset, a.length);
  const y = new Uint32Array(b.buffer, b.byteOffset, b.length);
  for (let i = 0; i < x.length; i++) if (x[i] !== y[i]) return false;
  return true;
}

/** §10.3: got === expected or |got − expected| ≤ atol + rtol·|expected| for every element. Returns a message or null. */
export function compareBlock(got, expected, atol, rtol) {
  if (got.length !== expected.length) return `length ${got.length} != expected ${expected.length}`;
  const bad = [];
  let count = 0;
  for (let i = 0; i < got.length; i++) {
    const g = got[i], e = expected[i];
    // §10.3: an infinite expected value (§6.8) matches the same infinity.
    if (!(g === e || Math.abs(g - e) <= atol + rtol * Math.abs(e))) {
      count++;
      if (bad.length < 4) bad.push(`[${i}] got ${g} expected ${e} (|diff| ${Math.abs(g - e)})`);
    }
  }
  return count ? `${count} element(s) outside atol=${atol} rtol=${rtol}: ${bad.join('; ')}` : null;
}

const num = (v) => (typeof v === 'bigint' ? Number(v) : v);

function errorProblem(err, code) {
  if (!(err instanceof Error)) return `threw a non-Error: ${String(err)}`;
  if (err.name !== 'SteermapError') return `threw ${err.name}: ${err.message} (not a SteermapError)`;
  if (err.code !== code) return `error code ${JSON.stringify(err.code)} != expected ${JSON.stringify(code)} (${err.message})`;
  return null;
}

/**
 * Runs one case of the vector manifest. Returns {id, calls, failures}; `failures` is empty when
 * the case passes.
 */
export async function runCase(api, c, defaults, readBytes, decode) {
  const failures = [];
  const fail = (m) => failures.push(m);
  const owned = []; // wasm objects to free
  let calls = 0;
  const atol = c.atol ?? defaults?.atol ?? 1e-5;
  const rtol = c.rtol ?? defaults?.rtol ?? 1e-4;
  try {
    const bytes = await readBytes(c.artifact);
    if (c.expect === 'invalid') {
      let err = null;
      try {
        const a = api.loadArtifact(bytes);
        owned.push(a);
        a.validate({ deep: !!c.deep });
        owned.push(a.prepare());
      } catch (e) {
        err = e;
      }
      if (err === null) fail(`expected error ${c.error}, but the artifact loaded${c.deep ? ' and passed deep validation' : ''}`);
      else {
        const p = errorProblem(err, c.error);
        if (p) fail(p);
      }
      return { id: c.id, calls, failures };
    }
    if (c.expect !== 'valid') {
      fail(`unknown expect ${JSON.stringify(c.expect)}`);
      return { id: c.id, calls, failures };
    }
    const a = api.loadArtifact(bytes);
    owned.push(a);
    a.validate({ deep: !!c.deep });
    const m = a.manifest();
    if (m === null || typeof m !== 'object' || m.format !== 'steermap') fail(`manifest() returned ${JSON.stringify(m)}`);
    const st = a.prepare();
    owned.push(st);
    if (st.hiddenSize !== m.target.hidden_size) fail(`hiddenSize ${st.hiddenSize} != manifest ${m.target.hidden_size}`);
    if (st.numSteps !== m.target.num_steps) fail(`numSteps ${st.numSteps} != manifest ${m.target.num_steps}`);
    if (Array.from(st.tokens).join() !== m.target.tokens.join()) fail(`tokens ${st.tokens} != manifest ${m.target.tokens}`);
    if (!c.calls) return { id: c.id, calls, failures };

    const list = decode(await readBytes(c.calls));
    if (!Array.isArray(list)) throw new Error('calls file is not a msgpack array');
    for (const [i, call] of list.entries()) {
      calls++;
      const where = `call ${i} (step ${call.step}, n_tokens ${call.n_tokens}, alpha ${call.alpha})`;
      const step = num(call.step), nTokens = num(call.n_tokens), alpha = num(call.alpha);
      const input = callBlock(call.hidden, num(nTokens), st.hiddenSize);
      const original = input.slice();

      // 1. apply: returns a new array, never touches the input.
      let res = null, err = null;
      try {
        res = st.apply(step, input, nTokens, alpha);
      } catch (e) {
        err = e;
      }
      if (!sameBits(input, original)) fail(`${where}: apply() modified the caller's array`);

      // 2. applyInPlace on a copy: edits in place on success, unchanged on error (§6.1).
      const block = original.slice();
      let resIP = null, errIP = null;
      try {
        resIP = st.applyInPlace(step, block, nTokens, alpha);
      } catch (e) {
        errIP = e;
      }

      if (call.error !== undefined) {
        if (err === null) fail(`${where}: expected error ${call.error}, apply succeeded`);
        else { const p = errorProblem(err, call.error); if (p) fail(`${where}: apply ${p}`); }
        if (errIP === null) fail(`${where}: expected error ${call.error}, applyInPlace succeeded`);
        else { const p = errorProblem(errIP, call.error); if (p) fail(`${where}: applyInPlace ${p}`); }
        if (!sameBits(block, original)) fail(`${where}: block changed on error (§6.1)`);
        continue;
      }
      if (err !== null) { fail(`${where}: apply threw ${err.code ?? err.name}: ${err.message}`); continue; }
      if (errIP !== null) { fail(`${where}: applyInPlace threw ${errIP.code ?? errIP.name}: ${errIP.message}`); continue; }
      if (!(res.hidden instanceof Float32Array) || !(res.steered instanceof Uint32Array)) {
        fail(`${where}: apply returned ${Object.prototype.toString.call(res.hidden)}/${Object.prototype.toString.call(res.steered)}`);
        continue;
      }
      const expected = f32FromLE(call.expected);
      const p = compareBlock(res.hidden, expected, atol, rtol);
      if (p) fail(`${where}: ${p}`);
      const want = (call.steered ?? []).map(num).join(',');
      if (Array.from(res.steered).join(',') !== want) fail(`${where}: steered [${Array.from(res.steered)}] != expected [${want}]`);
      if (!sameBits(block, res.hidden)) fail(`${where}: applyInPlace result differs from apply result`);
      if (Array.from(resIP).join(',') !== Array.from(res.steered).join(',')) fail(`${where}: applyInPlace steered differs`);
    }
  } catch (e) {
    fail(`unexpected exception: ${e?.code ? e.code + ': ' : ''}${e?.stack ?? e}`);
  } finally {
    for (const o of owned.reverse()) o.free();
  }
  return { id: c.id, calls, failures };
}

/** Runs every case of a vector manifest (already parsed). */
export async function runAll(api, vectorManifest, readBytes, decode) {
  const results = [];
  for (const c of vectorManifest.cases) results.push({ ...(await runCase(api, c, vectorManifest.defaults, readBytes, decode)), clause: c.clause });
  return results;
}

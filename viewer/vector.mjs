// Parsing of a pasted activation vector (the viewer's "paste a vector" box). Pure functions, no
// DOM: tests/wasm/viewer-vector.test.mjs runs them in Node.

const F32_MAX = 3.4028234663852886e38;
// A decimal number as people and NumPy print them (no hex, no Infinity/NaN, no empty string).
const NUMBER = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;

const short = (s) => (s.length > 24 ? `${s.slice(0, 21)}…` : s);

/**
 * Parses `text` as exactly `d` numbers: comma and/or whitespace separated, optionally in square
 * brackets (a JSON or NumPy-printed array). Returns `{ values: Float32Array }` or
 * `{ error: string, position?: number }` (1-based position of the offending value).
 */
export function parseVector(text, d) {
  let body = String(text ?? '').trim();
  if (!body) return { error: `Paste ${d} numbers (comma or space separated, or a JSON array).` };
  let tokens;
  if (body.startsWith('[')) {
    if (!body.endsWith(']')) return { error: 'The array starts with "[" but does not end with "]".' };
    let parsed = null;
    try { parsed = JSON.parse(body); } catch { /* NumPy style "[1. 2. 3.]": split below */ }
    if (parsed !== null) {
      if (!Array.isArray(parsed)) return { error: 'Expected an array of numbers.' };
      if (parsed.length === 1 && Array.isArray(parsed[0])) parsed = parsed[0]; // one row, [[…]]
      const bad = parsed.findIndex((v) => typeof v !== 'number');
      if (bad >= 0) {
        return { error: `Value ${bad + 1} is not a number: ${short(JSON.stringify(parsed[bad]) ?? String(parsed[bad]))}.`, position: bad + 1 };
      }
      tokens = parsed.map(String);
    } else {
      body = body.slice(1, -1).trim();
    }
  }
  tokens ??= body.split(/[\s,]+/).filter((t) => t.length);
  const values = new Float32Array(tokens.length);
  for (const [i, tok] of tokens.entries()) {
    if (!NUMBER.test(tok)) return { error: `Value ${i + 1} is not a number: "${short(tok)}".`, position: i + 1 };
    const v = Number(tok);
    if (!Number.isFinite(v) || Math.abs(v) > F32_MAX) {
      return { error: `Value ${i + 1} (${short(tok)}) is outside the float32 range (|x| ≤ 3.4e38).`, position: i + 1 };
    }
    values[i] = v;
  }
  if (tokens.length !== d) {
    return { error: `Expected ${d} numbers (the hidden size d), got ${tokens.length}.` };
  }
  return { values };
}

/** A vector as text that parseVector reads back exactly (shortest round-trip of each f32). */
export function formatVector(values) {
  return Array.from(values, (v) => (Object.is(v, -0) ? '-0' : String(v))).join(', ');
}

//! A minimal C-ABI surface, for wasm hosts that are not JavaScript (wasmtime, wasmer, WAMR, …).
//!
//! It is exported from the same `.wasm` as the wasm-bindgen API and never calls a JS import,
//! so a host can satisfy wasm-bindgen's imports with trapping stubs and use only these
//! functions. All integers are `usize` (i32 on wasm32); pointers are offsets into the module's
//! exported `memory`.
//!
//! Protocol:
//! 1. `steermap_alloc(len) -> ptr` (0 on failure) reserves `len` bytes owned by the module; the
//!    host writes into `memory[ptr..ptr+len]`. Every pointer passed to the functions below must
//!    be such a buffer (start address) and the length used must fit inside it: both are checked.
//!    A length of 0 needs no buffer (any pointer, 0 included).
//!    `steermap_free(ptr)` releases it.
//! 2. `steermap_load(ptr, len, deep) -> handle` (0 on error) loads the artifact bytes (with the
//!    §4.4 deep validation when `deep != 0`) and prepares a steerer.
//! 3. `steermap_apply(handle, step, hidden_ptr, hidden_len, n_tokens, alpha, steered_ptr,
//!    steered_cap) -> count` applies step `step` to `hidden_len` f32 (little-endian) values at
//!    `hidden_ptr`, in place, and writes the steered token positions as u32 LE at `steered_ptr`.
//!    Returns the number of steered tokens, or -1 on error (then the block is unchanged).
//!    `steered_cap` (in u32 elements) must be ≥ the number of selected tokens.
//! 4. On error, `steermap_last_error_code_ptr/len` give the error code (a spec §8 code, or
//!    `invalid_argument` for misuse of this ABI: unknown handle or buffer, buffer too small) and
//!    `steermap_last_error_message_ptr/len` a human-readable message (UTF-8, valid until the
//!    next call).
//!
//! Memory safety: no `unsafe` block is used. Buffers are `Box<[u8]>` kept in a registry and
//! looked up by address, so every access is a bounds-checked slice operation; the host writing
//! into linear memory between calls is what the host/guest contract is for.

// The `unsafe_code` lint flags `#[unsafe(no_mangle)]` (symbol-name collisions are the "unsafe"
// part). Exporting unmangled symbols is the whole point of a C ABI; this module contains no
// `unsafe` blocks, so the allowance is limited to that attribute.
#![allow(unsafe_code)]

use std::cell::RefCell;
use std::collections::BTreeMap;

/// ABI-only error code (not a spec code): unknown handle/buffer, or a buffer too small.
pub const INVALID_ARGUMENT: &str = "invalid_argument";

#[derive(Debug, Default)]
struct State {
    buffers: BTreeMap<usize, Box<[u8]>>,
    steerers: BTreeMap<usize, steermap::Steerer>,
    next_handle: usize,
    error_code: &'static str,
    error_message: String,
}

thread_local! {
    static STATE: RefCell<State> = RefCell::new(State::default());
}

impl State {
    fn fail(&mut self, code: &'static str, message: String) {
        self.error_code = code;
        self.error_message = message;
    }
    fn fail_core(&mut self, e: &steermap::Error) {
        self.fail(e.code().as_str(), e.to_string());
    }
    fn clear(&mut self) {
        self.error_code = "";
        self.error_message.clear();
    }
    /// The `len` bytes of the buffer starting at `ptr` (which must be a buffer start; any
    /// `ptr`, 0 included, when `len` is 0).
    fn bytes(&self, ptr: usize, len: usize) -> Result<&[u8], String> {
        if len == 0 {
            return Ok(&[]);
        }
        let buf = self
            .buffers
            .get(&ptr)
            .ok_or_else(|| format!("unknown buffer {ptr:#x}"))?;
        buf.get(..len)
            .ok_or_else(|| format!("buffer {ptr:#x} holds {} bytes, {len} used", buf.len()))
    }
    fn bytes_mut(&mut self, ptr: usize, len: usize) -> Result<&mut [u8], String> {
        if len == 0 {
            return Ok(&mut []);
        }
        let buf = self
            .buffers
            .get_mut(&ptr)
            .ok_or_else(|| format!("unknown buffer {ptr:#x}"))?;
        let have = buf.len();
        buf.get_mut(..len)
            .ok_or_else(|| format!("buffer {ptr:#x} holds {have} bytes, {len} used"))
    }
}

fn with_state<R>(f: impl FnOnce(&mut State) -> R) -> R {
    STATE.with(|s| f(&mut s.borrow_mut()))
}

/// Reserves `len` bytes (zeroed); returns their address, or 0 when `len` is 0.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_alloc(len: usize) -> usize {
    if len == 0 {
        return 0;
    }
    let buf = vec![0u8; len].into_boxed_slice();
    let ptr = buf.as_ptr() as usize;
    with_state(|s| s.buffers.insert(ptr, buf));
    ptr
}

/// Releases a buffer from `steermap_alloc`. Returns 0, or -1 if `ptr` is not a live buffer.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_free(ptr: usize) -> i32 {
    with_state(|s| {
        if s.buffers.remove(&ptr).is_some() {
            0
        } else {
            -1
        }
    })
}

/// Loads an artifact from `len` bytes at `ptr` and prepares a steerer. Returns a handle (> 0),
/// or 0 on error (see `steermap_last_error_code_*`).
#[unsafe(no_mangle)]
pub extern "C" fn steermap_load(ptr: usize, len: usize, deep: u32) -> usize {
    with_state(|s| {
        s.clear();
        let steerer = match s.bytes(ptr, len) {
            Err(m) => {
                s.fail(INVALID_ARGUMENT, m);
                return 0;
            }
            Ok(bytes) => steermap::Artifact::from_bytes(bytes).and_then(|a| {
                if deep != 0 {
                    a.validate_deep()?;
                }
                Ok(steermap::Steerer::new(&a))
            }),
        };
        match steerer {
            Err(e) => {
                s.fail_core(&e);
                0
            }
            Ok(st) => {
                s.next_handle += 1;
                s.steerers.insert(s.next_handle, st);
                s.next_handle
            }
        }
    })
}

/// Releases a steerer. Returns 0, or -1 for an unknown handle.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_release(handle: usize) -> i32 {
    with_state(|s| {
        if s.steerers.remove(&handle).is_some() {
            0
        } else {
            -1
        }
    })
}

fn query(handle: usize, f: impl FnOnce(&steermap::Steerer) -> usize) -> usize {
    with_state(|s| match s.steerers.get(&handle) {
        Some(st) => f(st),
        None => {
            s.fail(INVALID_ARGUMENT, format!("unknown handle {handle}"));
            0
        }
    })
}

/// d, or 0 for an unknown handle.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_hidden_size(handle: usize) -> usize {
    query(handle, steermap::Steerer::hidden_size)
}

/// M, or 0 for an unknown handle.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_num_steps(handle: usize) -> usize {
    query(handle, steermap::Steerer::num_steps)
}

/// |T|, or 0 for an unknown handle.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_num_tokens(handle: usize) -> usize {
    query(handle, |st| st.tokens().len())
}

/// The `i`-th selected token position, or `usize::MAX` for an unknown handle or `i ≥ |T|`.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_token_at(handle: usize, i: usize) -> usize {
    with_state(|s| {
        s.steerers
            .get(&handle)
            .and_then(|st| st.tokens().get(i).copied())
            .unwrap_or(usize::MAX)
    })
}

/// The manifest's default α (NaN for an unknown handle).
#[unsafe(no_mangle)]
pub extern "C" fn steermap_default_alpha(handle: usize) -> f32 {
    with_state(|s| {
        s.steerers
            .get(&handle)
            .map_or(f32::NAN, steermap::Steerer::default_alpha)
    })
}

/// Applies a step in place; see the module documentation. `hidden_ptr` may be 0 when
/// `hidden_len` is 0. `alpha` is converted like the JS API does (`crate::alpha_arg`).
#[unsafe(no_mangle)]
#[allow(clippy::too_many_arguments)]
pub extern "C" fn steermap_apply(
    handle: usize,
    step: usize,
    hidden_ptr: usize,
    hidden_len: usize,
    n_tokens: usize,
    alpha: f64,
    steered_ptr: usize,
    steered_cap: usize,
) -> i32 {
    with_state(|s| {
        s.clear();
        match apply_inner(
            s,
            handle,
            step,
            hidden_ptr,
            hidden_len,
            n_tokens,
            alpha,
            steered_ptr,
            steered_cap,
        ) {
            Ok(n) => i32::try_from(n).unwrap_or(i32::MAX),
            Err((code, message)) => {
                s.fail(code, message);
                -1
            }
        }
    })
}

#[allow(clippy::too_many_arguments)]
fn apply_inner(
    s: &mut State,
    handle: usize,
    step: usize,
    hidden_ptr: usize,
    hidden_len: usize,
    n_tokens: usize,
    alpha: f64,
    steered_ptr: usize,
    steered_cap: usize,
) -> Result<usize, (&'static str, String)> {
    let bad = |m: String| (INVALID_ARGUMENT, m);
    let n_sel = s
        .steerers
        .get(&handle)
        .ok_or_else(|| bad(format!("unknown handle {handle}")))?
        .tokens()
        .len();
    if steered_cap < n_sel {
        return Err(bad(format!(
            "steered_cap {steered_cap} < {n_sel} selected tokens"
        )));
    }
    let hidden_bytes = hidden_len
        .checked_mul(4)
        .ok_or_else(|| bad("hidden_len overflows".into()))?;
    let mut hidden = steermap::f32s_from_le(s.bytes(hidden_ptr, hidden_bytes).map_err(bad)?);
    s.bytes_mut(steered_ptr, n_sel * 4).map_err(bad)?; // checked before any change is made
    let st = s
        .steerers
        .get_mut(&handle)
        .ok_or_else(|| bad(format!("unknown handle {handle}")))?;
    let steered: Vec<usize> = st
        .apply(step, &mut hidden, n_tokens, crate::alpha_arg(alpha))
        .map_err(|e| (e.code().as_str(), e.to_string()))?
        .to_vec();
    let out = s.bytes_mut(hidden_ptr, hidden_bytes).map_err(bad)?;
    for (dst, v) in out.chunks_exact_mut(4).zip(&hidden) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
    let out = s.bytes_mut(steered_ptr, n_sel * 4).map_err(bad)?;
    for (dst, &t) in out.chunks_exact_mut(4).zip(&steered) {
        dst.copy_from_slice(&u32::try_from(t).unwrap_or(u32::MAX).to_le_bytes());
    }
    Ok(steered.len())
}

/// Address of the last error code (ASCII, static), or of an empty string after a success.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_code_ptr() -> usize {
    with_state(|s| s.error_code.as_ptr() as usize)
}

/// Length of the last error code.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_code_len() -> usize {
    with_state(|s| s.error_code.len())
}

/// Address of the last error message (UTF-8; valid until the next call).
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_message_ptr() -> usize {
    with_state(|s| s.error_message.as_ptr() as usize)
}

/// Length of the last error message.
#[unsafe(no_mangle)]
pub extern "C" fn steermap_last_error_message_len() -> usize {
    with_state(|s| s.error_message.len())
}

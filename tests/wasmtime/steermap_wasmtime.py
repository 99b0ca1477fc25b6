"""Run the steermap WebAssembly module outside JavaScript, under wasmtime (PyPI ``wasmtime``).

The module built by ``scripts/build-wasm.sh`` (``wasm/pkg/web/steermap_wasm_bg.wasm``, the same
bytes as the Node build) exports, next to its wasm-bindgen JS API, a small C ABI
(``steermap_alloc``/``steermap_load``/``steermap_apply``/…, see ``wasm/src/abi.rs``) that never
calls a JS import. This host satisfies the wasm-bindgen imports with stubs that trap if ever
called, and drives the C ABI.

Demo::

    .venv/bin/python tests/wasmtime/steermap_wasmtime.py ARTIFACT.steer.safetensors
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import wasmtime

REPO = Path(__file__).resolve().parents[2]
DEFAULT_WASM = REPO / "wasm" / "pkg" / "web" / "steermap_wasm_bg.wasm"
U32 = 0xFFFF_FFFF


class SteermapWasmError(Exception):
    """An error reported by the module: ``code`` is the spec §8 code (or ``invalid_argument``)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def _usize(v: int) -> int:
    """A non-negative index as wasm32 usize (i32 bits); out-of-range values saturate to u32::MAX,
    which the core rejects like the original value (mirrors ``index_arg`` of the JS API)."""
    v = int(v)
    if v < 0 or v > U32:
        v = U32
    return v - (1 << 32) if v >= 1 << 31 else v


class SteermapWasm:
    """One instance of the steermap module."""

    def __init__(self, wasm_path: str | Path = DEFAULT_WASM):
        wasm_path = Path(wasm_path)
        if not wasm_path.is_file():
            raise FileNotFoundError(f"{wasm_path} not found: build it with scripts/build-wasm.sh")
        self.engine = wasmtime.Engine()  # SIMD, reference types and multi-value are on by default
        self.store = wasmtime.Store(self.engine)
        module = wasmtime.Module.from_file(self.engine, str(wasm_path))
        linker = wasmtime.Linker(self.engine)
        self.stubbed_imports = []
        for imp in module.imports:
            if not isinstance(imp.type, wasmtime.FuncType):
                raise RuntimeError(f"unexpected non-function import {imp.module}.{imp.name}")
            linker.define_func(imp.module, imp.name, imp.type, self._trap(imp.module, imp.name))
            self.stubbed_imports.append(f"{imp.module}.{imp.name}")
        self.instance = linker.instantiate(self.store, module)
        self.exports = self.instance.exports(self.store)
        self.memory = self.exports["memory"]

    @staticmethod
    def _trap(module: str, name: str):
        def stub(*_args):
            raise wasmtime.Trap(f"wasm-bindgen JS import {module}.{name} called from the C ABI")

        return stub

    def _call(self, name: str, *args):
        return self.exports[name](self.store, *args)

    def _error(self) -> SteermapWasmError:
        def text(kind: str) -> str:
            ptr = self._call(f"steermap_last_error_{kind}_ptr") & U32
            n = self._call(f"steermap_last_error_{kind}_len") & U32
            return self.memory.read(self.store, ptr, ptr + n).decode("utf-8") if n else ""

        return SteermapWasmError(text("code"), text("message"))

    def _alloc(self, data: bytes | int) -> int:
        n = data if isinstance(data, int) else len(data)
        if n == 0:
            return 0
        ptr = self._call("steermap_alloc", _usize(n)) & U32
        if ptr == 0:
            raise MemoryError(f"steermap_alloc({n}) failed")
        if not isinstance(data, int):
            self.memory.write(self.store, data, ptr)
        return ptr

    def _free(self, ptr: int) -> None:
        if ptr:
            self._call("steermap_free", _usize(ptr))

    def load(self, artifact: bytes, deep: bool = False) -> WasmSteerer:
        """Loads (and, with ``deep``, deep-validates) an artifact; raises SteermapWasmError."""
        ptr = self._alloc(artifact)
        try:
            h = self._call("steermap_load", _usize(ptr), _usize(len(artifact)), 1 if deep else 0) & U32
        finally:
            self._free(ptr)
        if h == 0:
            raise self._error()
        return WasmSteerer(self, h)


class WasmSteerer:
    """A prepared steerer inside a SteermapWasm instance."""

    def __init__(self, wasm: SteermapWasm, handle: int):
        self.wasm, self.handle = wasm, handle
        self.hidden_size = wasm._call("steermap_hidden_size", handle) & U32
        self.num_steps = wasm._call("steermap_num_steps", handle) & U32
        self.num_tokens = wasm._call("steermap_num_tokens", handle) & U32
        self.default_alpha = wasm._call("steermap_default_alpha", handle)
        self.tokens = [wasm._call("steermap_token_at", handle, i) & U32 for i in range(self.num_tokens)]

    def apply(self, step: int, hidden: bytes, n_tokens: int, alpha: float) -> tuple[bytes, list[int]]:
        """Applies ``step`` to ``hidden`` (f32 little-endian bytes). Returns (new block bytes,
        steered token positions); raises SteermapWasmError (block unchanged) on error."""
        count = len(hidden) // 4
        if len(hidden) % 4:
            # §10.2: not whole f32s counts as a length != n_tokens * d; pass the whole f32s it
            # holds (one more if that count equals n_tokens * d) so the §6.1 checks run in order.
            if count == n_tokens * self.hidden_size:
                count += 1
            hidden = hidden[: 4 * (len(hidden) // 4)].ljust(4 * count, b"\0")
        w = self.wasm
        hp = w._alloc(hidden)
        sp = w._alloc(4 * max(self.num_tokens, 1))
        try:
            n = w._call(
                "steermap_apply",
                self.handle,
                _usize(step),
                _usize(hp),
                _usize(count),
                _usize(n_tokens),
                float(alpha),
                _usize(sp),
                _usize(self.num_tokens),
            )
            out = w.memory.read(w.store, hp, hp + len(hidden)) if hidden else b""
            if n < 0:
                err = w._error()
                if out != hidden:
                    raise AssertionError("block changed on error")
                raise err
            steered = list(struct.unpack(f"<{n}I", w.memory.read(w.store, sp, sp + 4 * n))) if n else []
            return out, steered
        finally:
            w._free(hp)
            w._free(sp)

    def release(self) -> None:
        self.wasm._call("steermap_release", self.handle)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__)
        return 2
    wasm = SteermapWasm()
    st = wasm.load(Path(argv[1]).read_bytes())
    print(
        f"loaded under wasmtime: d={st.hidden_size} M={st.num_steps} T={st.tokens} "
        f"default alpha={st.default_alpha}; {len(wasm.stubbed_imports)} JS imports stubbed (never called)"
    )
    n_tokens = 1 + max(st.tokens)
    block = struct.pack(f"<{n_tokens * st.hidden_size}f", *([0.5] * (n_tokens * st.hidden_size)))
    try:
        _, steered = st.apply(0, block, n_tokens, st.default_alpha)
        print(f"apply(step 0, {n_tokens} tokens of 0.5): steered {steered}")
    except SteermapWasmError as e:
        print(f"apply(step 0, {n_tokens} tokens of 0.5) -> {e.code}: {e.message}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

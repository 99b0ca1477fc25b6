"""steermap: the Rust runtime of the steermap steering-artifact format, for Python.

    import steermap

    art = steermap.read_file("speed-down.steer.safetensors")  # or steermap.load(data)
    art.validate(deep=True)
    steerer = art.prepare()
    steered = steerer.apply(step, hidden, n_tokens, alpha=0.5)  # hidden: float32, steered in place

``hidden`` is a C-contiguous, writeable numpy array or torch CPU tensor of float32 (float16 and
bfloat16 are converted: steered in f32 and the steered rows written back), of shape
``(n_tokens, d)``, ``(batch, n_tokens, d)`` (one call; one list of steered positions per batch
element) or flat. It is steered in place, never copied. The GIL is released while the core runs;
one ``Steerer`` may be called from any number of threads at once (each concurrent call uses its
own scratch from the steerer's pool; the prepared runtime is shared and immutable).

Errors: :class:`SteermapError` with ``.code`` the spec §8 code; wrong argument types, dtypes,
layouts or read-only blocks raise ``TypeError``/``ValueError`` naming what is expected.
"""

from __future__ import annotations

from ._errors import SteermapError
from ._native import Artifact, Steerer, __version__, error_codes, load, read_file

#: The stable error codes of spec §8, in the spec's order.
ERROR_CODES: tuple[str, ...] = tuple(error_codes())

__all__ = ["ERROR_CODES", "Artifact", "Steerer", "SteermapError", "__version__", "load", "read_file"]

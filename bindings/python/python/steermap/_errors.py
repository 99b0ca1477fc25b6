"""``SteermapError``: every failure of the format (spec §8) and of the runtime's §6.1 checks."""

from __future__ import annotations


class SteermapError(Exception):
    """A steermap error: ``.code`` is the stable spec §8 code (``"shape_mismatch"``, ...),
    ``.message`` says what failed and where. ``str(e)`` is ``"<code>: <message>"``, as in the
    reference implementation."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def __reduce__(self):
        return (type(self), (self.code, self.message))

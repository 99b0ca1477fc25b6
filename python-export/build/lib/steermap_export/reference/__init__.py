"""Independent Python reference implementation of the steermap artifact spec (spec/SPEC.md).

numpy only for the logic; the safetensors library is used for writing only.
"""

from .apply import Steerer
from .artifact import Artifact
from .codec import decode, encode, encode_unchecked, read_file, write_file
from .deep import validate_deep
from .errors import ErrorCode, SteermapError
from .halfprec import BF16Array, to_half
from .limits import Limits
from .manifest import canonical_manifest_json, validate_manifest

__all__ = [
    "Artifact",
    "BF16Array",
    "ErrorCode",
    "Limits",
    "SteermapError",
    "Steerer",
    "canonical_manifest_json",
    "decode",
    "encode",
    "encode_unchecked",
    "read_file",
    "to_half",
    "validate_deep",
    "validate_manifest",
    "write_file",
]

"""Reader limits of spec §7 (defaults are the conformance values)."""

from __future__ import annotations

from dataclasses import dataclass

KIB = 1024
MIB = 1024 * KIB
GIB = 1024 * MIB


@dataclass(frozen=True)
class Limits:
    max_file_bytes: int = 4 * GIB
    max_header_bytes: int = 16 * MIB
    max_manifest_bytes: int = 1 * MIB
    max_hidden_size: int = 65_536
    max_num_steps: int = 1_024
    max_tokens: int = 4_096
    max_token_index: int = 65_536
    max_samples: int = 1_048_576
    max_rank: int = 65_536

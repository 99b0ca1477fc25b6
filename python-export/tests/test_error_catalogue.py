"""The error catalogue: the reference's codes are spec §8's table, and the exporter's are disjoint."""

from __future__ import annotations

import re

from helpers import REPO_ROOT
from steermap_export.errors import EXPORT_ERROR_CODES, ExportError
from steermap_export.reference.errors import ErrorCode, SteermapError


def spec_table() -> dict[str, tuple[str, str]]:
    """code -> (raised by, meaning) from the table of ``## §8`` in spec/SPEC.md."""
    text = (REPO_ROOT / "spec" / "SPEC.md").read_text()
    section = re.search(r"^## §8 .*?(?=^## )", text, re.S | re.M)
    assert section, "spec/SPEC.md has no '## §8' section"
    rows = re.findall(r"^\|\s*`([a-z_]+)`\s*\|([^|]*)\|([^|]*)\|\s*$", section.group(0), re.M)
    assert rows, "no error table in §8"
    table = {code: (by.strip(), meaning.strip()) for code, by, meaning in rows}
    assert len(table) == len(rows), "a code appears twice in §8"
    return table


def test_reference_codes_are_the_spec_table():
    assert set(spec_table()) == ErrorCode.ALL


def test_exporter_codes_never_reuse_a_spec_code():
    assert not set(EXPORT_ERROR_CODES) & set(spec_table())
    assert all(re.fullmatch(r"[a-z][a-z_]*", c) for c in EXPORT_ERROR_CODES)


def test_both_error_types_print_code_colon_message():
    assert str(ExportError("input_io", "cannot read x")) == "input_io: cannot read x"
    assert str(SteermapError("io", "cannot read x")) == "io: cannot read x"

"""Fixtures of the binding's tests (helpers in ``_vectors``)."""

from __future__ import annotations

import pytest
from _vectors import artifact_path


@pytest.fixture
def a1():
    import steermap

    return steermap.read_file(artifact_path("appendix-a1-dimas"))

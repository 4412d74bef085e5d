"""The in-process graph of the node tests: nodes under test and a probe node, in one context."""

from __future__ import annotations

import pytest
from graph_harness import Harness


@pytest.fixture
def graph():
    harness = Harness()
    try:
        yield harness
    finally:
        harness.close()

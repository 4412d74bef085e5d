"""Shared test set-up: a private map cache per test session, so tests never touch the user's."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest

import underground_ros  # noqa: F401 - first, so its MKL setting is in place before any test loads torch

_CACHE = tempfile.mkdtemp(prefix="underground_ros_test_cache_")
os.environ.setdefault("UNDERGROUND_ROS_CACHE", _CACHE)
# The session's maps (about 80 MB) go with it; the graphs the tests start have ended by then.
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty map cache for one test."""
    monkeypatch.setenv("UNDERGROUND_ROS_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"

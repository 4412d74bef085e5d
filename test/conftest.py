"""Shared test set-up: a private map cache per test session, so tests never touch the user's."""

from __future__ import annotations

import os
import tempfile

import pytest

import underground_ros  # noqa: F401 - first, so its MKL setting is in place before any test loads torch

_CACHE = tempfile.mkdtemp(prefix="underground_ros_test_cache_")
os.environ.setdefault("UNDERGROUND_ROS_CACHE", _CACHE)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty map cache for one test."""
    monkeypatch.setenv("UNDERGROUND_ROS_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"

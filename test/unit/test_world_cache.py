"""The world cache: hits, invalidation by key, and recovery from a damaged cache file."""

from __future__ import annotations

import numpy as np
import pytest

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.world import load_world


def test_second_load_comes_from_the_cache_and_is_identical(fresh_cache):
    first = load_world("tunnels", resolution=0.4)
    second = load_world("tunnels", resolution=0.4)
    assert not first.cached and second.cached and first.key == second.key
    np.testing.assert_array_equal(first.grid.occupied, second.grid.occupied)
    np.testing.assert_array_equal(first.sdf.values, second.sdf.values)
    np.testing.assert_allclose(first.grid.origin, second.grid.origin)
    other = load_world("tunnels", resolution=0.5)
    assert other.key != first.key and not other.cached


def test_damaged_cache_file_is_rebuilt(fresh_cache):
    world = load_world("block", resolution=1.0)
    files = list(fresh_cache.glob("world-*.npz"))
    assert len(files) == 1
    files[0].write_bytes(b"not a numpy archive")
    again = load_world("block", resolution=1.0)
    assert not again.cached
    np.testing.assert_array_equal(again.sdf.values, world.sdf.values)


def test_cache_can_be_bypassed(fresh_cache):
    load_world("block", resolution=1.0, use_cache=False)
    assert not list(fresh_cache.glob("world-*.npz"))


@pytest.mark.parametrize(
    "spec, resolution, message",
    [("atlantis", 0.2, "unknown world"), ("block", 0.0, "positive"), ("block", float("nan"), "positive"),
     ("chamber", 0.001, "coarser"), ("missing.obj", 0.2, "not found")],
)
def test_bad_requests_are_input_errors(spec, resolution, message):
    with pytest.raises(InputError, match=message):
        load_world(spec, resolution=resolution)

"""Controllers from other packages: the ``underground_ros.controllers`` entry-point group.

A package adds a controller without editing this one by naming a :class:`ControllerPlugin` in
its packaging metadata::

    # pyproject.toml of the user's package
    [project.entry-points."underground_ros.controllers"]
    my_controller = "my_package.control:PLUGIN"

    # my_package/control.py
    PLUGIN = ControllerPlugin(name="my_controller", label="My controller", build=build)

where ``build(sdf, quadrotor, seed)`` returns an object with the episode runner's controller
interface (:class:`~underground_ros.core.evaluation.episode.Controller`: ``mode``,
``reset(state, goal)``, ``command(time_s, state) -> (4,)``, all in the core frame). From then on
the name works everywhere a controller is named: ``fly.py --controller my_controller``,
``bringup.py --controller my_controller`` (the generic plugin controller node answers the
supervisor's requests on ``/controller/my_controller/...``, with the safety controller as its
fallback, as for MPPI), the recorder (it records every topic it discovers) and
``benchmark.py --methods my_controller``.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import logging
import re
from collections.abc import Callable
from typing import Any

from underground_ros.core.errors import InputError

__all__ = ["CONTROLLERS", "ENTRY_POINT_GROUP", "RESERVED_NAMES", "ControllerPlugin", "controller_plugins"]

CONTROLLERS = ("safety", "mppi", "flowmppi", "combined", "combined-calibrated", "combined-checked")
"""The built-in controllers' names (``safety`` is the paper's AL-iLQR method; the last two go
beyond the paper, see :mod:`underground_ros.core.control.learned`). Kept here, in a module that
imports no torch, so the supervisor and bringup can check names without loading it."""
RESERVED_NAMES = (*CONTROLLERS, "learned", "hover")
"""Names a plugin cannot take: the built-in controllers, and the graph's own topic namespaces
and modes (``/controller/learned/...``, the supervisor's ``hover``)."""
ENTRY_POINT_GROUP = "underground_ros.controllers"
LOG = logging.getLogger(__name__)
_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")


@dataclasses.dataclass(frozen=True)
class ControllerPlugin:
    """A controller another package provides.

    Attributes:
        name: the controller's name (lower case, digits, underscores: it is also a ROS topic
            namespace); it must equal the entry point's name.
        build: ``(sdf, quadrotor, seed) -> controller``: the map
            (:class:`~underground_ros.core.mapping.sdf.SignedDistanceField`), the vehicle's
            :class:`~underground_ros.core.params.QuadrotorParams` and the run's seed.
        label: how the benchmark's table writes it (default: the name).
    """

    name: str
    build: Callable[[Any, Any, int], Any]
    label: str = ""

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise InputError(f"controller plugin name {self.name!r} must be lower case letters, digits and underscores")
        if not callable(self.build):
            raise InputError(f"controller plugin {self.name}: build is not callable")


@functools.cache
def controller_plugins() -> dict[str, ControllerPlugin]:
    """The installed plugins by name (read once per process).

    A plugin that fails to load, or whose name clashes with a built-in controller or another
    plugin, is left out with a warning: one broken package must not take the others down.
    """
    found: dict[str, ControllerPlugin] = {}
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            plugin = entry.load()
        except Exception as error:  # noqa: BLE001 - any import error of a foreign package
            LOG.warning("controller plugin %s (%s) does not load: %s", entry.name, entry.value, error)
            continue
        if not isinstance(plugin, ControllerPlugin) or plugin.name != entry.name:
            LOG.warning("controller plugin %s (%s) is not a ControllerPlugin named %s", entry.name, entry.value, entry.name)
            continue
        if plugin.name in RESERVED_NAMES or plugin.name in found:
            LOG.warning("controller plugin %s (%s) takes a name already in use", entry.name, entry.value)
            continue
        found[plugin.name] = plugin
    return found

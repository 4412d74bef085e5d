"""The project's ROS 2 interface packages (``interfaces/``): where they are installed, and their
definitions for the bag tools.

``make venv`` builds two packages with ``rosidl_generate_interfaces`` and installs them into the
virtual environment, the ament prefix of the ROS 2 wheels:

* ``tf2_msgs``, from its upstream definitions (the package index has no wheel of it), so
  ``/tf`` and ``/tf_static`` carry the upstream type and type hash;
* ``underground_ros_interfaces``: ``msg/SignedDistanceField`` (``/map/sdf``),
  ``msg/FlightStatus`` (``/task/status``) and ``action/FlyToGoal`` (the simulator's
  ``/fly_to_goal``).

``rosbags``' Jazzy type store knows ``tf2_msgs`` but not the project's own messages;
:func:`rosbags_types` reads them from the installed definitions, so bags are written with
complete ``ros2msg`` schemas and read back without ROS.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from underground_ros.core.errors import InputError

__all__ = ["PACKAGE", "share_directory", "rosbags_types"]

PACKAGE = "underground_ros_interfaces"


def share_directory(package: str = PACKAGE) -> Path:
    """``share/<package>`` of an installed interface package.

    Searched in ``AMENT_PREFIX_PATH``, then in the prefix the package's Python module lies in
    (``<prefix>/lib/pythonX.Y/site-packages/<package>``: the venv for ``make venv``).

    Raises:
        InputError: the package is not installed (``make venv`` builds it).
    """
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    try:
        module = importlib.import_module(package)
    except ImportError:
        module = None
    if module is not None and getattr(module, "__file__", None):
        prefixes.append(Path(module.__file__).resolve().parents[4])
    for prefix in prefixes:
        share = prefix / "share" / package
        if (share / "package.xml").is_file():
            return share
    raise InputError(f"ROS interface package {package} is not installed (make venv builds it from interfaces/)")


def rosbags_types(package: str = PACKAGE) -> dict:
    """rosbags type definitions of ``package``'s messages (``share/<package>/msg/*.msg``)."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for path in sorted((share_directory(package) / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
    return types

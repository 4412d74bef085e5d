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

__all__ = ["PACKAGE", "FEEDBACK_MESSAGE_SUFFIX", "share_directory", "rosbags_types"]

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


FEEDBACK_MESSAGE_SUFFIX = "_FeedbackMessage"
"""An action ``pkg/action/Name`` publishes feedback on ``<action>/_action/feedback`` as
``pkg/action/Name_FeedbackMessage``: the goal's UUID and ``pkg/Name_Feedback``."""


def rosbags_types(package: str = PACKAGE) -> dict:
    """rosbags type definitions of ``package``'s messages (``share/<package>/msg/*.msg``) and of
    its actions' feedback messages (``share/<package>/action/*.action``), so that a bag can hold
    an action's feedback topic.

    rosbags names every nested definition ``pkg/msg/Name`` (a ros2msg schema says ``MSG:
    pkg/Name``), so an action's ``Name_Feedback`` is registered as ``pkg/msg/Name_Feedback``; only
    the topic's own type keeps its ``action`` part.
    """
    from rosbags.typesys import get_types_from_msg

    share = share_directory(package)
    types: dict = {}
    for path in sorted((share / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
    for path in sorted((share / "action").glob("*.action")):
        parts = _action_sections(path.read_text())
        if len(parts) != 3:
            raise InputError(f"{path}: an action needs goal, result and feedback sections")
        feedback = f"{path.stem}_Feedback"
        types.update(get_types_from_msg(parts[2], f"{package}/msg/{feedback}"))
        types.update(get_types_from_msg(f"unique_identifier_msgs/UUID goal_id\n{package}/{feedback} feedback\n",
                                        f"{package}/action/{path.stem}{FEEDBACK_MESSAGE_SUFFIX}"))
    return types


def _action_sections(text: str) -> list[str]:
    """The goal, result and feedback definitions of an ``.action`` file (split at its ``---`` lines)."""
    sections: list[list[str]] = [[]]
    for line in text.splitlines():
        if line.strip() == "---":
            sections.append([])
        else:
            sections[-1].append(line)
    return ["\n".join(lines) + "\n" for lines in sections]

"""ament_python package definition; also installs with plain pip (``pip install .`` or ``-e .``).

An installed package finds its data in ``<prefix>/share/underground_ros/`` (config/, maps/,
models/: ``underground_ros/core/paths.py``), and every script is a console command
``underground_ros_<script>`` (and ``python -m underground_ros.cli.<script>``).
"""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "underground_ros"
SCRIPTS = sorted(path.stem for path in Path("scripts").glob("*.py"))
NODES = sorted(path.stem for path in Path("underground_ros/ros/nodes").glob("*.py")
               if path.stem not in ("__init__", "base", "controller", "learned"))


def _share(*folders: str) -> list[tuple[str, list[str]]]:
    """data_files entries that install each file under ``folders`` at the same place in share/PACKAGE."""
    entries: dict[str, list[str]] = {}
    for folder in folders:
        for path in sorted(Path(folder).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts:
                entries.setdefault(f"share/{PACKAGE}/{path.parent.as_posix()}", []).append(path.as_posix())
    return sorted(entries.items())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    python_requires=">=3.11",
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *_share("config", "maps", "models"),
    ],
    zip_safe=False,
    description="Resilient quadrotor flight through caves and mines (ROS 2 Jazzy)",
    license="MIT",
    entry_points={
        "console_scripts": [
            *(f"{PACKAGE}_{node} = {PACKAGE}.ros.nodes.{node}:main" for node in NODES),
            *(f"{PACKAGE}_{script} = {PACKAGE}.cli.{script}:run" for script in SCRIPTS),
        ],
    },
)

"""ament_python package definition; also installs with plain pip (``pip install -e .``)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "underground_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    python_requires=">=3.11",
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    zip_safe=False,
    description="Resilient quadrotor flight through caves and mines (ROS 2 Jazzy)",
    license="MIT",
    entry_points={
        "console_scripts": [
            f"{PACKAGE}_{node} = {PACKAGE}.ros.nodes.{node}:main"
            for node in ("simulator", "map_server", "planner", "tracker", "flow_mppi", "mppi", "supervisor", "recorder")
        ],
    },
)

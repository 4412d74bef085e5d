"""Map server: builds (or loads from the cache) the world and publishes it once, latched.

Publishes ``/map/sdf`` (``std_msgs/Float32MultiArray``, the signed distance field in the core
frame, see ``conversions.sdf_to_message``) for the nodes that need distances and ``/map/cloud``
(``sensor_msgs/PointCloud2``, the obstacle surface in ``map``) for viewers, both
transient_local so late subscribers get them. Parameters: ``config/map_server.yaml``.
"""

from __future__ import annotations

import time

from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32MultiArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.world import World, load_world
from underground_ros.ros import topics
from underground_ros.ros.conversions import sdf_to_message
from underground_ros.ros.map_messages import points_to_cloud, surface_points
from underground_ros.ros.nodes.base import OK, GraphNode, run_node
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import MapServerSettings

__all__ = ["MapServerNode", "main", "parse_free_point"]


def parse_free_point(text: str) -> list[float] | None:
    """``"X Y Z"`` to three floats; ``""`` to None.

    Raises:
        InputError: not three numbers.
    """
    if not text.strip():
        return None
    try:
        values = [float(part) for part in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) != 3:
        raise InputError(f"free_point must be 'X Y Z', got '{text}'")
    return values


class MapServerNode(GraphNode):
    """Loads the world named by its parameters and latches its SDF and surface cloud."""

    def __init__(self, **kwargs):
        super().__init__("map_server", **kwargs)
        self.settings = declare_dataclass(self, "", MapServerSettings)
        settings = self.settings
        started = time.perf_counter()
        self.world: World = load_world(settings.world, resolution=settings.resolution,
                                       free_point=parse_free_point(settings.free_point), up_axis=settings.up_axis,
                                       use_cache=settings.use_cache)
        self.load_s = time.perf_counter() - started
        self._sdf_publisher = self.create_publisher(Float32MultiArray, topics.MAP_SDF, topics.publisher_qos(topics.MAP_SDF))
        self._cloud_publisher = self.create_publisher(PointCloud2, topics.MAP_CLOUD, topics.publisher_qos(topics.MAP_CLOUD))
        self.points = surface_points(self.world.grid, self.settings.cloud_stride)
        stamp = self.get_clock().now().to_msg()
        self._sdf_publisher.publish(sdf_to_message(self.world.sdf))
        self._cloud_publisher.publish(points_to_cloud(self.points, stamp))
        self.get_logger().info(
            f"{self.world.name}: {self.world.sdf.shape} voxels at {self.world.resolution} m, "
            f"{len(self.points)} surface points, ready in {self.load_s:.1f} s")
        self.set_status(OK, "ready")

    def diagnostic_values(self) -> dict[str, str]:
        return {"world": self.world.name, "resolution_m": str(self.world.resolution),
                "shape": "x".join(str(n) for n in self.world.sdf.shape), "cached": str(self.world.cached),
                "surface_points": str(len(self.points)), "load_s": f"{self.load_s:.2f}"}


def main(args=None) -> None:
    """Run the map server (``--ros-args --params-file config/map_server.yaml``)."""
    run_node(MapServerNode, args)


if __name__ == "__main__":
    main()

"""Map server: builds (or loads from the cache) the world and publishes it once, latched.

Publishes ``/map/sdf`` (``underground_ros_interfaces/SignedDistanceField``, the signed distance
field in ``map``, see ``conversions.sdf_to_message``) for the nodes that need distances and ``/map/cloud``
(``sensor_msgs/PointCloud2``, the obstacle surface in ``map``) for viewers, both
transient_local so late subscribers get them. With ``cloud_topic`` set, the map is instead built
from the first PointCloud2 on that topic (the cave's surface, in ``map``), sealed as scans are
(``core/worlds/mesh.py``). Parameters: ``config/map_server.yaml``.
"""

from __future__ import annotations

import time

from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from underground_ros_interfaces.msg import SignedDistanceField as SdfMessage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.world import World, load_world, world_from_points
from underground_ros.ros import topics
from underground_ros.ros.conversions import MAP_FRAME, sdf_to_message
from underground_ros.ros.map_messages import cloud_to_points, points_to_cloud, surface_points
from underground_ros.ros.nodes.base import OK, WARN, GraphNode, run_node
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
    """Loads the world named by its parameters (or builds it from a PointCloud2 topic) and
    latches its SDF and surface cloud."""

    def __init__(self, **kwargs):
        super().__init__("map_server", **kwargs)
        self.settings = declare_dataclass(self, "", MapServerSettings)
        settings = self.settings
        self.world: World | None = None
        self.points = None
        self.load_s = 0.0
        self._loaded: World | None = None
        """The world loaded before the run started, until it is published."""
        self._sdf_publisher = self.create_publisher(SdfMessage, topics.MAP_SDF, topics.publisher_qos(topics.MAP_SDF))
        self._cloud_publisher = self.create_publisher(PointCloud2, topics.MAP_CLOUD, topics.publisher_qos(topics.MAP_CLOUD))
        if settings.cloud_topic:
            if settings.cloud_topic == topics.MAP_CLOUD:
                raise InputError(f"cloud_topic cannot be {topics.MAP_CLOUD}, which the map server publishes")
            # Best effort and volatile matches every publisher: a sensor's stream or a latched map.
            self._scan = self.create_subscription(PointCloud2, settings.cloud_topic, self._on_scan,
                                                  qos_profile_sensor_data)
            self.set_status(WARN, f"waiting for a PointCloud2 on {settings.cloud_topic}")
            return
        started = time.perf_counter()
        self._loaded = load_world(settings.world, resolution=settings.resolution,
                                  free_point=parse_free_point(settings.free_point), up_axis=settings.up_axis,
                                  use_cache=settings.use_cache)
        self.load_s = time.perf_counter() - started

    def on_run_started(self) -> None:
        """Publish the world loaded in the constructor (a cloud-built map waits for its cloud)."""
        if self._loaded is not None:
            self._publish(self._loaded)
            self._loaded = None

    def _on_scan(self, msg: PointCloud2) -> None:
        """The first usable cloud becomes the map (a bad one is reported and the next one awaited)."""
        if self.world is not None:
            return
        started = time.perf_counter()
        try:
            if msg.header.frame_id not in ("", MAP_FRAME):
                raise InputError(f"the cloud is in frame '{msg.header.frame_id}', not '{MAP_FRAME}'")
            points = cloud_to_points(msg)
            world = world_from_points(points, self.settings.cloud_topic, self.settings.resolution,
                                      free_point=parse_free_point(self.settings.free_point))
        except (InputError, ValueError) as error:
            self.get_logger().error(f"cannot build a map from {self.settings.cloud_topic}: {error}")
            self.set_status(WARN, f"bad cloud on {self.settings.cloud_topic}: {error}")
            return
        self.destroy_subscription(self._scan)
        self.load_s = time.perf_counter() - started
        self._publish(world)

    def _publish(self, world: World) -> None:
        self.world = world
        self.points = surface_points(world.grid, self.settings.cloud_stride)
        stamp = self.get_clock().now().to_msg()
        self._sdf_publisher.publish(sdf_to_message(world.sdf, stamp))
        self._cloud_publisher.publish(points_to_cloud(self.points, stamp))
        self.get_logger().info(
            f"{world.name}: {world.sdf.shape} voxels at {world.resolution} m, "
            f"{len(self.points)} surface points, ready in {self.load_s:.1f} s")
        self.set_status(OK, "ready")

    def diagnostic_values(self) -> dict[str, str]:
        if self.world is None:
            return {"cloud_topic": self.settings.cloud_topic}
        return {"world": self.world.name, "resolution_m": str(self.world.resolution),
                "shape": "x".join(str(n) for n in self.world.sdf.shape), "cached": str(self.world.cached),
                "surface_points": str(len(self.points)), "load_s": f"{self.load_s:.2f}"}


def main(args=None) -> None:
    """Run the map server (``--ros-args --params-file config/map_server.yaml``)."""
    run_node(MapServerNode, args)


if __name__ == "__main__":
    main()

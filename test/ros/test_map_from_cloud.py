"""The map server builds its map from a PointCloud2 topic when asked to, instead of a world file."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.ros


def _room_surface(size=(8.0, 6.0, 4.0), spacing: float = 0.05):
    """Points on the six faces of a closed box room [m; map frame], one corner at the origin."""
    import numpy as np

    axes = [np.arange(0.0, extent + 1e-9, spacing) for extent in size]
    faces = []
    for fixed in range(3):
        others = [axis for axis in range(3) if axis != fixed]
        grid = np.stack(np.meshgrid(axes[others[0]], axes[others[1]], indexing="ij"), axis=-1).reshape(-1, 2)
        for value in (0.0, size[fixed]):
            points = np.zeros((len(grid), 3))
            points[:, others] = grid
            points[:, fixed] = value
            faces.append(points)
    return np.concatenate(faces)


def test_the_map_server_builds_its_map_from_a_point_cloud_topic(graph):
    """A scan arriving as PointCloud2 (here a closed 8 x 6 x 4 m room) becomes the map; a cloud in
    the wrong frame is refused and the next one awaited."""
    from underground_ros.ros import topics
    from underground_ros.ros.map_messages import points_to_cloud
    from underground_ros.ros.nodes.map_server import MapServerNode

    node = graph.add(MapServerNode, cloud_topic="/scan/cloud", resolution=0.2)
    surface = _room_surface()
    stamp = node.get_clock().now().to_msg()
    publisher = graph.probe.create_publisher(type(points_to_cloud(surface[:1], stamp)), "/scan/cloud", 10)
    assert graph.spin_until(lambda: publisher.get_subscription_count() > 0, 10.0)
    publisher.publish(points_to_cloud(surface, stamp, frame_id="odom"))
    graph.spin_for(1.0)
    assert not node.ready and "not 'map'" in node._message
    maps = graph.listen(topics.MAP_SDF, type(node._sdf_publisher.msg_type()))
    publisher.publish(points_to_cloud(surface, stamp))
    assert graph.spin_until(lambda: node.ready, 60.0)
    assert graph.spin_until(lambda: maps, 10.0)
    interior = 7.8 * 5.8 * 3.8  # [m^3] the room less the voxel layer its walls occupy
    assert abs(node.world.grid.free_volume_m3 - interior) / interior < 0.15, node.world.grid.free_volume_m3

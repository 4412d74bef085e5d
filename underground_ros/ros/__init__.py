"""ROS 2 adapters over the core: nodes, message conversions, QoS profiles."""

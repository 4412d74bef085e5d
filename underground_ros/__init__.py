"""underground_ros: resilient quadrotor flight through caves and mines (ROS 2 Jazzy)."""

import os

# MKL picks its matrix-product code path by the operands' memory alignment unless told not to,
# so the same float32 flow sample differed between a node's process and an in-process flight
# (block, combined controller: 14.15 s against 18.775 s on a CPU without AMX). Strict conditional
# numerical reproducibility makes a product's result depend only on its inputs and the thread
# count. It must be set before torch loads MKL: this package is imported first by every entry
# point (nodes, scripts, tests); a user's setting wins.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

__version__ = "0.1.0"

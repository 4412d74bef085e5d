"""Waiting for discovery: a volatile message reaches only the subscribers matched when it goes out."""

from __future__ import annotations

import time

__all__ = ["SETTLE_S", "wait_for_subscribers"]

SETTLE_S = 2.0
"""How long [s, wall] a topic's subscribers must stay the same before a message goes out.

Discovery finds the graph's processes one by one (and RTPS announces a process's readers apart
from its writers): without the wait the simulator can fly a /goal_pose goal that the recorder,
matched a moment later, never saw. 2 s rather than 1: on a loaded 2-core machine a new
process's view of one node's readers came more than a second after the others'."""


def wait_for_subscribers(node, publisher, answering_node: str, timeout_s: float,
                         settle_s: float = SETTLE_S) -> bool:
    """Wait until ``publisher`` is matched to every subscriber of its topic the graph knows.

    Args:
        node: the rclpy node that owns ``publisher``.
        publisher: the publisher (its topic is its resolved name, in the node's namespace).
        answering_node: the node that must be among the subscribers (the one that answers).
        timeout_s: how long to wait at most [s, wall].
        settle_s: how long the set of subscribers and the match count must stay unchanged [s, wall].

    Returns:
        True when they are all matched and settled, False at the timeout.
    """
    deadline = time.monotonic() + timeout_s
    seen: tuple | None = None
    since = time.monotonic()
    while time.monotonic() < deadline:
        endpoints = node.get_subscriptions_info_by_topic(publisher.topic_name)
        state = (tuple(sorted(bytes(info.endpoint_gid) for info in endpoints)), publisher.get_subscription_count())
        now = time.monotonic()
        if state != seen:
            seen, since = state, now
        elif (now - since >= settle_s and state[1] >= len(endpoints)
              and any(info.node_name == answering_node for info in endpoints)):
            return True
        time.sleep(0.05)  # the middleware's threads discover and match; nothing here needs spinning
    return False

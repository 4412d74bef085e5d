"""Viewer: the graph live in the Foxglove app, through a Foxglove WebSocket server (``foxglove-sdk``).

``bringup.py --viewer`` starts it; the app (web or desktop: Open connection, Foxglove
WebSocket) opens ``ws://127.0.0.1:8765`` and ``config/viewers/underground_ros.foxglove.json``
is a layout for it (README, "Live viewer").

Each of the configured ``topics`` is advertised as a channel once it has a publisher, with
``cdr`` encoding and its type's full ``ros2msg`` definition (the text the recorder writes into
bags, from the same type store), so the app decodes the messages as ROS 2 messages. The
node is a thin adapter: its subscriptions are raw, and the serialised bytes go out as they came.
A topic is subscribed only while a client watches its channel (the sampling controllers compute
their rollouts only while someone listens), with its publishers' durability and reliability.
The latched topics (map cloud, plan, corridor, mode, status) keep their last messages: a client
that subscribes later gets them at once. Log times are the node's clock (sim time in the graph).

The server listens on ``host:port`` (``config/viewer.yaml``; 127.0.0.1 keeps it on this
machine). A port in use or an address that cannot be bound stops the node with one line
(exit 2), which bringup reports. It speaks the SDK's WebSocket subprotocol ``foxglove.sdk.v1``
only: a client that offers just the older ``foxglove.websocket.v1`` (old Foxglove Studio
releases, Lichtblick) is refused with HTTP 400.
"""

from __future__ import annotations

import collections
import queue
from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from underground_ros.core.errors import InputError
from underground_ros.ros import bag, topics
from underground_ros.ros.nodes.base import OK, GraphNode, run_node
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import ViewerSettings

__all__ = ["ViewerNode", "main", "start_server", "viewer_url"]

_DEPTH = 10
"""History of the viewer's subscriptions, and the latched messages kept per topic (/task/status has 10)."""
_EVENTS_PERIOD_S = 0.1
"""How often the clients' subscribe / unsubscribe requests are put into effect [s, wall]."""


def viewer_url(host: str, port: int) -> str:
    """``ws://host:port`` (an IPv6 address in brackets)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def _sdk():
    """The ``foxglove`` module (foxglove-sdk).

    Raises:
        InputError: it is not installed.
    """
    try:
        import foxglove
    except ImportError:
        raise InputError("the viewer needs foxglove-sdk (pip install -r requirements.txt)") from None
    return foxglove


def start_server(settings: ViewerSettings, listener: Any = None, context: Any = None):
    """A running ``foxglove.WebSocketServer`` on ``settings.host:settings.port``.

    Raises:
        InputError: foxglove-sdk is missing, the port is in use, or the address cannot be bound (one line).
    """
    foxglove = _sdk()
    try:
        return foxglove.start_server(name="underground_ros", host=settings.host, port=settings.port,
                                     server_listener=listener, context=context)
    except RuntimeError as error:
        reason = str(error).removeprefix("FoxgloveError: ").splitlines()[0] if str(error) else type(error).__name__
        where = viewer_url(settings.host, settings.port).removeprefix("ws://")
        if "in use" in reason:
            raise InputError(f"cannot serve on {where}: the port is in use (another viewer?): "
                             f"give another with -p port:=N (bringup.py --viewer-port N)") from None
        raise InputError(f"cannot serve on {where}: {reason}") from None


class _Listener:
    """Hands the server's subscribe / unsubscribe events (called on its own threads) to the node's thread."""

    def __init__(self, events: queue.SimpleQueue):
        self.events = events

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.events.put((True, channel.topic, client.id))

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.events.put((False, channel.topic, client.id))


class ViewerNode(GraphNode):
    """Serves the configured topics to Foxglove clients; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("viewer", **kwargs)
        self.settings = declare_dataclass(self, "", ViewerSettings)
        foxglove = self._foxglove = _sdk()
        self.wanted = [topic for topic in dict.fromkeys(self.settings.topics) if topic]
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._sdk_context = foxglove.Context()  # this node's channels reach this node's server only
        self.server = start_server(self.settings, _Listener(self._events), self._sdk_context)
        self.port = self.server.port
        self.url = viewer_url(self.settings.host, self.port)
        self.channels: dict[str, Any] = {}
        """Topic -> its foxglove channel (advertised to every client)."""
        self.types: dict[str, str] = {}
        self.watched: dict[str, Any] = {}
        """Topic -> the raw subscription, while a client watches it."""
        self._latched: dict[str, collections.deque] = {}
        self._skipped: set[str] = set()
        self._typestore = None
        self.forwarded = 0
        self._stopped = False
        self.create_timer(self.settings.discovery_period_s, self._discover, clock=self.steady_clock)
        self.create_timer(_EVENTS_PERIOD_S, self._apply_events, clock=self.steady_clock)
        self._discover()
        self.get_logger().info(f"viewer on {self.url}: open it in Foxglove (Open connection, Foxglove WebSocket)")
        self.set_status(OK, "ready")

    # -- channels --------------------------------------------------------------------------------

    def _discover(self) -> None:
        """Advertise each wanted topic that has a publisher now."""
        wanted = set(self.wanted) - set(self.channels) - self._skipped
        if not wanted:
            return
        for full_name, types in self.get_topic_names_and_types():
            name = topics.in_namespace(full_name, self.get_namespace())  # channels carry the graph's names
            if name in wanted and types and self.get_publishers_info_by_topic(full_name):
                self._advertise(name, types[0])

    def definition(self, msgtype: str) -> str:
        """The ``ros2msg`` definition of ``msgtype`` (``pkg/msg/Name``), as the recorder writes it into bags
        (the same type store: Jazzy's messages and the project's own interfaces).

        Raises:
            KeyError: a type the store does not know.
        """
        from rosbags.typesys import TypesysError

        if self._typestore is None:
            self._typestore = bag._typestore()
        try:
            return self._typestore.generate_msgdef(msgtype, ros_version=2)[0]
        except TypesysError as error:
            raise KeyError(f"{msgtype}: {error}") from None

    def _advertise(self, name: str, msgtype: str) -> None:
        try:
            bag.message_class(msgtype)
            definition = self.definition(msgtype)
        except (ImportError, AttributeError, KeyError, ValueError) as error:
            self.get_logger().warning(f"cannot serve {name} ({msgtype}): {error}")
            self._skipped.add(name)
            return
        schema = self._foxglove.Schema(name=msgtype, encoding="ros2msg", data=definition.encode())
        self.channels[name] = self._foxglove.Channel(name, message_encoding="cdr", schema=schema, context=self._sdk_context)
        self.types[name] = msgtype

    # -- subscriptions ---------------------------------------------------------------------------

    def _apply_events(self) -> None:
        """Subscribe a topic when its first client watches it, drop it after the last one left."""
        while True:
            try:
                subscribe, topic, client = self._events.get_nowait()
            except queue.Empty:
                return
            channel = self.channels.get(topic)
            if channel is None:
                continue
            if subscribe and topic not in self.watched:
                self._subscribe(topic, channel)
            elif subscribe:  # the subscription's latched messages went to the earlier clients
                for data, log_time in self._latched.get(topic, ()):
                    channel.log(data, log_time=log_time, sink_id=client)
            elif topic in self.watched and not channel.has_sinks():
                self.destroy_subscription(self.watched.pop(topic))
                self._latched.pop(topic, None)

    def _subscribe(self, topic: str, channel: Any) -> None:
        offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topics.relative(topic))]
        latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
        reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
        profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_DEPTH,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)
        cache = collections.deque(maxlen=_DEPTH) if latched else None
        if cache is not None:
            self._latched[topic] = cache
        clock = self.get_clock()

        def received(data: bytes) -> None:
            log_time = clock.now().nanoseconds
            channel.log(data, log_time=log_time)
            if cache is not None:
                cache.append((data, log_time))
            self.forwarded += 1

        self.watched[topic] = self.create_subscription(bag.message_class(self.types[topic]), topic, received,
                                                       profile, raw=True)

    # -- node ------------------------------------------------------------------------------------

    def diagnostic_values(self) -> dict[str, str]:
        return {"url": self.url, "channels": str(len(self.channels)), "watched": str(len(self.watched)),
                "forwarded": str(self.forwarded)}

    def close(self) -> None:
        if not self._stopped:
            self._stopped = True
            self.server.stop()


def main(args=None) -> None:
    """Run the viewer (``--ros-args --params-file config/viewer.yaml [-p port:=N]``)."""
    run_node(ViewerNode, args)


if __name__ == "__main__":
    main()

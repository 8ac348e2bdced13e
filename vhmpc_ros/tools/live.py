"""A live view of the ROS graph for Foxglove: every topic served on a Foxglove WebSocket.

:class:`FoxgloveSink` takes the place of the MCAP file of :mod:`vhmpc_ros.tools.record`:
the same recorder node finds every topic as it appears and hands each message,
still serialized (CDR), to a ``foxglove-sdk`` channel with the topic's ``ros2msg``
schema (the definitions the MCAP records carry). The Foxglove app connects to
``ws://HOST:PORT`` ("Open connection", "Foxglove WebSocket") and decodes the
messages itself, so every panel (3D with ``vhmpc/markers``, plots of ``odom``,
the ``/diagnostics`` table) works as on a recorded file, while the flight goes on.
"""

from __future__ import annotations

import threading
from typing import Any

from vhmpc_ros.tools.record import MESSAGE_ENCODING, SCHEMA_ENCODING, _split_type, message_definition

DEFAULT_PORT = 8765  # the Foxglove app's default for a WebSocket connection


class FoxgloveSink:
    """Foxglove channels for the recorder: one per topic, messages logged as they arrive."""

    def __init__(self, context: Any) -> None:
        self.context = context
        self._channels: list[Any] = []
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def add_channel(self, topic: str, type_name: str, offered_qos: str = "") -> int:
        """Open a channel for a topic of a type; return its index."""
        import foxglove

        package, _, name = _split_type(type_name)
        definition = message_definition(type_name).encode()
        schema = foxglove.Schema(name=f"{package}/msg/{name}", encoding=SCHEMA_ENCODING, data=definition)
        metadata = {"offered_qos_profiles": offered_qos} if offered_qos else None
        channel = foxglove.Channel(
            topic, schema=schema, message_encoding=MESSAGE_ENCODING, context=self.context, metadata=metadata
        )
        with self._lock:
            self._channels.append(channel)
            self.counts.setdefault(topic, 0)
            return len(self._channels) - 1

    def write(self, channel_id: int, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Log one serialized message (sent to every connected client subscribed to it)."""
        with self._lock:
            channel = self._channels[channel_id]
            self.counts[topic] += 1
        channel.log(bytes(data), log_time=log_time_ns)

    def close(self) -> None:
        """Close every channel (clients see them unadvertised)."""
        with self._lock:
            channels, self._channels = self._channels, []
        for channel in channels:
            channel.close()


def serve_graph(
    host: str = "127.0.0.1", port: int = DEFAULT_PORT, duration_s: float | None = None, say=print
) -> dict[str, int]:
    """Serve every topic of the domain on a Foxglove WebSocket until SIGINT/SIGTERM or duration_s.

    Returns the messages served per topic. ``port`` 0 picks a free port (said at start).
    """
    import foxglove

    from vhmpc_ros.tools.record import run_recorder

    context = foxglove.Context()
    server = foxglove.start_server(name="vhmpc", host=host, port=port, context=context)
    sink = FoxgloveSink(context)
    try:
        started = f"serving every topic on ws://{host}:{server.port} for Foxglove (Ctrl-C to stop)"
        return run_recorder(sink, duration_s, say, started)
    finally:
        sink.close()
        server.stop()


__all__ = ["DEFAULT_PORT", "FoxgloveSink", "serve_graph"]

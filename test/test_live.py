"""vhmpc live: every topic of the graph on a Foxglove WebSocket, read by a client speaking the protocol.

The client below is written from the WebSocket (RFC 6455) and Foxglove WebSocket
protocol specifications, with nothing of foxglove-sdk: it performs the handshake
with the ``foxglove.sdk.v1`` subprotocol, reads the server's ``advertise``,
subscribes to a channel and decodes the binary message frames.
"""

from __future__ import annotations

import base64
import json
import random
import re
import socket
import struct
import time

import numpy as np
import pytest

from ros_harness import executable

STARTUP_TIMEOUT_S = 60.0
SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 offers this one only (the ws-protocol messages)
RESUBSCRIBE_S = 3.0  # wall time without a message after which the client subscribes again
MESSAGE_DATA = 0x01  # the first byte of a server's binary frame carrying a message


class FoxgloveClient:
    """A minimal WebSocket client of the Foxglove protocol (unfragmented frames, as the server sends)."""

    def __init__(self, port: int, timeout_s: float) -> None:
        self.rng = random.Random(0)  # the handshake key and the frame masks
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        key = base64.b64encode(self.rng.randbytes(16)).decode()
        request = (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self._read(1)
        status, *headers = head.decode().split("\r\n")
        assert " 101 " in status, head
        assert f"sec-websocket-protocol: {SUBPROTOCOL}" in [h.lower() for h in headers], head

    def _read(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise EOFError("the server closed the connection")
            data += chunk
        return data

    def receive(self) -> tuple[int, bytes]:
        """Return the next data frame (opcode, payload); answer pings on the way."""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else b"\0\0\0\0"
            payload = bytes(b ^ mask[i % 4] for i, b in enumerate(self._read(n)))
            opcode = b0 & 0x0F
            if opcode == 0x9:
                self._send(0xA, payload)
                continue
            return opcode, payload

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = self.rng.randbytes(4)
        n = len(payload)
        size = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(bytes([0x80 | opcode]) + size + mask + masked)

    def send_json(self, message: dict) -> None:
        self._send(0x1, json.dumps(message).encode())

    def close(self) -> None:
        self.sock.close()


@pytest.mark.ros
def test_live_serves_the_plants_odometry_to_a_foxglove_client(procs, tmp_path) -> None:
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message

    procs.start("plant", [executable("plant")])
    live = procs.start("live", [executable("vhmpc"), "live", "--port", "0", "--duration", "120"])
    serving = r"serving every topic on ws://127\.0\.0\.1:(\d+)"
    match = procs.wait_for_output("live", serving, STARTUP_TIMEOUT_S)
    client = FoxgloveClient(int(match.group(1)), timeout_s=STARTUP_TIMEOUT_S)
    try:
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while "/odom" not in channels:  # the recorder finds the topic once the plant publishes it
            assert time.monotonic() < deadline, f"no /odom advertised; channels {sorted(channels)}"
            opcode, payload = client.receive()
            if opcode == 0x1:
                message = json.loads(payload)
                if message.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in message["channels"]})
        odom = channels["/odom"]
        assert (odom["encoding"], odom["schemaName"], odom["schemaEncoding"]) == (
            "cdr",
            "nav_msgs/msg/Odometry",
            "ros2msg",
        )
        assert re.search(r"^std_msgs/Header header$", odom["schema"], re.MULTILINE)  # the .msg definition
        # A subscription sent the moment a channel is advertised can reach foxglove-sdk 0.30 before
        # the channel is in its registry ("attempted to subscribe to unknown channel", once in
        # three runs): subscribe again, under a new id, until messages come.
        subscriptions = []

        def subscribe() -> None:
            subscriptions.append(len(subscriptions) + 1)
            request = [{"id": subscriptions[-1], "channelId": odom["id"]}]
            client.send_json({"op": "subscribe", "subscriptions": request})

        subscribe()
        client.sock.settimeout(RESUBSCRIBE_S)
        samples = []
        while len(samples) < 5:
            assert time.monotonic() < deadline, f"no odometry message from the server ({subscriptions})"
            try:
                opcode, payload = client.receive()
            except TimeoutError:  # 100 Hz odometry: silence means the subscription did not take
                subscribe()
                continue
            if opcode == 0x2 and payload[0] == MESSAGE_DATA:
                subscription, stamp_ns = struct.unpack_from("<IQ", payload, 1)
                assert subscription in subscriptions and stamp_ns > 0
                samples.append(deserialize_message(payload[13:], Odometry))
    finally:
        client.close()
    assert {(m.header.frame_id, m.child_frame_id) for m in samples} == {("odom", "base_link")}
    p = samples[-1].pose.pose.position
    assert np.allclose([p.x, p.y, p.z], [0.0, 0.0, 0.0], atol=1e-6)  # the plant at its start, held
    assert procs.stop("live") == 0, procs.report()
    assert re.search(r"^\s+\d+\s+/odom$", live.output(), re.MULTILINE)  # its count of /odom served


def test_live_without_foxglove_sdk_says_what_to_install(monkeypatch, capsys) -> None:
    import sys

    from vhmpc_ros.tools.commands import live

    monkeypatch.setitem(sys.modules, "foxglove", None)  # as on a ROS install without the package
    assert live.main(["--duration", "0"]) == 2
    assert "needs the foxglove-sdk package: pip install foxglove-sdk" in capsys.readouterr().err

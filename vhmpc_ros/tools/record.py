"""Flight records: every topic of a ROS graph written to an MCAP file, and read back.

:class:`Recorder` is an rclpy node that finds the topics of the graph as they
appear, subscribes to each with a QoS its publishers offer (transient local
where every publisher is latched, so a late recorder still gets the mission and
the markers) and writes each message as it arrived, serialized (CDR), into an
MCAP file with the ``ros2`` profile: one ``ros2msg`` schema per message type
(the ``.msg`` definitions of the installed packages, dependencies appended as
rosbag2 does), one channel per topic with the publishers' offered QoS in
rosbag2's format. Foxglove opens such a file, ``ros2 bag`` and the ``rosbags``
library read it.

:func:`read_messages` reads a record back into ROS message objects (rclpy's
deserialization of the installed types), for ``vhmpc plot``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
import os
import re
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

DISCOVERY_PERIOD_S = 0.2  # how often the graph is searched for new topics
RECORD_DEPTH = 1000  # subscription history: a burst is queued, not dropped
DRAIN_QUIET_S = 0.5  # on a stop, recording ends once nothing published before it arrived for this long
DRAIN_MAX_S = 10.0
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
SEPARATOR = "=" * 80
BUILTIN_TYPES = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}


class RecordError(RuntimeError):
    """A record cannot be written or read; ``str(error)`` says why."""


# ---- message definitions


def _share_dirs() -> list[Path]:
    """Return the directories where installed packages keep ``share/<package>``."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


def _msg_file(type_name: str) -> Path:
    package, _, name = _split_type(type_name)
    for share in _share_dirs():
        path = share / package / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    searched = ", ".join(str(d) for d in _share_dirs())
    raise RecordError(f"no definition of {type_name} ({package}/msg/{name}.msg is not under {searched})")


def _split_type(type_name: str) -> tuple[str, str, str]:
    """Return (package, 'msg', name) of 'pkg/msg/Name' or 'pkg/Name'."""
    parts = type_name.split("/")
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    raise RecordError(f"not a message type name: {type_name!r}")


def _field_types(text: str, package: str) -> list[str]:
    """Return the message types (pkg/msg/Name) of the fields of one ``.msg`` text, in order."""
    out = []
    for raw in text.splitlines():
        tokens = raw.split("#", 1)[0].split(maxsplit=1)
        if len(tokens) < 2 or re.match(r"^[A-Za-z_]\w*\s*=", tokens[1]):
            continue  # blank, comment or a constant
        field_type = tokens[0]
        base = re.sub(r"\[.*\]$", "", field_type)
        base = re.sub(r"<=\d+$", "", base)
        if base in BUILTIN_TYPES:
            continue
        pkg, _, name = _split_type(base) if "/" in base else (package, "msg", base)
        out.append(f"{pkg}/msg/{name}")
    return out


def message_definition(type_name: str) -> str:
    """Return the ``ros2msg`` schema text of a type: its ``.msg`` file, then each dependency once.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name``.

    Returns
    -------
    str
        The definition as rosbag2 stores it: the type's own text, then for every
        message type it uses (depth first, each once) a line of 80 ``=``, a line
        ``MSG: pkg/Name`` and that type's text.
    """
    package, _, _ = _split_type(type_name)
    top = _msg_file(type_name).read_text()
    parts = [top.rstrip("\n")]
    seen = {type_name}
    stack = list(reversed(_field_types(top, package)))
    while stack:
        dep = stack.pop()
        if dep in seen:
            continue
        seen.add(dep)
        text = _msg_file(dep).read_text()
        dep_package, _, dep_name = _split_type(dep)
        parts.append(f"{SEPARATOR}\nMSG: {dep_package}/{dep_name}\n{text.rstrip(chr(10))}")
        stack.extend(reversed(_field_types(text, dep_package)))
    return "\n".join(parts) + "\n"


def message_class(type_name: str) -> type:
    """Return the Python class of a ROS message type ``pkg/msg/Name``."""
    package, kind, name = _split_type(type_name)
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise RecordError(f"message type {type_name} is not installed ({exc})") from exc


# ---- QoS in rosbag2's format


def _duration_yaml(duration: Any) -> str:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return f"{{sec: {sec}, nsec: {nsec}}}"


def qos_yaml(profiles: list[Any]) -> str:
    """Return rosbag2's ``offered_qos_profiles`` YAML (format 9) of rclpy QoS profiles."""
    items = []
    for qos in profiles:
        items.append(
            f"- history: {qos.history.name.lower()}\n"
            f"  depth: {int(qos.depth)}\n"
            f"  reliability: {qos.reliability.name.lower()}\n"
            f"  durability: {qos.durability.name.lower()}\n"
            f"  deadline: {_duration_yaml(qos.deadline)}\n"
            f"  lifespan: {_duration_yaml(qos.lifespan)}\n"
            f"  liveliness: {qos.liveliness.name.lower()}\n"
            f"  liveliness_lease_duration: {_duration_yaml(qos.liveliness_lease_duration)}\n"
            f"  avoid_ros_namespace_conventions: false"
        )
    return "\n".join(items)


# ---- writing


class McapRecord:
    """An MCAP file being written: schemas and channels registered once, messages counted per topic."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile=PROFILE, library="vhmpc_ros")
        self._schemas: dict[str, int] = {}
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.closed = False

    def add_channel(self, topic: str, type_name: str, offered_qos: str = "") -> int:
        """Register a topic of a type; return its channel id."""
        with self._lock:
            if type_name not in self._schemas:
                package, _, name = _split_type(type_name)
                self._schemas[type_name] = self._writer.register_schema(
                    name=f"{package}/msg/{name}",
                    encoding=SCHEMA_ENCODING,
                    data=message_definition(type_name).encode(),
                )
            metadata = {"offered_qos_profiles": offered_qos} if offered_qos else {}
            channel = self._writer.register_channel(
                topic=topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schemas[type_name],
                metadata=metadata,
            )
            self.counts.setdefault(topic, 0)
            return channel

    def write(self, channel_id: int, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Append one serialized message."""
        with self._lock:
            if self.closed:
                return
            sequence = self.counts[topic]
            self._writer.add_message(channel_id, log_time_ns, data, publish_time_ns, sequence=sequence)
            self.counts[topic] = sequence + 1

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._stream.close()


class Recorder:
    """An rclpy node recording every topic of its domain into a :class:`McapRecord` (or a live sink)."""

    def __init__(self, node: Any, record: Any, exclude: tuple[str, ...] = ()) -> None:
        self.node = node
        self.record = record
        self.exclude = set(exclude)
        self._subscriptions: dict[str, Any] = {}
        self.skipped: dict[str, str] = {}  # topic -> why it is not recorded
        # On a stop: messages published up to cutoff_ns (wall clock) still taken; new ones not waited for.
        self.cutoff_ns: int | None = None
        self.taken_before_cutoff = 0
        self.node.create_timer(DISCOVERY_PERIOD_S, self.discover)
        self.discover()

    @property
    def topics(self) -> set[str]:
        """Return the topics subscribed to."""
        return set(self._subscriptions)

    def _qos(self, topic: str) -> tuple[Any, str]:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        offered = [info.qos_profile for info in self.node.get_publishers_info_by_topic(topic)]
        latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
        reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=RECORD_DEPTH,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        return qos, qos_yaml(offered)

    def discover(self) -> None:
        """Subscribe to every topic not subscribed yet that has a publisher."""
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._subscriptions or topic in self.skipped or topic in self.exclude:
                continue
            if not self.node.get_publishers_info_by_topic(topic):
                continue  # only subscribers so far: the QoS to ask for is not known yet
            if len(types) != 1:
                self.skipped[topic] = f"{len(types)} types on one topic: {types}"
                continue
            try:
                msg_type = message_class(types[0])
                channel = self.record.add_channel(topic, types[0], self._qos(topic)[1])
            except RecordError as exc:
                self.skipped[topic] = str(exc)
                self.node.get_logger().warn(f"not recording {topic}: {exc}")
                continue
            self._subscriptions[topic] = self.node.create_subscription(
                msg_type,
                topic,
                self._writer_of(channel, topic),
                self._qos(topic)[0],
                raw=True,
            )

    def _writer_of(self, channel: int, topic: str):
        record = self.record

        def on_message(data: bytes, info: dict[str, int]) -> None:
            received = int(info.get("received_timestamp", 0)) or time.time_ns()
            published = int(info.get("source_timestamp", received))
            record.write(channel, topic, data, received, published)
            if self.cutoff_ns is None or published <= self.cutoff_ns:
                self.taken_before_cutoff += 1

        return on_message


def record_graph(out: Path, duration_s: float | None = None, say=print) -> dict[str, int]:
    """Record every topic of the domain into ``out`` until SIGINT/SIGTERM or ``duration_s``; return counts.

    The node is named ``vhmpc_recorder``; it uses the process's ROS environment
    (``ROS_DOMAIN_ID`` and discovery settings). On a stop it first takes what
    is still queued (until nothing published before the stop arrived for ``DRAIN_QUIET_S``, at most
    ``DRAIN_MAX_S``): a recorder behind a busy flight loses no message it got.
    """
    record = McapRecord(out)
    try:
        return run_recorder(record, duration_s, say, f"recording every topic to {out} (Ctrl-C to stop)")
    finally:
        record.close()


def run_recorder(sink: Any, duration_s: float | None, say=print, started: str = "") -> dict[str, int]:
    """Feed every topic of the domain to ``sink`` until SIGINT/SIGTERM or ``duration_s``; return counts.

    ``sink`` is a :class:`McapRecord` or anything with its ``add_channel``, ``write``
    and ``counts`` (``vhmpc_ros.tools.live.FoxgloveSink``). ``started`` is said once
    the recorder node is up.
    """
    import signal

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("vhmpc_recorder")
    executor = SingleThreadedExecutor()
    recorder: Recorder | None = None
    try:
        recorder = Recorder(node, sink)
        executor.add_node(node)
        if started:
            say(started)
        deadline = math.inf if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        recorder.cutoff_ns = time.time_ns()
        _drain(executor, recorder)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    for topic, why in sorted(recorder.skipped.items() if recorder is not None else ()):
        say(f"not recorded: {topic}: {why}")
    return dict(sink.counts)


def _drain(executor: Any, recorder: Recorder) -> None:
    """Take the messages published before the stop until none came for DRAIN_QUIET_S (at most DRAIN_MAX_S).

    Messages published after the stop (``recorder.cutoff_ns``, the publishers' wall clock) are
    recorded as they come but not waited for: a publisher that keeps going (a plant at 100 Hz)
    once kept the drain busy for the whole DRAIN_MAX_S, so Ctrl-C took 10 s to end the record.
    """
    end = time.monotonic() + DRAIN_MAX_S
    total, quiet_since = recorder.taken_before_cutoff, time.monotonic()
    while time.monotonic() < end and time.monotonic() - quiet_since < DRAIN_QUIET_S:
        executor.spin_once(timeout_sec=0.02)
        if recorder.taken_before_cutoff != total:
            total, quiet_since = recorder.taken_before_cutoff, time.monotonic()


# ---- reading


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    """One message of a record: topic, ROS message, receive and publish times [ns]."""

    topic: str
    msg: Any
    log_time_ns: int
    publish_time_ns: int


def read_messages(path: Path, topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Yield the messages of an MCAP record in log-time order, deserialized as the installed types.

    Raises
    ------
    RecordError
        The file is not an MCAP record of ROS 2 messages.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    classes: dict[int, type] = {}
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages(topics=sorted(topics) if topics else None):
                if channel.message_encoding != MESSAGE_ENCODING or schema is None:
                    continue
                if channel.id not in classes:
                    classes[channel.id] = message_class(schema.name)
                yield RecordedMessage(
                    channel.topic,
                    deserialize_message(message.data, classes[channel.id]),
                    message.log_time,
                    message.publish_time,
                )
    except (McapError, OSError, ValueError) as exc:
        raise RecordError(f"{path}: not a readable MCAP record ({exc})") from exc


@dataclasses.dataclass
class RecordedFlight:
    """What a record says about one vehicle's flight: the messages, the first mission, when it began."""

    log: Any  # vhmpc_ros.tools.demo.FlightLog
    mission: Any  # vhmpc_ros.core.params.Mission, None if no valid waypoint list was recorded
    t0_s: float | None  # ROS time of mission 1's first plan
    counts: dict[str, int]  # messages per topic in the whole record


def recorded_flight(path: Path, namespace: str = "") -> RecordedFlight:
    """Return the flight of the vehicle in ``namespace`` from an MCAP record.

    Raises
    ------
    RecordError
        The file cannot be read, or it holds no odometry of that vehicle.
    """
    from msg_adapters import AdapterError, mission_from_pose_array
    from vhmpc_ros.ros.names import status_prefix, topic_name, vehicle_frames
    from vhmpc_ros.tools.demo import FlightLog, _number

    log = FlightLog(status_prefix=status_prefix(namespace), frames=vehicle_frames(namespace))
    odom, cmd, waypoints = (topic_name(namespace, t) for t in ("odom", "cmd_wrench", "waypoints"))
    mission = None
    counts: dict[str, int] = {}
    for rec in read_messages(path):
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
        if rec.topic == odom:
            log.add_odom(rec.msg)
        elif rec.topic == cmd:
            log.add_command(rec.msg)
        elif rec.topic == "/diagnostics":
            log.add_diagnostics(rec.msg)
        elif rec.topic == waypoints and mission is None:
            with contextlib.suppress(AdapterError):
                mission = mission_from_pose_array(rec.msg, frame_ids=("", log.frames[0]))
    if not log.odom:
        raise RecordError(f"{path}: no odometry on {odom} (topics: {', '.join(sorted(counts))})")
    report = log.mission_report(1)
    t0 = _number(report, "mission_start_s") if report is not None else None
    return RecordedFlight(log, mission, t0, counts)

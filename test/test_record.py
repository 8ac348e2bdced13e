"""Flight records: MCAP written by vhmpc_ros, read back by independent readers (rosbags, mcap_ros2).

The ROS tests fly a short lockstep mission with ``vhmpc demo --record`` and check
the record against the flight's own numbering (every lockstep step's odometry
and setpoint, every planner cycle), then check that ``vhmpc plot`` of the record
reproduces the summary the demo computed live.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from visualization_msgs.msg import Marker, MarkerArray

from ros_harness import ProcessGroup, executable
from vhmpc_ros.tools.record import (
    DRAIN_MAX_S,
    SEPARATOR,
    McapRecord,
    RecordError,
    message_definition,
    read_messages,
    recorded_flight,
)

SHORT_MISSION = """\
/**:
  ros__parameters:
    mission:
      waypoints_m: [2.0, 0.0, 1.0]
      final_position_m: [2.0, 2.0, 1.0]
      final_yaw_rad: 0.0
"""
FLIGHT_TIMEOUT_S = 240.0  # a short lockstep flight plus start-up, on a loaded machine
STEP_S = 0.01  # the plant's lockstep step (odom_rate_hz 100)


def rosbags_messages(path: Path) -> dict[str, list]:
    """Return every message of a record by topic, deserialized by rosbags from the record's own schemas."""
    store = get_typestore(Stores.EMPTY)
    out: dict[str, list] = {}
    with Reader(path) as reader:
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(store.deserialize_cdr(raw, conn.msgtype))
    return out


def stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def test_schema_text_has_each_dependency_once() -> None:
    text = message_definition("visualization_msgs/msg/MarkerArray")
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(headers) == len(set(headers))
    for dep in (
        "visualization_msgs/Marker",
        "std_msgs/Header",
        "geometry_msgs/Pose",
        "builtin_interfaces/Time",
    ):
        assert f"MSG: {dep}" in headers
    assert text.count(SEPARATOR) == len(headers)
    with pytest.raises(RecordError, match="no definition"):
        message_definition("no_such_pkg/msg/Nothing")


def test_written_record_reads_back_in_rosbags_mcap_ros2_and_rclpy(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    record = McapRecord(path)
    odom = record.add_channel("/uav1/odom", "nav_msgs/msg/Odometry")
    markers = record.add_channel("/vhmpc/markers", "visualization_msgs/msg/MarkerArray")
    for i in range(7):
        msg = Odometry()
        msg.header.stamp.sec, msg.header.frame_id = i, "uav1/odom"
        msg.pose.pose.position.x = 0.5 * i
        record.write(odom, "/uav1/odom", serialize_message(msg), 1_000 + i, 900 + i)
    array = MarkerArray(markers=[Marker(ns="waypoints", id=3, action=Marker.DELETE)])
    record.write(markers, "/vhmpc/markers", serialize_message(array), 5_000, 5_000)
    record.close()
    record.close()  # idempotent

    by_rosbags = rosbags_messages(path)
    assert {t: len(v) for t, v in by_rosbags.items()} == {"/uav1/odom": 7, "/vhmpc/markers": 1}
    assert [m.pose.pose.position.x for m in by_rosbags["/uav1/odom"]] == [0.5 * i for i in range(7)]
    assert by_rosbags["/uav1/odom"][0].header.frame_id == "uav1/odom"
    assert (by_rosbags["/vhmpc/markers"][0].markers[0].ns, by_rosbags["/vhmpc/markers"][0].markers[0].id) == (
        "waypoints",
        3,
    )

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as stream:  # the decoder Foxglove's tools use, from the embedded schemas
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = [(ch.topic, msg) for _, ch, _, msg in reader.iter_decoded_messages()]
    assert [m.pose.pose.position.x for t, m in decoded if t == "/uav1/odom"] == [0.5 * i for i in range(7)]

    ours = list(read_messages(path))
    assert [r.log_time_ns for r in ours] == [*range(1_000, 1_007), 5_000]
    assert isinstance(ours[0].msg, Odometry) and ours[-1].msg.markers[0].action == Marker.DELETE


def test_unreadable_record_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordError, match="not a readable MCAP record"):
        list(read_messages(bad))
    empty = tmp_path / "empty.mcap"
    McapRecord(empty).close()
    with pytest.raises(RecordError, match="no odometry on /odom"):
        recorded_flight(empty)


@pytest.mark.ros
def test_demo_record_has_every_step_and_plot_reproduces_the_live_summary(
    procs: ProcessGroup, tmp_path: Path
) -> None:
    config = tmp_path / "short.yaml"
    config.write_text(SHORT_MISSION)
    live, replay = tmp_path / "live", tmp_path / "replay"
    argv = [executable("vhmpc"), "demo", "--lockstep", "--config", config, "--record", "--out", live]
    demo = procs.start("demo", argv)
    assert demo.wait(timeout=FLIGHT_TIMEOUT_S) == 0, procs.report()
    record = live / "flight.mcap"
    summary = json.loads((live / "sim.json").read_text())
    assert summary["success"] and summary["exit_codes"] == {"plant": 0, "planner": 0, "recorder": 0}

    msgs = rosbags_messages(record)
    for topic in ("/odom", "/cmd_wrench", "/clock", "/diagnostics", "/vhmpc/predicted_path", "/rosout"):
        assert msgs.get(topic), f"{topic} missing from the record: {sorted(msgs)}"
    assert len(msgs["/waypoints"]) == 1  # the mission, once
    # Every lockstep step: odometry stamps (re-sent steps aside) run 0, 10 ms, 20 ms ... with no gap,
    # the clock ticks the same steps, and the planner answered each of them
    odom_steps = np.unique(np.round([stamp_s(m) / STEP_S for m in msgs["/odom"]]).astype(int))
    assert odom_steps[0] == 0 and np.array_equal(odom_steps, np.arange(odom_steps[-1] + 1))
    clock_steps = np.unique(
        np.round([(m.clock.sec + m.clock.nanosec * 1e-9) / STEP_S for m in msgs["/clock"]])
    )
    # (the clock of a step goes out before its odometry: a stop in between leaves one more tick)
    assert np.array_equal(clock_steps.astype(int)[: len(odom_steps)], odom_steps)
    assert len(clock_steps) - len(odom_steps) in (0, 1)
    cmd_steps = np.unique(np.round([stamp_s(m) / STEP_S for m in msgs["/cmd_wrench"]]).astype(int))
    assert set(cmd_steps) <= set(odom_steps) and len(cmd_steps) >= len(odom_steps) - 1
    cycles = [
        int({kv.key: kv.value for kv in s.values}["cycle"])
        for m in msgs["/diagnostics"]
        for s in m.status
        if s.name == "planner: mpc" and {kv.key: kv.value for kv in s.values}["status"] != "none"
    ]
    assert cycles == list(range(1, len(cycles) + 1)) and len(cycles) >= summary["cycles"]

    plot = procs.start("plot", [executable("vhmpc"), "plot", record, "--config", config, "--out", replay])
    assert plot.wait(timeout=120) == 0, procs.report()
    replayed = json.loads((replay / "sim.json").read_text())
    assert replayed["topic_counts"] == {t: len(v) for t, v in msgs.items()}
    for field, value in summary.items():  # the live watcher and the recorder got the same messages
        if field in replayed and field != "wall_time_s":
            assert replayed[field] == value, field
    for name in summary["figures"]:
        assert (replay / name).stat().st_size > 10_000


@pytest.mark.ros
def test_record_of_nodes_started_by_hand_closes_cleanly_on_sigint(
    procs: ProcessGroup, tmp_path: Path
) -> None:
    out = tmp_path / "hand.mcap"
    procs.start("plant", [executable("plant")])
    recorder = procs.start("record", [executable("vhmpc"), "record", "--out", out])
    procs.wait_for_output("record", "recording every topic", timeout=60)
    procs.wait_for(lambda: out.stat().st_size > 20_000, timeout=60, what="odometry in the record")
    stopped_ns = time.time_ns()
    assert recorder.stop() == 0, procs.report()
    # The plant goes on publishing at 100 Hz: the stop takes what was published before it and does not
    # wait for the rest (it once recorded DRAIN_MAX_S = 10 s more, and Ctrl-C took that long).
    published_after_s = max(m.publish_time_ns for m in read_messages(out)) * 1e-9 - stopped_ns * 1e-9
    assert published_after_s < DRAIN_MAX_S / 2, published_after_s
    msgs = rosbags_messages(out)  # a summary was written: the seeking reader opens it
    stamps = [stamp_s(m) for m in msgs["/odom"]]
    assert len(stamps) > 1 and all(math.isfinite(s) for s in stamps) and stamps == sorted(stamps)
    assert all(m.header.frame_id == "odom" for m in msgs["/odom"])
    assert "/diagnostics" in msgs

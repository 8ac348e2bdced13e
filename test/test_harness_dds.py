"""The process harness: real processes talk over DDS in the isolated domain and stop cleanly."""

from __future__ import annotations

import re
import shutil
import signal
import sys
import textwrap
from pathlib import Path

import pytest

from ros_harness import ProbeNode, ProcessExited, ProcessGroup, executable, lease_domain_id

DISCOVERY_TIMEOUT_S = 30.0  # generous: discovery is 0.3-2 s, but a loaded 2-core machine is slow

# The fixtures run under the product's own node runner (vhmpc_ros.ros.node_common.run_node):
# the harness exists to start and stop the product's nodes, and their stop is what it must see.
_NODE_MAIN = """
import re
import shutil
import signal
import sys

import rclpy
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from std_msgs.msg import String

from vhmpc_ros.ros.node_common import run_node

QOS = QoSProfile(
    depth=10, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.VOLATILE
)


def build():
    node = rclpy.create_node(NODE_NAME)
    setup(node)
    return node


def main():
    sys.exit(run_node(NODE_NAME, build, None))
"""

TALKER = (
    "NODE_NAME = 'harness_talker'\n"
    + _NODE_MAIN
    + textwrap.dedent(
        """
        def setup(node):
            pub = node.create_publisher(String, 'harness_chatter', QOS)
            count = [0]

            def tick():
                count[0] += 1
                pub.publish(String(data=f'hello {count[0]}'))

            node.create_timer(0.1, tick)


        main()
        """
    )
)

LISTENER = (
    "NODE_NAME = 'harness_listener'\n"
    + _NODE_MAIN
    + textwrap.dedent(
        """
        def setup(node):
            def heard(msg):
                print(f'heard: {msg.data}', flush=True)

            node.create_subscription(String, 'harness_chatter', heard, QOS)


        main()
        """
    )
)


def _script(tmp_path: Path, name: str, source: str) -> list[str]:
    path = tmp_path / f"{name}.py"
    path.write_text(source)
    return [sys.executable, str(path)]


@pytest.mark.ros
def test_two_processes_exchange_a_message_and_exit_cleanly(procs: ProcessGroup, tmp_path: Path) -> None:
    procs.start("talker", _script(tmp_path, "talker", TALKER))
    procs.start("listener", _script(tmp_path, "listener", LISTENER))

    match = procs.wait_for_output("listener", r"heard: hello \d+", timeout=DISCOVERY_TIMEOUT_S)
    assert match.group(0).startswith("heard: hello")

    codes = procs.stop_all()
    assert codes == {"talker": 0, "listener": 0}, procs.report()
    assert not any(p.escalated for p in procs), procs.report()


@pytest.mark.ros
def test_probe_node_hears_a_child_process(procs: ProcessGroup, ros_node: ProbeNode, tmp_path: Path) -> None:
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
    from std_msgs.msg import String

    qos = QoSProfile(
        depth=10, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.VOLATILE
    )
    received: list[str] = []
    ros_node.node.create_subscription(String, "harness_chatter", lambda msg: received.append(msg.data), qos)
    procs.start("talker", _script(tmp_path, "talker", TALKER))

    procs.wait_for(lambda: received, DISCOVERY_TIMEOUT_S, what="a message from talker", spin=ros_node)
    assert received[0].startswith("hello ")
    assert procs.stop_all() == {"talker": 0}, procs.report()


@pytest.mark.ros
def test_planner_and_plant_executables_start_and_stop_on_sigint(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    procs.start("planner", [executable("planner")])
    procs.start("plant", [executable("plant")])

    ros_node.wait_for_nodes({"planner", "plant"}, timeout=DISCOVERY_TIMEOUT_S, procs=procs)

    assert procs.stop_all() == {"planner": 0, "plant": 0}, procs.report()


@pytest.mark.ros
def test_wait_fails_fast_and_reports_when_a_process_dies(procs: ProcessGroup) -> None:
    procs.start("doomed", [sys.executable, "-c", "import sys; print('bye'); sys.exit(3)"])

    with pytest.raises(ProcessExited) as excinfo:
        procs.wait_for(lambda: False, timeout=DISCOVERY_TIMEOUT_S, what="something that never happens")

    message = str(excinfo.value)
    assert "doomed: exit code 3" in message
    assert "bye" in message


@pytest.mark.ros
def test_children_get_the_isolated_environment(procs: ProcessGroup, ros_env: dict[str, str]) -> None:
    show = "import os; print([os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')])"
    # -S skips site, hence the bootstrapper: this child sees exactly the environment it was given.
    proc = procs.start("env", [sys.executable, "-S", "-c", show])

    assert proc.wait(timeout=DISCOVERY_TIMEOUT_S) == 0, procs.report()
    domain_id = int(ros_env["ROS_DOMAIN_ID"])
    assert 1 <= domain_id <= 101
    assert proc.output().strip() == str([str(domain_id), "LOCALHOST"])
    assert "_ROS_WHEELS_BOOTSTRAP_COMPLETE" not in ros_env
    assert ros_env["ROS_LOG_DIR"]


def test_domain_leases_are_exclusive_until_released(tmp_path: Path) -> None:
    first = lease_domain_id(pid=41, lock_dir=tmp_path)
    second = lease_domain_id(pid=41, lock_dir=tmp_path)
    try:
        assert first.domain_id == 42
        assert second.domain_id == 43
    finally:
        first.release()
        second.release()
    again = lease_domain_id(pid=41, lock_dir=tmp_path)
    again.release()
    assert again.domain_id == 42


@pytest.mark.skipif(shutil.which("gdb") is None, reason="gdb is not installed")
def test_a_process_that_ignores_sigint_is_escalated_with_its_native_stacks_in_the_log(
    procs: ProcessGroup,
) -> None:
    proc = procs.start(
        "deaf",
        [
            sys.executable,
            "-c",
            "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "print('deaf', flush=True); time.sleep(600)",
        ],
    )
    procs.wait_for_output("deaf", r"deaf", timeout=DISCOVERY_TIMEOUT_S)

    code = proc.stop(sigint_timeout=0.5)

    assert (code, proc.escalated) == (-signal.SIGTERM, "SIGTERM"), procs.report()
    log = proc.output()
    assert "native stacks of deaf (gdb)" in log
    assert re.search(r"^#0 .*(sleep|select|poll)", log, re.MULTILINE), log  # the main thread in time.sleep

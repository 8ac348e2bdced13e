"""A node's teardown is bounded: a middleware that hangs in destroy_node cannot keep the process alive.

CI saw the plant stop its loop on SIGINT and then hang in ``rclpy``'s
``destroy_node`` (native code, GIL held) until it was killed. These tests make the
teardown hang on purpose, with and without the GIL held, in a real node process
under the product's ``run_node``, and check that the process exits on its own with
the status it would have returned, and says where it was.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ros_harness import ProcessGroup
from vhmpc_ros.ros.exit_guard import DUMP_LEAD_S, ExitGuard
from vhmpc_ros.ros.node_common import TEARDOWN_MARGIN_S

WAIT_S = 60.0  # far above every limit below: only a guard that never fires runs into it
SHUTDOWN_WAIT_S = 1.0  # the node's executor wait; the guard fires TEARDOWN_MARGIN_S after it

# A C loop that never returns to the interpreter: it holds the GIL, as the native hang does.
HOLD_GIL_FOREVER = "collections.deque(itertools.repeat(0), maxlen=0)"
# A wait that releases the GIL forever.
BLOCK_FOREVER = "threading.Event().wait()"


def _run(source: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(source)],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
        check=False,
    )


@pytest.mark.parametrize("hang", [HOLD_GIL_FOREVER, BLOCK_FOREVER])
@pytest.mark.parametrize("status", [0, 3])
def test_a_hang_past_the_limit_ends_the_process_with_the_given_status(hang: str, status: int) -> None:
    result = _run(
        f"""
        import collections, itertools, threading
        from vhmpc_ros.ros.exit_guard import ExitGuard
        ExitGuard(0.5, {status})
        print('armed', flush=True)
        {hang}
        print('never here')
        """
    )
    assert result.returncode == status, result
    assert result.stdout == "armed\n"
    assert "Timeout (0:00:00.300000)!" in result.stderr  # the dump, DUMP_LEAD_S before the exit
    assert 'File "<string>", line 6 in <module>' in result.stderr  # the hanging line


def test_a_cancelled_guard_neither_dumps_nor_exits() -> None:
    result = _run(
        """
        import time
        from vhmpc_ros.ros.exit_guard import ExitGuard
        ExitGuard(0.5, 3).cancel()
        time.sleep(1.5)
        print('still here', flush=True)
        """
    )
    assert (result.returncode, result.stdout, result.stderr) == (0, "still here\n", "")


def test_a_limit_inside_the_dump_lead_is_refused() -> None:
    with pytest.raises(ValueError, match="must exceed"):
        ExitGuard(DUMP_LEAD_S, 0)


_HANGING_NODE = """
import collections, itertools, sys, threading

import rclpy
from rclpy.node import Node

from vhmpc_ros.ros.node_common import run_node


class Hanging(Node):
    def __init__(self):
        super().__init__('hanging_teardown')
        self.crashed = CRASHED
        print('node up', flush=True)

    def destroy_node(self):
        print('destroying', flush=True)
        HANG


sys.exit(run_node('hanging_teardown', Hanging, None, shutdown_wait_s=SHUTDOWN_WAIT_S))
"""


@pytest.mark.ros
@pytest.mark.parametrize(
    ("hang", "crashed", "status"), [(HOLD_GIL_FOREVER, "None", 0), (BLOCK_FOREVER, "'boom'", 1)]
)
def test_a_node_whose_destroy_hangs_exits_after_sigint_with_its_status(
    procs: ProcessGroup, tmp_path: Path, hang: str, crashed: str, status: int
) -> None:
    script = tmp_path / "hanging.py"
    script.write_text(
        _HANGING_NODE.replace("HANG", hang)
        .replace("CRASHED", crashed)
        .replace("SHUTDOWN_WAIT_S", repr(SHUTDOWN_WAIT_S))
    )
    proc = procs.start("hanging", [sys.executable, str(script)])
    procs.wait_for_output("hanging", r"node up", timeout=WAIT_S)

    proc.interrupt()
    code = proc.wait(timeout=WAIT_S)

    log = proc.output()
    assert code == status, procs.report()
    assert proc.escalated is None
    assert "destroying" in log
    # the exit comes SHUTDOWN_WAIT_S + TEARDOWN_MARGIN_S after the loop ended, the dump DUMP_LEAD_S before it
    lead = SHUTDOWN_WAIT_S + TEARDOWN_MARGIN_S - DUMP_LEAD_S
    assert f"Timeout (0:00:0{lead:.6f})!" in log, log
    assert "in destroy_node" in log and "in run_node" in log, log


def test_a_finalization_that_hangs_after_bound_exit_ends_with_the_status() -> None:
    # a module global whose __del__ never returns: it runs in Py_FinalizeEx, after the script ended
    result = _run(
        """
        from vhmpc_ros.ros.exit_guard import bound_exit

        class Stuck:
            def __del__(self):
                while True:
                    pass

        stuck = Stuck()
        raise SystemExit(bound_exit(4, 0.5))
        """
    )
    assert result.returncode == 4, result
    assert "Timeout (0:00:00.300000)!" in result.stderr and "in __del__" in result.stderr, result.stderr


def test_a_finalization_in_time_keeps_the_exit_status() -> None:
    result = _run("from vhmpc_ros.ros.exit_guard import bound_exit\nraise SystemExit(bound_exit(5, 0.5))")
    assert (result.returncode, result.stderr) == (5, "")


@pytest.mark.parametrize("script", ["planner", "plant", "vhmpc"])
def test_the_console_scripts_exit_through_the_bounded_entry(script: str) -> None:
    from importlib.metadata import entry_points

    (point,) = [e for e in entry_points(group="console_scripts") if e.name == script]
    assert point.attr == "entry", point
    assert point.load().__doc__.startswith("Console-script entry")

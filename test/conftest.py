"""Session set-up and the fixtures integration tests share (see ``ros_harness`` for the API).

The whole session runs on one leased ``ROS_DOMAIN_ID`` with localhost-only discovery and
a temporary ``ROS_LOG_DIR``; the test process adopts these settings before any test can
call ``rclpy.init()``.

Fixtures:

- ``ros_env`` -> ``dict[str, str]``: the isolated environment for children (a fresh copy).
- ``procs`` -> :class:`ros_harness.ProcessGroup`: starts named processes, stopped at teardown.
- ``ros_node`` -> :class:`ros_harness.ProbeNode`: an rclpy node in the test process.

When a test using ``procs`` fails, every process's exit code and output tail are added
to the failure report.

``--burn-cpus N`` runs the session beside N busy-loop processes at the tests' own
priority (``ros_harness.start_burners``): a check that no verdict depends on the
machine being idle, e.g. ``pytest -m ros --burn-cpus 4 test/test_nodes_safety.py``.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

import ros_harness

_session: dict[str, object] = {}


def pytest_addoption(parser: pytest.Parser) -> None:
    """Add ``--burn-cpus``."""
    parser.addoption(
        "--burn-cpus",
        type=int,
        default=0,
        metavar="N",
        help="keep N busy-loop processes running beside the whole session (artificial CPU load)",
    )


def pytest_configure(config: pytest.Config) -> None:
    """Lease a ROS domain for the session and make this process use the isolated settings."""
    lease = ros_harness.lease_domain_id()
    log_dir = Path(tempfile.mkdtemp(prefix="vhmpc_ros_roslog_"))
    env = ros_harness.isolated_env(lease.domain_id, log_dir)
    ros_harness.adopt_isolated_env(env)
    _session.update(lease=lease, log_dir=log_dir, env=env)
    burners = config.getoption("burn_cpus")
    if burners < 0:
        raise pytest.UsageError(f"--burn-cpus must be 0 or more, got {burners}")
    if burners:
        group = ros_harness.ProcessGroup(env, log_dir / "burners")
        _session["burners"] = group
        ros_harness.start_burners(group, burners)


def pytest_unconfigure(config: pytest.Config) -> None:
    """Stop the burners, release the domain and remove the ROS log directory."""
    burners = _session.pop("burners", None)
    if isinstance(burners, ros_harness.ProcessGroup):
        burners.stop_all()
    lease = _session.pop("lease", None)
    if isinstance(lease, ros_harness.DomainLease):
        lease.release()
    log_dir = _session.pop("log_dir", None)
    if isinstance(log_dir, Path):
        shutil.rmtree(log_dir, ignore_errors=True)


def pytest_report_header(config: pytest.Config) -> str:
    """Show the session's ROS isolation in pytest's header."""
    env = _session.get("env", {})
    assert isinstance(env, dict)
    header = f"ROS_DOMAIN_ID={env.get('ROS_DOMAIN_ID')} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"
    burners = _session.get("burners")
    if isinstance(burners, ros_harness.ProcessGroup):
        header += f"; {len(list(burners))} CPU burners running"
    return header


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[pytest.TestReport]:
    """Append the processes' report to a failing test that used ``procs``."""
    report: pytest.TestReport = yield
    group = getattr(item, "funcargs", {}).get("procs")
    already_in_message = call.excinfo is not None and call.excinfo.errisinstance(
        (ros_harness.HarnessTimeout, ros_harness.ProcessExited)
    )
    if report.failed and isinstance(group, ros_harness.ProcessGroup) and not already_in_message:
        report.sections.append((f"ROS processes ({report.when})", group.report()))
    return report


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Return a copy of the isolated environment for spawning ROS processes."""
    env = _session["env"]
    assert isinstance(env, dict)
    return dict(env)


@pytest.fixture
def procs(ros_env: dict[str, str], tmp_path: Path) -> Iterator[ros_harness.ProcessGroup]:
    """Yield a process group in the isolated environment; stop every process at teardown."""
    group = ros_harness.ProcessGroup(ros_env, tmp_path / "procs")
    try:
        yield group
    finally:
        group.stop_all()


@pytest.fixture
def ros_node() -> Iterator[ros_harness.ProbeNode]:
    """Yield an rclpy node in the test process on the session's domain."""
    probe = ros_harness.ProbeNode("test_probe")
    try:
        yield probe
    finally:
        probe.close()

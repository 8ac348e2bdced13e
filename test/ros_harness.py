"""Process harness for integration tests: an isolated ROS 2 environment, named child processes.

Every integration test uses this module through the fixtures of ``conftest.py``:

- ``ros_env``: a copy of the isolated environment (unique ``ROS_DOMAIN_ID`` held for
  the whole test session, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``ROS_LOG_DIR``
  in a temp dir, ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` scrubbed).
- ``procs``: a :class:`ProcessGroup` that starts executables in that environment, each
  in its own session, with output captured to a file; waits take a deadline; stopping
  goes by process group (SIGINT, then SIGTERM, then SIGKILL).
- ``ros_node``: a :class:`ProbeNode`, an rclpy node inside the test process on the same
  domain, for publishing, subscribing and inspecting the graph.

Example::

    from ros_harness import executable

    def test_planner_comes_up(procs, ros_node):
        procs.start("planner", [executable("planner"), "--ros-args", "-p", "use_sim_time:=true"])
        procs.wait_for_output("planner", r"planner node up", timeout=30.0)
        ros_node.wait_for_nodes({"planner"}, timeout=30.0, procs=procs)
        assert procs.stop_all() == {"planner": 0}, procs.report()

The test process adopts the isolated environment itself (``conftest.pytest_configure``
calls :func:`adopt_isolated_env`), so anything calling ``rclpy.init()`` in a test is on
the session's domain too. The lease and the environment are the package's
(:mod:`vhmpc_ros.tools.ros_isolation`, which ``vhmpc demo`` uses as well).
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vhmpc_ros.tools.ros_isolation import (  # noqa: F401 - the harness's interface
    BOOTSTRAP_GUARD,
    DomainLease,
    adopt_isolated_env,
    isolated_env,
    lease_domain_id,
)

POLL_PERIOD_S = 0.05
REPORT_TAIL_CHARS = 6000
GDB_TIMEOUT_S = 60.0  # attaching and unwinding a DDS process's threads takes a few seconds


class HarnessTimeout(AssertionError):
    """A condition did not hold before its deadline (the message carries the process report)."""


class ProcessExited(AssertionError):
    """A process of the group exited while the test was waiting on it."""


# ---------------------------------------------------------------------------------------------
# Isolated environment


def executable(name: str) -> str:
    """Return the path of a console script (``planner``, ``plant``, ``vhmpc``, ``colcon`` ...).

    Looks beside the running interpreter first (the venv's ``bin``), then on ``PATH``.
    """
    beside = Path(sys.executable).parent / name
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"executable {name!r} is neither beside {sys.executable} nor on PATH")
    return found


# ---------------------------------------------------------------------------------------------
# Processes


@dataclass
class ManagedProcess:
    """One child process started by a :class:`ProcessGroup`, output captured to ``log_path``."""

    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_path: Path
    escalated: str | None = None  # the signal stop() had to escalate to, if SIGINT was not enough
    interrupted: bool = False  # SIGINT already sent: a second one would break a clean shutdown

    @property
    def pid(self) -> int:
        """Return the process id (also its process-group id)."""
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """Return the exit code (negative: killed by that signal), or None while running."""
        return self.popen.poll()

    def running(self) -> bool:
        """Return whether the process has not exited yet."""
        return self.popen.poll() is None

    def output(self) -> str:
        """Return everything the process wrote to stdout and stderr so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to the process's whole group (no error if it is already gone)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def interrupt(self) -> None:
        """Send SIGINT to the process group once (further calls do nothing)."""
        if not self.interrupted and self.running():
            self.interrupted = True
            self.signal_group(signal.SIGINT)

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; return its code or raise :class:`HarnessTimeout`."""
        __tracebackhide__ = True
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise HarnessTimeout(
                f"{self.name} still running after {timeout:.1f} s\n{self.describe()}"
            ) from None

    def stop(self, sigint_timeout: float = 10.0, kill_timeout: float = 5.0) -> int:
        """Stop the process group: SIGINT, then SIGTERM, then SIGKILL; return the leader's exit code.

        A clean ROS node exits 0 on SIGINT; ``escalated`` records a harder signal if needed.
        """
        if self.running():
            self.interrupt()
            try:
                self.popen.wait(timeout=sigint_timeout)
            except subprocess.TimeoutExpired:
                self.dump_native_stacks()
                for sig in (signal.SIGTERM, signal.SIGKILL):
                    self.escalated = sig.name
                    self.signal_group(sig)
                    try:
                        self.popen.wait(timeout=kill_timeout)
                        break
                    except subprocess.TimeoutExpired:
                        continue
        # The leader is gone; take down anything it left behind in its group.
        self.signal_group(signal.SIGKILL)
        return self.popen.wait(timeout=kill_timeout)

    def dump_native_stacks(self) -> None:
        """Append every thread's native stack (gdb, if installed) to the log: where a hang sits in C.

        Python's own dump (SIGTERM, faulthandler) stops at the last Python frame; a hang in
        the middleware is below it.
        """
        gdb = shutil.which("gdb")
        if gdb is None or not self.running():
            return
        commands = ["set print frame-arguments none", "thread apply all bt 30"]
        argv = [gdb, "-p", str(self.pid), "-batch", "-nx", "-iex", "set auto-load python-scripts off"]
        argv += [a for c in commands for a in ("-ex", c)]
        with open(self.log_path, "ab") as log:
            log.write(f"\n-------------------- native stacks of {self.name} (gdb)\n".encode())
            log.flush()
            with contextlib.suppress(subprocess.TimeoutExpired, OSError):
                subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log, timeout=GDB_TIMEOUT_S)

    def describe(self, tail_chars: int = REPORT_TAIL_CHARS) -> str:
        """Return a report block: name, argv, state, and the tail of the output."""
        code = self.returncode
        state = "running" if code is None else f"exit code {code}"
        if self.escalated:
            state += f" (did not stop on SIGINT; escalated to {self.escalated})"
        text = self.output()
        if len(text) > tail_chars:
            text = f"[... {len(text) - tail_chars} chars cut ...]\n" + text[-tail_chars:]
        rule = "-" * 20
        command = shlex.join(self.argv)
        return f"{rule} {self.name}: {state}\n$ {command}\n{text.rstrip()}\n{rule} end {self.name}"


class ProcessGroup:
    """Named child processes in one isolated ROS environment.

    Parameters
    ----------
    env
        Environment for every child (normally the ``ros_env`` fixture).
    log_dir
        Directory receiving one ``<name>.log`` per process (stdout and stderr merged).
    cwd
        Working directory of the children (default: the log directory).
    """

    def __init__(self, env: Mapping[str, str], log_dir: Path | str, cwd: Path | str | None = None) -> None:
        self.env = dict(env)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.cwd = Path(cwd) if cwd is not None else self.log_dir
        self._procs: dict[str, ManagedProcess] = {}

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop_all()

    def __getitem__(self, name: str) -> ManagedProcess:
        return self._procs[name]

    def __iter__(self) -> Iterator[ManagedProcess]:
        return iter(list(self._procs.values()))

    def start(
        self,
        name: str,
        argv: Sequence[str | os.PathLike[str]],
        env: Mapping[str, str] | None = None,
        cwd: Path | str | None = None,
    ) -> ManagedProcess:
        """Start ``argv`` as process ``name`` in a new session; return its handle.

        ``env`` holds extra variables laid over the group's environment (the bootstrap
        guard is scrubbed regardless). ROS arguments go in ``argv`` as usual, e.g.
        ``[executable("planner"), "--ros-args", "--params-file", path]``.
        """
        if name in self._procs:
            raise ValueError(f"a process named {name!r} was already started in this group")
        child_env = dict(self.env)
        child_env.update(env or {})
        child_env.pop(BOOTSTRAP_GUARD, None)
        args = [os.fspath(a) for a in argv]
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            popen = subprocess.Popen(
                args,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=child_env,
                cwd=os.fspath(cwd if cwd is not None else self.cwd),
                start_new_session=True,
            )
        proc = ManagedProcess(name, args, popen, log_path)
        self._procs[name] = proc
        return proc

    def wait_for(
        self,
        predicate: Callable[[], Any],
        timeout: float,
        what: str = "condition",
        fail_on_exit: bool | Iterable[str] = True,
        spin: ProbeNode | None = None,
    ) -> Any:
        """Poll ``predicate`` until it returns a truthy value; return that value.

        Raises :class:`HarnessTimeout` after ``timeout`` seconds and :class:`ProcessExited`
        as soon as a watched process exits (``fail_on_exit``: True watches every process,
        False none, or give the names to watch). Both carry :meth:`report`. With ``spin``
        the probe node is spun between polls, so its callbacks run while waiting.
        """
        __tracebackhide__ = True
        watched = self._watched(fail_on_exit)
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            gone = [p.name for p in watched if not p.running()]
            if gone:
                raise ProcessExited(f"while waiting for {what}: {', '.join(gone)} exited\n{self.report()}")
            if time.monotonic() >= deadline:
                raise HarnessTimeout(f"timed out after {timeout:.1f} s waiting for {what}\n{self.report()}")
            if spin is None:
                time.sleep(POLL_PERIOD_S)
            else:
                spin.spin_once(POLL_PERIOD_S)

    def wait_for_output(
        self,
        name: str,
        pattern: str | re.Pattern[str],
        timeout: float,
        fail_on_exit: bool | Iterable[str] = True,
    ) -> re.Match[str]:
        """Wait until process ``name``'s output matches the regex ``pattern``; return the match."""
        __tracebackhide__ = True
        regex = re.compile(pattern) if isinstance(pattern, str) else pattern
        proc = self._procs[name]
        return self.wait_for(
            lambda: regex.search(proc.output()),
            timeout,
            what=f"{name} to print /{regex.pattern}/",
            fail_on_exit=fail_on_exit,
        )

    def stop(self, name: str, sigint_timeout: float = 10.0) -> int:
        """Stop process ``name`` by its process group; return its exit code."""
        return self._procs[name].stop(sigint_timeout=sigint_timeout)

    def stop_all(self, sigint_timeout: float = 20.0) -> dict[str, int]:
        """Stop every process (SIGINT to all groups at once, then escalate); return ``{name: code}``."""
        for proc in self._procs.values():
            proc.interrupt()
        return {proc.name: proc.stop(sigint_timeout=sigint_timeout) for proc in self._procs.values()}

    def report(self) -> str:
        """Return the state and output tail of every process, for assertion messages."""
        if not self._procs:
            return "(no processes started)"
        return "\n".join(proc.describe() for proc in self._procs.values())

    def _watched(self, fail_on_exit: bool | Iterable[str]) -> list[ManagedProcess]:
        if fail_on_exit is True:
            return list(self._procs.values())
        if fail_on_exit is False:
            return []
        return [self._procs[name] for name in fail_on_exit]


# ---------------------------------------------------------------------------------------------
# Artificial CPU load

# A process that keeps one core busy until SIGINT (exit 0) or SIGTERM.
BURN_SOURCE = "import signal, sys; signal.signal(signal.SIGINT, lambda *a: sys.exit(0))\nwhile True: pass"


def start_burners(group: ProcessGroup, count: int, prefix: str = "burner") -> list[ManagedProcess]:
    """Start ``count`` busy-loop processes at the test's own priority in ``group``; return them.

    They load the machine the way other work beside a test run does (each keeps a core
    busy); :meth:`ProcessGroup.stop_all` ends them with the group.
    """
    return [group.start(f"{prefix}{k}", [sys.executable, "-c", BURN_SOURCE]) for k in range(count)]


# ---------------------------------------------------------------------------------------------
# A node inside the test process


class ProbeNode:
    """An rclpy node in the test process, in its own context, on the isolated domain.

    Owns a context (so it never disturbs another test's ``rclpy.init``), a node and a
    single-threaded executor that only spins inside :meth:`spin_until`. No signal handlers
    are installed, so Ctrl-C still reaches pytest.
    """

    def __init__(self, name: str = "test_probe", domain_id: int | None = None) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        if domain_id is None:
            domain_id = int(os.environ["ROS_DOMAIN_ID"])
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(name, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except Exception:
            rclpy.try_shutdown(context=self.context)
            raise

    def spin_until(self, predicate: Callable[[], Any], timeout: float, what: str = "condition") -> Any:
        """Spin the node until ``predicate`` is truthy; return its value or raise :class:`HarnessTimeout`."""
        __tracebackhide__ = True
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise HarnessTimeout(f"timed out after {timeout:.1f} s waiting for {what}")
            self.spin_once(min(POLL_PERIOD_S, remaining))

    def spin_once(self, timeout: float = POLL_PERIOD_S) -> None:
        """Run at most one ready callback, waiting up to ``timeout`` seconds for one."""
        self.executor.spin_once(timeout_sec=timeout)

    def node_names(self) -> set[str]:
        """Return the names of the nodes currently visible on the domain (without namespaces)."""
        return set(self.node.get_node_names())

    def wait_for_nodes(self, names: Iterable[str], timeout: float, procs: ProcessGroup | None = None) -> None:
        """Wait until every node in ``names`` has been discovered.

        With ``procs`` the wait fails early if one of its processes exits, and failures
        carry the processes' output.
        """
        __tracebackhide__ = True
        wanted = set(names)
        what = f"nodes {sorted(wanted)} in the graph"
        if procs is None:
            self.spin_until(lambda: wanted <= self.node_names(), timeout, what=what)
        else:
            procs.wait_for(lambda: wanted <= self.node_names(), timeout, what=what, spin=self)

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> ProbeNode:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

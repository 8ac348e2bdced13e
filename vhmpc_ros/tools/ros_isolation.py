"""A ROS 2 environment of their own for spawned nodes: a leased domain id, localhost discovery, own logs.

``vhmpc demo`` and the test harness (test/ros_harness.py) both use this, so that
demos and test runs on one machine (other checkouts, other users) never share
a ``ROS_DOMAIN_ID`` and never send discovery traffic off the machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO

# Set by the ROS wheels' bootstrapper once it has re-executed the interpreter; a child that
# inherits it skips the bootstrap and cannot load rclpy, so children never get it.
BOOTSTRAP_GUARD = "_ROS_WHEELS_BOOTSTRAP_COMPLETE"
DOMAIN_ID_MIN = 1  # 0 is everyone's default domain: never used
DOMAIN_ID_MAX = 101  # the DDS ports of higher ids reach the Linux ephemeral range
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "vhmpc_ros_domains"
_SCRUBBED = (BOOTSTRAP_GUARD, "PYTHONHOME", "PYTHONSTARTUP")  # would tie a child to this interpreter
_ADOPTED = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "FASTDDS_BUILTIN_TRANSPORTS")
_REMOVED = ("ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY")  # the discovery range replaces both on Jazzy


class DomainsExhausted(RuntimeError):
    """Every domain id is leased by another run on this machine."""


@dataclasses.dataclass
class DomainLease:
    """A ``ROS_DOMAIN_ID`` held exclusively by this process through a lock file."""

    domain_id: int
    _lock: IO[str] | None = dataclasses.field(default=None, repr=False)

    def release(self) -> None:
        """Give the domain back."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None


def lease_domain_id(pid: int | None = None, lock_dir: Path | None = None) -> DomainLease:
    """Lease a domain id in ``[DOMAIN_ID_MIN, DOMAIN_ID_MAX]`` that no other run on this machine holds.

    The search starts at an id derived from ``pid`` and takes the first whose lock
    file can be locked; the lock lives as long as the returned lease.

    Raises
    ------
    DomainsExhausted
        Every id is leased.
    """
    pid = os.getpid() if pid is None else pid
    lock_dir = DOMAIN_LOCK_DIR if lock_dir is None else lock_dir
    lock_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(OSError):
        lock_dir.chmod(0o1777)  # shared by every user's runs, like /tmp itself
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    for k in range(span):
        domain_id = DOMAIN_ID_MIN + (pid + k) % span
        path = lock_dir / f"domain_{domain_id}.lock"
        try:
            handle = open(path, "a")  # kept open: the lock is the lease
        except OSError:
            continue  # another user's lock file: taken
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        with contextlib.suppress(OSError):
            path.chmod(0o666)
        handle.truncate(0)
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return DomainLease(domain_id, handle)
    raise DomainsExhausted(f"every ROS domain id {DOMAIN_ID_MIN}..{DOMAIN_ID_MAX} is leased by another run")


def isolated_env(
    domain_id: int, log_dir: Path | str, base: Mapping[str, str] | None = None
) -> dict[str, str]:
    """Return ``base`` (default ``os.environ``) made safe for spawning ROS processes.

    Sets the domain, localhost-only discovery, the log directory and unbuffered
    output; removes the bootstrap guard so every child bootstraps its own libraries.
    """
    env = dict(os.environ if base is None else base)
    for name in _SCRUBBED + _REMOVED:
        env.pop(name, None)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_LOG_DIR"] = str(log_dir)
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    return env


def adopt_isolated_env(env: Mapping[str, str]) -> None:
    """Give this process the ROS settings of ``env`` (before its own ``rclpy.init``), for good.

    rclpy reads discovery range, log directory and transports only from the
    environment. The bootstrap guard stays (this process is bootstrapped already).
    """
    for name in _ADOPTED:
        if name in env:
            os.environ[name] = env[name]
        else:
            os.environ.pop(name, None)
    for name in _REMOVED:
        os.environ.pop(name, None)


@contextlib.contextmanager
def isolated_process(env: Mapping[str, str]) -> Iterator[None]:
    """Apply :func:`adopt_isolated_env` inside the block and restore this process's variables after it."""
    saved = {name: os.environ.get(name) for name in _ADOPTED + _REMOVED}
    adopt_isolated_env(env)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value

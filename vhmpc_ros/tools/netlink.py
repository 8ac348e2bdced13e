"""Two hosts on one machine: two network namespaces joined by a userspace link with delay and loss.

The kernel here has no ``netem`` qdisc, so the link is emulated in userspace: the
emulator process (``python -m vhmpc_ros.tools.netlink``, run as root) opens two TAP
devices, moves one into each namespace, gives them private addresses of their own
(``10.77.0.1/24`` and ``10.77.0.2/24``, seen only inside the two namespaces) and a
multicast route for DDS discovery, then moves every Ethernet frame from one TAP to the
other after a fixed one-way delay, dropping a seeded random fraction of them in each
direction. Nothing is routed anywhere else: the namespaces have no other interface
than their loopback, so no traffic can leave the machine.

:class:`TwoHosts` sets it up and tears it down (always, also on failure); its
:meth:`TwoHosts.exec_prefix` runs a command on one host, :meth:`TwoHosts.enter` moves
the calling thread there, and :meth:`TwoHosts.stats` reads the frame counts the
emulator writes (forwarded and dropped, per direction).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import dataclasses
import fcntl
import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

TUNSETIFF = 0x400454CA
IFF_TAP = 0x0002
IFF_NO_PI = 0x1000
CLONE_NEWNET = 0x40000000
PR_SET_PDEATHSIG = 1
FRAME_MAX_BYTES = 65536
SUBNET_PREFIX = "10.77.0"  # private; exists only inside the two namespaces
HOST_NAMES = ("plant", "planner")
STATS_PERIOD_S = 0.5
READY_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 5.0


class LinkError(RuntimeError):
    """The two-host link could not be set up (not root, no /dev/net/tun, ip failed)."""


@dataclasses.dataclass(frozen=True)
class LinkSpec:
    """A symmetric link: the same one-way delay and loss fraction in both directions."""

    delay_s: float = 0.0
    loss: float = 0.0  # fraction of frames dropped, each direction
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 2.0):
            raise ValueError(f"link delay must be in [0, 2] s, got {self.delay_s!r}")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss < 1.0):
            raise ValueError(f"link loss must be in [0, 1), got {self.loss!r}")


def can_create_namespaces() -> str | None:
    """Return why network namespaces and TAP devices cannot be made here (None if they can)."""
    if os.geteuid() != 0:
        return "network namespaces and TAP devices need root"
    if not os.path.exists("/dev/net/tun"):
        return "no /dev/net/tun"
    if subprocess.run(["ip", "-V"], capture_output=True).returncode != 0:
        return "no iproute2 'ip' command"
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise LinkError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")


def open_tap(name: str) -> int:
    """Create a TAP device (Ethernet frames, no packet header) and return its non-blocking fd."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    try:
        fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TAP | IFF_NO_PI))
    except OSError:
        os.close(fd)
        raise
    return fd


# ---- the emulator loop


@dataclasses.dataclass
class Direction:
    """One direction of the link: frames waiting for their delivery time, and the counts."""

    name: str
    src_fd: int
    dst_fd: int
    rng: np.random.Generator
    queue: collections.deque[tuple[float, bytes]] = dataclasses.field(default_factory=collections.deque)
    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    write_errors: int = 0

    def counts(self) -> dict[str, int]:
        """Return the frame counts."""
        return {
            "received": self.received,
            "forwarded": self.forwarded,
            "dropped": self.dropped,
            "queued": len(self.queue),
            "write_errors": self.write_errors,
        }


class Emulator:
    """Moves frames between two TAP fds with a fixed delay and seeded Bernoulli loss."""

    def __init__(self, fd_a: int, fd_b: int, spec: LinkSpec) -> None:
        self.spec = spec
        rng_ab, rng_ba = (np.random.default_rng(s) for s in np.random.SeedSequence(spec.seed).spawn(2))
        self.directions = {
            fd_a: Direction(f"{HOST_NAMES[0]}->{HOST_NAMES[1]}", fd_a, fd_b, rng_ab),
            fd_b: Direction(f"{HOST_NAMES[1]}->{HOST_NAMES[0]}", fd_b, fd_a, rng_ba),
        }
        self.running = True

    def receive(self, fd: int, now_s: float) -> None:
        """Read every frame waiting on fd; queue it for delivery or drop it."""
        d = self.directions[fd]
        while True:
            try:
                frame = os.read(fd, FRAME_MAX_BYTES)
            except BlockingIOError:
                return
            except OSError:
                return
            if not frame:
                return
            d.received += 1
            if self.spec.loss > 0.0 and d.rng.random() < self.spec.loss:
                d.dropped += 1
            else:
                d.queue.append((now_s + self.spec.delay_s, frame))

    def deliver(self, now_s: float) -> float | None:
        """Write every frame that is due; return the next due time (None when nothing waits)."""
        next_due: float | None = None
        for d in self.directions.values():
            while d.queue and d.queue[0][0] <= now_s:
                _, frame = d.queue.popleft()
                try:
                    os.write(d.dst_fd, frame)
                    d.forwarded += 1
                except OSError:
                    d.write_errors += 1  # the receiving side's queue is full: lost like on a wire
            if d.queue:
                due = d.queue[0][0]
                next_due = due if next_due is None else min(next_due, due)
        return next_due

    def stats(self) -> dict[str, Any]:
        """Return the link's settings and per-direction counts."""
        dirs = {d.name: d.counts() for d in self.directions.values()}
        return {
            "delay_ms": self.spec.delay_s * 1e3,
            "loss": self.spec.loss,
            "seed": self.spec.seed,
            "directions": dirs,
            "forwarded": sum(c["forwarded"] for c in dirs.values()),
            "dropped": sum(c["dropped"] for c in dirs.values()),
        }

    def run(self, stats_path: Path | None = None) -> None:
        """Forward frames until ``running`` turns False (SIGTERM/SIGINT in the CLI)."""
        fds = list(self.directions)
        next_stats = time.monotonic()
        while self.running:
            now = time.monotonic()
            next_due = self.deliver(now)
            timeout = STATS_PERIOD_S if next_due is None else max(0.0, next_due - now)
            try:
                readable, _, _ = select.select(fds, [], [], min(timeout, STATS_PERIOD_S))
            except InterruptedError:
                continue
            now = time.monotonic()
            for fd in readable:
                self.receive(fd, now)
            if stats_path is not None and now >= next_stats:
                write_stats(stats_path, self.stats())
                next_stats = now + STATS_PERIOD_S
        if stats_path is not None:
            write_stats(stats_path, self.stats())


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Write the counts atomically (a reader never sees half a file)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(stats))
    os.replace(tmp, path)


def serve(namespaces: tuple[str, str], taps: tuple[str, str], spec: LinkSpec, stats_path: Path) -> None:
    """Create the TAPs, put one in each namespace with its address, print ``ready``, forward frames."""
    fds = [open_tap(name) for name in taps]
    for k, (ns, tap) in enumerate(zip(namespaces, taps, strict=True)):
        _ip("link", "set", tap, "netns", ns)
        _ip("-n", ns, "addr", "add", f"{SUBNET_PREFIX}.{k + 1}/24", "dev", tap)
        _ip("-n", ns, "link", "set", tap, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", tap)  # DDS discovery multicast
    emulator = Emulator(fds[0], fds[1], spec)
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)  # dies with its parent

    def stop(*_: Any) -> None:
        emulator.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    write_stats(stats_path, emulator.stats())
    print("ready", flush=True)
    emulator.run(stats_path)


# ---- setting up and tearing down


def remove_stale_namespaces() -> list[str]:
    """Delete namespaces ``vhmpc_<pid>_*`` whose creating process is gone (killed before its teardown)."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split("\n")
    removed = []
    for line in listed:
        name = line.split(" ")[0]
        parts = name.split("_")
        if len(parts) == 3 and parts[0] == "vhmpc" and parts[1].isdigit() and parts[2] in HOST_NAMES:
            if not os.path.exists(f"/proc/{parts[1]}"):
                subprocess.run(["ip", "netns", "del", name], capture_output=True)
                removed.append(name)
    return removed


class TwoHosts:
    """Two network namespaces, ``plant`` and ``planner``, joined by the emulated link.

    Use as a context manager: the namespaces and the emulator exist inside the ``with``
    block and are removed on the way out, whatever happened inside.
    """

    def __init__(self, spec: LinkSpec, tag: str | None = None) -> None:
        reason = can_create_namespaces()
        if reason is not None:
            raise LinkError(reason)
        self.spec = spec
        tag = tag or f"{os.getpid()}"
        self.namespaces = {h: f"vhmpc_{tag}_{h}" for h in HOST_NAMES}
        self.taps = {h: f"vht{tag[-8:]}{k}" for k, h in enumerate(HOST_NAMES)}
        self.addresses = {h: f"{SUBNET_PREFIX}.{k + 1}" for k, h in enumerate(HOST_NAMES)}
        self._dir = Path(tempfile.mkdtemp(prefix="vhmpc_link_"))
        self.stats_path = self._dir / "link.json"
        self._proc: subprocess.Popen[str] | None = None
        self._created: list[str] = []
        self._last_stats: dict[str, Any] | None = None

    def __enter__(self) -> TwoHosts:
        remove_stale_namespaces()
        try:
            for ns in self.namespaces.values():
                _ip("netns", "add", ns)
                self._created.append(ns)
            self._start_emulator()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start_emulator(self) -> None:
        ns, taps = (tuple(d[h] for h in HOST_NAMES) for d in (self.namespaces, self.taps))
        cmd = [sys.executable, "-m", "vhmpc_ros.tools.netlink", "--namespaces", ",".join(ns),
               "--taps", ",".join(taps), "--delay-ms", repr(self.spec.delay_s * 1e3),
               "--loss", repr(self.spec.loss), "--seed", str(self.spec.seed),
               "--stats", str(self.stats_path)]  # fmt: skip
        env = dict(os.environ)
        env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
        self._proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
        )
        deadline = time.monotonic() + READY_TIMEOUT_S
        assert self._proc.stdout is not None
        while time.monotonic() < deadline:
            readable, _, _ = select.select([self._proc.stdout], [], [], 0.2)
            if readable:
                line = self._proc.stdout.readline()
                if line.strip() == "ready":
                    return
                if not line:
                    break
            if self._proc.poll() is not None:
                break
        err = ""
        if self._proc.poll() is not None and self._proc.stderr is not None:
            err = self._proc.stderr.read()[-1500:]
        raise LinkError(f"the link emulator did not come up: {err.strip() or 'timed out'}")

    def exec_prefix(self, host: str) -> list[str]:
        """Return the command prefix that runs a command on ``host`` ("plant" or "planner")."""
        return ["ip", "netns", "exec", self.namespaces[host]]

    def environment(self, env: dict[str, str]) -> dict[str, str]:
        """Return env for DDS between the hosts: UDP only (shared memory would bypass the link), subnet."""
        env = dict(env)
        env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        return env

    @contextlib.contextmanager
    def enter(self, host: str) -> Iterator[None]:
        """Run the calling thread in ``host``'s network namespace inside the block."""
        libc = ctypes.CDLL(None, use_errno=True)
        with open("/proc/thread-self/ns/net") as home, open(f"/run/netns/{self.namespaces[host]}") as there:
            if libc.setns(there.fileno(), CLONE_NEWNET) != 0:
                raise LinkError(f"setns into {self.namespaces[host]}: {os.strerror(ctypes.get_errno())}")
            try:
                yield
            finally:
                libc.setns(home.fileno(), CLONE_NEWNET)

    def stats(self) -> dict[str, Any]:
        """Return the emulator's latest counts (forwarded, dropped, per direction)."""
        with contextlib.suppress(OSError, ValueError):
            self._last_stats = json.loads(self.stats_path.read_text())
        return dict(self._last_stats or {})

    def close(self) -> None:
        """Stop the emulator (its final counts are kept) and delete the namespaces; idempotent."""
        if self._proc is not None:
            if self._proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self._proc.pid, signal.SIGTERM)
                try:
                    self._proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(self._proc.pid, signal.SIGKILL)
                    self._proc.wait()
            for stream in (self._proc.stdout, self._proc.stderr):
                if stream is not None:
                    stream.close()
            self._proc = None
            self.stats()
        for ns in reversed(self._created):
            # Kill anything still running on the host before its namespace goes.
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._created.clear()
        with contextlib.suppress(OSError):
            for p in self._dir.iterdir():
                p.unlink()
            self._dir.rmdir()


def main(argv: list[str] | None = None) -> int:
    """Run the emulator between two existing namespaces (as :class:`TwoHosts` starts it)."""
    p = argparse.ArgumentParser(prog="python -m vhmpc_ros.tools.netlink", description=__doc__.splitlines()[0])
    p.add_argument("--namespaces", required=True, help="NS_A,NS_B")
    p.add_argument("--taps", required=True, help="TAP_A,TAP_B (names to create)")
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stats", required=True, help="JSON file of the frame counts")
    args = p.parse_args(argv)
    namespaces = tuple(args.namespaces.split(","))
    taps = tuple(args.taps.split(","))
    if len(namespaces) != 2 or len(taps) != 2:
        p.error("--namespaces and --taps take two names each")
    spec = LinkSpec(args.delay_ms * 1e-3, args.loss, args.seed)
    try:
        serve(namespaces, taps, spec, Path(args.stats))  # type: ignore[arg-type]
    except (LinkError, OSError) as exc:
        print(f"netlink: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

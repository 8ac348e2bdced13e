"""Two hosts over an emulated link: the emulator's delay, loss and counts; namespaces; the demo over it."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time

import pytest

from vhmpc_ros.tools.netlink import Emulator, LinkError, LinkSpec, TwoHosts, can_create_namespaces

NO_NAMESPACES = can_create_namespaces()
needs_namespaces = pytest.mark.skipif(
    NO_NAMESPACES is not None, reason=f"cannot create namespaces here: {NO_NAMESPACES}"
)


def _fake_link(spec: LinkSpec):
    """Two datagram socket pairs standing for the TAPs: (host_a, host_b, emulator, thread)."""
    host_a, link_a = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    host_b, link_b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (link_a, link_b):
        s.setblocking(False)
    emulator = Emulator(link_a.fileno(), link_b.fileno(), spec)
    thread = threading.Thread(target=emulator.run, daemon=True)
    thread.start()
    return host_a, host_b, emulator, thread, (link_a, link_b)


class Receiver(threading.Thread):
    """Reads one fake TAP end as frames arrive (a datagram socket pair queues only a few)."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(daemon=True)
        self.sock = sock
        self.frames: list[tuple[float, bytes]] = []
        self.running = True
        sock.settimeout(0.02)
        self.start()

    def run(self) -> None:
        while self.running:
            try:
                frame = self.sock.recv(2048)
            except TimeoutError:
                continue
            self.frames.append((time.monotonic(), frame))

    def wait_for(self, count: int, timeout_s: float) -> list[tuple[float, bytes]]:
        deadline = time.monotonic() + timeout_s
        while len(self.frames) < count and time.monotonic() < deadline:
            time.sleep(0.01)
        self.running = False
        self.join(timeout=5)
        return self.frames


def _settled(emulator: Emulator, received: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        dirs = emulator.stats()["directions"].values()
        if sum(d["received"] for d in dirs) >= received and not any(d["queued"] for d in dirs):
            return
        time.sleep(0.01)


def test_frames_arrive_after_the_delay_in_order_and_both_ways():
    host_a, host_b, emulator, thread, keep = _fake_link(LinkSpec(delay_s=0.05))
    got_a, got_b = Receiver(host_a), Receiver(host_b)
    try:
        sent = {}
        for i in range(10):
            sent[i] = time.monotonic()
            host_a.send(b"a%d" % i)
            host_b.send(b"b%d" % i)
            time.sleep(0.002)
        frames_b = got_b.wait_for(10, timeout_s=10.0)
        frames_a = got_a.wait_for(10, timeout_s=10.0)
    finally:
        emulator.running = False
        thread.join(timeout=5)
    assert [f for _, f in frames_b] == [b"a%d" % i for i in range(10)]
    assert [f for _, f in frames_a] == [b"b%d" % i for i in range(10)]
    for t, frame in frames_b:
        assert t - sent[int(frame[1:])] >= 0.05  # never early
    stats = emulator.stats()
    assert stats["forwarded"] == 20 and stats["dropped"] == 0
    assert all(d["received"] == d["forwarded"] == 10 for d in stats["directions"].values())
    del keep


def test_losses_are_a_seeded_fraction_and_counted():
    def run(seed: int) -> tuple[list[bytes], dict]:
        host_a, host_b, emulator, thread, keep = _fake_link(LinkSpec(loss=0.2, seed=seed))
        receiver = Receiver(host_b)
        try:
            for i in range(400):
                host_a.send(b"%d" % i)
                time.sleep(0.0005)  # the pair queues only a few datagrams
            _settled(emulator, 400, timeout_s=10.0)
            forwarded = emulator.stats()["forwarded"]
            got = receiver.wait_for(forwarded, timeout_s=10.0)
        finally:
            emulator.running = False
            thread.join(timeout=5)
        del keep
        return [f for _, f in got], emulator.stats()

    frames, stats = run(seed=3)
    d = stats["directions"]["plant->planner"]
    assert d["write_errors"] == 0
    assert d["received"] == 400 and d["forwarded"] + d["dropped"] == 400
    assert len(frames) == d["forwarded"]
    assert 0.12 * 400 <= d["dropped"] <= 0.28 * 400  # 20 % +- 4 sigma
    again, _ = run(seed=3)
    other, _ = run(seed=4)
    assert again == frames  # the same seed drops the same frames
    assert other != frames


def test_link_spec_refuses_bad_values():
    with pytest.raises(ValueError, match="loss"):
        LinkSpec(loss=1.0)
    with pytest.raises(ValueError, match="delay"):
        LinkSpec(delay_s=-0.01)


@needs_namespaces
def test_two_namespaces_talk_only_over_the_link_and_are_removed_even_on_failure():
    spec = LinkSpec(delay_s=0.03, loss=0.0)
    with pytest.raises(RuntimeError, match="inside"), TwoHosts(spec, tag=f"t{os.getpid()}") as hosts:
        names = set(hosts.namespaces.values())
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert all(n in listed for n in names)
        ready = threading.Event()
        rtts: list[float] = []

        def echo() -> None:
            with hosts.enter("planner"):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((hosts.addresses["planner"], 7777))
                s.settimeout(2.0)
                ready.set()
                try:
                    while True:
                        data, addr = s.recvfrom(64)
                        s.sendto(data, addr)
                except TimeoutError:
                    pass
                finally:
                    s.close()

        thread = threading.Thread(target=echo)
        thread.start()
        assert ready.wait(5)
        with hosts.enter("plant"):
            c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            c.settimeout(1.0)
            for i in range(5):
                t = time.monotonic()
                c.sendto(b"%d" % i, (hosts.addresses["planner"], 7777))
                c.recvfrom(64)
                rtts.append(time.monotonic() - t)
            c.close()
        thread.join(timeout=10)
        assert min(rtts) >= 2 * spec.delay_s
        # The planner's address is not reachable from this (the root) namespace.
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.settimeout(0.3)
        with pytest.raises(OSError):
            probe.sendto(b"x", (hosts.addresses["planner"], 7777))
            probe.recvfrom(64)
        probe.close()
        assert hosts.stats()["forwarded"] >= 10
        raise RuntimeError("failure inside the block")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)


def test_two_hosts_says_why_it_cannot_run_without_root(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(LinkError, match="root"):
        TwoHosts(LinkSpec())


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--two-hosts", "--link-loss", "1.5"], "--link-loss must be in [0, 1)"),
        (["--link-delay-ms", "20"], "need --two-hosts"),
    ],
)
def test_demo_refuses_a_bad_link_before_starting_anything(argv, message, capsys, tmp_path):
    from vhmpc_ros.tools.cli import main

    assert main(["demo", *argv, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err

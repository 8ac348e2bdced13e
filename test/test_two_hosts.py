"""Two hosts over an emulated link: the emulator's delay, loss and counts; namespaces; the demo over it."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time

import numpy as np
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


# ---- the stamps: the planner's prediction and lead, the plant's schedule


def test_prediction_matches_a_constant_climb_exactly():
    from vhmpc_ros.core.delay import predict_state
    from vhmpc_ros.core.model import hover_input
    from vhmpc_ros.core.params import load_config

    vehicle = load_config().vehicle
    extra_n = 0.5
    u = hover_input(vehicle) + np.array([extra_n, 0.0, 0.0, 0.0])
    x0 = np.zeros(12)
    x0[0:3] = [1.0, 2.0, 3.0]
    x = predict_state(lambda t, x: u, vehicle, x0, 0.3, 0.55)
    a = extra_n / vehicle.mass_kg  # level attitude: all of the extra thrust goes up
    assert x[2] == pytest.approx(3.0 + 0.5 * a * 0.25**2, abs=1e-12)
    assert x[5] == pytest.approx(a * 0.25, abs=1e-12)
    assert np.allclose(x[[0, 1, 3, 4, 6, 7, 8, 9, 10, 11]], [1.0, 2.0, 0, 0, 0, 0, 0, 0, 0, 0], atol=1e-15)
    # Nothing to predict over, or a law that gives up: the measurement itself.
    assert np.array_equal(predict_state(lambda t, x: u, vehicle, x0, 0.5, 0.5), x0)
    assert np.array_equal(predict_state(lambda t, x: np.full(4, np.nan), vehicle, x0, 0.0, 0.1), x0)


def test_lead_is_the_median_odometry_age_plus_a_margin_capped():
    from vhmpc_ros.core.delay import LinkDelayEstimate

    est = LinkDelayEstimate(window=5, margin_s=0.01, max_lead_s=0.15)
    assert est.lead_s() == 0.0 and est.one_way_s() == 0.0
    for age in (0.05, 0.05, 0.30, 0.04, 0.05):  # one retransmitted straggler does not move the median
        est.observe(10.0, 10.0 + age)
    assert est.one_way_s() == pytest.approx(0.05)
    assert est.lead_s() == pytest.approx(0.06)
    for _ in range(5):
        est.observe(10.0, 10.5)
    assert est.lead_s() == 0.15  # capped
    est.observe(10.0, 9.9)  # a clock slightly ahead counts as no delay
    est.observe(10.0, float("nan"))
    assert est.samples == 5


def test_schedule_applies_each_setpoint_at_its_stamp_and_the_newest_due_one():
    from vhmpc_ros.core.delay import SetpointSchedule

    s = SetpointSchedule(max_ahead_s=1.0)
    u = [np.full(4, float(k)) for k in range(6)]
    assert s.push(1.00, u[1], now_s=0.95) and s.push(1.01, u[2], now_s=0.95)
    assert s.due(0.999) is None  # sent ahead: not yet
    assert s.due(1.000)[0] == 1.00 and np.array_equal(s.due(1.005)[1], u[1])  # held until the next is due
    assert s.due(1.02)[0] == 1.01
    # Two arrive at once, both due: the newer one is applied, the older never.
    s.push(1.03, u[3], now_s=1.05)
    s.push(1.04, u[4], now_s=1.05)
    assert s.due(1.05)[0] == 1.04 and s.superseded == 1 and s.late == 2
    # An older one arriving after a newer one was applied changes nothing.
    s.push(1.035, u[5], now_s=1.06)
    assert s.due(1.06)[0] == 1.04 and s.waiting == 0
    assert not s.push(3.0, u[0], now_s=1.06)  # stamped too far ahead
    assert not s.push(1.07, np.array([1.0, np.nan, 0, 0]), now_s=1.06)
    assert s.refused == 2 and s.newest_stamp_s == 1.04


def test_a_newer_schedule_replaces_the_waiting_setpoints_from_its_first_stamp_on():
    from vhmpc_ros.core.delay import SetpointSchedule

    s = SetpointSchedule(max_ahead_s=1.0)
    for k in range(5):  # a tick's schedule: 1.00 ... 1.04, from older odometry
        s.push(1.0 + 0.01 * k, np.full(4, 1.0), now_s=0.99)
    for k in range(3):  # the next tick's, on a grid 5 ms later
        s.push(1.015 + 0.01 * k, np.full(4, 2.0), now_s=1.0)
    assert s.waiting == 2 + 3 and s.superseded == 3  # 1.02, 1.03, 1.04 of the old one dropped
    assert s.due(1.012)[1][0] == 1.0
    assert s.due(1.029)[0] == pytest.approx(1.025) and s.due(1.029)[1][0] == 2.0  # never an old one again
    assert s.due(1.06)[0] == pytest.approx(1.035)


def test_sent_setpoints_are_flown_in_the_prediction_until_the_law_takes_over():
    from vhmpc_ros.core.delay import SentSetpoints

    sent = SentSetpoints(horizon_s=0.5)
    for k in range(5):
        sent.record(1.0 + 0.01 * k, np.full(4, float(k)))
    law = sent.then(lambda t, x: np.full(4, -1.0), period_s=0.01)
    assert law(1.015, None)[0] == 1.0  # held like the vehicle holds it
    assert law(1.04, None)[0] == 4.0
    assert law(1.05, None)[0] == -1.0  # past the newest: the law
    assert law(0.5, None)[0] == -1.0  # before any: the law
    sent.record(1.02, np.full(4, 9.0))  # re-stamped back (the lead shrank): replaces from there
    assert sent.newest_stamp_s == 1.02 and sent.held_at(1.03)[0] == 9.0
    sent.record(2.0, np.zeros(4))
    assert sent.held_at(1.2) is None  # forgotten beyond the horizon


SHORT_MISSION = ((3.0, 0.0, 3.0), (3.0, 3.0, 2.0))


def _short_mission():
    from vhmpc_ros.core.params import Mission

    return Mission(np.array([SHORT_MISSION[0]]), np.array(SHORT_MISSION[1]), 0.0)


def test_with_the_stamps_a_slow_lossy_link_is_flown_as_if_it_were_not_there():
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.link_sim import fly_over_link

    cfg = load_config()
    mission = _short_mission()
    local = fly_over_link(cfg, mission, LinkSpec(), compensate=True, max_time_s=15.0)
    near = fly_over_link(cfg, mission, LinkSpec(0.02, 0.05, seed=2), compensate=True, max_time_s=15.0)
    far = fly_over_link(cfg, mission, LinkSpec(0.1, 0.1, seed=2), compensate=True, max_time_s=15.0)
    assert local["success"] and near["success"] and far["success"], (near, far)
    assert near["flight_time_s"] <= 1.1 * local["flight_time_s"]
    # 100 ms each way: the start waits a round trip and a lead; the flight itself is nearly the same.
    # 1.2, not 1.1: since the controller re-solves plans that leave the tilt box between nodes, this
    # flight takes 2.45 s (2.32 s before; local 1.88 s), its corrections acting a lead later.
    assert far["flight_time_s"] <= 1.2 * local["flight_time_s"] + 2 * 0.1 + far["lead_ms_median"] * 1e-3
    assert far["max_tilt_rad"] <= local["max_tilt_rad"] + 0.2  # upright, nearly as on a local link
    assert far["odom"]["dropped"] > 0 and far["setpoints"]["dropped"] > 0
    assert 105.0 <= far["lead_ms_median"] <= 115.0  # 100 ms measured from the stamps, plus the margin


def test_without_the_stamps_fifty_milliseconds_upset_the_vehicle():
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.link_sim import fly_over_link

    cfg = load_config()
    blind = fly_over_link(cfg, _short_mission(), LinkSpec(0.05), compensate=False, max_time_s=15.0)
    assert not blind["success"]
    assert blind["max_tilt_rad"] > cfg.limits.tilt_max_rad


@pytest.mark.ros
def test_the_plant_applies_a_setpoint_sent_ahead_at_its_stamp_not_on_arrival(procs, ros_node):
    from msg_adapters import time_from_seconds, wrench_from_control
    from nodes_support import start_plant_with_commander
    from vhmpc_ros.core.model import hover_input
    from vhmpc_ros.core.params import load_config

    ahead_s = 0.3
    cfg = load_config()
    rec, pub = start_plant_with_commander(procs, ros_node)
    hover = hover_input(cfg.vehicle)
    climb = hover + np.array([1.0, 0.0, 0.0, 0.0])
    state = {"climb_sent_s": None}

    def now_s() -> float:
        return ros_node.node.get_clock().now().nanoseconds * 1e-9

    def send() -> None:
        t = now_s()
        climbing = len(rec.odom) > 300  # a steady stream first: the failsafe releases
        if climbing and state["climb_sent_s"] is None:
            state["climb_sent_s"] = t
        pub.publish(wrench_from_control(climb if climbing else hover, time_from_seconds(t + ahead_s)))

    timer = ros_node.node.create_timer(0.01, send)
    try:
        procs.wait_for(
            lambda: state["climb_sent_s"] is not None and rec.odom[-1][0] > state["climb_sent_s"] + 1.0,
            60.0, "a second of climb", spin=ros_node,
        )  # fmt: skip
    finally:
        ros_node.node.destroy_timer(timer)
    sent = state["climb_sent_s"]
    t = np.array([s for s, _ in rec.odom])
    vz = np.array([x[5] for _, x in rec.odom])
    after = (t > sent + ahead_s + 0.3) & (t < sent + 1.0)
    a = 1.0 / cfg.vehicle.mass_kg
    # Nothing before the stamp (the failsafe has long released; the vehicle hovers still) ...
    before = (t > sent - 0.5) & (t <= sent + ahead_s - 0.02)
    assert np.max(np.abs(vz[before])) < 0.01, vz[before]
    # ... then the climb, from its stamp on: v_z = a (t - t_stamp).
    onset = t[after] - vz[after] / a
    assert np.all(np.abs(onset - (sent + ahead_s)) < 0.03), onset - sent
    values = rec.plant[-1][2]
    assert int(values["setpoints_waiting"]) > 0  # sent ahead, held for their time
    assert values["failsafe_active"] == "false"
    assert procs.stop_all() == {"plant": 0}, procs.report()


def test_the_planner_stamps_setpoints_ahead_by_the_odometry_age_and_predicts_to_then():
    from vhmpc_ros.core.delay import predict_state
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.core.runtime import PlannerRuntime, RuntimeSettings

    cfg = load_config()
    clock = {"t": 0.0}
    rt = PlannerRuntime(cfg, RuntimeSettings(lockstep=False), clock=lambda: clock["t"])
    x = np.zeros(12)
    x[3] = 1.0  # drifting at 1 m/s: the prediction has something to do
    for k in range(20):
        t_meas = 0.01 * k
        clock["t"] = t_meas + 0.05  # every sample arrives 50 ms after it was measured
        rt.on_odometry(t_meas, x)
    assert rt.link_delay_s() == pytest.approx(0.05)
    assert rt.lead_s() == pytest.approx(0.06)
    now = clock["t"]
    law = rt.law
    t_apply, u = rt.setpoint_at(now)
    assert t_apply == pytest.approx(now + 0.06)
    x_then = predict_state(law.command, cfg.vehicle, x, 0.19, t_apply)
    assert x_then[0] > 0.1  # 110 ms of drift to account for
    assert u == pytest.approx(law.command(t_apply, x_then))
    # Lockstep (simulated time has no transport delay) and without compensation: stamped now.
    off = PlannerRuntime(cfg, RuntimeSettings(lockstep=False, latency_compensation=False), clock=lambda: 1.0)
    off.on_odometry(0.5, x)
    assert off.lead_s() == 0.0 and off.setpoint_at(1.0)[0] == 1.0


STOP_MARGIN_S = 100.0  # beyond the demo's own flight timeout: setup, teardown, the figures


def _fly_over_the_link(
    procs, out, delay_ms: float, loss: float, mission: list[str], timeout_s: float
) -> dict:
    """Fly ``vhmpc demo --lockstep --two-hosts`` over the link; return sim.json after the common checks.

    In lockstep every 10 ms step costs a round trip of the link and the resends of its losses.
    """
    import json

    from ros_harness import executable

    argv = [executable("vhmpc"), "demo", "--lockstep", "--two-hosts", "--link-delay-ms", str(delay_ms),
            "--link-loss", str(loss), "--link-seed", "1", "--timeout-s", str(timeout_s),
            *mission, "--out", str(out)]  # fmt: skip
    proc = procs.start("demo", argv)
    assert proc.wait(timeout=timeout_s + STOP_MARGIN_S) == 0, procs.report()
    summary = json.loads((out / "sim.json").read_text())
    assert summary["success"] is True
    for rec in [*summary["waypoints"], summary["final"]]:
        assert rec["passed"] and rec["min_distance_m"] <= 0.5
    assert summary["exit_codes"] == {"plant": 0, "planner": 0}
    assert summary["max_tilt_rad"] < np.pi / 2 and summary["final_tilt_rad"] < 0.1  # never overturned
    link = summary["link"]
    assert link["delay_ms"] == delay_ms and link["loss"] == loss
    for counts in link["directions"].values():  # both ways carried the flight and lost about P of it
        assert 0.5 * loss <= counts["dropped"] / counts["received"] <= 1.5 * loss
    assert "frames forwarded" in proc.output()
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"vhmpc_{proc.pid}_" not in listed  # torn down
    return summary


@pytest.mark.ros
@needs_namespaces
def test_demo_flies_a_two_waypoint_mission_over_a_slow_lossy_link_between_two_hosts(procs, tmp_path):
    # In lockstep the link costs wall time only: simulated time waits for every round trip and
    # a lost step is sent again and answered alike, so the flight is the one flown without the
    # link (the thesis mission in lockstep: test_nodes_flight, test_demo). Two waypoints
    # (2.0 s of flight, 1.26 s to the second, in process) cross the link about 200 steps each
    # way; the thesis mission flown here before took 990 steps (76 s of the suite at low load).
    mission = ["--waypoints=0,0,3;2,0,3", "--final=2,2,3"]
    summary = _fly_over_the_link(procs, tmp_path / "demo", 20.0, 0.05, mission, 200.0)
    assert len(summary["waypoints"]) == 2 and 1.8 < summary["flight_time_s"] < 2.3
    for counts in summary["link"]["directions"].values():
        assert counts["forwarded"] > 300


@pytest.mark.ros
@needs_namespaces
def test_demo_completes_over_fifty_milliseconds_and_ten_percent_loss_between_two_hosts(procs, tmp_path):
    # A short mission: in lockstep each 10 ms step costs a 100 ms round trip plus resends of lost
    # steps, so the thesis mission takes about 3 minutes here (docs/two_hosts.md); the DDS path
    # (discovery, the mission, every step's odometry and answer) is the same.
    mission = ["--waypoints=0,0,3", "--final=2,0,3"]
    summary = _fly_over_the_link(procs, tmp_path / "demo", 50.0, 0.1, mission, 200.0)
    assert len(summary["waypoints"]) == 1 and 1.0 < summary["flight_time_s"] < 4.0
    for counts in summary["link"]["directions"].values():
        assert counts["forwarded"] > 300


def test_the_demo_keeps_each_kind_of_warning_the_nodes_gave():
    from msg_adapters import diagnostics_from_report
    from vhmpc_ros.tools.demo import MAX_WARNINGS, FlightLog

    log = FlightLog()

    def hear(name, level, message, **values):
        log.add_diagnostics(diagnostics_from_report(name, level, message, values, 1.0))

    hear("planner: mpc", 0, "idle: holding hover, waiting for waypoints", mission_id=0)
    hear("plant: sim", 2, "failsafe hold: no setpoint yet")
    for k in range(2 * MAX_WARNINGS):
        hear("planner: mpc", 2, f"odometry stale (0.4{k} s old): not commanding", mission_id=1)
        hear("planner: mpc", 1, f"solver: {k}: using previous plan", mission_id=1)
    hear("plant: sim", 2, "failsafe hold: no setpoint yet")
    assert log.warnings == [  # each kind of message once, however its numbers change
        ("plant", "failsafe hold: no setpoint yet"),
        ("planner", "odometry stale (0.40 s old): not commanding"),
        ("planner", "solver: 0: using previous plan"),
    ]
    for k in range(2 * MAX_WARNINGS):
        hear("planner: mpc", 2, f"fault {chr(65 + k)}", mission_id=1)
    assert len(log.warnings) == MAX_WARNINGS  # the first few kinds


@pytest.mark.ros
@needs_namespaces
def test_beyond_what_the_stamps_cover_the_planner_stops_commanding_and_says_why(procs, tmp_path):
    # 200 ms one way: every odometry sample arrives that old, past link_delay_max_s (0.18 s) and
    # inside odom_timeout_s (0.3 s), whatever the machine's load, so the planner refuses to command
    # over the link and the plant's failsafe holds. Before that limit this link overturned the vehicle.
    import json

    from ros_harness import executable

    out = tmp_path / "demo"
    argv = [executable("vhmpc"), "demo", "--two-hosts", "--link-delay-ms", "200", "--link-seed", "1",
            "--timeout-s", "8", "--out", str(out)]  # fmt: skip
    proc = procs.start("demo", argv)
    assert proc.wait(timeout=8.0 + STOP_MARGIN_S) == 1, procs.report()  # the mission failed, cleanly
    summary = json.loads((out / "sim.json").read_text())
    assert summary["success"] is False and summary["mission_started"] is False
    assert summary["exit_codes"] == {"plant": 0, "planner": 0}
    assert summary["max_tilt_rad"] < 0.1 and summary["final_speed_mps"] < 0.1  # held, upright
    assert 5.0 < summary["flight_time_s"] < 30.0  # watched from the mission's publication
    said = {(w["node"], w["message"].split(" (")[0]) for w in summary["warnings"]}
    assert ("planner", "link too slow") in said, summary["warnings"]
    slow = next(w["message"] for w in summary["warnings"] if w["message"].startswith("link too slow"))
    assert "limit 180 ms" in slow and "not commanding" in slow
    age_ms = float(slow.split("odometry arrives ")[1].split(" ms")[0])
    assert 200.0 <= age_ms < 300.0  # the link's 200 ms, measured from the stamps
    assert any(node == "plant" and "failsafe" in message for node, message in said)


def test_the_thesis_mission_completes_over_a_hundred_milliseconds_in_simulated_time():
    """At 100 ms one way the tilt re-solve's plans fail warm for a while; the brake keeps it upright.

    Measured: 12.98 s, tilt 1.151 rad with the node tilt bound tightened for the delay (0.85 rad;
    12.91 s, 1.229 rad without; 10.21 s before the tilt re-solve; with it and the brake toward
    rest at once, the vehicle overturned at 2.7 s).
    """
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.link_sim import fly_over_link

    cfg = load_config()
    flight = fly_over_link(cfg, cfg.mission, LinkSpec(0.1, 0.0, seed=1), compensate=True, max_time_s=40.0)
    assert flight["success"] and flight["max_tilt_rad"] < 1.4 and flight["waypoints_passed"] == 4

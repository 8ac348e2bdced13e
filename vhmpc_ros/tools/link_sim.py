"""The closed loop over a slow, lossy link in simulated time (no ROS): what the stamps buy.

The same loop as the two nodes over :mod:`vhmpc_ros.tools.netlink`, made deterministic:
every 10 ms the plant sends its odometry stamped with the measurement time; it
arrives ``delay`` later unless the seeded loss drops it. The planner runs an MPC cycle
every cycle period from the newest odometry it has and, at 100 Hz, sends a setpoint.
The setpoints travel back with the same delay and loss.

With ``compensate`` (what the nodes do): the planner predicts the state from the
odometry's stamp to the time the setpoint will apply, ``now + lead``
(:class:`vhmpc_ros.core.delay.LinkDelayEstimate`), stamps the setpoint with that time,
and the plant applies the newest setpoint whose stamp is due
(:class:`vhmpc_ros.core.delay.SetpointSchedule`). Without: the planner commands from
the odometry as it arrives and the plant applies each setpoint when it arrives.
Solves take no simulated time and run without a wall-time budget, so a flight is a
function of its arguments. Passage is judged on the plant's true fine-step path.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any

import numpy as np

from sim_plant.plant import plant_from_config
from vhmpc_ros.core.controller import VhMpc
from vhmpc_ros.core.delay import LinkDelayEstimate, SentSetpoints, SetpointSchedule, predict_state
from vhmpc_ros.core.params import Config, Mission
from vhmpc_ros.tools.netlink import LinkSpec

STEP_S = 0.01  # odometry and setpoint period (the nodes' 100 Hz)


@dataclasses.dataclass
class _Wire:
    """One direction of the link: messages in flight, delivered in order after the delay."""

    delay_s: float
    loss: float
    rng: np.random.Generator
    in_flight: collections.deque[tuple[float, float, np.ndarray]] = dataclasses.field(
        default_factory=collections.deque
    )
    sent: int = 0
    dropped: int = 0

    def send(self, now_s: float, stamp_s: float, value: np.ndarray) -> None:
        self.sent += 1
        if self.loss > 0 and self.rng.random() < self.loss:
            self.dropped += 1
            return
        self.in_flight.append((now_s + self.delay_s, stamp_s, value.copy()))

    def receive(self, now_s: float) -> list[tuple[float, np.ndarray]]:
        out = []
        while self.in_flight and self.in_flight[0][0] <= now_s + 1e-12:
            _, stamp, value = self.in_flight.popleft()
            out.append((stamp, value))
        return out


def fly_over_link(
    cfg: Config,
    mission: Mission,
    link: LinkSpec,
    compensate: bool = True,
    max_time_s: float = 40.0,
) -> dict[str, Any]:
    """Fly the mission with planner and plant on the two ends of the link; return the summary.

    Parameters
    ----------
    cfg : configuration (its solve budget is replaced by 0: no wall-time limit).
    mission : waypoints and final rest point.
    link : one-way delay and loss fraction, each direction, and the loss seed.
    compensate : use the stamps (prediction to the apply time, scheduled setpoints).
    max_time_s : simulated time limit [s].
    """
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    plant = plant_from_config(cfg)
    ctrl = VhMpc(cfg, mission)
    judge = VhMpc(cfg, mission)  # observes the true path only
    ctrl.prepare()
    up_rng, down_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(link.seed).spawn(2))
    up = _Wire(link.delay_s, link.loss, up_rng)
    down = _Wire(link.delay_s, link.loss, down_rng)

    estimate = LinkDelayEstimate()
    schedule = SetpointSchedule()
    sent = SentSetpoints()
    latest: tuple[float, np.ndarray] | None = None
    next_cycle_s = 0.0
    leads, ages = [], []
    max_tilt = 0.0
    judge.observe(plant.time_s, plant.state)
    for k in range(int(math.ceil(max_time_s / STEP_S))):
        t = k * STEP_S
        up.send(t, t, plant.state)
        for stamp, x in up.receive(t):
            if latest is None or stamp > latest[0]:
                latest = (stamp, x)
                ctrl.observe(stamp, x)
            estimate.observe(stamp, t)
        if latest is not None:
            ages.append(t - latest[0])
            lead = estimate.lead_s() if compensate else 0.0
            if t >= next_cycle_s - 1e-9 and not ctrl.done:
                # The new plan starts when its first setpoint can apply: now + lead.
                if compensate:
                    law = sent.then(ctrl.command, STEP_S)
                    x0 = predict_state(law, cfg.vehicle, latest[1], latest[0], t + lead)
                else:
                    x0 = latest[1]
                ctrl.set_link_delay(estimate.one_way_s() if compensate else 0.0)  # as the runtime does
                ctrl.cycle(t + lead, x0)
                next_cycle_s = t + cfg.mpc.cycle_period_s
            if compensate:
                law = sent.then(ctrl.command, STEP_S)
                x_apply = predict_state(law, cfg.vehicle, latest[1], latest[0], t + lead)
                u = ctrl.command(t + lead, x_apply)
                sent.record(t + lead, u)
                down.send(t, t + lead, u)
                leads.append(lead)
            else:
                down.send(t, t, ctrl.command(t, latest[1]))
        for stamp, u in down.receive(t):
            if compensate:
                schedule.push(stamp, u, t)
            else:
                plant.set_input(u)
        if compensate:
            due = schedule.due(t)
            if due is not None:
                plant.set_input(due[1])
        path = plant.advance_dense(None, STEP_S, target=judge.active_target)
        judge.observe_path(path.times_s[1:], path.states[1:])
        max_tilt = max(max_tilt, float(np.max(np.abs(path.states[:, 6:8]))))
        if judge.done and plant.time_s >= judge.capture_time_s + cfg.mpc.capture_hold_s:
            break
        if not np.all(np.isfinite(plant.state)) or max_tilt > math.pi / 2:
            break  # upside down: nothing left to fly
    interior = judge.records[:-1]
    success = judge.done and all(r.passed for r in interior)
    x_end = plant.state
    return {
        "delay_ms": link.delay_s * 1e3,
        "loss": link.loss,
        "seed": link.seed,
        "compensate": compensate,
        "success": bool(success),
        "flight_time_s": judge.capture_time_s if success else None,
        "waypoints_passed": sum(r.passed for r in interior),
        # None: a target never made active (the flight ended before it).
        "closest_approach_m": [
            float(r.min_distance_m) if math.isfinite(r.min_distance_m) else None for r in judge.records
        ],  # fmt: skip
        "final_error_m": float(np.linalg.norm(x_end[0:3] - mission.final_position_m)),
        "max_tilt_rad": max_tilt,
        "fallbacks": ctrl.fallbacks,
        "solver_failures": ctrl.solver_failures,
        "odom": {"sent": up.sent, "dropped": up.dropped},
        "setpoints": {
            "sent": down.sent,
            "dropped": down.dropped,
            "late": schedule.late,
            "superseded": schedule.superseded,
        },  # fmt: skip
        "lead_ms_median": float(np.median(leads)) * 1e3 if leads else 0.0,
        "odom_age_ms_median": float(np.median(ages)) * 1e3 if ages else 0.0,
        "simulated_s": plant.time_s,
    }

"""The plant's failsafe: an autopilot's recovery controller that works from any reachable state.

When the offboard setpoints stop, the plant (which stands for the vehicle *and*
its autopilot) flies itself with this cascaded controller, using its own true
state and parameters as an autopilot uses its estimator:

1. position / velocity loop -> desired world acceleration a_des. Until the
   vehicle has come to rest over the ground (ground speed below
   ``latch_speed_mps``, tilt within the tilt bound) it only arrests the
   velocity; then it latches the position it got to and holds it
   (``action="hold"``) or descends at ``land_speed_mps`` to ``land_altitude_m``
   and stays there (``action="land"``). The vertical demand is served first:
   the horizontal acceleration gets what the thrust limit leaves, never more
   than the tilt bound allows, and a descent narrows the wide tilt bound of
   the first second. The velocity it arrests and holds is the ground velocity
   p' = v + w_p, with w estimated from the last step (below): under a
   disturbance on the position rows, holding a point takes v = -w_p. Once
   latched the velocity, attitude and rate loops are faster (``hold_*``
   gains), so that a disturbance that steps moves the vehicle little;
2. a_des + g -> desired thrust direction b3_des (within the tilt bound) and a
   collective thrust that compensates the *current* tilt (1 / cos, capped at the
   thrust limit, fading to zero towards 90 degrees so an inverted vehicle does
   not push itself down);
3. reduced-attitude loop: the shortest rotation of the body z axis onto b3_des
   gives a body-rate demand, shaped so the torque limit can stop it in time
   (``min(k angle, sqrt(2 alpha angle))``, alpha half the angular acceleration
   the torque limit gives); yaw is left free and its rate is killed; while
   holding, the estimated roll and pitch rows of w are cancelled by a body-rate
   feed-forward;
4. body-rate loop -> torque (rigid-body gyroscopic term cancelled), saturated
   per axis to the torque limits.

The disturbance estimate is the last step's state change minus the model's
(trapezoid), from the true states and the input the failsafe sent: an
estimator's view of x' = f(x, u) + w.

Priorities follow from the cascade: the attitude loop acts at once and at full
torque, the thrust only becomes useful as the vehicle comes upright, and the
position loop asks for no more tilt than the bound. This is not a linearisation
at hover: it is meant for tumbling, inverted and fast-falling states.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

from sim_plant.plant import Plant, Trajectory
from vhmpc_ros.core.model import dynamics_numpy, rotation_matrix
from vhmpc_ros.core.params import NU, NX, Limits, VehicleParams


class FailsafeAction(enum.Enum):
    """What the failsafe does once the vehicle is at rest."""

    HOLD = "hold"  # hold the position it came to rest at
    LAND = "land"  # descend at land_speed_mps to land_altitude_m and stay there


class FailsafePhase(enum.Enum):
    """Where the failsafe is in its sequence (reported in the plant's diagnostics)."""

    ARREST = "arrest"  # levelling and stopping: velocity loop only
    HOLD = "hold"  # position latched and held
    LANDING = "landing"  # descending to the landing altitude
    LANDED = "landed"  # holding at the landing altitude


@dataclasses.dataclass(frozen=True)
class FailsafeGains:
    """Gains and bounds of the cascade (units in the names; defaults tuned for the thesis vehicle)."""

    tilt_max_rad: float = 0.5  # bound on the commanded tilt (28.6 deg)
    arrest_tilt_max_rad: float = 1.0  # larger bound while braking right after the engagement (57.3 deg)
    arrest_tilt_time_s: float = 1.0  # the larger bound lasts this long, then ramps down over 0.3 s
    # Altitude before position: while descending the larger bound narrows to this (by 0.3 m/s down).
    descending_tilt_max_rad: float = 0.8
    position_gain_per_s: float = 1.0  # v_des = k e, near the target
    horizontal_velocity_gain_per_s: float = 4.0
    vertical_velocity_gain_per_s: float = 4.0
    horizontal_speed_max_mps: float = 2.0  # speed demand cap while holding
    vertical_speed_max_mps: float = 1.5
    descent_accel_max_mps2: float = 5.0  # largest commanded downward acceleration
    attitude_gain_per_s: float = 7.0
    rate_gain_per_s: float = 22.0
    body_rate_max_radps: float = 12.0
    braking_fraction: float = (
        0.5  # share of the torque-limited angular acceleration the attitude loop plans with
    )
    thrust_cos_min: float = 0.5  # below this cos(tilt) the 1 / cos compensation fades out
    latch_speed_mps: float = 0.5
    horizontal_share: float = 1.5  # side acceleration [g] kept for braking while the vertical is served
    # Once the position is latched (hold, landing, landed) the loops are faster, so that a disturbance
    # that steps (a gust, the random profile every 0.5 s) moves the vehicle little over the ground.
    hold_horizontal_velocity_gain_per_s: float = 8.0
    hold_vertical_velocity_gain_per_s: float = 10.0
    hold_attitude_gain_per_s: float = 25.0
    hold_rate_gain_per_s: float = 60.0
    hold_descent_accel_max_mps2: float = 8.0  # largest downward acceleration while holding

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"failsafe gain {f.name} must be a finite number > 0, got {value!r}")
        if not self.tilt_max_rad <= self.arrest_tilt_max_rad < math.pi / 2:
            raise ValueError("failsafe gains need tilt_max_rad <= arrest_tilt_max_rad < pi/2")
        if not self.tilt_max_rad <= self.descending_tilt_max_rad <= self.arrest_tilt_max_rad:
            raise ValueError(
                "failsafe gains need tilt_max_rad <= descending_tilt_max_rad <= arrest_tilt_max_rad"
            )
        if not (self.braking_fraction <= 1 and self.thrust_cos_min <= 1):
            raise ValueError("failsafe braking_fraction and thrust_cos_min must be <= 1")


def tilt_rad(x: np.ndarray) -> np.ndarray | float:
    """Return the angle between the body z axis and the world z axis [rad] of state(s) x (12,) or (n, 12)."""
    x = np.asarray(x, dtype=float)
    phi, theta = x[..., 6], x[..., 7]
    return np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1.0, 1.0))


DESCENT_NARROWING_MPS = 0.3  # descent speed over which the arrest tilt bound narrows
POSITION_ROW_MAX_MPS = 5.0  # bound on the estimated position-row disturbance w_p
EULER_ROW_MAX_RADPS = 2.0  # bound on the estimated Euler-angle-row disturbance w_e
# The hold's loops are fast for a 100 Hz command (rate gain 60 /s: 0.6 per step). A loop whose
# gain times the command period passes 1 overshoots every step and, from 2 on, diverges, so
# with a slower command the hold gains are scaled down together (their ratios kept) until the
# rate loop's is HOLD_GAIN_STEP_MAX per period, never below the arrest gains (or the hold's, if lower).
HOLD_GAIN_STEP_MAX = 0.8

UPRIGHT_TILT_RAD = 0.5  # an attitude-guard engagement ends only this upright ...
UPRIGHT_RATE_RADPS = 0.5  # ... and this still


class GuardStep(enum.Enum):
    """What :meth:`AttitudeGuard.update` found at one step."""

    CLEAR = "clear"  # not holding
    PAST = "past"  # tilted past the limit now: the failsafe takes over
    HOLDING = "holding"  # took over, not yet upright and still
    RELEASED = "released"  # upright and still again: the steady stream that hands back starts now


class AttitudeGuard:
    """The autopilot's attitude failure detection, as the plant node and its models run it.

    Past the tilt limit the failsafe takes over whatever the setpoints, and holds until the
    vehicle is upright (tilt <= UPRIGHT_TILT_RAD) and still (rates <= UPRIGHT_RATE_RADPS).
    """

    def __init__(self) -> None:
        self.holding = False
        self.trips = 0  # engagements from a clear state

    def update(self, x: np.ndarray, tilt_max_rad: float) -> GuardStep:
        """Advance on the true state x (12,) with the tilt limit [rad]; return what this step is."""
        if tilt_rad(x) > tilt_max_rad:
            if not self.holding:
                self.holding = True
                self.trips += 1
            return GuardStep.PAST
        if self.holding and tilt_rad(x) <= UPRIGHT_TILT_RAD and np.linalg.norm(x[9:12]) <= UPRIGHT_RATE_RADPS:
            self.holding = False
            return GuardStep.RELEASED
        return GuardStep.HOLDING if self.holding else GuardStep.CLEAR


def _shaped_demand(error: float, gain: float, accel: float, cap: float) -> float:
    """Return a speed demand toward zero error that a deceleration ``accel`` can stop in time."""
    mag = min(gain * abs(error), math.sqrt(2.0 * accel * abs(error)), cap)
    return math.copysign(mag, error)


class Failsafe:
    """Recovery controller of the plant: state in, saturated input out.

    Parameters
    ----------
    vehicle : VehicleParams
        The plant's true parameters.
    limits : Limits
        The actuator box the returned inputs stay within.
    action : FailsafeAction or str
        ``hold`` or ``land`` once at rest.
    gains : FailsafeGains, optional
    land_speed_mps : float
        Descent speed of ``land`` [m/s].
    land_altitude_m : float
        Altitude ``land`` descends to (the ground of the odom frame) [m].
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        limits: Limits,
        action: FailsafeAction | str = FailsafeAction.HOLD,
        gains: FailsafeGains | None = None,
        land_speed_mps: float = 0.5,
        land_altitude_m: float = 0.0,
    ) -> None:
        self.vehicle = vehicle
        self.limits = limits
        self.action = FailsafeAction(action)
        self.gains = FailsafeGains() if gains is None else gains
        if not (math.isfinite(land_speed_mps) and land_speed_mps > 0):
            raise ValueError(f"land_speed_mps must be finite and > 0, got {land_speed_mps!r}")
        if not math.isfinite(land_altitude_m):
            raise ValueError(f"land_altitude_m must be finite, got {land_altitude_m!r}")
        self.land_speed_mps = float(land_speed_mps)
        self.land_altitude_m = float(land_altitude_m)
        self._inertia = np.array([vehicle.inertia_xx_kgm2, vehicle.inertia_yy_kgm2, vehicle.inertia_zz_kgm2])
        self._torque_max = np.array(
            [limits.torque_xy_max_nm, limits.torque_xy_max_nm, limits.torque_z_max_nm]
        )
        # Angular acceleration the attitude loop plans its stops with (the weaker of roll and pitch).
        self._alpha = self.gains.braking_fraction * limits.torque_xy_max_nm / max(self._inertia[:2])
        self.reset()

    def reset(self, t_s: float = 0.0) -> None:
        """Start a new engagement at time t_s [s]: arrest first, latch the hold point when at rest."""
        self.phase = FailsafePhase.ARREST
        self.hold_position_m: np.ndarray | None = None
        self.engaged_s = float(t_s)
        self._previous: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, x, u) of the last command
        self.period_s: float | None = None  # time between the last two commands [s]
        self.disturbance_estimate = np.zeros(NX)  # w the last step showed (all rows used)

    def tilt_bound_rad(self, t_s: float) -> float:
        """Return the commanded-tilt bound [rad] at time t_s: larger while arresting, early on."""
        g = self.gains
        if self.phase is not FailsafePhase.ARREST:
            return g.tilt_max_rad
        fade = np.clip((t_s - self.engaged_s - g.arrest_tilt_time_s) / 0.3, 0.0, 1.0)
        return float(g.arrest_tilt_max_rad + fade * (g.tilt_max_rad - g.arrest_tilt_max_rad))

    # ---- outer loop
    def ground_velocity_mps(self, x: np.ndarray) -> np.ndarray:
        """Return the velocity over the ground p' = v + w_p (3,) [m/s], w_p from the disturbance estimate.

        With a disturbance on the position rows (x' = f(x, u) + w) the velocity state is not the
        ground velocity: holding a point takes v = -w_p.
        """
        return x[3:6] + self.disturbance_estimate[0:3]

    def _update_phase(self, x: np.ndarray) -> None:
        g = self.gains
        if self.phase is FailsafePhase.ARREST:
            ground = self.ground_velocity_mps(x)
            if np.linalg.norm(ground) < g.latch_speed_mps and tilt_rad(x) < g.tilt_max_rad:
                self.hold_position_m = x[0:3].copy()
                landing = self.action is FailsafeAction.LAND
                self.phase = FailsafePhase.LANDING if landing else FailsafePhase.HOLD
        if self.phase is FailsafePhase.LANDING and self.hold_position_m is not None:
            if x[2] <= self.land_altitude_m + 0.05:
                self.hold_position_m[2] = self.land_altitude_m
                self.phase = FailsafePhase.LANDED

    def desired_acceleration(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """Return the world acceleration demand a_des (3,) [m/s^2] within the thrust and tilt bounds.

        Parameters
        ----------
        x : (12,) array
            True state.
        t_s : float
            Time [s] (the tilt bound is larger for a while after the engagement).

        Returns
        -------
        (3,) array
            a_des, with ``g + a_des[2] > 0`` (the thrust direction stays defined).
        """
        g, vp = self.gains, self.vehicle
        grav = vp.gravity_mps2
        a_thrust_max = self.limits.thrust_max_n / vp.mass_kg
        v = self.ground_velocity_mps(x)  # arrested and held over the ground
        hold = self.hold_position_m
        # Vertical first.
        if hold is None:
            vz_des = 0.0
        elif self.phase is FailsafePhase.LANDING:
            vz_des = max(-self.land_speed_mps, _shaped_demand(
                self.land_altitude_m - x[2], g.position_gain_per_s, g.descent_accel_max_mps2,
                g.vertical_speed_max_mps))  # fmt: skip
        else:
            vz_des = _shaped_demand(
                hold[2] - x[2], g.position_gain_per_s, g.descent_accel_max_mps2, g.vertical_speed_max_mps
            )
        tilt_bound = self.tilt_bound_rad(t_s)
        if hold is None and v[2] < 0:
            # Descending: the vertical first, so less side tilt (narrowed over the first 0.3 m/s down).
            narrowed = g.descending_tilt_max_rad + (g.arrest_tilt_max_rad - g.descending_tilt_max_rad) * max(
                1.0 + v[2] / DESCENT_NARROWING_MPS, 0.0
            )
            tilt_bound = min(tilt_bound, narrowed)
        if hold is None:
            vh_des = np.zeros(2)
        else:
            e = hold[0:2] - x[0:2]
            dist = float(np.linalg.norm(e))
            ah_brake = grav * math.tan(tilt_bound)
            speed = _shaped_demand(dist, g.position_gain_per_s, 0.5 * ah_brake, g.horizontal_speed_max_mps)
            vh_des = e / dist * speed if dist > 1e-9 else np.zeros(2)
        w = self.disturbance_estimate[3:6]  # the estimated force disturbance, cancelled
        k_h = self._gain(g.horizontal_velocity_gain_per_s, g.hold_horizontal_velocity_gain_per_s)
        ah = k_h * (vh_des - v[0:2]) - w[0:2]
        k_z = self._gain(g.vertical_velocity_gain_per_s, g.hold_vertical_velocity_gain_per_s)
        az = k_z * (vz_des - v[2]) - w[2]
        # Slowing a climb must not take the lift the horizontal braking needs (a climb loses no height).
        lift_for_horizontal = float(np.linalg.norm(ah)) / math.tan(tilt_bound)
        az = max(az, min(lift_for_horizontal - grav, 0.0))
        descent_max = g.descent_accel_max_mps2 if hold is None else g.hold_descent_accel_max_mps2
        az = float(np.clip(az, -min(descent_max, 0.9 * grav), a_thrust_max - grav))
        lift = grav + az  # > 0
        # Horizontal: what the thrust limit leaves, no more than the tilt bound, and at least a small
        # share: at full thrust (2.5 g) a side force of 1 g costs 8 % of the lift (the thrust is a vector).
        norm = float(np.linalg.norm(ah))
        ah_share = min(norm, g.horizontal_share * grav)
        ah_max = min(
            lift * math.tan(tilt_bound), max(math.sqrt(max(a_thrust_max**2 - lift**2, 0.0)), ah_share)
        )
        if norm > ah_max:
            ah = ah * (ah_max / norm)
        lift = min(lift, math.sqrt(max(a_thrust_max**2 - float(ah @ ah), 0.0)))
        return np.array([ah[0], ah[1], lift - grav])

    # ---- thrust and attitude
    def thrust_n(self, x: np.ndarray, a_des: np.ndarray) -> float:
        """Return the collective thrust [N]: vertical demand over cos(tilt), capped, fading past c_min."""
        vp = self.vehicle
        cos_tilt = math.cos(x[6]) * math.cos(x[7])
        c_min = self.gains.thrust_cos_min
        f_vertical = vp.mass_kg * (vp.gravity_mps2 + a_des[2])
        if cos_tilt >= c_min:
            thrust = f_vertical / cos_tilt
        else:  # continuous at c_min, zero at 90 degrees and beyond
            thrust = f_vertical * max(cos_tilt, 0.0) / c_min**2
        return float(np.clip(thrust, self.limits.thrust_min_n, self.limits.thrust_max_n))

    @property
    def holding(self) -> bool:
        """Return True once the position is latched (hold, landing, landed): the faster loops fly."""
        return self.phase is not FailsafePhase.ARREST

    def hold_gain_scale(self) -> float:
        """Return the factor (<= 1) on the hold gains for the command period seen (1 when unknown)."""
        if self.period_s is None:
            return 1.0
        return min(1.0, HOLD_GAIN_STEP_MAX / (self.gains.hold_rate_gain_per_s * self.period_s))

    def _gain(self, arrest: float, hold: float) -> float:
        """Return the loop gain [1/s]: the arrest gain, or the scaled hold gain (not below both)."""
        return max(min(arrest, hold), self.hold_gain_scale() * hold) if self.holding else arrest

    def euler_rate_feedforward_radps(self, x: np.ndarray) -> np.ndarray:
        """Return the body rates (3,) [rad/s] that cancel the estimated roll and pitch rows of w.

        The Euler rates are T(phi, theta) omega + w_e; the body rates -T^-1 (w_phi, w_theta, 0) keep
        roll and pitch where the attitude loop puts them (yaw stays free). Used while holding only.
        """
        if not self.holding:
            return np.zeros(3)
        w_phi, w_theta = self.disturbance_estimate[6], self.disturbance_estimate[7]
        phi = x[6]
        return -np.array([w_phi, math.cos(phi) * w_theta, -math.sin(phi) * w_theta])

    def body_rate_demand(self, x: np.ndarray, b3_des: np.ndarray) -> np.ndarray:
        """Return the body-rate demand (3,) [rad/s] that turns the body z axis onto b3_des (unit, world)."""
        rot = rotation_matrix(x[6], x[7], x[8])
        b3 = rot[:, 2]
        axis = np.cross(b3, b3_des)
        s = float(np.linalg.norm(axis))
        angle = math.atan2(s, float(b3 @ b3_des))
        feedforward = self.euler_rate_feedforward_radps(x)
        if angle < 1e-9:
            return feedforward
        # Exactly inverted: any horizontal axis will do; take the body x axis.
        axis_body = rot.T @ (axis / s) if s > 1e-9 else np.array([1.0, 0.0, 0.0])
        axis_body[2] = 0.0  # perpendicular to b3 already; drop round-off so yaw stays free
        axis_body /= np.linalg.norm(axis_body)
        g = self.gains
        gain = self._gain(g.attitude_gain_per_s, g.hold_attitude_gain_per_s)
        rate = min(gain * angle, math.sqrt(2.0 * self._alpha * angle), g.body_rate_max_radps)
        return rate * axis_body + feedforward

    def torque_nm(self, x: np.ndarray, rate_des: np.ndarray) -> np.ndarray:
        """Return the body torque (3,) [N m] tracking rate_des, gyroscopic term and estimated w cancelled."""
        omega = x[9:12]
        jw = self._inertia * omega
        gain = self._gain(self.gains.rate_gain_per_s, self.gains.hold_rate_gain_per_s)
        tau = self._inertia * (gain * (rate_des - omega) - self.disturbance_estimate[9:12])
        return np.clip(tau + np.cross(omega, jw), -self._torque_max, self._torque_max)

    def _estimate_disturbance(self, x: np.ndarray, t_s: float) -> None:
        """Estimate w as the last step's state change minus the model's (trapezoid), as an estimator would.

        The position rows give the ground velocity (p' = v + w_p), the velocity and body-rate rows
        the force and torque the inputs cancel, the roll and pitch rows a rate fed forward while
        holding. They are bounded: w_p by ``POSITION_ROW_MAX_MPS``, w_v by g, w_e by
        ``EULER_ROW_MAX_RADPS``, w_omega by the torque limit's angular acceleration.
        """
        if self._previous is None:
            return
        t0, x0, u0 = self._previous
        dt = t_s - t0
        if not 1e-6 < dt <= 0.1:
            return
        model = 0.5 * (dynamics_numpy(x0, u0, self.vehicle) + dynamics_numpy(x, u0, self.vehicle))
        w = (x - x0) / dt - model
        w[0:3] = np.clip(w[0:3], -POSITION_ROW_MAX_MPS, POSITION_ROW_MAX_MPS)
        w[3:6] = np.clip(w[3:6], -self.vehicle.gravity_mps2, self.vehicle.gravity_mps2)
        w[6:9] = np.clip(w[6:9], -EULER_ROW_MAX_RADPS, EULER_ROW_MAX_RADPS)
        w[9:12] = np.clip(w[9:12], -self._torque_max / self._inertia, self._torque_max / self._inertia)
        self.disturbance_estimate = w

    def command(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """Return u = [Fz, tau_x, tau_y, tau_z] (4,) within the limits for the true state x (12,) at t_s."""
        x = np.asarray(x, dtype=float)
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ValueError(f"failsafe needs a finite state of {NX} numbers, got {x!r}")
        if self._previous is not None and t_s - self._previous[0] > 1e-6:
            self.period_s = float(t_s - self._previous[0])
        self._estimate_disturbance(x, t_s)
        self._update_phase(x)
        a_des = self.desired_acceleration(x, t_s)
        f_des = a_des + np.array([0.0, 0.0, self.vehicle.gravity_mps2])
        b3_des = f_des / np.linalg.norm(f_des)
        u = np.empty(NU)
        u[0] = self.thrust_n(x, a_des)
        u[1:4] = self.torque_nm(x, self.body_rate_demand(x, b3_des))
        u = self.limits.clip_input(u)
        self._previous = (float(t_s), x.copy(), u.copy())
        return u


def fly_failsafe(plant: Plant, failsafe: Failsafe, duration_s: float, period_s: float = 0.01) -> Trajectory:
    """Fly the plant with the failsafe for duration_s [s], the input recomputed every period_s [s].

    Returns every fine integration step (the plant's own RK4), start point included.
    """
    times, states = [np.array([plant.time_s])], [plant.state[None, :]]
    n = int(round(duration_s / period_s))
    failsafe.reset(plant.time_s)
    for _ in range(n):
        path = plant.advance_dense(failsafe.command(plant.state, plant.time_s), period_s)
        times.append(path.times_s[1:])
        states.append(path.states[1:])
    return Trajectory(np.concatenate(times), np.concatenate(states))

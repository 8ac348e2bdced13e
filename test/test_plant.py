"""The simulated plant against analytic solutions and the convergence order of RK4."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_plant.disturbances import COMPONENTS, PROFILES, make_disturbance
from sim_plant.plant import (
    InputStatus,
    Mismatch,
    NonFiniteInputError,
    NonFiniteStateError,
    Plant,
    plant_from_config,
)
from vhmpc_ros.core.model import Drag, hover_input
from vhmpc_ros.core.params import (
    Config,
    ConfigError,
    Limits,
    PlantSettings,
    VehicleParams,
    load_config,
    settings_from_mapping,
)

VP = VehicleParams()
LIM = Limits()
G = VP.gravity_mps2


def _rest(position_m: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> np.ndarray:
    x = np.zeros(12)
    x[0:3] = position_m
    x[8] = yaw_rad
    return x


def _config_with_plant(**plant: object) -> Config:
    """Return the default config with plant parameters replaced (nested blocks merged key by key)."""
    cfg = load_config()
    section = dataclasses.asdict(cfg.plant)
    for key, value in plant.items():
        section[key] = {**section[key], **value} if isinstance(value, dict) else value
    return dataclasses.replace(cfg, plant=settings_from_mapping(PlantSettings, section))


def test_hover_is_an_equilibrium() -> None:
    x0 = _rest((1.0, -2.0, 3.0), yaw_rad=0.7)
    plant = Plant(VP, LIM, 0.005, x0=x0)
    x = plant.advance(hover_input(VP), 5.0)
    assert np.max(np.abs(x - x0)) < 1e-9
    assert plant.time_s == 5.0
    assert plant.steps_taken == 1000
    assert plant.max_disturbance_norm == 0.0


@pytest.mark.parametrize("disturbed", [False, True])
def test_rk4_converges_with_order_four(disturbed: bool) -> None:
    # An aggressive manoeuvre: moving, tilting, spinning; optionally under a sinusoidal w on all
    # 12 components, which must not spoil the order (w is evaluated at the RK4 stage times).
    u = np.array([8.0, 0.05, -0.04, 0.02])
    x0 = _rest()
    x0[3:6] = [1.0, 0.0, 0.5]

    def final_state(step_s: float) -> np.ndarray:
        w = make_disturbance("sinusoid", 3.0, "all", seed=1, frequency_hz=2.0) if disturbed else None
        return Plant(VP, LIM, step_s, w, x0=x0).advance(u, 1.0)

    reference = final_state(0.005 / 16)
    errors = [np.linalg.norm(final_state(0.005 / 2**k) - reference) for k in range(3)]
    orders = [math.log2(errors[k] / errors[k + 1]) for k in range(2)]
    assert errors[0] < 1e-6
    assert all(3.7 < p < 4.3 for p in orders), (errors, orders)


def test_constant_vertical_disturbance_in_hover_is_a_parabola() -> None:
    w_mps2 = 1.7
    w_fn = make_disturbance("constant", w_mps2, "translational", direction=[0.0, 0.0, 1.0])
    plant = Plant(VP, LIM, 0.005, w_fn)
    traj = plant.advance_dense(hover_input(VP), 2.0)
    np.testing.assert_allclose(traj.states[:, 2], 0.5 * w_mps2 * traj.times_s**2, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(traj.states[:, 5], w_mps2 * traj.times_s, rtol=1e-11, atol=1e-13)
    assert np.all(traj.states[:, [0, 1, 3, 4, 6, 7, 8, 9, 10, 11]] == 0.0)
    assert plant.max_disturbance_norm == pytest.approx(w_mps2, rel=1e-15)
    np.testing.assert_allclose(plant.last_disturbance[3:6], [0.0, 0.0, w_mps2])


def test_free_fall_without_thrust() -> None:
    plant = Plant(VP, LIM, 0.005, x0=_rest((0.0, 0.0, 50.0)))
    traj = plant.advance_dense(np.zeros(4), 3.0)
    np.testing.assert_allclose(traj.states[:, 2], 50.0 - 0.5 * G * traj.times_s**2, rtol=1e-12)
    np.testing.assert_allclose(traj.states[:, 5], -G * traj.times_s, rtol=1e-12, atol=1e-13)


def test_out_of_range_input_is_saturated_and_counted() -> None:
    plant = Plant(VP, LIM, 0.005)
    assert plant.set_input([1.0, 0.1, -0.1, 0.05]) is InputStatus.ACCEPTED
    assert plant.saturation_count == 0
    assert plant.set_input([100.0, 1.0, -1.0, -0.5]) is InputStatus.SATURATED
    np.testing.assert_array_equal(
        plant.input, [LIM.thrust_max_n, LIM.torque_xy_max_nm, -LIM.torque_xy_max_nm, -LIM.torque_z_max_nm]
    )
    plant.advance([-3.0, 0.0, 0.0, 0.0], 0.01)
    assert plant.last_input_status is InputStatus.SATURATED
    assert plant.input[0] == LIM.thrust_min_n
    assert plant.saturation_count == 2


@pytest.mark.parametrize(
    "bad", [[math.nan, 0.0, 0.0, 0.0], [1.0, math.inf, 0.0, 0.0], [1.0, 0.0, 0.0], "thrust", None]
)
def test_non_finite_input_is_rejected_and_the_previous_one_kept(bad: object) -> None:
    plant = Plant(VP, LIM, 0.005)
    plant.advance([5.0, 0.0, 0.0, 0.01], 0.1)
    before_x, before_u, before_t = plant.state, plant.input, plant.time_s
    assert plant.set_input(bad) is InputStatus.REJECTED
    np.testing.assert_array_equal(plant.input, before_u)
    if bad is not None:  # None means "hold the current input" to advance
        with pytest.raises(NonFiniteInputError):
            plant.advance(bad, 0.1)
        assert plant.rejected_input_count == 2
    np.testing.assert_array_equal(plant.state, before_x)
    np.testing.assert_array_equal(plant.input, before_u)
    assert plant.time_s == before_t


def test_heavier_plant_sinks_under_nominal_hover_thrust() -> None:
    scale = 1.25
    cfg = _config_with_plant(mismatch={"mass_scale": scale})
    plant = plant_from_config(cfg, x0=_rest((0.0, 0.0, 10.0)))
    assert plant.vehicle.mass_kg == pytest.approx(scale * VP.mass_kg)
    traj = plant.advance_dense(hover_input(VP), 2.0)  # the planner's idea of hover
    accel_mps2 = G / scale - G
    np.testing.assert_allclose(traj.states[:, 2], 10.0 + 0.5 * accel_mps2 * traj.times_s**2, rtol=1e-12)


def test_inertia_scale_slows_the_angular_response() -> None:
    scale = 2.0
    vehicle = Mismatch(inertia_scale=scale).vehicle(VP)
    plant = Plant(vehicle, LIM, 0.005)
    tau_nm = 0.01
    x = plant.advance([0.0, tau_nm, 0.0, 0.0], 0.5)
    assert x[9] == pytest.approx(tau_nm * 0.5 / (scale * VP.inertia_xx_kgm2), rel=1e-12)


def test_linear_drag_decays_velocity_exponentially() -> None:
    c = 0.3  # [N s/m]
    x0 = _rest((1.0, 2.0, 3.0))
    v0 = np.array([2.0, -1.0, 0.5])
    x0[3:6] = v0
    plant = Plant(VP, LIM, 0.005, drag=Drag(linear_n_per_mps=c), x0=x0)
    traj = plant.advance_dense(hover_input(VP), 4.0)  # thrust balances gravity, no tilt
    t = traj.times_s[:, None]
    decay = np.exp(-c * t / VP.mass_kg)
    np.testing.assert_allclose(traj.states[:, 3:6], v0 * decay, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(
        traj.states[:, 0:3], x0[0:3] + v0 * VP.mass_kg / c * (1.0 - decay), rtol=1e-9, atol=1e-12
    )


def test_angular_drag_decays_body_rate_exponentially() -> None:
    c = 2e-3  # [N m s/rad]
    x0 = _rest((0.0, 0.0, 100.0))
    x0[9] = 1.5  # roll rate [rad/s]
    plant = Plant(VP, LIM, 0.005, drag=Drag(angular_nm_per_radps=c), x0=x0)
    traj = plant.advance_dense(np.zeros(4), 2.0)
    decay = np.exp(-c * traj.times_s / VP.inertia_xx_kgm2)
    np.testing.assert_allclose(traj.states[:, 9], 1.5 * decay, rtol=1e-9)
    np.testing.assert_allclose(traj.states[:, 6], 1.5 * VP.inertia_xx_kgm2 / c * (1 - decay), rtol=1e-9)


def test_adversarial_disturbance_pushes_away_from_the_target() -> None:
    w_fn = make_disturbance("adversarial", 0.8, "all")
    plant = Plant(VP, LIM, 0.005, w_fn)
    x = plant.advance(hover_input(VP), 2.0, target=np.array([10.0, 0.0, 0.0]))
    assert x[0] == pytest.approx(-0.5 * 0.8 * 2.0**2, rel=1e-12)
    assert plant.max_disturbance_norm == pytest.approx(0.8, rel=1e-15)
    assert plant.advance(None, 0.5)[0] == pytest.approx(x[0] + x[3] * 0.5)  # no target: no push


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("components", sorted(COMPONENTS))
def test_applied_disturbance_respects_the_bound(profile: str, components: str) -> None:
    bound = 2.0
    w_fn = make_disturbance(profile, bound, components, seed=3, resample_period_s=0.1, mean_gap_s=0.2)
    plant = Plant(VP, LIM, 0.005, w_fn, x0=_rest((0.0, 0.0, 5.0)))
    plant.advance(hover_input(VP), 2.0, target=np.array([3.0, 4.0, 5.0]))
    assert plant.max_disturbance_norm <= bound * (1 + 1e-12)
    if profile != "none":
        assert plant.max_disturbance_norm > 0.5 * bound


def test_dense_output_with_a_shortened_last_step() -> None:
    plant = Plant(VP, LIM, 0.005, x0=_rest((0.0, 0.0, 1.0)))
    other = Plant(VP, LIM, 0.005, x0=_rest((0.0, 0.0, 1.0)))
    u = np.array([5.0, 0.01, 0.0, 0.0])
    traj = plant.advance_dense(u, 0.0123)
    np.testing.assert_allclose(traj.times_s, [0.0, 0.005, 0.01, 0.0123], rtol=0, atol=1e-15)
    assert traj.states.shape == (4, 12)
    np.testing.assert_array_equal(traj.states[-1], plant.state)
    np.testing.assert_array_equal(other.advance(u, 0.0123), plant.state)  # dense or not, same path
    assert plant.time_s == 0.0123 and plant.steps_taken == 3
    assert plant.advance_dense(u, 0.0).states.shape == (1, 12)


def test_split_calls_match_one_call() -> None:
    u = np.array([6.0, 0.02, -0.01, 0.005])
    one = Plant(VP, LIM, 0.005)
    many = Plant(VP, LIM, 0.005)
    x_one = one.advance(u, 1.0)
    x_many = many.advance(u, 0.1)
    for _ in range(9):
        x_many = many.advance(None, 0.1)  # hold the input
    np.testing.assert_allclose(x_many, x_one, rtol=1e-12, atol=1e-12)
    assert many.time_s == pytest.approx(1.0, abs=1e-14)


def test_diverging_state_is_not_committed() -> None:
    def broken(t: float, x: np.ndarray | None = None, target: np.ndarray | None = None) -> np.ndarray:
        return np.full(12, math.nan) if t > 0.05 else np.zeros(12)

    plant = Plant(VP, LIM, 0.005, broken)
    with pytest.raises(NonFiniteStateError):
        plant.advance(hover_input(VP), 0.1)
    np.testing.assert_array_equal(plant.state, np.zeros(12))
    assert plant.time_s == 0.0


@pytest.mark.parametrize("step_s", [0.0, -0.001, 0.006, math.nan])
def test_step_must_be_fine(step_s: float) -> None:
    with pytest.raises(ValueError, match="step_s"):
        Plant(VP, LIM, step_s)


@pytest.mark.parametrize("duration_s", [-0.1, math.inf, math.nan])
def test_bad_duration_is_rejected(duration_s: float) -> None:
    with pytest.raises(ValueError, match="duration_s"):
        Plant(VP, LIM).advance(None, duration_s)


def test_plant_from_default_config() -> None:
    cfg = load_config()
    plant = plant_from_config(cfg)
    assert plant.step_s == cfg.plant.integration_step_s
    assert plant.vehicle == cfg.vehicle
    assert plant.drag == Drag()
    np.testing.assert_array_equal(plant.state, np.zeros(12))


def test_plant_from_config_builds_disturbance_and_mismatch() -> None:
    cfg = _config_with_plant(
        disturbance={"bound": 1.5, "profile": "random", "components": "translational", "seed": 4},
        mismatch={"linear_drag_n_per_mps": 0.1, "angular_drag_nm_per_radps": 1e-4, "inertia_scale": 1.1},
    )
    plant = plant_from_config(cfg)
    assert plant.drag == Drag(0.1, 1e-4)
    assert plant.vehicle.inertia_zz_kgm2 == pytest.approx(1.1 * VP.inertia_zz_kgm2)
    plant.advance(None, 2.0)
    assert 0.0 < plant.max_disturbance_norm <= 1.5
    assert np.all(plant.last_disturbance[[0, 1, 2, 6, 7, 8, 9, 10, 11]] == 0.0)


@pytest.mark.parametrize(
    "plant_section",
    [
        {"disturbance": {"profile": "hurricane", "bound": 1.0}},
        {"disturbance": {"profile": "random", "bound": -1.0}},
        {"disturbance": {"profile": "random", "bound": 1.0, "components": "rotational"}},
        {"mismatch": {"mass_scale": 0.0}},
        {"mismatch": {"mass_scale": math.nan}},
        {"mismatch": {"linear_drag_n_per_mps": -0.1}},
        {"mismatch": {"mas_scale": 1.0}},
        {"integration_step_s": 0.01},
    ],
)
def test_plant_from_config_rejects_bad_values(plant_section: dict) -> None:
    with pytest.raises(ConfigError):
        plant_from_config(_config_with_plant(**plant_section))  # an unknown key fails in the parser
